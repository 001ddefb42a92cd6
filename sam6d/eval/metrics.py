"""Pose error functions following the BOP definitions (metres in, metres/pixels out).

Exact float64 reference loops over symmetries, kept for existing callers; the BOP scorer uses the
vectorised ``sam6d.eval.pose_errors`` (same definitions, float32 work arrays).
"""
from __future__ import annotations

import numpy as np

from ..geometry.camera import project


def mssd(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, points: np.ndarray,
         symmetries: list[tuple[np.ndarray, np.ndarray]] | None = None) -> float:
    """Maximum Symmetry-aware Surface Distance: min over symmetries S of max_p ||T_est p - T_gt S p||."""
    est = points @ R_est.T + t_est
    best = np.inf
    for R_s, t_s in symmetries or [(np.eye(3), np.zeros(3))]:
        gt = (points @ R_s.T + t_s) @ R_gt.T + t_gt
        best = min(best, float(np.linalg.norm(est - gt, axis=1).max()))
    return best


def mspd(R_est, t_est, R_gt, t_gt, points, K, symmetries=None) -> float:
    """Maximum Symmetry-aware Projection Distance (pixels)."""
    est = project(points @ R_est.T + t_est, K)
    best = np.inf
    for R_s, t_s in symmetries or [(np.eye(3), np.zeros(3))]:
        gt = project((points @ R_s.T + t_s) @ R_gt.T + t_gt, K)
        best = min(best, float(np.linalg.norm(est - gt, axis=1).max()))
    return best
