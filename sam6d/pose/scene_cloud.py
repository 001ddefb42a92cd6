"""Oriented, voxel-subsampled point clouds: the scene side (from organised depth) and the shared
normal-aware voxel subsampling the model side of the point-pair features uses too.

Depth is (H, W) float32 metres with 0 = missing; K is the OpenCV (3, 3) intrinsic matrix; points
are camera-frame metres and normals point towards the camera.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..segmentation.depth_ops import estimate_normals, normal_edges, smooth_depth, valid_depth

__all__ = ["voxel_downsample", "scene_cloud", "SceneClouds"]


def voxel_downsample(
    points: np.ndarray, normals: np.ndarray, voxel: float, split_deg: float = 30.0, max_rounds: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """Normal-aware voxel subsampling of oriented points (N, 3) m / (N, 3) unit -> (M, 3), (M, 3).

    In every ``voxel`` m cell the first point's normal seeds a group of all the cell's points whose
    normals are within ``split_deg`` of it; the group becomes one point (mean position, mean normal).
    Points left over seed further groups, for up to ``max_rounds`` rounds, so a cell on an edge keeps
    one point per face. Output is float32, ordered by cell.
    """
    pts_out, nrm_out = [], []
    p = np.asarray(points, np.float32)
    n = np.asarray(normals, np.float32)
    cos_t = np.float32(math.cos(math.radians(split_deg)))
    for _ in range(max_rounds):
        if len(p) == 0:
            break
        ijk = np.floor(p / np.float32(voxel)).astype(np.int64)
        ijk -= ijk.min(0)
        dims = ijk.max(0) + 1
        key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
        _, first, inv = np.unique(key, return_index=True, return_inverse=True)
        inv = inv.reshape(-1)
        member = (n * n[first][inv]).sum(1) >= cos_t
        g = inv[member]
        cnt = np.bincount(g, minlength=len(first)).astype(np.float32)
        mean_p = np.stack([np.bincount(g, p[member, k], len(first)) for k in range(3)], 1) / cnt[:, None]
        mean_n = np.stack([np.bincount(g, n[member, k], len(first)) for k in range(3)], 1)
        norm = np.linalg.norm(mean_n, axis=1, keepdims=True)
        pts_out.append(mean_p.astype(np.float32))
        nrm_out.append((mean_n / np.maximum(norm, 1e-12)).astype(np.float32))
        p, n = p[~member], n[~member]
    if not pts_out:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    return np.concatenate(pts_out), np.concatenate(nrm_out)


def scene_cloud(
    depth: np.ndarray,
    K: np.ndarray,
    voxel: float,
    mask: np.ndarray | None = None,
    split_deg: float = 30.0,
    max_depth: float | None = None,
    crease_deg: float | None = None,
    jump_margin_px: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Organised depth (H, W) m -> voxel-subsampled camera points (N, 3) m and unit normals (N, 3).

    The depth is first subsampled to about two pixels per voxel at the median depth (nearest
    pixel), smoothed over valid pixels (3 x 3) and differentiated for normals; pixels within
    ``jump_margin_px`` (subsampled) pixels of a depth jump get no normal and are dropped, and so,
    when ``crease_deg`` is given, are pixels where the normal turns by more than that. ``mask``
    (H, W) bool keeps only those pixels. Normals point towards the camera. Returns empty (0, 3)
    arrays when nothing is valid.

    Keeping the crease pixels and a 1-pixel jump margin (instead of 20 deg and 2 pixels) doubles
    the points on small objects; with PPF voting inside the true masks of the hard synthetic sets
    the best-voted pose was correct for 0.56 / 0.31 / 0.50 of the instances (lmo- / ycbv- /
    tless-like, 6 images each) instead of 0.36 / 0.14 / 0.41: the blended normals at a crease
    cost less than the missing points.
    """
    empty = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    ok = valid_depth(depth, max_depth)
    if mask is not None:
        ok &= mask
    if not ok.any():
        return empty
    z_med = float(np.median(depth[ok][:: max(1, int(ok.sum()) // 4096)]))
    stride = int(np.clip(voxel * K[0, 0] / z_med / 2.0, 1, 4))
    d = np.where(ok, depth, 0).astype(np.float32)[::stride, ::stride]
    ok_s = d > 0
    Ks = np.array(K, np.float64)
    Ks[:2] /= stride
    ds = smooth_depth(d, ok_s, 3)
    normals, n_ok = estimate_normals(ds, Ks, 1)
    # no normal near a depth jump: there the smoothed depth departs from the raw one
    jump = (np.abs(ds - d) > np.float32(0.3 * voxel + 0.002)) & ok_s
    side = 2 * jump_margin_px + 1
    near_jump = cv2.dilate(jump.astype(np.uint8), np.ones((side, side), np.uint8)) > 0
    keep = n_ok & ok_s & ~near_jump
    if crease_deg is not None:  # optionally not near a crease, where the window blends two faces' normals
        keep &= ~normal_edges(normals, n_ok, crease_deg, 1)
    keep[:2] = keep[-2:] = False  # the smoothing reflects at the border: biased slopes
    keep[:, :2] = keep[:, -2:] = False
    vs, us = np.nonzero(keep)
    z = d[vs, us]
    pts = np.stack([(us - Ks[0, 2]) * z / Ks[0, 0], (vs - Ks[1, 2]) * z / Ks[1, 1], z], 1).astype(np.float32)
    nrm = normals[:, vs, us].T
    flip = (nrm * pts).sum(1) > 0
    nrm[flip] *= -1
    if len(pts) == 0:
        return empty
    return voxel_downsample(pts, nrm, voxel, split_deg)


class SceneClouds:
    """Per-image cache of ``scene_cloud`` results by voxel size (objects of similar size share one).

    Voxel sizes are snapped to a geometric ladder with ``ratio`` between rungs, so a request for
    7.4 mm and one for 7.6 mm return the same cloud (computed at the rung's voxel).
    """

    def __init__(self, depth: np.ndarray, K: np.ndarray, ratio: float = 1.15, max_depth: float | None = None):
        self.depth, self.K, self.ratio, self.max_depth = depth, np.asarray(K, np.float64), ratio, max_depth
        self._clouds: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def rung(self, voxel: float) -> tuple[int, float]:
        """Ladder index and snapped voxel size (m) for a requested voxel (m)."""
        k = int(round(math.log(voxel) / math.log(self.ratio)))
        return k, float(self.ratio**k)

    def get(self, voxel: float) -> tuple[np.ndarray, np.ndarray]:
        """(points (N, 3) m, normals (N, 3)) at the snapped ``voxel``; computed once per rung."""
        k, v = self.rung(voxel)
        if k not in self._clouds:
            self._clouds[k] = scene_cloud(self.depth, self.K, v, max_depth=self.max_depth)
        return self._clouds[k]
