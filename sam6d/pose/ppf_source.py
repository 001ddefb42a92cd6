"""PPF as a hypothesis source of the scene-level pose stage: the model table is built at
onboarding (cached in ``templates.extras``), the scene cloud once per image and voxel size."""

from __future__ import annotations

import numpy as np

from ..geometry.mesh_ops import sample_surface
from ..types import Detections, ObjectTemplates, Observation
from .ppf import PpfConfig, PpfModel, ppf_hypotheses
from .scene_cloud import SceneClouds

PPF_KEY = "ppf_model"
# references: one point in 4 of the object's candidate segments
PPF_CONFIG = PpfConfig(mask_ref_stride=4)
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


def _foreground(det: Detections) -> np.ndarray | None:
    """(H, W) bool union of the given detections' masks, dilated by 4 px (None without any)."""
    import cv2

    if not len(det):
        return None
    fg = np.logical_or.reduce(det.masks, axis=0)
    return cv2.dilate(fg.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0


def ppf_pose_hypotheses(
    obs: Observation, tpl: ObjectTemplates, cache: dict, n: int, det: Detections, config: PpfConfig = PPF_CONFIG
) -> tuple[np.ndarray, np.ndarray]:
    """Up to n PPF pose clusters (R (n,3,3), t (n,3) m) of one object, best voted first.

    References and their pair partners are the scene points inside the (dilated) masks of ``det``
    (the segments this object is tried on), one reference in ``mask_ref_stride``; none without
    segments (voting over the whole scene takes seconds per object and lets the table win).
    """
    model = _cached_model(tpl, cache, config)
    clouds = cache.setdefault("clouds", SceneClouds(obs.depth, obs.K))
    pts, nrm = clouds.get(config.sampling * tpl.object.diameter)
    if len(pts) < 3:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    rng = np.random.default_rng([config.seed, tpl.object_id])
    fg = _foreground(det)
    if fg is None:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    K = obs.K
    u = np.clip(np.rint(pts[:, 0] / pts[:, 2] * K[0, 0] + K[0, 2]).astype(np.int64), 0, fg.shape[1] - 1)
    v = np.clip(np.rint(pts[:, 1] / pts[:, 2] * K[1, 1] + K[1, 2]).astype(np.int64), 0, fg.shape[0] - 1)
    inside = fg[v, u]
    if inside.sum() < 10:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    R, t, _ = ppf_hypotheses(model, pts, nrm, config, ref_mask=inside, pair_mask=inside, generator=rng)
    return R[:n], t[:n]
