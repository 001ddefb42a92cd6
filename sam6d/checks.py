"""Invariants of the core types, checked where they are built: images, depth, intrinsics, mesh units.

Messages say how to fix the input. Decisions: non-finite depth values become 0 (missing) silently;
negative depth is an error; depth whose median valid value is > 20 m is taken as millimetres
passed as metres, < 0.01 m as a wrong scale. Only ``sam6d.errors`` is imported here, so
``sam6d.types`` can use these without an import circle.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = [
    "validate_observation",
    "validate_rgb",
    "validate_depth",
    "validate_K",
    "check_mesh_units",
    "MAX_MEDIAN_DEPTH_M",
    "MIN_MEDIAN_DEPTH_M",
    "SENSOR_RANGE_M",
]

MAX_MEDIAN_DEPTH_M = 20.0
MIN_MEDIAN_DEPTH_M = 0.01
SENSOR_RANGE_M = (0.15, 6.0)  # median scene depth of typical RGB-D sensors (structured light, ToF, stereo)


def validate_rgb(rgb) -> np.ndarray:
    """(H, W, 3) uint8 contiguous; grey (H, W) or (H, W, 1) is repeated to 3 channels."""
    if rgb is None:
        raise InputError("rgb is missing; pass an (H, W, 3) uint8 image")
    rgb = np.asarray(rgb)
    if rgb.ndim == 3 and rgb.shape[2] == 1:
        rgb = rgb[:, :, 0]
    if rgb.ndim == 2:
        rgb = np.repeat(rgb[:, :, None], 3, axis=2)
    if rgb.ndim == 3 and rgb.shape[0] in (3, 4) and rgb.shape[2] not in (3, 4):
        raise InputError(
            f"rgb has shape {rgb.shape}, which looks channel-first; pass (H, W, 3), e.g. rgb.transpose(1, 2, 0)"
        )
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise InputError(f"rgb has shape {rgb.shape}; expected (H, W, 3) (drop alpha with rgb[..., :3])")
    if rgb.shape[0] == 0 or rgb.shape[1] == 0:
        raise InputError(f"rgb is empty (shape {rgb.shape}); check the image file")
    if rgb.dtype != np.uint8:
        hint = (
            "(rgb * 255).round().astype(np.uint8)" if rgb.dtype.kind == "f" else "np.clip(rgb, 0, 255).astype(np.uint8)"
        )
        raise InputError(f"rgb has dtype {rgb.dtype}; expected uint8 in 0..255: convert with {hint}")
    return np.ascontiguousarray(rgb)


def validate_depth(depth, size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W) float32 metres, non-finite -> 0. ``size`` = (H, W) of the RGB image, checked if given."""
    if depth is None:
        raise InputError("depth is missing; pass an (H, W) float32 depth map in metres")
    depth = np.asarray(depth)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2:
        raise InputError(f"depth has shape {depth.shape}; expected (H, W) metres")
    if size is not None and depth.shape != tuple(size):
        raise InputError(
            f"depth is {depth.shape[1]}x{depth.shape[0]} (WxH) but rgb is {size[1]}x{size[0]}; "
            "use a depth map registered to the colour image, at the same resolution"
        )
    if depth.dtype.kind in "iub":
        raise InputError(
            f"depth has integer dtype {depth.dtype}, which looks like raw PNG values; convert "
            "to metres: depth.astype(np.float32) * depth_scale / 1000 (or use read_depth)"
        )
    depth = np.array(depth, dtype=np.float32, copy=True)
    depth[~np.isfinite(depth)] = 0.0
    if (depth < 0).any():
        raise InputError(
            f"depth has {(depth < 0).sum()} negative values; depth must be the z distance "
            "in metres with 0 = missing (an OpenGL z-buffer must be negated/linearised)"
        )
    valid = depth[depth > 0]
    if valid.size == 0:
        raise InputError("depth has no valid pixels (all zero/NaN); check the depth file and depth_scale")
    med = float(np.median(valid))
    if med > MAX_MEDIAN_DEPTH_M:
        raise InputError(
            f"depth median is {med:.1f} m: depth looks like millimetres; pass depth_scale "
            "(read_depth / camera.json) or divide by 1000"
        )
    if med < MIN_MEDIAN_DEPTH_M:
        raise InputError(
            f"depth median is {med:.2g} m: the depth scale looks wrong (e.g. divided by 1000 "
            "twice); pass depth in metres, from a 16-bit PNG with the right depth_scale"
        )
    return np.ascontiguousarray(depth)


def validate_K(K, size: tuple[int, int] | None = None) -> np.ndarray:
    """(3, 3) float64 intrinsics; checks finiteness, fx, fy > 0, last row and the principal point."""
    if K is None:
        raise InputError("camera intrinsics K are missing; pass --camera camera.json or K (3x3)")
    from .io.camera import parse_K

    K = parse_K(K, "K")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"K has fx={K[0, 0]:g}, fy={K[1, 1]:g}; focal lengths must be > 0 (pixels)")
    if not np.allclose(K[2], [0, 0, 1]) or abs(K[1, 0]) > 1e-9:
        raise InputError(
            f"K's last row is {K[2].tolist()}; expected [0, 0, 1] (is K transposed? "
            "cam_K is row-major [fx, 0, cx, 0, fy, cy, 0, 0, 1])"
        )
    if size is not None:
        h, w = size
        cx, cy = K[0, 2], K[1, 2]
        if not (0 <= cx <= w and 0 <= cy <= h):
            raise InputError(
                f"principal point ({cx:g}, {cy:g}) is outside the {w}x{h} image; K may belong "
                "to another resolution (scale fx, fy, cx, cy with the image) or be transposed"
            )
    return np.ascontiguousarray(K)


def validate_observation(rgb, depth, K) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Check and normalise one RGB-D frame -> (rgb (H,W,3) uint8, depth (H,W) float32 m, K (3,3) float64)."""
    rgb = validate_rgb(rgb)
    size = rgb.shape[:2]
    depth = validate_depth(depth, size)
    K = validate_K(K, size)
    return rgb, depth, K


def check_mesh_units(model, depth_median_m: float | None = None, warn: bool = False) -> None:
    """Raise InputError (with ``warn``: warn instead) when ``model.diameter`` (m) is implausible,
    i.e. the mesh units are wrong.

    Absolute bounds: > 5 m -> mesh in mm loaded with units="m"; < 1 mm -> mesh in m loaded with
    units="mm". With the scene's median depth: > 20 x depth or < depth / 500 (object ~1 px).
    """
    try:
        _check_mesh_units(model, depth_median_m)
    except InputError as exc:
        if not warn:
            raise
        import warnings

        warnings.warn(str(exc), UserWarning, stacklevel=3)


def _check_mesh_units(model, depth_median_m: float | None) -> None:
    d = float(model.diameter)
    label = getattr(model, "label", "object")
    too_big = d > 5.0 or (depth_median_m is not None and d > 20.0 * depth_median_m)
    too_small = d < 1e-3 or (depth_median_m is not None and d < depth_median_m / 500.0)
    scene = "" if depth_median_m is None else f" for a scene at {depth_median_m:.2f} m"
    if too_big:
        raise InputError(
            f"mesh '{label}' has diameter {d:.3g} m, implausible{scene}: it looks like the file "
            "is in millimetres but was loaded with units='m'; load it with units=\"mm\""
        )
    if too_small:
        raise InputError(
            f"mesh '{label}' has diameter {d * 1000:.3g} mm, implausible{scene}: it looks like the "
            "file is in metres but was loaded with units='mm'; load it with units=\"m\""
        )
