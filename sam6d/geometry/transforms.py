"""Rotations, rigid transforms and pinhole projection (numpy and torch agnostic where cheap)."""
from __future__ import annotations

import numpy as np


def look_at_rotation(view_dir: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """Camera->world rotation (3, 3) whose OpenCV z axis points along ``view_dir``."""
    z = np.asarray(view_dir, np.float64)
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, np.float64)
    if abs(np.dot(up, z)) > 0.999:
        up = np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], 1)


def rotation_about_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation (3, 3) by ``angle`` radians about ``axis``."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle between rotations (…, 3, 3) in degrees."""
    c = (np.einsum("...ij,...ij->...", R_a, R_b) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def project(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (…, 3) to pixel coordinates (…, 2) with the OpenCV convention."""
    p = points @ np.asarray(K, points.dtype).T
    return p[..., :2] / np.maximum(p[..., 2:3], 1e-12)


def backproject_pixels(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel columns u (M,), rows v (M,) and depths z (M,) m to camera points (M, 3) float32."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], 1).astype(np.float32)


def backproject(depth: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Depth (H, W) m to camera points: (H, W, 3), or (M, 3) at ``mask`` pixels."""
    H, W = depth.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if mask is not None:
        v, u = np.nonzero(mask)
        return backproject_pixels(u, v, depth[v, u], K)
    u = np.arange(W, dtype=np.float32)[None, :]
    v = np.arange(H, dtype=np.float32)[:, None]
    z = depth.astype(np.float32)
    return np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], -1).astype(np.float32)


def pose_batch(R, t, what: str = "poses") -> tuple[np.ndarray, np.ndarray]:
    """One pose (3,3)/(3,) or a batch (N,3,3)/(N,3) -> float64 (N,3,3), (N,3); InputError otherwise."""
    from ..errors import InputError
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64)
    if R.ndim == 2:
        R, t = R[None], t.reshape(1, 3)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (R.shape[0], 3):
        raise InputError(f"{what} must be R (N, 3, 3) and t (N, 3) metres, got {R.shape} and {t.shape}")
    return R, t
