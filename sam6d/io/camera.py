"""Camera files: the SAM-6D demo ``camera.json`` and BOP ``scene_camera.json``.

Demo format: ``{"cam_K": [fx, 0, cx, 0, fy, cy, 0, 0, 1], "depth_scale": 1.0}`` (row-major K).
BOP format: ``{"0": {"cam_K": [...], "depth_scale": 0.1, ...}, "1": {...}}`` keyed by image id.
``depth_scale`` is millimetres per depth-PNG unit (missing -> 1.0, i.e. the PNG holds mm).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import atomic_write_json

__all__ = ["read_camera", "write_camera", "write_scene_camera", "parse_K", "camera_entry"]


def parse_K(value, where: str = "K") -> np.ndarray:
    """9 numbers (row-major) or a 3x3 nested list -> (3, 3) float64; checks shape and finiteness."""
    try:
        K = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{where} is not numeric ({e}); give 9 numbers, row-major") from e
    if K.size != 9:
        raise InputError(
            f"{where} has {K.size} values (shape {K.shape}); a camera matrix needs 9 "
            "(row-major [fx, 0, cx, 0, fy, cy, 0, 0, 1])"
        )
    K = K.reshape(3, 3)
    if not np.isfinite(K).all():
        raise InputError(f"{where} contains NaN or infinite values; fix the camera file")
    return K


def camera_entry(d: dict, where: str) -> tuple[np.ndarray, float]:
    """One camera record (``cam_K`` or fx/fy/cx/cy, optional ``depth_scale``) -> K (3, 3) float64 and
    depth_scale (mm per depth unit, finite and > 0); ``where`` names the record in error messages."""
    if "cam_K" in d:
        K = parse_K(d["cam_K"], f"'cam_K' in {where}")
    elif all(k in d for k in ("fx", "fy", "cx", "cy")):
        K = parse_K([d["fx"], 0, d["cx"], 0, d["fy"], d["cy"], 0, 0, 1], where)
    else:
        raise InputError(
            f'{where} has no \'cam_K\'; expected {{"cam_K": [fx, 0, cx, 0, fy, cy, 0, 0, 1], "depth_scale": 1.0}}'
        )
    s = d.get("depth_scale", 1.0)
    try:
        s = float(s)
    except (TypeError, ValueError) as e:
        raise InputError(f"'depth_scale' in {where} is not a number ({s!r})") from e
    if not np.isfinite(s) or s <= 0:
        raise InputError(f"'depth_scale' in {where} is {s}; it must be > 0 (mm per depth unit, e.g. 1.0)")
    return K, s


def _is_scene_camera(d: dict) -> bool:
    return bool(d) and all(str(k).lstrip("-").isdigit() and isinstance(v, dict) for k, v in d.items())


def read_camera(path: str | Path, image_id: int | None = None) -> tuple[np.ndarray, float]:
    """Read K (3, 3) float64 and depth_scale (mm per depth unit) from a demo or BOP camera file.

    For a BOP ``scene_camera.json`` pick ``image_id``; with ``image_id=None`` the file must hold
    exactly one image. ``image_id`` is ignored for the demo format.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"camera file not found: '{p}'; pass the path of camera.json or scene_camera.json")
    try:
        d = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"cannot parse camera file '{p}' as JSON ({e}); fix or regenerate it") from e
    if not isinstance(d, dict):
        raise InputError(f"camera file '{p}' holds a {type(d).__name__}, expected a JSON object with 'cam_K'")
    if "cam_K" in d or not _is_scene_camera(d):
        return camera_entry(d, f"camera file '{p}'")
    ids = sorted(d, key=lambda k: int(k))
    if image_id is None:
        if len(ids) != 1:
            shown = ", ".join(ids[:10]) + (", ..." if len(ids) > 10 else "")
            raise InputError(f"'{p}' holds cameras for {len(ids)} images ({shown}); pass image_id to choose one")
        key = ids[0]
    else:
        key = str(int(image_id))
        if key not in d:
            shown = ", ".join(ids[:10]) + (", ..." if len(ids) > 10 else "")
            raise InputError(f"image {image_id} is not in '{p}' (image ids: {shown}); pass one of these ids")
    return camera_entry(d[key], f"image {key} of '{p}'")


def _record(K: np.ndarray, depth_scale: float) -> dict:
    return {"cam_K": [float(x) for x in parse_K(K).ravel()], "depth_scale": float(depth_scale)}


def write_camera(path: str | Path, K: np.ndarray, depth_scale: float = 1.0) -> Path:
    """Write a SAM-6D demo ``camera.json`` (atomic)."""
    return atomic_write_json(path, _record(K, depth_scale))


def write_scene_camera(path: str | Path, cameras: dict[int, tuple[np.ndarray, float]]) -> Path:
    """Write a BOP ``scene_camera.json`` from ``{image_id: (K, depth_scale)}`` (atomic, sorted ids)."""
    out = {str(int(i)): _record(K, s) for i, (K, s) in sorted(cameras.items(), key=lambda kv: int(kv[0]))}
    return atomic_write_json(path, out, indent=2)
