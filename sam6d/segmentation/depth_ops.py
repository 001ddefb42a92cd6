"""Helpers of the built-in segmenter: depth smoothing, normals, support planes, edges, mask crops.

Depth is (H, W) float32 metres with 0 = missing; K is the OpenCV (3, 3) intrinsic matrix.
Everything is vectorised numpy / OpenCV and runs on one CPU core.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "Plane",
    "valid_depth",
    "smooth_depth",
    "backproject_planes",
    "estimate_normals",
    "ransac_plane",
    "depth_noise_scale",
    "depth_jump_edges",
    "normal_edges",
    "colour_edges",
    "close_and_fill",
    "boundary_support",
    "crop_iou",
]


@dataclass(frozen=True)
class Plane:
    """Plane ``n . p + offset = 0`` in the camera frame; ``normal`` (3,) unit, offset in m.

    Oriented so that the camera (origin) has positive signed distance (offset > 0): points in
    front of the plane, seen from the camera, have positive distance.
    """

    normal: np.ndarray
    offset: float

    def distance_planes(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (H, W) m of channel-first points (3, H, W)."""
        n = self.normal.astype(np.float32)
        return points[0] * n[0] + points[1] * n[1] + points[2] * n[2] + np.float32(self.offset)


def valid_depth(depth: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """(H, W) bool: finite, positive depth (and below ``max_depth`` m when given)."""
    ok = np.isfinite(depth) & (depth > 0)
    if max_depth is not None:
        ok &= depth < max_depth
    return ok


def depth_noise_scale(z: np.ndarray, ref_depth: float, max_scale: float = 4.0) -> np.ndarray:
    """Factor (same shape as z) by which depth-noise thresholds grow: (z / ref)^2 in [1, max_scale].

    The cap keeps far points (a floor seen at grazing angle, tens of metres away) from being
    everybody's inliers.
    """
    return np.clip((z / ref_depth) ** 2, 1.0, max_scale)


def smooth_depth(depth: np.ndarray, valid: np.ndarray, ksize: int) -> np.ndarray:
    """Box-filtered depth over valid pixels only (normalised convolution), (H, W) float32 m.

    ``depth`` must already be 0 wherever ``valid`` is False. Pixels with no valid neighbour in the
    ``ksize`` window stay 0.
    """
    d = depth.astype(np.float32, copy=False)
    w = valid.astype(np.float32)
    num = cv2.blur(d, (ksize, ksize), borderType=cv2.BORDER_REFLECT)
    den = cv2.blur(w, (ksize, ksize), borderType=cv2.BORDER_REFLECT)
    return np.where(den > 1e-3, num / np.maximum(den, 1e-3), 0).astype(np.float32)


def _shift_ok(ok: np.ndarray, step: int) -> np.ndarray:
    """(H, W) bool: ok at the pixel and at its four neighbours ``step`` pixels away."""
    out = ok.copy()
    out[:, step:] &= ok[:, :-step]
    out[:, :-step] &= ok[:, step:]
    out[step:, :] &= ok[:-step, :]
    out[:-step, :] &= ok[step:, :]
    out[:, :step] = out[:, -step:] = False
    out[:step, :] = out[-step:, :] = False
    return out


def backproject_planes(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth (H, W) m to channel-first camera points (3, H, W) float32 (fast per-channel maths)."""
    from ..geometry.camera import normalized_coordinates

    H, W = depth.shape
    z = depth.astype(np.float32)
    u, v = normalized_coordinates(K, H, W, dtype=np.float32)
    return np.stack([z * u[None, :], z * v[:, None], z])


def estimate_normals(
    depth_s: np.ndarray, K: np.ndarray, step: int, points: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals, channel-first (3, H, W) float32 pointing towards the camera, and (H, W) validity.

    Central differences of the back-projected (smoothed) depth ``step`` pixels each way;
    ``points`` (3, H, W) is ``backproject_planes(depth_s, K)`` when the caller already has it.
    """
    P = backproject_planes(depth_s, K) if points is None else points
    du = np.zeros_like(P)
    dv = np.zeros_like(P)
    du[:, :, step:-step] = P[:, :, 2 * step :] - P[:, :, : -2 * step]
    dv[:, step:-step, :] = P[:, 2 * step :, :] - P[:, : -2 * step, :]
    # dv x du points towards the camera for a surface seen from the front
    n = np.stack([dv[1] * du[2] - dv[2] * du[1], dv[2] * du[0] - dv[0] * du[2], dv[0] * du[1] - dv[1] * du[0]])
    norm = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    ok = _shift_ok(depth_s > 0, step) & (norm > 1e-12)
    n *= np.where(ok, 1.0 / np.maximum(norm, 1e-12), 0).astype(np.float32)[None]
    return n, ok


def _fit_lsq(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane through points (M, 3): unit normal (3,), offset."""
    c = points.mean(0)
    X = points - c
    _, vecs = np.linalg.eigh(X.T @ X)
    n = vecs[:, 0]
    return n, float(-n @ c)


def ransac_plane(
    points: np.ndarray,
    rng: np.random.Generator,
    n_iter: int,
    n_samples: int,
    inlier_m: float,
    ref_depth: float,
    refine_max: int = 20000,
    noise: np.ndarray | None = None,
) -> Plane | None:
    """Dominant plane of camera points (M, 3) m by RANSAC + least-squares refinement.

    A point is an inlier when its distance is below ``inlier_m * depth_noise_scale(z)``; ``noise``
    (M,) is that ``depth_noise_scale(points[:, 2], ref_depth)`` of float32 points when the caller
    already has it.
    Returns None with fewer than 3 points or no non-degenerate hypothesis.
    """
    M = len(points)
    if M < 3:
        return None
    pick = rng.choice(M, size=min(n_samples, M), replace=False)
    S = points[pick].astype(np.float32)
    thr_s = inlier_m * (depth_noise_scale(S[:, 2], ref_depth) if noise is None else noise[pick])
    tri = rng.integers(0, len(S), size=(n_iter, 3))
    a, b, c = S[tri[:, 0]], S[tri[:, 1]], S[tri[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    good = norm > 1e-7
    if not good.any():
        return None
    n = n[good] / norm[good, None]
    d = -(n * a[good]).sum(1)
    counts = (np.abs(S @ n.T + d) < thr_s[:, None]).sum(0)
    best = int(np.argmax(counts))
    normal, offset = n[best], float(d[best])
    P = points
    thr = inlier_m * (depth_noise_scale(P[:, 2], ref_depth) if noise is None else noise)
    for _ in range(2):
        inl = np.flatnonzero(np.abs(P @ normal + offset) < thr)
        if len(inl) < 3:
            break
        if len(inl) > refine_max:
            inl = inl[rng.choice(len(inl), size=refine_max, replace=False)]
        normal, offset = _fit_lsq(P[inl].astype(np.float64))
    if offset < 0:
        normal, offset = -normal, -offset
    return Plane(normal.astype(np.float32), float(offset))


def depth_jump_edges(depth: np.ndarray, valid: np.ndarray, jump_m: float, jump_rel: float) -> np.ndarray:
    """(H, W) bool: pixels on either side of a 4-neighbour depth jump.

    A jump is ``|z_a - z_b| > max(jump_m, jump_rel * min(z_a, z_b))`` between two valid pixels.
    """
    z = depth.astype(np.float32)
    e = np.zeros(z.shape, bool)
    for axis in (0, 1):
        a = [slice(None)] * 2
        b = [slice(None)] * 2
        a[axis], b[axis] = slice(1, None), slice(None, -1)
        za, zb = z[tuple(a)], z[tuple(b)]
        thr = np.maximum(jump_m, jump_rel * np.minimum(za, zb))
        jump = (np.abs(za - zb) > thr) & valid[tuple(a)] & valid[tuple(b)]
        e[tuple(a)] |= jump
        e[tuple(b)] |= jump
    return e


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-pixel dot product of channel-first (3, ...) arrays."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def normal_edges(
    normals: np.ndarray, ok: np.ndarray, max_deg: float, step: int, points: np.ndarray | None = None
) -> np.ndarray:
    """(H, W) bool: pixels whose normals (3, H, W) ``step`` px to either side (u or v) differ by
    more than max_deg.

    With ``points`` (3, H, W) m, only concave creases count: ``(n_a - n_b) . (p_a - p_b) < 0``
    (the two surfaces face each other, as where an object touches another one), while convex
    creases (the edges of one box) do not cut.
    """
    cos_t = np.float32(np.cos(np.radians(max_deg)))
    e = np.zeros(ok.shape, bool)
    s2 = 2 * step
    for axis in (0, 1):
        a = [slice(None)] * 2
        b = [slice(None)] * 2
        mid = [slice(None)] * 2
        a[axis], b[axis], mid[axis] = slice(s2, None), slice(None, -s2), slice(step, -step)
        ca, cb = (slice(None), *a), (slice(None), *b)
        na, nb = normals[ca], normals[cb]
        edge = (_dot3(na, nb) < cos_t) & ok[tuple(a)] & ok[tuple(b)]
        if points is not None:
            edge &= _dot3(na - nb, points[ca] - points[cb]) < 0
        e[tuple(mid)] |= edge
    return e


def colour_edges(rgb: np.ndarray, low: float, high: float, blur_px: int) -> np.ndarray:
    """(H, W) bool: Canny edges of each blurred RGB channel, OR-ed."""
    k = blur_px | 1
    img = cv2.GaussianBlur(rgb, (k, k), 0)
    e = np.zeros(rgb.shape[:2], bool)
    for c in range(3):
        e |= cv2.Canny(np.ascontiguousarray(img[..., c]), low, high, L2gradient=True) > 0
    return e


_K3 = np.ones((3, 3), np.uint8)


def close_and_fill(crop: np.ndarray, kernel: np.ndarray) -> tuple[np.ndarray, float]:
    """Morphological closing then hole filling of a (h, w) bool crop.

    Returns the filled mask (h, w) bool and its solidity (contour area / convex-hull area, 0 if empty).
    """
    m = cv2.morphologyEx(crop.astype(np.uint8), cv2.MORPH_CLOSE, kernel)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    filled = np.zeros_like(m)
    if not contours:
        return filled > 0, 0.0
    cv2.drawContours(filled, contours, -1, 1, thickness=-1)
    hull = cv2.contourArea(cv2.convexHull(np.concatenate(contours)))
    solidity = min(1.0, sum(cv2.contourArea(c) for c in contours) / hull) if hull > 0 else 0.0
    return filled > 0, solidity


def boundary_support(inside: np.ndarray, support: np.ndarray) -> float:
    """Fraction of the mask's boundary pixels with a ``support`` pixel (background or depth jump)
    just outside the mask; (h, w) bool crops. Pixels beyond the crop edge give no support."""
    u8 = inside.astype(np.uint8)
    boundary = inside & (cv2.erode(u8, _K3, borderType=cv2.BORDER_CONSTANT, borderValue=0) == 0)
    outside = (support & ~inside).astype(np.uint8)
    near = cv2.dilate(outside, _K3, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
    return float((boundary & near).sum()) / max(1, int(boundary.sum()))


def crop_iou(box_a, mask_a: np.ndarray, box_b, mask_b: np.ndarray) -> float:
    """IoU of two bool masks given as crops at integer boxes (x0, y0, x1, y1) of one image."""
    ax0, ay0 = box_a[:2]
    bx0, by0 = box_b[:2]
    x0, y0 = max(ax0, bx0), max(ay0, by0)
    x1, y1 = min(box_a[2], box_b[2]), min(box_a[3], box_b[3])
    inter = 0
    if x0 < x1 and y0 < y1:
        inter = int(
            (mask_a[y0 - ay0 : y1 - ay0, x0 - ax0 : x1 - ax0] & mask_b[y0 - by0 : y1 - by0, x0 - bx0 : x1 - bx0]).sum()
        )
    union = int(mask_a.sum()) + int(mask_b.sum()) - inter
    return inter / union if union > 0 else 0.0
