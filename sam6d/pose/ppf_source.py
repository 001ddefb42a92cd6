"""PPF as a hypothesis source of the scene-level pose stage: the model table is built at
onboarding (cached in ``templates.extras``), the scene cloud once per image and voxel size."""
from __future__ import annotations

import numpy as np

from ..geometry.mesh_ops import sample_surface
from ..types import Detections, ObjectTemplates, Observation
from .ppf import PpfConfig, PpfModel, ppf_hypotheses
from .scene_cloud import SceneClouds

PPF_KEY = "ppf_model"
PPF_CONFIG = PpfConfig()
MODEL_SAMPLES = 20000         # dense surface samples the model table is subsampled from


def prepare_ppf(templates: ObjectTemplates, config: PpfConfig = PPF_CONFIG) -> PpfModel:
    """The object's PPF model, built once and stored in ``templates.extras``."""
    if PPF_KEY in templates.extras:
        return PpfModel.from_arrays(templates.extras[PPF_KEY])
    obj = templates.object
    pts, nrm = sample_surface(obj.vertices, obj.faces, MODEL_SAMPLES, seed=config.seed)
    model = PpfModel.build(pts, nrm, obj.diameter, config)
    templates.extras[PPF_KEY] = model.to_arrays()
    return model


def _cached_model(templates: ObjectTemplates, cache: dict) -> PpfModel:
    key = ("ppf", templates.object_id)
    if key not in cache:
        cache[key] = prepare_ppf(templates)
    return cache[key]


def _foreground(obs: Observation, det: Detections, cache: dict) -> np.ndarray | None:
    """(H, W) bool union of every scored proposal (the segmenter's above-the-table regions)."""
    if "foreground" not in cache:
        cache["foreground"] = np.logical_or.reduce(det.masks, axis=0) if len(det) else None
    return cache["foreground"]


def ppf_pose_hypotheses(obs: Observation, tpl: ObjectTemplates, cache: dict, n: int, det: Detections,
                        config: PpfConfig = PPF_CONFIG) -> tuple[np.ndarray, np.ndarray]:
    """Up to n PPF pose clusters (R (n,3,3), t (n,3) m) of one object, best voted first.

    Scene reference points are a seeded 1/ref_stride of the points inside the segmenter's
    foreground (all points when it found none); every scene point is a pair partner.
    """
    model = _cached_model(tpl, cache)
    clouds = cache.setdefault("clouds", SceneClouds(obs.depth, obs.K))
    pts, nrm = clouds.get(config.sampling * tpl.object.diameter)
    if len(pts) < 3:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    rng = np.random.default_rng([config.seed, tpl.object_id])
    ref = rng.random(len(pts)) < 1.0 / max(1, config.ref_stride)
    fg = _foreground(obs, det, cache)
    if fg is not None and fg.any():
        K = obs.K
        u = np.clip(np.rint(pts[:, 0] / pts[:, 2] * K[0, 0] + K[0, 2]).astype(np.int64), 0, fg.shape[1] - 1)
        v = np.clip(np.rint(pts[:, 1] / pts[:, 2] * K[1, 1] + K[1, 2]).astype(np.int64), 0, fg.shape[0] - 1)
        inside = fg[v, u]
        if inside.sum() >= 10:
            ref &= inside
    R, t, _ = ppf_hypotheses(model, pts, nrm, config, ref_mask=ref)
    return R[:n], t[:n]
