"""Built-in, weight-free, class-agnostic RGB-D segmenter (the offline replacement for SAM/FastSAM).

Pipeline for one Observation (all thresholds in ``BuiltinSegmenterConfig``):

1. back-project depth, estimate normals on a hole-aware smoothed depth map;
2. remove up to ``max_planes`` large planes (table, wall) found by seeded RANSAC: a pixel stays
   foreground when it is clearly above every plane, or slightly above it with a tilted normal
   (the bottom rim of an object's side);
3. cut the foreground with depth-jump, normal-angle and colour (Canny) edges at several levels,
   from none (whole above-plane blobs: touching objects merged) to strict (faces / parts);
4. connected components per level, grown back over the edge pixels, closed and hole-filled;
5. score each mask (boundary support by depth jumps or background, solidity, size, height above
   the plane, stability across levels), drop near-duplicates (mask IoU > ``dedup_iou``), cap.

Missing-depth blobs (dark / shiny objects) are also proposed, with a low score.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import InputError
from ..stages import Segmenter, StageContext, register_segmenter
from ..types import Observation, Proposals
from . import depth_ops as ops

__all__ = ["EdgeLevel", "BuiltinSegmenterConfig", "BuiltinSegmenter"]


@dataclass(frozen=True)
class EdgeLevel:
    """One segmentation level: which edges cut the foreground before connected components.

    depth: cut at depth jumps; normal_deg: cut where normals turn by more than this (None = no
    normal cut); concave_only: cut only at concave creases (where two objects meet), not at the
    convex edges of one object; colour: cut at Canny edges of the RGB image.
    """

    depth: bool = True
    normal_deg: float | None = None
    colour: bool = False
    concave_only: bool = False


DEFAULT_LEVELS = (
    EdgeLevel(depth=False),
    EdgeLevel(),
    EdgeLevel(normal_deg=30.0, concave_only=True),
    EdgeLevel(normal_deg=30.0, concave_only=True, colour=True),
    EdgeLevel(normal_deg=45.0),
    EdgeLevel(normal_deg=25.0, colour=True),
)


@dataclass(frozen=True)
class BuiltinSegmenterConfig:
    """Thresholds of the built-in segmenter. Pixel sizes are for a 640x480 image and scale with
    sqrt(H*W / 640*480); areas are fractions of H*W; distances are metres."""

    seed: int = 0
    max_depth_m: float | None = None  # ignore depth beyond this (None: keep all)
    smooth_px: int = 5  # box filter of depth before normal estimation
    normal_step_px: int = 2  # central-difference half-step for normals
    normal_compare_px: int = 3  # normals compared this far to either side
    # support planes
    max_planes: int = 2
    ransac_iters: int = 200
    ransac_samples: int = 3000
    plane_inlier_m: float = 0.006  # |distance| counted as on the plane
    above_plane_m: float = 0.008  # foreground when this far above the plane ...
    band_above_m: float = 0.003  # ... or this far with a normal tilted by band_normal_deg
    band_normal_deg: float = 40.0
    noise_ref_depth_m: float = 1.0  # distance thresholds grow as (z / ref)^2 beyond ref
    min_plane_frac: float = 0.15  # plane inliers / valid pixels to accept a plane
    max_behind_ratio: float = 1.0  # foreground pixels behind a plane / its inliers, at most
    min_plane_border_frac: float = 0.1  # a 2nd+ plane needs this fraction of the image border
    # edges
    depth_jump_m: float = 0.01
    depth_jump_rel: float = 0.015  # jump threshold: max(depth_jump_m, rel * depth)
    canny_low: float = 40.0
    canny_high: float = 120.0
    canny_blur_px: int = 5
    levels: tuple[EdgeLevel, ...] = DEFAULT_LEVELS
    # masks
    grow_px: int = 3  # components grow back over edge pixels by this much
    close_px: int = 5  # closing kernel of each mask
    min_area_frac: float = 0.0005
    max_area_frac: float = 0.5
    dedup_iou: float = 0.9
    max_proposals: int = 60
    hole_proposals: bool = True  # propose missing-depth blobs and merge them at level 0
    hole_score: float = 0.25  # score cap of a missing-depth blob
    # score = weighted mean of these parts (each in [0, 1])
    w_support: float = 0.4
    w_solidity: float = 0.2
    w_size: float = 0.1
    w_height: float = 0.15
    w_stability: float = 0.15
    full_height_m: float = 0.02  # height above the plane that earns the full height score

    def __post_init__(self) -> None:
        if not self.levels:
            raise InputError("BuiltinSegmenterConfig.levels is empty; give at least one EdgeLevel")
        if not 0 < self.min_area_frac < self.max_area_frac <= 1:
            raise InputError(
                "BuiltinSegmenterConfig needs 0 < min_area_frac < max_area_frac <= 1; "
                f"got {self.min_area_frac}, {self.max_area_frac}"
            )
        if self.max_proposals < 1 or not 0 < self.dedup_iou <= 1:
            raise InputError("BuiltinSegmenterConfig needs max_proposals >= 1 and 0 < dedup_iou <= 1")


@dataclass
class _Candidate:
    """A cleaned mask crop at (x0, y0) with its score parts."""

    x0: int
    y0: int
    mask: np.ndarray
    area: int
    parts: np.ndarray  # support, solidity, size, height
    level: int
    levels: set = field(default_factory=set)
    score: float = 0.0

    @property
    def box(self) -> tuple[int, int, int, int]:
        return self.x0, self.y0, self.x0 + self.mask.shape[1], self.y0 + self.mask.shape[0]


@dataclass
class _Maps:
    """Per-image maps shared by all candidates."""

    support: np.ndarray  # (H, W) bool: background or depth-jump pixels
    height: np.ndarray | None  # (H, W) float32 m above the nearest plane (nan where invalid)
    min_area: int
    max_area: int
    pad: int
    kernel: np.ndarray


class BuiltinSegmenter(Segmenter):
    """Observation -> Proposals from depth geometry (plus colour edges), no learned weights."""

    name = "builtin"

    def __init__(self, config: BuiltinSegmenterConfig = BuiltinSegmenterConfig()):
        self.config = config

    # ------------------------------------------------------------------ public
    def __call__(self, observation: Observation) -> Proposals:
        """Proposals for one frame: masks (N, H, W) bool, boxes (N, 4) xyxy float32, scores (N,)."""
        cfg = self.config
        rgb, depth, K = observation.rgb, np.asarray(observation.depth, np.float32), np.asarray(observation.K)
        H, W = depth.shape
        s = float(np.sqrt(H * W / (640.0 * 480.0)))
        px = lambda v: max(1, int(round(v * s)))  # noqa: E731
        valid = ops.valid_depth(depth, cfg.max_depth_m)
        min_area = max(4, int(round(cfg.min_area_frac * H * W)))
        if valid.sum() < min_area:
            return Proposals.empty(H, W)
        depth = np.where(valid, depth, 0).astype(np.float32)
        rng = np.random.default_rng(cfg.seed)
        P = ops.backproject_planes(depth, K)
        depth_s = ops.smooth_depth(depth, valid, px(cfg.smooth_px) | 1)
        P_s = ops.backproject_planes(depth_s, K)
        normals, n_ok = ops.estimate_normals(depth_s, K, px(cfg.normal_step_px), P_s)
        fg, height = self._foreground(P, depth, valid, normals, n_ok, rng)
        e_depth = ops.depth_jump_edges(depth, valid, cfg.depth_jump_m, cfg.depth_jump_rel)
        close = px(cfg.close_px) | 1
        maps = _Maps(
            ~fg | e_depth,
            height,
            min_area,
            int(cfg.max_area_frac * H * W),
            close // 2 + 1,
            cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close, close)),
        )
        holes = self._holes(valid) if cfg.hole_proposals else np.zeros_like(valid)
        cands: list[_Candidate] = []
        cache: dict = {}
        for li, lvl in enumerate(cfg.levels):
            barrier = self._barrier(lvl, e_depth, normals, n_ok, P_s, rgb, px, cache)
            region = fg & ~barrier if barrier is not None else fg
            cut = barrier is not None
            cands += self._components(region, fg, cut, li, maps, px(cfg.grow_px) if cut else 0)
        if holes.any():
            cands += self._components(fg | holes, fg | holes, False, len(cfg.levels), maps, 0)
            cands += self._hole_candidates(holes, maps)
        return self._finish(self._dedup(cands), H, W)

    # ------------------------------------------------------------------ foreground
    def _foreground(self, P, depth, valid, normals, n_ok, rng) -> tuple[np.ndarray, np.ndarray | None]:
        """Remove support planes: (H, W) bool foreground and height above the planes (m) or None.

        P and normals are channel-first (3, H, W)."""
        cfg = self.config
        noise = ops.depth_noise_scale(depth, cfg.noise_ref_depth_m)
        border = np.zeros_like(valid)
        border[0], border[-1], border[:, 0], border[:, -1] = True, True, True, True
        n_valid, n_border = int(valid.sum()), int(border.sum())
        cos_band = np.cos(np.radians(cfg.band_normal_deg))
        fg, height = valid.copy(), None
        for k in range(cfg.max_planes):
            plane = ops.ransac_plane(
                P[:, fg].T,
                rng,
                cfg.ransac_iters,
                cfg.ransac_samples,
                cfg.plane_inlier_m,
                cfg.noise_ref_depth_m,
                noise=noise[fg],
            )
            if plane is None:
                break
            dist = plane.distance_planes(P)
            on = fg & (np.abs(dist) < cfg.plane_inlier_m * noise)
            n_on = int(on.sum())
            behind = int((fg & (dist < -cfg.above_plane_m * noise)).sum())
            if n_on < cfg.min_plane_frac * n_valid or behind > cfg.max_behind_ratio * n_on:
                break  # too small, or a face in front of the scene rather than a support
            if k > 0 and (on & border).sum() < cfg.min_plane_border_frac * n_border:
                break  # later planes (walls) must reach the image border, unlike object faces
            pn = plane.normal
            tilted = n_ok & (normals[0] * pn[0] + normals[1] * pn[1] + normals[2] * pn[2] < cos_band)
            fg &= (dist > cfg.above_plane_m * noise) | ((dist > cfg.band_above_m * noise) & tilted)
            height = dist if height is None else np.minimum(height, dist)
        if height is not None:
            height = np.where(valid, height, np.nan).astype(np.float32)
        return fg, height

    def _holes(self, valid: np.ndarray) -> np.ndarray:
        """(H, W) bool: missing-depth blobs not touching the image border and below max area."""
        H, W = valid.shape
        n, lab, st, _ = cv2.connectedComponentsWithStats((~valid).astype(np.uint8), connectivity=8)
        x, y, w, h, a = st[:, 0], st[:, 1], st[:, 2], st[:, 3], st[:, 4]
        ok = (x > 0) & (y > 0) & (x + w < W) & (y + h < H) & (a <= self.config.max_area_frac * H * W)
        ok[0] = False
        return ok[lab]

    def _barrier(self, lvl: EdgeLevel, e_depth, normals, n_ok, points_s, rgb, px, cache) -> np.ndarray | None:
        """Edge pixels that cut the foreground at this level (None: no cut); points_s (3, H, W) m
        is the back-projected smoothed depth."""
        cfg = self.config
        parts = []
        if lvl.depth:
            parts.append(e_depth)
        if lvl.normal_deg is not None:
            key = ("n", lvl.normal_deg, lvl.concave_only)
            if key not in cache:
                pts = points_s if lvl.concave_only else None
                cache[key] = ops.normal_edges(normals, n_ok, lvl.normal_deg, px(cfg.normal_compare_px), pts)
            parts.append(cache[key])
        if lvl.colour:
            if "c" not in cache:
                cache["c"] = ops.colour_edges(rgb, cfg.canny_low, cfg.canny_high, px(cfg.canny_blur_px))
            parts.append(cache["c"])
        if not parts:
            return None
        return np.logical_or.reduce(parts) if len(parts) > 1 else parts[0]

    # ------------------------------------------------------------------ candidates
    def _components(self, region, grow_into, cut: bool, level: int, maps: _Maps, grow: int) -> list[_Candidate]:
        """Connected components of ``region`` (4-connected when cut by edges), grown ``grow`` px
        back into ``grow_into``, cleaned and scored."""
        n, lab, st, _ = cv2.connectedComponentsWithStats(
            region.astype(np.uint8), connectivity=4 if cut else 8, ltype=cv2.CV_32S
        )
        keep = (st[:, 4] >= maps.min_area // 2) & (st[:, 4] <= maps.max_area)
        keep[0] = False
        if not keep.any():
            return []
        if grow > 0:
            lut = np.where(keep, np.arange(n), 0).astype(np.float32)
            labf = lut[lab]
            k3 = np.ones((3, 3), np.uint8)
            for _ in range(grow):
                free = (labf == 0) & grow_into
                labf[free] = cv2.dilate(labf, k3)[free]
            lab = labf
        H, W = region.shape
        out = []
        for i in np.flatnonzero(keep):
            x, y, w, h = st[i, :4]
            m = grow + maps.pad
            x0, y0, x1, y1 = max(0, x - m), max(0, y - m), min(W, x + w + m), min(H, y + h + m)
            c = self._candidate(lab[y0:y1, x0:x1] == i, x0, y0, level, maps)
            if c is not None:
                out.append(c)
        return out

    def _hole_candidates(self, holes: np.ndarray, maps: _Maps) -> list[_Candidate]:
        """Missing-depth blobs as low-score proposals (score = hole_score * solidity)."""
        out = self._components(holes, holes, False, -1, maps, 0)
        for c in out:
            c.score = self.config.hole_score * float(c.parts[1])
        return out

    def _candidate(self, crop: np.ndarray, x0: int, y0: int, level: int, maps: _Maps) -> _Candidate | None:
        """Close and hole-fill one mask crop, score it; None when its area is out of range."""
        inside, solidity = ops.close_and_fill(crop, maps.kernel)
        area = int(inside.sum())
        if not maps.min_area <= area <= maps.max_area:
            return None
        h, w = inside.shape
        support = ops.boundary_support(inside, maps.support[y0 : y0 + h, x0 : x0 + w])
        size = np.clip(np.log(area / maps.min_area) / np.log(16.0), 0, 1)
        size *= np.clip(2.0 * (maps.max_area - area) / maps.max_area, 0, 1)
        if maps.height is None:
            hscore = 0.5
        else:
            hv = maps.height[y0 : y0 + h, x0 : x0 + w][inside]
            hv = hv[np.isfinite(hv)]
            hscore = float(np.clip(np.percentile(hv, 90) / self.config.full_height_m, 0, 1)) if len(hv) else 0.0
        ys, xs = np.nonzero(inside.any(1))[0], np.nonzero(inside.any(0))[0]
        tight = inside[ys[0] : ys[-1] + 1, xs[0] : xs[-1] + 1]
        return _Candidate(
            x0 + int(xs[0]),
            y0 + int(ys[0]),
            tight,
            area,
            np.array([support, solidity, size, hscore], np.float64),
            level,
            {level},
        )

    # ------------------------------------------------------------------ selection
    def _dedup(self, cands: list[_Candidate]) -> list[_Candidate]:
        """Greedy removal of masks with IoU > dedup_iou with a better one; adds the stability part."""
        if not cands:
            return []
        cfg = self.config
        w = np.array([cfg.w_support, cfg.w_solidity, cfg.w_size, cfg.w_height])
        wsum = w.sum() + cfg.w_stability
        pre = np.array([c.score if c.level < 0 else float(c.parts @ w) / wsum for c in cands])
        boxes = np.array([c.box for c in cands], np.float64)
        areas = np.array([c.area for c in cands], np.float64)
        order = np.argsort(-pre, kind="stable")
        kept: list[int] = []
        for i in order:
            dup = None
            if kept:
                kb = boxes[kept]
                iw = np.minimum(kb[:, 2], boxes[i, 2]) - np.maximum(kb[:, 0], boxes[i, 0])
                ih = np.minimum(kb[:, 3], boxes[i, 3]) - np.maximum(kb[:, 1], boxes[i, 1])
                ratio = np.minimum(areas[kept], areas[i]) / np.maximum(areas[kept], areas[i])
                for j in np.asarray(kept)[(iw > 0) & (ih > 0) & (ratio > cfg.dedup_iou)]:
                    if ops.crop_iou(cands[i].box, cands[i].mask, cands[j].box, cands[j].mask) > cfg.dedup_iou:
                        dup = j
                        break
            if dup is None:
                kept.append(int(i))
            else:
                cands[dup].levels |= cands[i].levels
        n_levels = len(cfg.levels)
        out = []
        for i in kept:
            c = cands[i]
            if c.level >= 0:
                stab = min(1.0, len([lv for lv in c.levels if 0 <= lv < n_levels]) / n_levels)
                c.score = float(np.clip(pre[i] + cfg.w_stability * stab / wsum, 0, 1))
            out.append(c)
        return out

    def _finish(self, cands: list[_Candidate], H: int, W: int) -> Proposals:
        """Sort by score, cap at max_proposals and paint full-size masks."""
        if not cands:
            return Proposals.empty(H, W)
        scores = np.array([c.score for c in cands])
        order = np.argsort(-scores, kind="stable")[: self.config.max_proposals]
        masks = np.zeros((len(order), H, W), bool)
        boxes = np.zeros((len(order), 4), np.float32)
        for k, i in enumerate(order):
            c = cands[i]
            x0, y0, x1, y1 = c.box
            masks[k, y0:y1, x0:x1] = c.mask
            boxes[k] = (x0, y0, x1, y1)
        return Proposals(masks, boxes, np.clip(scores[order], 0, 1).astype(np.float32))


@register_segmenter(
    "builtin",
    config=BuiltinSegmenterConfig,
    summary="RGB-D proposals: support planes, depth/normal/colour edges (no weights)",
)
def _build(context: StageContext, variant: str | None, config: BuiltinSegmenterConfig) -> BuiltinSegmenter:
    return BuiltinSegmenter(config)
