"""Building an Observation from files: rgb + depth + camera file (or explicit K)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..types import Observation
from .camera import read_camera
from .images import read_depth, read_rgb

__all__ = ["load_observation"]


def load_observation(
    rgb: str | Path | np.ndarray,
    depth: str | Path | np.ndarray,
    camera: str | Path | None = None,
    K: np.ndarray | None = None,
    depth_scale: float | None = None,
    scene_id: int = 0,
    image_id: int | None = None,
) -> Observation:
    """Read one RGB-D frame.

    ``camera`` (demo camera.json or BOP scene_camera.json, entry ``image_id``) gives K and
    depth_scale; explicit ``K`` / ``depth_scale`` override it. Without a camera file depth_scale
    defaults to 1.0 (PNG in mm). Arrays may be passed instead of paths (depth then in metres).
    """
    cam_K, cam_scale = None, None
    if camera is not None:
        cam_K, cam_scale = read_camera(camera, image_id=image_id)
    K = K if K is not None else cam_K
    if K is None:
        raise InputError(
            "no camera intrinsics: pass --camera camera.json or K (3x3); "
            'camera.json is {"cam_K": [fx, 0, cx, 0, fy, cy, 0, 0, 1], "depth_scale": 1.0}'
        )
    scale = depth_scale if depth_scale is not None else (cam_scale if cam_scale is not None else 1.0)
    rgb_img = read_rgb(rgb) if isinstance(rgb, (str, Path)) else rgb
    depth_m = read_depth(depth, depth_scale=scale) if isinstance(depth, (str, Path)) else depth
    return Observation(rgb=rgb_img, depth=depth_m, K=K, scene_id=int(scene_id), image_id=int(image_id or 0))
