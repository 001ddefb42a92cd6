"""Visible Surface Discrepancy (BOP19 definition), with depth rendered by sam6d's renderer.

Given distance images (distance of the surface point along the pixel's ray, metres) of the test
depth D, the model at the GT pose G and at the estimated pose E, and the tolerance delta:

* visib_gt  = (G > 0) & ((G - D <= delta) | (D == 0))
* visib_est = ((E > 0) & ((E - D <= delta) | (D == 0))) | (visib_gt & (E > 0))
* on the intersection, cost = 1 where |G - E| / diameter >= tau (step cost), else 0
* e_tau = (sum(cost) + |union| - |intersection|) / |union|   (1 when the union is empty)

Only the bounding region of both projected model boxes is rendered (pixels outside it are empty in
both renders), so the cost does not grow with the image size. The scorer renders each pose once in
its own region (``render_distance``) and compares pairs in the union of the two regions
(``vsd_from_renders``), which is the region ``vsd_error`` renders the pair in.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..types import ObjectModel

__all__ = [
    "vsd_error",
    "vsd_from_depths",
    "vsd_from_renders",
    "render_distance",
    "image_distance",
    "depth_to_distance",
    "visib_mask_gt",
    "visib_mask_est",
    "VSD_TAUS",
    "VSD_DELTA",
    "PIXEL_CONVENTIONS",
    "pixel_offset",
]

Region = tuple[int, int, int, int]  # pixel box [x0, x1) x [y0, y1)

VSD_TAUS = np.round(np.arange(0.05, 0.501, 0.05), 2)  # fractions of the diameter
VSD_DELTA = 0.015  # metres (BOP: 15 mm; ITODD 5 mm)
# Where the model renders fall: "opencv" = pixel centres at integer coordinates (sam6d's renderer);
# "bop-toolkit" = the BOP toolkit's OpenGL renderer, whose pixel centres sit at +0.5, so its
# silhouettes lie 0.5 px up-left: rendering with cx, cy - 0.5 reproduces its VSD exactly.
PIXEL_CONVENTIONS = {"opencv": 0.0, "bop-toolkit": 0.5}


def pixel_offset(convention: str) -> float:
    """The principal-point shift (px) of a VSD pixel convention; InputError for an unknown name."""
    if convention not in PIXEL_CONVENTIONS:
        raise InputError(f"unknown VSD pixel convention '{convention}'; use one of {', '.join(PIXEL_CONVENTIONS)}")
    return PIXEL_CONVENTIONS[convention]


def depth_to_distance(depth: np.ndarray, K: np.ndarray, x0: int = 0, y0: int = 0) -> np.ndarray:
    """(H, W) depth (m, z) -> distance along the ray (m); (x0, y0) = offset of the crop in the image."""
    from ..geometry.camera import normalized_coordinates

    H, W = depth.shape
    u, v = normalized_coordinates(K, H, W, x0, y0)
    scale = np.sqrt(u[None, :] ** 2 + v[:, None] ** 2 + 1.0)
    return (depth * scale).astype(np.float64)


def visib_mask_gt(dist_test: np.ndarray, dist_gt: np.ndarray, delta: float) -> np.ndarray:
    """BOP19 visibility of the GT surface: rendered, and not behind the test surface by > delta."""
    return (dist_gt > 0) & ((dist_gt - dist_test <= delta) | (dist_test == 0))


def visib_mask_est(dist_test: np.ndarray, dist_est: np.ndarray, visib_gt: np.ndarray, delta: float) -> np.ndarray:
    """BOP19 visibility of the estimated surface: as for GT, plus rendered pixels where GT is visible."""
    est = dist_est > 0
    return (est & ((dist_est - dist_test <= delta) | (dist_test == 0))) | (visib_gt & est)


def vsd_from_depths(
    dist_test: np.ndarray,
    dist_est: np.ndarray,
    dist_gt: np.ndarray,
    diameter: float,
    taus=VSD_TAUS,
    delta: float = VSD_DELTA,
) -> np.ndarray:
    """(len(taus),) VSD errors from distance images (m) of the same size."""
    taus = np.asarray(taus, np.float64).reshape(-1)
    v_gt = visib_mask_gt(dist_test, dist_gt, delta)
    v_est = visib_mask_est(dist_test, dist_est, v_gt, delta)
    inter = v_gt & v_est
    n_union = int((v_gt | v_est).sum())
    if n_union == 0:
        return np.ones(len(taus))
    diff = np.abs(dist_gt[inter] - dist_est[inter]) / float(diameter)
    n_out = n_union - int(inter.sum())
    costs = (diff[None, :] >= taus[:, None]).sum(axis=1)
    return (costs + n_out) / n_union


def _region(
    model: ObjectModel, Rs: np.ndarray, ts: np.ndarray, K: np.ndarray, W: int, H: int
) -> tuple[int, int, int, int]:
    """Pixel box [x0, x1) x [y0, y1) holding both projected model bounding boxes (clipped)."""
    lo, hi = model.vertices.min(0).astype(np.float64), model.vertices.max(0).astype(np.float64)
    corners = np.array([[a[0], b[1], c[2]] for a in (lo, hi) for b in (lo, hi) for c in (lo, hi)])
    cam = np.einsum("vij,nj->vni", Rs, corners) + ts[:, None]
    if (cam[..., 2] <= 1e-6).any():
        return 0, W, 0, H
    p = cam @ K.T
    uv = p[..., :2] / p[..., 2:3]
    x0 = int(np.floor(uv[..., 0].min())) - 1
    x1 = int(np.ceil(uv[..., 0].max())) + 2
    y0 = int(np.floor(uv[..., 1].min())) - 1
    y1 = int(np.ceil(uv[..., 1].max())) + 2
    return max(x0, 0), min(x1, W), max(y0, 0), min(y1, H)


def render_distance_pair(
    model: ObjectModel, Rs: np.ndarray, ts: np.ndarray, K: np.ndarray, W: int, H: int, renderer, offset: float = 0.0
) -> tuple[tuple[int, int, int, int], np.ndarray | None]:
    """Render the model at V poses in their common region -> (region, (V, h, w) distance images).
    ``offset`` (px) shifts the rendering's principal point up-left (`PIXEL_CONVENTIONS`); the
    depth -> distance conversion keeps the true K, as the BOP toolkit does."""
    from ..render import render_views

    x0, x1, y0, y1 = _region(model, Rs, ts, K, W, H)
    if x1 <= x0 or y1 <= y0:
        return (x0, x1, y0, y1), None
    Kc = K.copy()
    Kc[0, 2] -= x0 + offset
    Kc[1, 2] -= y0 + offset
    out = render_views(renderer, model, Rs, ts, Kc, x1 - x0, y1 - y0)
    dist = np.stack([depth_to_distance(d, K, x0, y0) for d in out.depth])
    return (x0, x1, y0, y1), dist


def render_distance(
    model: ObjectModel, R: np.ndarray, t: np.ndarray, K: np.ndarray, W: int, H: int, renderer, offset: float = 0.0
) -> tuple[Region, np.ndarray | None]:
    """Render the model at one pose in its own region -> (region, (h, w) distance image m, None if empty)."""
    region, dist = render_distance_pair(
        model,
        np.asarray(R, np.float64).reshape(1, 3, 3),
        np.asarray(t, np.float64).reshape(1, 3),
        K,
        W,
        H,
        renderer,
        offset,
    )
    return region, None if dist is None else dist[0]


def image_distance(depth_test: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) test depth m (0 = missing) -> (H, W) float64 distance image m of the whole image."""
    depth_test = np.asarray(depth_test, np.float32)
    if depth_test.ndim != 2:
        raise InputError(f"depth_test must be (H, W) metres, got shape {depth_test.shape}")
    return depth_to_distance(depth_test, np.asarray(K, np.float64))


