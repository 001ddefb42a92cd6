"""Rotations and rigid transforms (numpy); the pinhole camera is in ``camera.py``."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike


def look_at_rotation(view_dir: ArrayLike, up: ArrayLike | None = None) -> np.ndarray:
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


def rotation_about_axis(axis: ArrayLike, angle: float) -> np.ndarray:
    """Rodrigues rotation (3, 3) by ``angle`` radians about ``axis``."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle between rotations (…, 3, 3) in degrees."""
    c = (np.einsum("...ij,...ij->...", R_a, R_b) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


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
