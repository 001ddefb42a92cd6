"""RGB-only pose hypotheses for segments without depth (black, shiny or transparent surfaces).

A segment with almost no valid depth cannot be posed by PPF or ICP. Its silhouette is compared
with the object's template masks (every template view, turned in-plane): the rotation comes from
the best matches, the distance from the apparent size (each template was rendered at a known
distance), the position from the mask's box. The renders of these poses are then compared with the
segment (silhouette IoU). Their confidence is that IoU times ``SilhouetteConfig.confidence`` (0.4:
under the display threshold): a distance read off the apparent size is a few per cent off, which
is more than the BOP 0.1 x diameter tolerance at a metre, so these poses are returned (and scored
by ``sam6d eval``) but never shown as found.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..types import ObjectTemplates


@dataclass(frozen=True)
class SilhouetteConfig:
    max_depth_fraction: float = 0.3  # segments with less valid depth than this get RGB-only poses
    in_plane_steps: int = 16  # in-plane turns of each template mask
    side_px: int = 40  # masks are compared at this size, normalised by their bounding box
    hypotheses: int = 4  # best matches (view and turn) per segment
    confidence: float = 0.4  # confidence = this x silhouette IoU of the render


@dataclass
class SilhouetteBank:
    """Template masks of one object, turned in-plane and normalised: masks (M, S, S) bool; for each,
    the template view (M,) and its rotation as seen straight on (M, 3, 3) (object -> camera, the
    object centre on the optical axis), turn (M,) rad (about the camera z axis), box side (M,) px, offset of the
    projected object centre from the box centre (M, 2) px, and the centre's template depth z (M,) m;
    the template focal length f (px)."""

    masks: np.ndarray
    view: np.ndarray
    rotation: np.ndarray
    turn: np.ndarray
    side: np.ndarray
    offset: np.ndarray
    depth: np.ndarray
    focal: float

    @classmethod
    def build(cls, tpl: ObjectTemplates, config: SilhouetteConfig = SilhouetteConfig()) -> SilhouetteBank:
        K = np.asarray(tpl.K, np.float64)
        centre = tpl.object.center
        h, w = tpl.mask.shape[1:]
        pivot = ((w - 1) / 2.0, (h - 1) / 2.0)
        out: dict[str, list] = {k: [] for k in ("masks", "view", "rotation", "turn", "side", "offset", "depth")}
        for v in range(tpl.n_views):
            c_cam = tpl.rotations[v] @ centre + tpl.translations[v]
            c_px = (K @ c_cam)[:2] / c_cam[2]
            straight = _ray_alignment(c_cam).T @ tpl.rotations[v]  # the view as seen straight on
            for k in range(config.in_plane_steps):
                deg = 360.0 * k / config.in_plane_steps
                M = cv2.getRotationMatrix2D(pivot, deg, 1.0)
                m = cv2.warpAffine(tpl.mask[v].astype(np.uint8), M, (w, h), flags=cv2.INTER_NEAREST) > 0
                norm = normalise_mask(m, config.side_px)
                if norm is None:
                    continue
                crop, box_centre, side = norm
                out["masks"].append(crop)
                out["view"].append(v)
                out["rotation"].append(straight)
                # cv2 turns the image by +deg (counter-clockwise as seen, y down): the object turned
                # about the camera z axis by -deg
                out["turn"].append(-math.radians(deg))
                out["side"].append(side)
                out["offset"].append(M[:, :2] @ c_px + M[:, 2] - box_centre)
                out["depth"].append(float(c_cam[2]))
        return cls(
            np.stack(out["masks"]) if out["masks"] else np.zeros((0, config.side_px, config.side_px), bool),
            np.asarray(out["view"], np.int64),
            np.asarray(out["rotation"], np.float64).reshape(-1, 3, 3),
            np.asarray(out["turn"], np.float64),
            np.asarray(out["side"], np.float64),
            np.asarray(out["offset"], np.float64).reshape(-1, 2),
            np.asarray(out["depth"], np.float64),
            float(0.5 * (K[0, 0] + K[1, 1])),
        )


def normalise_mask(mask: np.ndarray, side_px: int) -> tuple[np.ndarray, np.ndarray, float] | None:
    """A mask cropped to a square around its bounding box and resized to side_px: (crop (S, S) bool,
    box centre (2,) px, box side px), or None for an empty mask."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = float(max(x1 - x0, y1 - y0))
    cx, cy = (x0 + x1 - 1) / 2.0, (y0 + y1 - 1) / 2.0
    scale = side_px / side
    A = np.array([[scale, 0.0, side_px / 2.0 - 0.5 - scale * cx], [0.0, scale, side_px / 2.0 - 0.5 - scale * cy]])
    crop = cv2.warpAffine(mask.astype(np.uint8), A, (side_px, side_px), flags=cv2.INTER_AREA)
    return crop > 0, np.array([cx, cy]), side