def _paste(render: tuple[Region, np.ndarray | None], box: Region) -> np.ndarray:
    """A per-pose render placed in ``box`` (zeros outside the pose's region)."""
    (rx0, rx1, ry0, ry1), dist = render
    x0, x1, y0, y1 = box
    out = np.zeros((y1 - y0, x1 - x0))
    if dist is not None:
        out[ry0 - y0 : ry1 - y0, rx0 - x0 : rx1 - x0] = dist
    return out


def vsd_from_renders(
    dist_test: np.ndarray,
    est: tuple[Region, np.ndarray | None],
    gt: tuple[Region, np.ndarray | None],
    diameter: float,
    taus=VSD_TAUS,
    delta: float = VSD_DELTA,
) -> np.ndarray:
    """(len(taus),) VSD errors from the image's test distance (H, W) m and two ``render_distance`` results,
    compared in the union of their regions (= the region ``vsd_error`` renders the pair in)."""
    (ex0, ex1, ey0, ey1), (gx0, gx1, gy0, gy1) = est[0], gt[0]
    box = (min(ex0, gx0), max(ex1, gx1), min(ey0, gy0), max(ey1, gy1))
    x0, x1, y0, y1 = box
    if x1 <= x0 or y1 <= y0:
        return np.ones(len(np.atleast_1d(taus)))
    return vsd_from_depths(dist_test[y0:y1, x0:x1], _paste(est, box), _paste(gt, box), diameter, taus, delta)


def vsd_error(
    R_est,
    t_est,
    R_gt,
    t_gt,
    depth_test: np.ndarray,
    K: np.ndarray,
    model: ObjectModel,
    diameter: float,
    taus=VSD_TAUS,
    delta: float = VSD_DELTA,
    renderer=None,
) -> np.ndarray:
    """(len(taus),) VSD errors of one estimate; depth_test (H, W) m (0 = missing), diameter m."""
    depth_test = np.asarray(depth_test, np.float32)
    if depth_test.ndim != 2:
        raise InputError(f"depth_test must be (H, W) metres, got shape {depth_test.shape}")
    if not diameter > 0:
        raise InputError(f"diameter must be > 0 metres, got {diameter}")
    if renderer is None:
        from ..render import make_renderer

        renderer = make_renderer("auto")
    K = np.asarray(K, np.float64)
    H, W = depth_test.shape
    Rs = np.stack([np.asarray(R_est, np.float64).reshape(3, 3), np.asarray(R_gt, np.float64).reshape(3, 3)])
    ts = np.stack([np.asarray(t_est, np.float64).reshape(3), np.asarray(t_gt, np.float64).reshape(3)])
    (x0, x1, y0, y1), dist = render_distance_pair(model, Rs, ts, K, W, H, renderer)
    if dist is None:
        return np.ones(len(np.atleast_1d(taus)))
    d_test = depth_to_distance(depth_test[y0:y1, x0:x1], K, x0, y0)
    return vsd_from_depths(d_test, dist[0], dist[1], diameter, taus, delta)
