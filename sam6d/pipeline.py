"""The SAM6D pipeline: onboard objects once, then find and pose every instance in RGB-D frames.

    model = SAM6D.from_preset("builtin")
    templates = model.onboard(ObjectModel.from_mesh("obj.ply"), cache_dir="cache/")
    poses = model(Observation.from_files("rgb.png", "depth.png", "camera.json"), [templates])
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from .config import PipelineConfig, preset
from .errors import InputError
from .types import Detections, ObjectModel, ObjectTemplates, Observation, PoseEstimates, Proposals


@dataclass
class PipelineResult:
    """Everything one call produced: the stage outputs and per-stage wall times (s).

    ``detections`` are all scored proposals; ``instances`` indexes the ones taken as distinct
    object instances (what ``vis_ism.png`` shows); ``poses.detection_index`` indexes ``detections``.
    """

    proposals: Proposals
    detections: Detections
    poses: PoseEstimates
    instances: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)

    @cached_property
    def instance_detections(self) -> Detections:
        """The detections taken as instances (selected once, on first access)."""
        return self.detections.select(self.instances)

    @property
    def total_time(self) -> float:
        return float(sum(self.timings.values()))


def write_frame_outputs(out: str | Path, observation: Observation, result: PipelineResult,
                        templates: list[ObjectTemplates], suffix: str = "", vis_threshold: float = 0.0) -> None:
    """SAM-6D per-frame files in ``out``: detection_ism{suffix}.json, detection_pem{suffix}.json and
    the vis_ism{suffix}.png / vis_pem{suffix}.png drawings (poses scoring >= ``vis_threshold``)."""
    from .io.bop import write_detection_ism_json, write_detection_pem_json
    from .io.images import write_rgb
    from .viz import draw_detections, draw_poses
    out, obs, res = Path(out), observation, result
    sid, iid = obs.scene_id, obs.image_id
    write_detection_ism_json(out / f"detection_ism{suffix}.json", res.instance_detections, sid, iid,
                             res.timings.get("matching", 0.0))
    write_detection_pem_json(out / f"detection_pem{suffix}.json", res.poses, res.detections, sid, iid,
                             res.total_time)
    labels = {t.object_id: t.object.label for t in templates}
    write_rgb(out / f"vis_ism{suffix}.png", draw_detections(obs.rgb, res.instance_detections, labels))
    write_rgb(out / f"vis_pem{suffix}.png", draw_poses(obs.rgb, res.poses, {t.object_id: t for t in templates},
                                                     obs.K, threshold=vis_threshold))


def _variant(name: str, family: str, default: str) -> str | None:
    """"family" -> default variant, "family-variant" -> variant, anything else -> None."""
    if name == family:
        return default
    return name[len(family) + 1:] if name.startswith(family + "-") else None


def _build_segmenter(name: str, config: PipelineConfig):
    if name == "builtin":
        from .segmentation.builtin import BuiltinSegmenter
        return BuiltinSegmenter()
    sam = _variant(name, "sam", "vit-h")
    if sam in ("vit-h", "vit-l", "vit-b"):
        from .segmentation.sam import SamSegmenter, SamSegmenterConfig
        return SamSegmenter(SamSegmenterConfig(model_type=sam.replace("-", "_"), weights_dir=config.weights_dir,
                                               precision=config.precision, device=config.device))
    fast = _variant(name, "fastsam", "x")
    if fast in ("x", "s"):
        from .segmentation.fastsam import FastSamConfig, FastSamSegmenter
        return FastSamSegmenter(FastSamConfig(model=f"FastSAM-{fast}", weights_dir=config.weights_dir,
                                              precision=config.precision, device=config.device))
    raise InputError(f"unknown segmenter '{name}'; available: builtin, sam (= sam-vit-h), sam-vit-l, sam-vit-b, "
                     "fastsam (= fastsam-x), fastsam-s")


def _build_descriptor(name: str, config: PipelineConfig):
    if name == "handcrafted":
        from .description.handcrafted import HandcraftedDescriptor
        return HandcraftedDescriptor()
    arch = _variant(name, "dinov2", "vitl14")
    if arch is not None:
        from .description.dinov2 import Dinov2Config, Dinov2Descriptor
        return Dinov2Descriptor(Dinov2Config(arch=arch, weights_dir=config.weights_dir, precision=config.precision,
                                             device=config.device))
    raise InputError(f"unknown descriptor '{name}'; available: handcrafted, dinov2 (= dinov2-vitl14), "
                     "dinov2-vits14, dinov2-vitb14, dinov2-vitg14")


def _build_pose(name: str, config: PipelineConfig):
    if name == "builtin":
        from .pose.builtin import BuiltinPoseEstimator
        return BuiltinPoseEstimator(device=config.device)
    if name == "scene":
        from .pose.scene import ScenePoseEstimator
        return ScenePoseEstimator(device=config.device)
    if name == "sam6d":
        from .pose.pem.estimator import PemEstimatorConfig, PemPoseEstimator
        return PemPoseEstimator(PemEstimatorConfig(weights_dir=config.weights_dir, precision=config.precision),
                                device=config.device)
    raise InputError(f"unknown pose estimator '{name}'; available: builtin, scene, sam6d")


def _build_refiner(name: str | None, config: PipelineConfig):
    if name is None:
        return None
    if name == "icp":
        from .pose.refiner import DepthIcpRefiner
        return DepthIcpRefiner(device=config.device)
    raise InputError(f"unknown refiner '{name}'; available: icp")


class SAM6D:
    """Segmenter -> ISM scorer -> pose estimator (-> refiner), built from a :class:`PipelineConfig`."""

    def __init__(self, config: PipelineConfig = PipelineConfig()):
        from .matching.ism import IsmScoreConfig
        self.config = config
        self.segmenter = _build_segmenter(config.segmenter, config)
        self.descriptor = _build_descriptor(config.descriptor, config)
        self.pose_estimator = _build_pose(config.pose, config)
        self.refiner = _build_refiner(config.refiner, config)
        # box NMS would drop a whole object in favour of a higher-scoring part of it; the mask-
        # disjointness selection in _select_for_pose replaces it and keeps such segments as alternatives
        self.score_config = IsmScoreConfig(nms_iou=None)
        self._renderer = None

    @classmethod
    def from_preset(cls, name: str = "builtin", **overrides) -> "SAM6D":
        return cls(preset(name, **overrides))

    @property
    def renderer(self):
        if self._renderer is None:
            from .render import make_renderer
            self._renderer = make_renderer(self.config.renderer)
        return self._renderer

    def onboard(self, obj: ObjectModel | str | Path, cache_dir: str | Path | None = None,
                units: str = "mm", object_id: int = 1) -> ObjectTemplates:
        """Render, describe and prepare one object (cached in ``cache_dir`` when given)."""
        from .onboarding.templates import component_key, onboard
        if not isinstance(obj, ObjectModel):
            obj = ObjectModel.from_mesh(obj, units=units, object_id=object_id)
        pose = self.pose_estimator
        prepare = [pose.prepare] if hasattr(pose, "prepare") else []
        return onboard(obj, self.renderer, self.descriptor, self.config.onboarding, cache_dir, prepare,
                       component_key(pose))

    def __call__(self, observation: Observation, templates: list[ObjectTemplates]) -> PoseEstimates:
        return self.run(observation, templates).poses

    def run(self, observation: Observation, templates: list[ObjectTemplates]) -> PipelineResult:
        """All stages on one frame, for any number of objects and instances."""
        from .io.validate import check_mesh_units, check_run_inputs
        from .description.describe import describe_crops
        from .matching.ism import score_proposals, size_ok
        check_run_inputs(observation, templates)
        if not templates:
            raise InputError("no object templates given; onboard at least one object with model.onboard(mesh)")
        by_id = {t.object_id: t for t in templates}
        if len(by_id) != len(templates):
            raise InputError("two onboarded objects share an object_id; give each object its own object_id")
        valid = observation.depth[observation.depth > 0]
        for t in templates:
            check_mesh_units(t.object, float(np.median(valid)))
        timings: dict[str, float] = {}
        H, W = observation.depth.shape

        t0 = time.perf_counter()
        proposals = self.segmenter(observation)
        timings["segmentation"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        scored = np.nonzero(size_ok(proposals, self.score_config))[0]   # the scorer drops the rest anyway
        if len(scored):
            sub = proposals.select(scored)
            query = describe_crops(self.descriptor, observation.rgb, sub.masks, sub.boxes)
            detections = score_proposals(observation, sub, query, templates, self.score_config)
            detections.proposal_index = scored[detections.proposal_index]
        else:
            detections = Detections.empty(H, W)
        timings["matching"] = time.perf_counter() - t0

        if getattr(self.pose_estimator, "interprets_scene", False):
            return self._run_scene_level(observation, proposals, detections, by_id, timings)

        t0 = time.perf_counter()
        groups = self._select_for_pose(detections)
        flat = np.array([i for g in groups for i in g], dtype=np.int64)
        poses = self.pose_estimator(observation, detections.select(flat), by_id)
        poses.detection_index = flat[poses.detection_index] if len(poses) else poses.detection_index
        poses = self._best_per_group(observation, poses, groups, detections, by_id)
        timings["pose"] = time.perf_counter() - t0

        if self.refiner is not None:
            t0 = time.perf_counter()
            poses = self.refiner(observation, poses, by_id)
            timings["refine"] = time.perf_counter() - t0
        poses = self._filter_poses(poses, by_id)
        instances = np.array([g[0] for g in groups], dtype=np.int64)
        return PipelineResult(proposals, detections, poses, instances, timings)

    def _run_scene_level(self, obs: Observation, proposals: Proposals, detections: Detections,
                         by_id: dict[int, ObjectTemplates], timings: dict[str, float]) -> PipelineResult:
        """A pose stage that interprets the whole scene takes every scored proposal as evidence and
        returns the accepted instances; they become the detections of the result."""
        t0 = time.perf_counter()
        self.pose_estimator.renderer = self.renderer       # one GL context for onboarding and verification
        poses = self.pose_estimator(obs, detections, by_id)
        poses = poses.select(np.nonzero(poses.scores >= self.config.pose_threshold)[0])
        timings["pose"] = time.perf_counter() - t0
        instances = Detections.from_poses(poses)
        poses.detection_index = np.arange(len(poses), dtype=np.int64)
        return PipelineResult(proposals, instances, poses, np.arange(len(poses), dtype=np.int64), timings)

    def _select_for_pose(self, det: Detections) -> list[list[int]]:
        """Groups of detection indices for the pose stage: a primary first, then its alternatives.

        Visible instances do not overlap in the image, so greedily by score a detection is not a
        new instance when more than ``max_overlap`` of its mask is already claimed by a better one
        (of any object): this removes object parts and duplicates that box NMS cannot see. Such a
        detection of the *same* object scoring >= ``alternative_ratio`` x the primary becomes one of
        its (at most ``max_alternatives``) alternatives: a segment that is larger or smaller than
        the primary (a mug with or without its handle) and may support a better pose.
        """
        cfg = self.config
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
                if (int(oids[p]) == oid and len(g) <= cfg.max_alternatives and
                        scores[i] >= cfg.alternative_ratio * scores[p] and
                        np.count_nonzero(masks[i] & masks[p]) > cfg.max_overlap * min(area, areas[p])):
                    g.append(int(i))
                    break
        return groups

    def _best_per_group(self, obs: Observation, poses: PoseEstimates, groups: list[list[int]],
                        det: Detections, by_id: dict[int, ObjectTemplates]) -> PoseEstimates:
        """One pose per group: the estimator's ``select_best`` on the union of the group's masks."""
        keep = []
        for g in groups:
            cand = np.nonzero(np.isin(poses.detection_index, g))[0]
            if len(cand) == 0:
                continue
            if len(cand) > 1 and hasattr(self.pose_estimator, "select_best"):
                union = np.logical_or.reduce(det.masks[g])
                tpl = by_id[int(det.object_ids[g[0]])]
                keep.append(cand[self.pose_estimator.select_best(obs, poses.select(cand), union, tpl)])
            else:
                keep.append(cand[int(np.argmax(poses.scores[cand]))])
        return poses.select(np.array(keep, dtype=np.int64))

    def _filter_poses(self, poses: PoseEstimates, by_id: dict[int, ObjectTemplates]) -> PoseEstimates:
        """Drop low scores, merge duplicates of one instance, sort by score."""
        order = [i for i in np.argsort(-poses.scores) if poses.scores[i] >= self.config.pose_threshold]
        kept: list[int] = []
        for i in order:
            oid = int(poses.object_ids[i])
            lim = self.config.duplicate_distance * by_id[oid].object.diameter
            centre = poses.R[i] @ by_id[oid].object.center + poses.t[i]
            if all(int(poses.object_ids[j]) != oid or
                   np.linalg.norm(poses.R[j] @ by_id[oid].object.center + poses.t[j] - centre) > lim for j in kept):
                kept.append(i)
        return poses.select(np.array(kept, dtype=np.int64))
