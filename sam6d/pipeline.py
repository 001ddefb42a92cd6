"""The SAM6D pipeline: onboard objects once, then find and pose every instance in RGB-D frames.

    model = SAM6D.from_preset("builtin")
    templates = model.onboard(ObjectModel.from_mesh("obj.ply"), cache_dir="cache/")
    poses = model(Observation.from_files("rgb.png", "depth.png", "camera.json"), [templates])
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import PipelineConfig, preset
from .errors import InputError
from .types import Detections, ObjectModel, ObjectTemplates, Observation, PoseEstimates, Proposals


@dataclass
class PipelineResult:
    """Everything one call produced: the stage outputs and per-stage wall times (s)."""

    proposals: Proposals
    detections: Detections
    poses: PoseEstimates
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def total_time(self) -> float:
        return float(sum(self.timings.values()))


def _build_segmenter(name: str, config: PipelineConfig):
    if name == "builtin":
        from .segmentation.builtin import BuiltinSegmenter
        return BuiltinSegmenter()
    raise InputError(f"unknown segmenter '{name}'; available: builtin")


def _build_descriptor(name: str, config: PipelineConfig):
    if name == "handcrafted":
        from .scoring.builtin_descriptor import HandcraftedDescriptor
        return HandcraftedDescriptor()
    raise InputError(f"unknown descriptor '{name}'; available: handcrafted")


def _build_pose(name: str, config: PipelineConfig):
    if name == "builtin":
        from .pose.builtin import BuiltinPoseEstimator
        return BuiltinPoseEstimator(device=config.device)
    raise InputError(f"unknown pose estimator '{name}'; available: builtin")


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
        from .scoring.ism import IsmScoreConfig
        self.config = config
        self.segmenter = _build_segmenter(config.segmenter, config)
        self.descriptor = _build_descriptor(config.descriptor, config)
        self.pose_estimator = _build_pose(config.pose, config)
        self.refiner = _build_refiner(config.refiner, config)
        self.score_config = IsmScoreConfig()
        self._renderer = None

    @classmethod
    def from_preset(cls, name: str = "builtin", **overrides) -> "SAM6D":
        return cls(preset(name, **overrides))

    @property
    def renderer(self):
        if self._renderer is None:
            from .onboarding.renderer import make_renderer
            self._renderer = make_renderer(self.config.renderer)
        return self._renderer

    def onboard(self, obj: ObjectModel | str | Path, cache_dir: str | Path | None = None,
                units: str = "mm", object_id: int = 1) -> ObjectTemplates:
        """Render, describe and prepare one object (cached in ``cache_dir`` when given)."""
        from .onboarding.templates import onboard
        if not isinstance(obj, ObjectModel):
            obj = ObjectModel.from_mesh(obj, units=units, object_id=object_id)
        pose = self.pose_estimator
        prepare = [pose.prepare] if hasattr(pose, "prepare") else []
        key = f"{pose.name}:{getattr(pose, 'config', None)!r}"
        return onboard(obj, self.renderer, self.descriptor, self.config.onboarding, cache_dir, prepare, key)

    def __call__(self, observation: Observation, templates: list[ObjectTemplates]) -> PoseEstimates:
        return self.run(observation, templates).poses

    def run(self, observation: Observation, templates: list[ObjectTemplates]) -> PipelineResult:
        """All stages on one frame, for any number of objects and instances."""
        from .io.validate import check_mesh_units
        from .scoring.describe import describe_crops
        from .scoring.ism import score_proposals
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
        if len(proposals):
            query = describe_crops(self.descriptor, observation.rgb, proposals.masks, proposals.boxes)
            detections = score_proposals(observation, proposals, query, templates, self.score_config)
        else:
            detections = Detections.empty(H, W)
        timings["matching"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        selected = self._select_for_pose(detections)
        poses = self.pose_estimator(observation, detections.select(selected), by_id)
        poses.detection_index = selected[poses.detection_index] if len(poses) else poses.detection_index
        timings["pose"] = time.perf_counter() - t0

        if self.refiner is not None:
            t0 = time.perf_counter()
            poses = self.refiner(observation, poses, by_id)
            timings["refine"] = time.perf_counter() - t0
        poses = self._filter_poses(poses, by_id)
        return PipelineResult(proposals, detections, poses, timings)

    def _select_for_pose(self, det: Detections) -> np.ndarray:
        """Indices of detections sent to the pose stage, best first.

        Visible instances do not overlap in the image, so greedily by score a detection is dropped
        when more than ``max_overlap`` of its mask is already claimed by a better one (of any
        object): this removes object parts and duplicates that box NMS cannot see. At most
        ``max_instances_per_object`` per object, each scoring >= ``detection_threshold``.
        """
        cfg = self.config
        claimed = np.zeros(det.masks.shape[1:], bool)
        per_object: dict[int, int] = {}
        keep = []
        for i in np.argsort(-det.scores, kind="stable"):
            oid = int(det.object_ids[i])
            if det.scores[i] < cfg.detection_threshold or per_object.get(oid, 0) >= cfg.max_instances_per_object:
                continue
            area = det.masks[i].sum()
            if area == 0 or (det.masks[i] & claimed).sum() > cfg.max_overlap * area:
                continue
            claimed |= det.masks[i]
            per_object[oid] = per_object.get(oid, 0) + 1
            keep.append(i)
        return np.array(sorted(keep), dtype=np.int64)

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