def silhouette_poses(
    mask: np.ndarray, bank: SilhouetteBank, tpl: ObjectTemplates, K: np.ndarray, config: SilhouetteConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Up to ``config.hypotheses`` poses (R (k,3,3), t (k,3) m) of the object for a segment mask
    (H, W) bool seen with intrinsics K, best silhouette match first, and the match IoU (k,)."""
    norm = normalise_mask(mask, config.side_px)
    if norm is None or len(bank.masks) == 0:
        return np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0)
    crop, box_centre, side = norm
    inter = (bank.masks & crop).sum((1, 2))
    union = (bank.masks | crop).sum((1, 2))
    iou = inter / np.maximum(union, 1)
    K = np.asarray(K, np.float64)
    f = 0.5 * (K[0, 0] + K[1, 1])
    Rs, ts = [], []
    best = np.argsort(-iou, kind="stable")[: config.hypotheses]
    for m in best:
        scale = side / bank.side[m]  # observed px per template px
        z = bank.depth[m] * (f / bank.focal) / scale
        u, v = box_centre + bank.offset[m] * scale
        c_cam = z * np.linalg.solve(K, np.array([u, v, 1.0]))
        c, s = math.cos(bank.turn[m]), math.sin(bank.turn[m])
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        R = _ray_alignment(c_cam) @ Rz @ bank.rotation[m]
        Rs.append(R)
        ts.append(c_cam - R @ tpl.object.center)
    return np.stack(Rs), np.stack(ts), iou[best].astype(np.float64)


def _ray_alignment(p: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) taking the optical axis onto the ray to p (3,): a template seen straight on
    looks the same off-centre once turned with its ray."""
    d = p / np.linalg.norm(p)
    axis = np.cross([0.0, 0.0, 1.0], d)
    s, c = np.linalg.norm(axis), d[2]
    if s < 1e-9:
        return np.eye(3)
    k = axis / s
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * Kx + (1 - c) * (Kx @ Kx)


def segment_depth_fraction(obs_depth: np.ndarray, mask: np.ndarray) -> float:
    """Share of a segment's pixels with valid depth (0 for an empty mask)."""
    n = int(mask.sum())
    return float((obs_depth[mask] > 0).sum()) / n if n else 0.0


def verify_silhouettes(r, masks: np.ndarray, config: SilhouetteConfig) -> tuple[np.ndarray, np.ndarray]:
    """Renders ``r`` (``HypothesisRenders``, H) of RGB-only poses against their segments' masks
    (H, img H, img W) bool: the confidence (H,) = ``config.confidence`` x the silhouette IoU in the
    crop, and the crop pixels each pose explains (H, S, S) (render and segment)."""
    seg = np.stack([r.sample(h, masks[h]) for h in range(len(r))]) & r.inside
    rendered = r.mask & r.inside
    iou = (rendered & seg).sum((1, 2)) / np.maximum((rendered | seg).sum((1, 2)), 1)
    return config.confidence * iou, rendered & seg
