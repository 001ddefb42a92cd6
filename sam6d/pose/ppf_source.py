"""PPF as a hypothesis source of the scene-level pose stage: the model table is built at
onboarding (cached in ``templates.extras``), the scene cloud once per image and voxel size."""

from __future__ import annotations

import numpy as np

from ..geometry.mesh_ops import sample_surface
from ..types import Detections, ObjectTemplates, Observation
from .ppf import PpfConfig, PpfModel, ppf_hypotheses
from .scene_cloud import SceneClouds

PPF_KEY = "ppf_model"
# references: one point in 8 of the object's candidate segments (with the denser scene cloud of
# scene_cloud, 8 scored as 4 had on the hard sets, AR 0.391 vs 0.395 over the three, in less time)
PPF_CONFIG = PpfConfig(mask_ref_stride=8)
MODEL_SAMPLES = 20000  # dense surface samples the model table is subsampled from


def prepare_ppf(templates: ObjectTemplates, config: PpfConfig = PPF_CONFIG) -> PpfModel:
    """The object's PPF model, built once and stored in ``templates.extras``."""
    if PPF_KEY in templates.extras:
        return PpfModel.from_arrays(templates.extras[PPF_KEY])
    obj = templates.object
    pts, nrm = sample_surface(obj.vertices, obj.faces, MODEL_SAMPLES, seed=config.seed)
    model = PpfModel.build(pts, nrm, obj.diameter, config)
    templates.extras[PPF_KEY] = model.to_arrays()
    return model


def _cached_model(templates: ObjectTemplates, cache: dict, config: PpfConfig) -> PpfModel:
    models = cache.setdefault("ppf_models", {})
    key = (templates.object.content_hash(), config)
    if key not in models:
        if len(models) >= 32:
            models.pop(next(iter(models)))
        models[key] = prepare_ppf(templates, config)
    return models[key]


def _regions(det: Detections) -> np.ndarray | None:
    """(N, H, W) bool masks of the given detections, each dilated by 4 px (None without any)."""
    import cv2

    if not len(det):
        return None
    k = np.ones((9, 9), np.uint8)
    return np.stack([cv2.dilate(m.astype(np.uint8), k) > 0 for m in det.masks])


def ppf_pose_hypotheses(
    obs: Observation,
    tpl: ObjectTemplates,
    cache: dict,
    n: int,
    det: Detections,
    config: PpfConfig = PPF_CONFIG,
    per_segment: int | None = None,
    pairs_within_segment: bool = False,
    max_segments: int | None = None,
    keep_segments: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Up to n PPF pose clusters (R (n,3,3), t (n,3) m) of one object, best voted first.

    References and their pair partners are the scene points inside the (dilated) masks of ``det``
    (the segments this object is tried on), one reference in ``mask_ref_stride``; none without
    segments (voting over the whole scene takes seconds per object and lets the table win).
    ``per_segment``: the votes of each segment are clustered apart and each gives up to
    ``per_segment`` clusters; every segment's best comes first, so each gets a say, then the rest by
    votes. None: one clustering of all. ``max_segments``: besides the first ``keep_segments``, only
    the segments that match the object best (``ppf_hypotheses``' match quality) give clusters.
    """
    model = _cached_model(tpl, cache, config)
    clouds = cache.setdefault("clouds", SceneClouds(obs.depth, obs.K))
    pts, nrm = clouds.get(config.sampling * tpl.object.diameter)
    if len(pts) < 3:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    rng = np.random.default_rng([config.seed, tpl.object_id])
    regions = _regions(det)
    if regions is None:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    K = obs.K
    u = np.clip(np.rint(pts[:, 0] / pts[:, 2] * K[0, 0] + K[0, 2]).astype(np.int64), 0, regions.shape[2] - 1)
    v = np.clip(np.rint(pts[:, 1] / pts[:, 2] * K[1, 1] + K[1, 2]).astype(np.int64), 0, regions.shape[1] - 1)
    member = regions[:, v, u]  # (S, N): scene point in segment
    inside = np.logical_or.reduce(member, axis=0)
    if inside.sum() < 10:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    groups = member if per_segment is not None else None
    R, t, _ = ppf_hypotheses(
        model,
        pts,
        nrm,
        config,
        ref_mask=inside,
        pair_mask=inside,
        generator=rng,
        ref_groups=groups,
        per_group=per_segment,
        pairs_within_group=pairs_within_segment,
        max_groups=max_segments,
        keep_groups=keep_segments,
    )
    return R[:n], t[:n]
