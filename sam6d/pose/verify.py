"""Render-based verification of pose hypotheses, for every pose source (PPF, template ICP, PEM).

Each hypothesis is rendered with the project's renderer in a square crop around its projected
bounding sphere (``crop_px`` pixels a side, whatever the object's size in the image) and compared
with the observation sampled at the same pixels:

* depth: a rendered pixel with valid observed depth is an *inlier* (within the depth tolerance),
  *occluded* (something observed in front of it: allowed, not evidence), or a *free-space
  violation* (the observed surface is behind the model: the model floats where there is nothing);
* silhouette: the fraction of the rendered outline that lies on an observed depth or colour edge;
* occlusion: an occluded pixel next to an inlier whose observed depth continues smoothly from that
  inlier is not hidden behind something else: the model sits *inside* the observed surface (an
  absent object fitted into a wall or a larger object);
* colour: lighting-robust chromaticity and intensity agreement on the inliers.

:func:`hypothesis_features` returns these as a dict of (H,) arrays; ``sam6d.pose.confidence``
turns them into a calibrated probability that the pose is correct.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..render.base import render_crops
from ..segmentation.depth_ops import colour_edges, depth_jump_edges
from ..types import ObjectModel, ObjectTemplates, Observation
from .icp import color_agreement


@dataclass(frozen=True)
class VerifyConfig:
    """Verification settings (metres, pixels)."""

    crop_px: int = 96  # side of the rendered crop
    crop_margin: float = 1.1  # crop half-side = this x the projected bounding radius
    inlier_frac: float = 0.02  # depth tolerance: this x the diameter ...
    inlier_min_m: float = 0.004  # ... at least this ...
    noise_per_m2: float = 0.004  # ... plus this x z^2 (sensor noise grows with z^2)
    edge_px: int = 2  # observed edges count within this many full-image pixels
    depth_jump_m: float = 0.01  # observed depth edges: jumps above max(this, rel x z)
    depth_jump_rel: float = 0.02
    canny_low: float = 30.0  # observed colour edges (Canny on the blurred RGB)
    canny_high: float = 90.0
    canny_blur_px: int = 5
    hole_min_px: int = 12  # holes this large, or lying across a depth jump, have edges (speckle has none)
    border_prior_px: float = 8.0  # smooth occlusion: pseudo-count of crop pixels (see smooth_occlusion)


@dataclass
class FrameEvidence:
    """Per-image inputs of the verification, computed once: depth (H, W) m, rgb (H, W, 3) in
    [0, 1], dilated depth-edge and colour-edge maps (H, W) bool, K (3, 3)."""

    depth: np.ndarray
    rgb: np.ndarray
    depth_edges: np.ndarray
    colour_edges: np.ndarray
    K: np.ndarray

    @classmethod
    def from_observation(cls, obs: Observation, config: VerifyConfig = VerifyConfig()) -> FrameEvidence:
        valid = obs.depth > 0
        de = depth_jump_edges(obs.depth, valid, config.depth_jump_m, config.depth_jump_rel)
        # the border of a hole in the depth is an edge too (dark objects, shadows, the dropout along
        # occluding edges), but not the speckle dropout inside far or grazing surfaces, which would
        # put edges everywhere there: a hole counts when it is large or lies across a depth jump
        n, labels, stats, _ = cv2.connectedComponentsWithStats((~valid).astype(np.uint8), connectivity=4)
        holes = (stats[:, cv2.CC_STAT_AREA] >= config.hole_min_px)[labels] & ~valid
        win = np.ones((5, 5), np.uint8)
        z = obs.depth.astype(np.float32)
        z_hi = cv2.dilate(np.where(valid, z, 0.0).astype(np.float32), win)
        z_lo = cv2.erode(np.where(valid, z, np.float32(1e6)).astype(np.float32), win)
        jump = np.maximum(config.depth_jump_m, config.depth_jump_rel * z_lo)
        across = (z_hi > 0) & (z_lo < 1e5) & (z_hi - z_lo > jump)
        holes |= ~valid & across
        de |= valid & (cv2.dilate(holes.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
        ce = colour_edges(obs.rgb, config.canny_low, config.canny_high, config.canny_blur_px)
        k = np.ones((2 * config.edge_px + 1,) * 2, np.uint8)
        return cls(
            obs.depth.astype(np.float32),
            obs.rgb.astype(np.float32) / 255.0,
            cv2.dilate(de.astype(np.uint8), k) > 0,
            cv2.dilate(ce.astype(np.uint8), k) > 0,
            np.asarray(obs.K, np.float64),
        )

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth.shape


@dataclass
class HypothesisRenders:
    """Crops of H rendered hypotheses (S = crop side): rendered depth (H, S, S) m (0 = background),
    rgb (H, S, S, 3) in [0, 1], crop origin and pixel step in the full image (H, 2), (H,) (crop pixel
    (i, j) is full-image pixel (x0 + step j + (step - 1) / 2, y0 + step i + (step - 1) / 2)), and
    the observation sampled there: depth (H, S, S) (0 outside the image), rgb, edge maps; ``inside``
    (H, S, S) marks crop pixels inside the image, pixel_u (H, S) / pixel_v (H, S) their clipped
    full-image columns / rows."""

    depth: np.ndarray
    rgb: np.ndarray
    origin: np.ndarray
    step: np.ndarray
    obs_depth: np.ndarray
    obs_rgb: np.ndarray
    obs_depth_edges: np.ndarray
    obs_colour_edges: np.ndarray
    inside: np.ndarray
    pixel_u: np.ndarray
    pixel_v: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        return self.depth > 0

    def __len__(self) -> int:
        return int(self.depth.shape[0])

    def select(self, idx) -> HypothesisRenders:
        idx = np.asarray(idx, dtype=np.int64)
        return HypothesisRenders(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))

    def concat(self, other: HypothesisRenders) -> HypothesisRenders:
        """These hypotheses followed by ``other``'s (the same crop side)."""
        return HypothesisRenders(
            *(np.concatenate([getattr(self, f), getattr(other, f)]) for f in self.__dataclass_fields__)
        )

    def sample(self, h: int, image: np.ndarray) -> np.ndarray:
        """A full-image (H, W) array sampled at the crop pixels of hypothesis h -> (S, S)."""
        return image[self.pixel_v[h][:, None], self.pixel_u[h][None, :]]

    def full_image_pixels(self, h: int, crop_mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """A crop mask (S, S) of hypothesis h painted into a full-image (H, W) bool mask."""
        return self.full_image(h, crop_mask.astype(np.uint8), shape) > 0

    def full_image(self, h: int, crop: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """A crop array (S, S) of hypothesis h (uint8 or float32) painted, nearest-neighbour, into a
        full-image (H, W) array of its dtype, 0 outside the crop."""
        H, W = shape
        out = np.zeros(shape, crop.dtype)
        x1, y1 = (int(round(v)) for v in self.origin[h])
        size = max(1, int(round(float(self.step[h]) * crop.shape[0])))
        m = cv2.resize(crop, (size, size), interpolation=cv2.INTER_NEAREST)
        xa, ya, xb, yb = max(x1, 0), max(y1, 0), min(x1 + size, W), min(y1 + size, H)
        if xa < xb and ya < yb:
            out[ya:yb, xa:xb] = m[ya - y1 : yb - y1, xa - x1 : xb - x1]
        return out


def crop_geometry(
    model: ObjectModel, R: np.ndarray, t: np.ndarray, K: np.ndarray, config: VerifyConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-hypothesis crop origin (H, 2), pixel step (H,) and crop intrinsics (H, 3, 3)."""
    centre = np.einsum("hij,j->hi", R, model.center) + t
    z = np.maximum(centre[:, 2], 1e-3)
    f = 0.5 * (K[0, 0] + K[1, 1])
    half = config.crop_margin * f * model.radius / np.maximum(z - model.radius, 0.3 * z)
    uv = centre[:, :2] / z[:, None] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    step = 2 * half / config.crop_px
    origin = uv - half[:, None]
    Kc = np.repeat(np.asarray(K, np.float64)[None], len(R), 0)
    Kc[:, 0, 0] /= step
    Kc[:, 1, 1] /= step
    Kc[:, 0, 2] = (K[0, 2] - origin[:, 0] - (step - 1) / 2) / step
    Kc[:, 1, 2] = (K[1, 2] - origin[:, 1] - (step - 1) / 2) / step
    return origin, step, Kc


def render_hypotheses(
    renderer,
    model: ObjectModel,
    R: np.ndarray,
    t: np.ndarray,
    frame: FrameEvidence,
    config: VerifyConfig = VerifyConfig(),
    render_model: ObjectModel | None = None,
) -> HypothesisRenders:
    """Render H poses (R (H, 3, 3), t (H, 3) m) of ``model`` in crops and sample the frame there.
    ``render_model``: a lighter mesh of the same object to draw (``render_mesh``); the crops are
    placed by ``model``."""
    R = np.asarray(R, np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, np.float64).reshape(-1, 3)
    S = config.crop_px
    origin, step, Kc = crop_geometry(model, R, t, frame.K, config)
    depth, rgb_u8 = render_crops(renderer, render_model or model, R, t, Kc, S)
    rgb = rgb_u8.astype(np.float32) / 255.0
    j = np.arange(S, dtype=np.float64)
    u = np.rint(origin[:, 0, None] + step[:, None] * j + (step[:, None] - 1) / 2).astype(np.int64)  # (H, S)
    v = np.rint(origin[:, 1, None] + step[:, None] * j + (step[:, None] - 1) / 2).astype(np.int64)
    Hh, Ww = frame.shape
    inside = ((v >= 0) & (v < Hh))[:, :, None] & ((u >= 0) & (u < Ww))[:, None, :]
    uu = np.clip(u, 0, Ww - 1)[:, None, :].repeat(S, 1)
    vv = np.clip(v, 0, Hh - 1)[:, :, None].repeat(S, 2)
    obs_depth = np.where(inside, frame.depth[vv, uu], 0.0).astype(np.float32)
    return HypothesisRenders(
        depth,
        rgb,
        origin,
        step,
        obs_depth,
        frame.rgb[vv, uu],
        frame.depth_edges[vv, uu] & inside,
        frame.colour_edges[vv, uu] & inside,
        inside,
        np.clip(u, 0, Ww - 1),
        np.clip(v, 0, Hh - 1),
    )


def render_mesh(model: ObjectModel, config: VerifyConfig = VerifyConfig(), max_faces: int = 6000) -> ObjectModel:
    """The mesh the verification draws: ``model`` itself, or, when it has more than ``max_faces``
    faces and no texture, its vertices clustered on a grid of ``1 / crop_px`` of the diameter (about
    one crop pixel: a crop spans 2.2 bounding radii). Rendering is vertex-bound on the CPU (16 crops
    of a 57k-face mesh: 199 ms, clustered to 28k faces: 115 ms); features moved by at most 0.05."""
    if len(model.faces) <= max_faces or model.texture is not None:
        return model
    from ..geometry.mesh_ops import cluster_vertices

    v, f, c = cluster_vertices(model.vertices, model.faces, model.diameter / config.crop_px, model.vertex_colors)
    if len(f) == 0:
        return model
    return ObjectModel(v, f, object_id=model.object_id, label=model.label, vertex_colors=c, n_points=16)


RENDER_MESH_KEY = "render_mesh"


def prepare_render_mesh(templates: ObjectTemplates, config: VerifyConfig = VerifyConfig()) -> ObjectModel:
    """The mesh verification draws (``verify.render_mesh``), made once at onboarding and kept in
    ``templates.extras`` (``own_mesh``: the object's own mesh is light enough)."""
    obj = templates.object
    if RENDER_MESH_KEY not in templates.extras:
        light = render_mesh(obj, config)
        entry: dict[str, np.ndarray] = (
            {"own_mesh": np.ones(1, bool)} if light is obj else {"vertices": light.vertices, "faces": light.faces}
        )
        if light is not obj and light.vertex_colors is not None:
            entry["colors"] = light.vertex_colors
        templates.extras[RENDER_MESH_KEY] = entry
    entry = templates.extras[RENDER_MESH_KEY]
    if "vertices" not in entry:
        return obj
    return ObjectModel(
        entry["vertices"], entry["faces"], obj.object_id, obj.label, vertex_colors=entry.get("colors"), n_points=16
    )


def depth_tolerance(z: np.ndarray, diameter: float, config: VerifyConfig) -> np.ndarray:
    """Inlier depth tolerance (m) at depth z (m)."""
    return np.maximum(config.inlier_frac * diameter, config.inlier_min_m) + config.noise_per_m2 * z * z


def hypothesis_features(
    r: HypothesisRenders, diameter: float, config: VerifyConfig = VerifyConfig(), occluders: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Agreement of each rendered hypothesis with the observation: a dict of (H,) float arrays.

    ``occluders`` (H, S, S) bool marks crop pixels explained by accepted instances in front of this
    one; they are neither evidence for nor against it. Fractions are of the pixels that can be
    judged (rendered, inside the image, not explained by an occluder).
    """
    m = r.mask & r.inside
    if occluders is not None:
        m &= ~occluders
    zo, zr = r.obs_depth, r.depth
    tol = depth_tolerance(zr, diameter, config)
    valid = m & (zo > 0)
    inl = valid & (np.abs(zr - zo) <= tol)
    front = valid & (zo < zr - tol)
    behind = valid & (zo > zr + tol)
    n_vis = m.sum((1, 2)).astype(np.float64)
    n_valid = valid.sum((1, 2)).astype(np.float64)
    n_inl = inl.sum((1, 2)).astype(np.float64)
    step2 = r.step.astype(np.float64) ** 2
    # silhouette pixels that are not hidden by something in front and can be seen
    er = (
        np.stack([cv2.erode(mm.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0) > 0 for mm in r.mask])
        if len(r.mask)
        else r.mask
    )
    sil = r.mask & ~er & r.inside & ~front
    if occluders is not None:
        sil &= ~occluders
    n_sil = sil.sum((1, 2)).astype(np.float64)
    edge_depth = (sil & r.obs_depth_edges).sum((1, 2)) / np.maximum(n_sil, 1)
    edge_colour = (sil & (r.obs_colour_edges | r.obs_depth_edges)).sum((1, 2)) / np.maximum(n_sil, 1)
    res = np.where(inl, np.abs(zr - zo) / tol, 0.0).sum((1, 2)) / np.maximum(n_inl, 1)
    if len(r.mask):
        Hn, sub = len(r.mask), np.s_[:, ::3, ::3]  # every third crop pixel is plenty for colour
        colour = (
            color_agreement(
                torch.from_numpy(np.ascontiguousarray(r.obs_rgb[sub]).reshape(Hn, -1, 3)),
                torch.from_numpy(np.ascontiguousarray(r.rgb[sub]).reshape(Hn, -1, 3)),
                torch.from_numpy(np.ascontiguousarray(inl[sub]).reshape(Hn, -1)),
            )
            .numpy()
            .astype(np.float64)
        )
    else:
        colour = np.zeros(0)
    n_behind = behind.sum((1, 2)).astype(np.float64)
    smooth = smooth_occlusion(inl, front, zo, config)
    return {
        "agree": n_inl / np.maximum(n_inl + n_behind, 1),  # of the model pixels not hidden by something
        "inlier": n_inl / np.maximum(n_valid, 1),  # of the judged pixels with depth
        "support": n_inl / np.maximum(n_vis, 1),  # of all judged pixels
        "violation": behind.sum((1, 2)) / np.maximum(n_valid, 1),
        "occluded": front.sum((1, 2)) / np.maximum(n_valid, 1),
        "missing": 1.0 - n_valid / np.maximum(n_vis, 1),
        "visible": n_vis / np.maximum(r.mask.sum((1, 2)), 1),  # not outside the image or behind accepted ones
        "edge_depth": edge_depth,
        "edge_colour": edge_colour,
        "colour": colour,
        "residual": res,
        "log_inlier_px": np.log1p(n_inl * step2),  # full-image inlier pixels
        "occlusion_smooth": smooth,
    }


def smooth_occlusion(inl: np.ndarray, front: np.ndarray, zo: np.ndarray, config: VerifyConfig) -> np.ndarray:
    """(H,) fraction of the occluded crop pixels bordering an inlier (8-neighbours) whose observed
    depth continues from one of those inliers without a jump (``depth_jump_m`` / ``_rel``), with
    ``border_prior_px`` added to the count of bordering pixels (a 1-pixel border is no evidence).

    A real occluder is a depth jump away from the visible part; an observed surface that runs on
    smoothly from the inliers into the "occluded" pixels is the surface the model is buried in.
    Holes do not matter: only pixels with depth are compared.
    """
    H, S = inl.shape[0], inl.shape[-1]
    pad = lambda a, v: np.pad(a, ((0, 0), (1, 1), (1, 1)), constant_values=v)  # noqa: E731
    inl_p, zo_p = pad(inl, False), pad(zo, 0.0)
    thr = np.maximum(config.depth_jump_m, config.depth_jump_rel * zo)
    border = np.zeros_like(front)
    smooth = np.zeros_like(front)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == dx == 0:
                continue
            win = np.s_[:, 1 + dy : 1 + dy + S, 1 + dx : 1 + dx + S]
            nb = front & inl_p[win]
            border |= nb
            smooth |= nb & (np.abs(zo_p[win] - zo) <= thr)
    # a few bordering pixels say little: the ratio is shrunk towards 0 by a prior of border_prior_px
    n_border = border.sum((1, 2)).astype(np.float64)
    return smooth.sum((1, 2)) / (n_border + config.border_prior_px) if H else np.zeros(0)


def inlier_masks(r: HypothesisRenders, diameter: float, config: VerifyConfig = VerifyConfig()) -> np.ndarray:
    """(H, S, S) bool crop pixels of each hypothesis that agree with the observed depth."""
    zo, zr = r.obs_depth, r.depth
    return r.mask & r.inside & (zo > 0) & (np.abs(zr - zo) <= depth_tolerance(zr, diameter, config))
