"""From scored detections to instances, and from poses to one pose per instance.

Visible instances do not overlap in the image, so detections are taken greedily by score and one
whose mask is mostly claimed by a better detection (of any object) is not a new instance: this
removes object parts and duplicates that box NMS cannot see. Such a detection of the *same*
object scoring nearly as well becomes an alternative segment of the better one (a mug with or
without its handle), and the pose that best explains the union of the group's masks is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..types import Detections, ObjectTemplates, Observation, PoseEstimates

__all__ = ["SelectionConfig", "select_instance_groups", "best_pose_per_group", "filter_poses"]


@dataclass(frozen=True)
class SelectionConfig:
    detection_threshold: float = 0.2  # ISM score a detection needs to reach the pose stage
    max_instances_per_object: int = 8  # best detections per object sent to the pose stage
    max_overlap: float = 0.3  # a detection mostly inside a better one is not a new instance
    max_alternatives: int = 1  # ... but may be posed as an alternative segment of it
    alternative_ratio: float = 0.8  # if it scores at least this x the better one
    pose_threshold: float = 0.15  # final score a pose needs to be kept
    duplicate_distance: float = 0.3  # poses of one object closer than this x diameter are merged


def select_instance_groups(det: Detections, cfg: SelectionConfig) -> list[list[int]]:
    """Groups of detection indices for the pose stage: a primary first, then its alternatives.

    Greedily by score, a detection is not a new instance when more than ``max_overlap`` of its
    mask is already claimed; a same-object one scoring >= ``alternative_ratio`` x the primary and
    overlapping it becomes one of its (at most ``max_alternatives``) alternatives.
    """
    masks, scores, oids = det.masks, det.scores, det.object_ids
    areas = np.count_nonzero(masks, axis=(1, 2))
    order = np.argsort(-scores, kind="stable")
    order = order[~(scores[order] < cfg.detection_threshold) & (areas[order] > 0)]
    claimed = np.zeros(masks.shape[1:], bool)
    groups: list[list[int]] = []
    per_object: dict[int, int] = {}
    for i in order:
        oid, area = int(oids[i]), areas[i]
        if np.count_nonzero(masks[i] & claimed) <= cfg.max_overlap * area:
            if per_object.get(oid, 0) < cfg.max_instances_per_object:
                claimed |= masks[i]
                groups.append([int(i)])
                per_object[oid] = per_object.get(oid, 0) + 1
            continue
        for g in groups:
            p = g[0]
            if (
                int(oids[p]) == oid
                and len(g) <= cfg.max_alternatives
                and scores[i] >= cfg.alternative_ratio * scores[p]
                and np.count_nonzero(masks[i] & masks[p]) > cfg.max_overlap * min(area, areas[p])
            ):
                g.append(int(i))
                break
    return groups


def best_pose_per_group(
    obs: Observation,
    poses: PoseEstimates,
    groups: list[list[int]],
    det: Detections,
    templates: dict[int, ObjectTemplates],
    pose_stage,
) -> PoseEstimates:
    """One pose per group: the pose stage's ``select_best`` on the union of the group's masks."""
    keep = []
    for g in groups:
        cand = np.nonzero(np.isin(poses.detection_index, g))[0]
        if len(cand) == 0:
            continue
        if len(cand) > 1:
            union = np.logical_or.reduce(det.masks[g])
            tpl = templates[int(det.object_ids[g[0]])]
            keep.append(cand[pose_stage.select_best(obs, poses.select(cand), union, tpl)])
        else:
            keep.append(cand[0])
    return poses.select(np.array(keep, dtype=np.int64))


def filter_poses(poses: PoseEstimates, templates: dict[int, ObjectTemplates], cfg: SelectionConfig) -> PoseEstimates:
    """Drop scores under ``pose_threshold``, merge duplicates of one instance, sort by score."""
    order = [i for i in np.argsort(-poses.scores) if poses.scores[i] >= cfg.pose_threshold]
    kept: list[int] = []
    for i in order:
        oid = int(poses.object_ids[i])
        lim = cfg.duplicate_distance * templates[oid].object.diameter
        centre = poses.R[i] @ templates[oid].object.center + poses.t[i]
        if all(
            int(poses.object_ids[j]) != oid
            or np.linalg.norm(poses.R[j] @ templates[oid].object.center + poses.t[j] - centre) > lim
            for j in kept
        ):
            kept.append(i)
    return poses.select(np.array(kept, dtype=np.int64))
