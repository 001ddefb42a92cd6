"""The SAM6D pipeline: onboard objects once, then find and pose every instance in RGB-D frames.

    model = SAM6D.from_preset("builtin")
    templates = model.onboard(ObjectModel.from_mesh("obj.ply"), cache_dir="cache/")
    poses = model(Observation.from_files("rgb.png", "depth.png", "camera.json"), [templates])

This module only orchestrates: the stages come from the registries of ``sam6d.stages``, instance
selection from ``sam6d.matching.selection``, the result files from ``sam6d.io.results``.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from .config import PipelineConfig, apply_settings, preset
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


@contextmanager
def _timed(timings: dict[str, float], stage: str):
    t0 = time.perf_counter()
    yield
    timings[stage] = time.perf_counter() - t0


class SAM6D:
    """Segmenter -> ISM scorer -> pose estimator (-> refiner), built from a :class:`PipelineConfig`."""

    def __init__(self, config: PipelineConfig = PipelineConfig()):
        from .stages import DESCRIPTORS, POSE_ESTIMATORS, REFINERS, SEGMENTERS

        self.config = config
        self._renderer = None
        context = replace(config.context, renderer=lambda: self.renderer)
        self.segmenter = SEGMENTERS.build(config.segmenter, context)
        self.descriptor = DESCRIPTORS.build(config.descriptor, context)
        self.pose_estimator = POSE_ESTIMATORS.build(config.pose, context)
        self.refiner = REFINERS.build(config.refiner, context) if config.refiner is not None else None

    @classmethod
    def from_preset(cls, name: str = "builtin", settings: list[str] | dict | None = None, **overrides) -> SAM6D:
        """The named preset with fields overridden (``device="cuda"``) and dotted ``settings`` applied
        (``["pose.iterations=20"]``, see :func:`sam6d.config.apply_settings`)."""
        config = preset(name, **overrides)
        return cls(apply_settings(config, settings) if settings else config)

    @property
    def renderer(self):
        if self._renderer is None:
            from .render import make_renderer

            self._renderer = make_renderer(self.config.renderer)
        return self._renderer

    def onboard(
        self, obj: ObjectModel | str | Path, cache_dir: str | Path | None = None, units: str = "mm", object_id: int = 1
    ) -> ObjectTemplates:
        """Render, describe and prepare one object (cached in ``cache_dir`` when given)."""
        from .onboarding.templates import component_key, onboard

        if not isinstance(obj, ObjectModel):
            obj = ObjectModel.from_mesh(obj, units=units, object_id=object_id)
        pose = self.pose_estimator
        return onboard(
            obj, self.renderer, self.descriptor, self.config.onboarding, cache_dir, [pose.prepare], component_key(pose)
        )

    def __call__(self, observation: Observation, templates: list[ObjectTemplates]) -> PoseEstimates:
        return self.run(observation, templates).poses

    def run(self, observation: Observation, templates: list[ObjectTemplates]) -> PipelineResult:
        """All stages on one frame, for any number of objects and instances."""
        from .io.validate import check_pipeline_inputs

        by_id = check_pipeline_inputs(observation, templates)
        timings: dict[str, float] = {}
        with _timed(timings, "segmentation"):
            proposals = self.segmenter(observation)
        with _timed(timings, "matching"):
            detections = self._match(observation, proposals, templates)
        if self.pose_estimator.interprets_scene:
            return self._run_scene_level(observation, proposals, detections, by_id, timings)
        return self._run_per_instance(observation, proposals, detections, by_id, timings)

    def _match(self, obs: Observation, proposals: Proposals, templates: list[ObjectTemplates]) -> Detections:
        """ISM scores of the proposals the scorer keeps (the others are never described)."""
        from .description.describe import describe_crops
        from .matching.ism import score_proposals, size_ok

        scored = np.nonzero(size_ok(proposals, self.config.ism))[0]
        if len(scored) == 0:
            return Detections.empty(*obs.depth.shape)
        sub = proposals.select(scored)
        query = describe_crops(self.descriptor, obs.rgb, sub.masks, sub.boxes)
        detections = score_proposals(obs, sub, query, templates, self.config.ism)
        detections.proposal_index = scored[detections.proposal_index]
        return detections

    def _run_per_instance(
        self,
        obs: Observation,
        proposals: Proposals,
        detections: Detections,
        by_id: dict[int, ObjectTemplates],
        timings: dict[str, float],
    ) -> PipelineResult:
        """Instance groups first, one pose per group, optional refinement, then the final filter."""
        from .matching.selection import best_pose_per_group, filter_poses, select_instance_groups

        selection = self.config.selection
        with _timed(timings, "pose"):
            groups = select_instance_groups(detections, selection)
            flat = np.array([i for g in groups for i in g], dtype=np.int64)
            poses = self.pose_estimator(obs, detections.select(flat), by_id)
            poses.detection_index = flat[poses.detection_index] if len(poses) else poses.detection_index
            poses = best_pose_per_group(obs, poses, groups, detections, by_id, self.pose_estimator)
        if self.refiner is not None:
            with _timed(timings, "refine"):
                poses = self.refiner(obs, poses, by_id)
        poses = filter_poses(poses, by_id, selection)
        instances = np.array([g[0] for g in groups], dtype=np.int64)
        return PipelineResult(proposals, detections, poses, instances, timings)

    def _run_scene_level(
        self,
        obs: Observation,
        proposals: Proposals,
        detections: Detections,
        by_id: dict[int, ObjectTemplates],
        timings: dict[str, float],
    ) -> PipelineResult:
        """A pose stage that interprets the whole scene takes every scored proposal as evidence and
        returns the accepted instances; they become the detections of the result."""
        with _timed(timings, "pose"):
            poses = self.pose_estimator(obs, detections, by_id)
            poses = poses.select(np.nonzero(poses.scores >= self.config.pose_threshold)[0])
        instances = Detections.from_poses(poses)
        poses.detection_index = np.arange(len(poses), dtype=np.int64)
        return PipelineResult(proposals, instances, poses, np.arange(len(poses), dtype=np.int64), timings)
