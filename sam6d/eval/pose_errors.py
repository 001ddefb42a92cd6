"""Symmetry-aware pose errors MSSD (metres) and MSPD (pixels), vectorised over symmetries and poses.

MSSD(est, gt) = min_S max_p || (R_est p + t_est) - (R_gt (R_s p + t_s) + t_gt) ||
MSPD(est, gt) = min_S max_p || proj(R_est p + t_est) - proj(R_gt (R_s p + t_s) + t_gt) ||
with p over the model (``models_eval``) vertices and S over ``symmetry_transforms`` (identity first).
MSSD is computed in the GT object frame (distances are rotation invariant), so the symmetric point
sets are shared by all GT instances of an object; MSPD is computed in the camera frame.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..geometry.transforms import pose_batch
from .symmetry import split_rt

__all__ = ["SymmetricPoints", "mssd_errors", "mspd_errors", "mssd_matrix", "mspd_matrix"]

_CHUNK = 1 << 22  # elements of the (chunk, S, N) work arrays per step


class SymmetricPoints:
    """Model points (N, 3) m and their images under the symmetries, stored coordinate-major:
    coords (3, S, N) float32 with coords[:, s, n] = R_s p_n + t_s (fast BLAS / contiguous slices)."""

    def __init__(self, points: np.ndarray, syms: np.ndarray | None = None) -> None:
        pts = np.asarray(points, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise InputError(f"points must be (N, 3) metres with N > 0, got {pts.shape}")
        if syms is None or len(syms) == 0:
            syms = np.eye(4)[None]
        self.R, self.t = split_rt(syms)
        self.points = pts
        self.coords = np.ascontiguousarray(
            (np.einsum("sij,nj->isn", self.R, pts) + self.t.T[:, :, None]).astype(np.float32)
        )

    @property
    def n_syms(self) -> int:
        return int(self.R.shape[0])


def _min_max(diff_sq_fn, n_rows: int, S: int, N: int) -> np.ndarray:
    """Apply ``diff_sq_fn(a, b) -> (b-a, S, N)`` squared distances in row chunks; min_S max_N sqrt."""
    step = max(1, _CHUNK // max(S * N, 1))
    out = np.empty(n_rows, np.float64)
    for a in range(0, n_rows, step):
        b = min(n_rows, a + step)
        out[a:b] = np.sqrt(diff_sq_fn(a, b).max(axis=2).min(axis=1))
    return out


def mssd_matrix(R_est, t_est, R_gt, t_gt, sp: SymmetricPoints) -> np.ndarray:
    """(E, G) MSSD in metres between E estimates and G GT poses of one object."""
    R_est, t_est = pose_batch(R_est, t_est, "estimated poses")
    R_gt, t_gt = pose_batch(R_gt, t_gt, "ground-truth poses")
    E, G, S, N = len(R_est), len(R_gt), sp.n_syms, len(sp.points)
    if E == 0 or G == 0:
        return np.zeros((E, G))
    # estimate in the GT object frame: q = R_gt^T (R_est p + t_est - t_gt), for every (e, g) pair
    A = np.einsum("gji,ejk->egik", R_gt, R_est).reshape(E * G, 3, 3)
    b = np.einsum("gji,egj->egi", R_gt, t_est[:, None] - t_gt[None]).reshape(E * G, 3)
    q = (np.einsum("mij,nj->imn", A, sp.points) + b.T[:, :, None]).astype(np.float32)  # (3, EG, N)
    Y = sp.coords

    def dsq(a, c):
        out = None
        for k in range(3):  # (m, S, N) per coordinate, no (m, S, N, 3) temp
            d = q[k, a:c, None, :] - Y[k][None]
            d *= d
            out = d if out is None else out.__iadd__(d)
        return out

    return _min_max(dsq, E * G, S, N).reshape(E, G)


def mspd_matrix(R_est, t_est, R_gt, t_gt, sp: SymmetricPoints, K: np.ndarray) -> np.ndarray:
    """(E, G) MSPD in pixels between E estimates and G GT poses of one object (camera ``K``)."""
    R_est, t_est = pose_batch(R_est, t_est, "estimated poses")
    R_gt, t_gt = pose_batch(R_gt, t_gt, "ground-truth poses")
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3):
        raise InputError(f"K must be (3, 3), got {K.shape}")
    E, G, S, N = len(R_est), len(R_gt), sp.n_syms, len(sp.points)
    if E == 0 or G == 0:
        return np.zeros((E, G))

    pts32 = sp.coords.reshape(3, S * N)
    est_cam = np.einsum("eij,nj->eni", R_est, sp.points) + t_est[:, None]
    pe = est_cam @ K.T
    est_u = (pe[..., 0] / np.maximum(pe[..., 2], 1e-12)).astype(np.float32)  # (E, N)
    est_v = (pe[..., 1] / np.maximum(pe[..., 2], 1e-12)).astype(np.float32)
    out = np.empty((E, G))
    for g in range(G):
        M = (K @ R_gt[g]).astype(np.float32)  # pixel_h = K (R_gt y + t_gt)
        h = M @ pts32
        h += (K @ t_gt[g]).astype(np.float32)[:, None]  # (3, S N)
        z = np.maximum(h[2], 1e-12)
        gu = (h[0] / z).reshape(S, N)
        gv = (h[1] / z).reshape(S, N)

        def dsq(a, c, gu=gu, gv=gv):
            du = est_u[a:c, None] - gu[None]
            dv = est_v[a:c, None] - gv[None]
            du *= du
            dv *= dv
            du += dv
            return du

        out[:, g] = _min_max(dsq, E, S, N)
    return out


def mssd_errors(R_est, t_est, R_gt, t_gt, points: np.ndarray, syms=None) -> float:
    """MSSD (m) of one estimate against one GT pose; ``syms`` (S, 4, 4) from ``symmetry_transforms``."""
    return float(mssd_matrix(R_est, t_est, R_gt, t_gt, SymmetricPoints(points, syms))[0, 0])


def mspd_errors(R_est, t_est, R_gt, t_gt, points: np.ndarray, K: np.ndarray, syms=None) -> float:
    """MSPD (px, not rescaled by image width) of one estimate against one GT pose."""
    return float(mspd_matrix(R_est, t_est, R_gt, t_gt, SymmetricPoints(points, syms), K)[0, 0])
