"""The pinhole camera: the one back-projection and projection core, for numpy arrays and torch tensors.

Convention (OpenCV): pixel (u, v) = column, row of the pixel centre; K = [[fx, s, cx], [0, fy, cy],
[0, 0, 1]]; camera points in metres, z forward. A pixel back-projects to z * ((u - cx) / fx,
(v - cy) / fy, 1) (skew ignored, as every depth camera driver does).
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _is_torch(a: Any) -> bool:
    return type(a).__module__.startswith("torch")


def normalized_coordinates(
    K, height: int, width: int, x0: float = 0, y0: float = 0, dtype=np.float64
) -> tuple[np.ndarray, np.ndarray]:
    """Per-column x (W,) = (u + x0 - cx) / fx and per-row y (H,) = (v + y0 - cy) / fy in ``dtype``
    ((x0, y0) = offset of a crop in the image); a pixel's ray is (x[u], y[v], 1)."""
    K = np.asarray(K)
    one = np.dtype(dtype).type
    x = (np.arange(width, dtype=dtype) + x0 - one(K[0, 2])) / one(K[0, 0])
    y = (np.arange(height, dtype=dtype) + y0 - one(K[1, 2])) / one(K[1, 1])
    return x, y


def ray_grid(K, height: int, width: int) -> np.ndarray:
    """(H, W, 3) float64 rays (x, y, 1) of every pixel (not normalised)."""
    x, y = normalized_coordinates(K, height, width)
    return np.stack(
        [
            np.broadcast_to(x[None, :], (height, width)),
            np.broadcast_to(y[:, None], (height, width)),
            np.ones((height, width)),
        ],
        -1,
    )


def backproject_pixels(u, v, z, K):
    """Pixel columns u (M,), rows v (M,), depths z (M,) m -> camera points (M, 3).

    numpy: computed in float64, returned float32; torch: in the dtype and on the device of ``z``.
    """
    if _is_torch(z):
        import torch

        Kt = torch.as_tensor(np.asarray(K, np.float64), dtype=z.dtype, device=z.device)
        return torch.stack([(u - Kt[0, 2]) / Kt[0, 0] * z, (v - Kt[1, 2]) / Kt[1, 1] * z, z], -1)
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    z64 = np.asarray(z, np.float64)
    return np.stack([(u - cx) / fx * z64, (v - cy) / fy * z64, z64], -1).astype(np.float32)


def backproject(depth, K, mask=None):
    """Depth (H, W) m -> camera points (H, W, 3), or (M, 3) at the ``mask`` pixels (row-major order).

    numpy: float32 (computed in float64); torch: ``depth``'s dtype and device.
    """
    H, W = depth.shape
    if _is_torch(depth):
        import torch

        if mask is not None:
            v, u = torch.nonzero(torch.as_tensor(mask, device=depth.device), as_tuple=True)
            return backproject_pixels(u.to(depth.dtype), v.to(depth.dtype), depth[v, u], K)
        v, u = torch.meshgrid(
            torch.arange(H, device=depth.device, dtype=depth.dtype),
            torch.arange(W, device=depth.device, dtype=depth.dtype),
            indexing="ij",
        )
        return backproject_pixels(u, v, depth, K)
    if mask is not None:
        v, u = np.nonzero(mask)
        return backproject_pixels(u, v, depth[v, u], K)
    x, y = normalized_coordinates(K, H, W)
    z = depth.astype(np.float64)
    return np.stack([x[None, :] * z, y[:, None] * z, z], -1).astype(np.float32)


def project(points, K):
    """Camera-frame points (..., 3) -> pixel coordinates (..., 2) (numpy or torch, dtype kept)."""
    if _is_torch(points):
        import torch

        Kt = torch.as_tensor(np.asarray(K), dtype=points.dtype, device=points.device)
        p = points @ Kt.T
        return p[..., :2] / p[..., 2:3].clamp_min(1e-12)
    p = points @ np.asarray(K, points.dtype).T
    return p[..., :2] / np.maximum(p[..., 2:3], 1e-12)
