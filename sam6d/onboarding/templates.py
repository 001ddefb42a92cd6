"""Onboarding: render an object's template views, describe them, cache everything on disk.

The cache key is the mesh content hash plus the onboarding config and the descriptor's name and
config, so a changed mesh or setting never reuses stale templates.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..geometry.boxes import mask_boxes
from ..types import Descriptors, ObjectModel, ObjectTemplates
from .viewpoints import object_poses

log = logging.getLogger(__name__)
CACHE_VERSION = 2


@dataclass(frozen=True)
class OnboardingConfig:
    """Template camera as the official renderer: 512 px, fx 711.1, camera at 4 x the object radius."""

    level: int = 0  # icosphere level: 0/1/2 = 42/162/642 views
    image_size: int = 512
    focal: float = 711.1
    distance_factor: float = 4.0


def template_camera(model: ObjectModel, config: OnboardingConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotations (V, 3, 3), translations (V, 3) m and K (3, 3) of the template views."""
    poses = object_poses(config.level)
    R = poses[:, :3, :3].astype(np.float64)
    centre = model.center.astype(np.float64)
    radius = float(np.linalg.norm(model.vertices - centre, axis=1).max())
    dist = config.distance_factor * radius
    t = np.array([0.0, 0.0, dist])[None] - R @ centre
    s = config.image_size
    K = np.array([[config.focal, 0, (s - 1) / 2], [0, config.focal, (s - 1) / 2], [0, 0, 1]])
    return R.astype(np.float32), t.astype(np.float32), K


def render_templates(model: ObjectModel, renderer, config: OnboardingConfig = OnboardingConfig()) -> ObjectTemplates:
    """Render the template views (no descriptors yet)."""
    from ..render import render_views

    R, t, K = template_camera(model, config)
    out = render_views(renderer, model, R, t, K, config.image_size, config.image_size)
    empty = np.nonzero(~out.mask.any(axis=(1, 2)))[0]
    if len(empty):
        _tilt_edge_on_views(model, renderer, config, R, t, K, out, empty)
    return ObjectTemplates(
        object=model,
        rotations=R,
        translations=t,
        K=K,
        rgb=out.rgb,
        mask=out.mask,
        xyz=out.xyz,
        depth=out.depth,
        boxes=mask_boxes(out.mask),
    )


TILT_DEG = (4.0, 10.0, 25.0)  # tilts tried for a view that sees a planar object edge-on


def _tilt_edge_on_views(
    model: ObjectModel,
    renderer,
    config: OnboardingConfig,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    out,
    views: np.ndarray,
) -> None:
    """Re-render, in place, the views that see nothing: a planar object (a card, a label, one
    triangle) seen exactly edge-on. Each is tilted by the smallest of `TILT_DEG` about the camera's
    x, then y axis that shows the object; R / t of the view become the tilted pose."""
    from ..errors import MeshError
    from ..geometry.transforms import rotation_about_axis
    from ..render import render_views

    centre = model.center.astype(np.float64)
    dist = config.distance_factor * float(np.linalg.norm(model.vertices - centre, axis=1).max())
    for v in views:
        for deg in TILT_DEG:
            tilts = [rotation_about_axis(axis, np.radians(deg)) for axis in ([1.0, 0, 0], [0, 1.0, 0])]
            Rs = np.stack([T @ R[v].astype(np.float64) for T in tilts])
            ts = np.array([0.0, 0.0, dist])[None] - Rs @ centre
            tried = render_views(
                renderer, model, Rs.astype(np.float32), ts.astype(np.float32), K, config.image_size, config.image_size
            )
            seen = np.nonzero(tried.mask.any(axis=(1, 2)))[0]
            if len(seen):
                k = seen[0]
                R[v], t[v] = Rs[k], ts[k]
                for name in ("rgb", "depth", "xyz", "mask", "instance"):
                    getattr(out, name)[v] = getattr(tried, name)[k]
                break
        else:
            raise MeshError(
                f"mesh '{model.label}' shows no surface in template view {v}, even tilted by "
                f"{TILT_DEG[-1]:g} degrees; check that its faces have a non-zero area"
            )


def component_key(component) -> str:
    """Cache-key text of a stage backend: its ``cache_key`` if it has one, else "name:repr(config)"."""
    from ..stages import default_cache_key

    return getattr(component, "cache_key", None) or default_cache_key(component)


def cache_key(model: ObjectModel, config: OnboardingConfig, descriptor, extra_key: str = "") -> str:
    """20 hex chars naming the templates of ``model`` under ``config``, ``descriptor`` and ``extra_key``."""
    text = (
        f"v{CACHE_VERSION}|{model.content_hash()}|{asdict(config)}|{descriptor.name}|"
        f"{component_key(descriptor)}|{extra_key}"
    )
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def onboard(
    model: ObjectModel,
    renderer,
    descriptor,
    config: OnboardingConfig = OnboardingConfig(),
    cache_dir: str | Path | None = None,
    prepare=(),
    extra_key: str = "",
) -> ObjectTemplates:
    """Templates of ``model`` with descriptors, loaded from ``cache_dir`` when present.

    ``prepare`` is a sequence of callables run on the templates before caching (e.g. a pose
    estimator's per-object precomputation, which stores arrays in ``templates.extras``);
    ``extra_key`` must change whenever what they compute changes (e.g. their config's repr).
    """
    from ..checks import check_mesh_units
    from ..description.describe import describe_templates

    check_mesh_units(model, warn=True)  # before any rendering
    path = None
    if cache_dir is not None:
        from ..io.atomic import clean_stale_tmp

        clean_stale_tmp(cache_dir)
        path = Path(cache_dir) / f"{model.label}-{cache_key(model, config, descriptor, extra_key)}.npz"
        if path.exists():
            try:
                return load_templates(path, model)
            except Exception as exc:  # a corrupt cache is rebuilt, never trusted
                log.warning("ignoring unreadable template cache %s (%s)", path, exc)
    tpl = render_templates(model, renderer, config)
    tpl.descriptors = describe_templates(descriptor, tpl.rgb, tpl.mask, tpl.boxes)
    tpl.descriptor_name = descriptor.name
    for fn in prepare:
        fn(tpl)
    if path is not None:
        save_templates(path, tpl)
    return tpl


def save_templates(path: str | Path, tpl: ObjectTemplates) -> None:
    """Write templates atomically as one compressed .npz (xyz/depth stored as float16)."""
    from ..io.atomic import atomic_save_npz

    arrays = {
        "rotations": tpl.rotations,
        "translations": tpl.translations,
        "K": tpl.K,
        "rgb": tpl.rgb,
        "mask": tpl.mask,
        "xyz": tpl.xyz.astype(np.float16),
        "depth": tpl.depth.astype(np.float16),
        "boxes": tpl.boxes,
        "descriptor_name": np.array(tpl.descriptor_name),
    }
    if tpl.descriptors is not None:
        d = tpl.descriptors
        arrays.update(
            {
                "desc_global": d.global_.cpu().numpy(),
                "desc_patches": d.patches.cpu().numpy(),
                "desc_valid": d.patch_valid.cpu().numpy(),
            }
        )
    for name, sub in tpl.extras.items():
        for k, v in sub.items():
            arrays[f"extra/{name}/{k}"] = np.asarray(v)
    atomic_save_npz(path, compressed=True, **arrays)


def load_templates(path: str | Path, model: ObjectModel) -> ObjectTemplates:
    import torch

    with np.load(path, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    desc = None
    if "desc_global" in a:
        desc = Descriptors(
            torch.from_numpy(a["desc_global"]), torch.from_numpy(a["desc_patches"]), torch.from_numpy(a["desc_valid"])
        )
    extras: dict = {}
    for k, v in a.items():
        if k.startswith("extra/"):
            _, name, key = k.split("/", 2)
            extras.setdefault(name, {})[key] = v
    return ObjectTemplates(
        object=model,
        rotations=a["rotations"],
        translations=a["translations"],
        K=a["K"],
        rgb=a["rgb"],
        mask=a["mask"],
        xyz=a["xyz"].astype(np.float32),
        depth=a["depth"].astype(np.float32),
        boxes=a["boxes"],
        descriptors=desc,
        descriptor_name=str(a["descriptor_name"]),
        extras=extras,
    )
