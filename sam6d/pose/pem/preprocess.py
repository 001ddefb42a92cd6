"""PEM input preparation: observed instances and object templates, as the official data pipeline.

Semantics follow the official custom demo (``PEM/run_inference_custom.py`` ``get_test_data`` and
``_get_template``) and ``PEM/utils/data_utils.py`` (``get_bbox``, ``get_resize_rgb_choose``):

* square crop box from the mask (tight extent, no context margin, even side);
* images are fed to the ViT in **BGR** order, normalised with the ImageNet RGB statistics
  (channel 0 = blue uses mean 0.485 / std 0.229): the released checkpoint was trained that way;
* the crop is ``uint8`` BGR x mask, resized to 224 with ``cv2.INTER_LINEAR`` (still uint8), then /255
  and normalised, so background pixels are ``-mean/std``;
* ``*_choose`` are flat indices ``row * 224 + col`` into the 224x224 crop.

Units are metres throughout. Randomness comes only from the ``torch.Generator`` passed in
(the official code uses the unseeded numpy global RNG, so its samples are not reproducible).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ...description.crops import imagenet_normalize
from ...errors import InputError
from ...geometry.camera import backproject
from ...types import ObjectTemplates, Observation

__all__ = [
    "PemInstance",
    "square_bbox",
    "resize_choose",
    "sample_indices",
    "crop_rgb",
    "prepare_instance",
    "prepare_templates",
    "stack_instances",
]


@dataclass
class PemInstance:
    """One observed instance ready for the PEM (CPU tensors).

    pts (N, 3) float32 camera-frame points in m; rgb (3, S, S) float32 normalised BGR crop;
    rgb_choose (N,) int64 flat index of each point's pixel in the S x S crop; bbox (y1, y2, x1, x2)
    crop box in image pixels (exclusive ends); n_valid_pixels = pixels of mask AND depth > 0.
    """

    pts: torch.Tensor
    rgb: torch.Tensor
    rgb_choose: torch.Tensor
    bbox: tuple[int, int, int, int]
    n_valid_pixels: int


def square_bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    """Official ``get_bbox``: square crop box (y1, y2, x1, x2), exclusive ends, of an (H, W) mask.

    Tight extent h x w of the mask; side b = min(max(h, w), min(H, W)); centre = floor of the
    extent midpoint; box = centre -/+ floor(b / 2), so the side is even and an odd extent loses one
    row/column; then shifted (not shrunk) to lie inside the image.
    Deviation: for b == 1 the official box is empty (and the resize crashes); we use half-side 1.
    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise InputError(f"mask must be (H, W), got shape {mask.shape}")
    H, W = mask.shape
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        raise InputError("mask is empty; a crop box needs at least one foreground pixel")
    r0, r1 = int(rows[0]), int(rows[-1]) + 1
    c0, c1 = int(cols[0]), int(cols[-1]) + 1
    b = min(max(r1 - r0, c1 - c0), min(H, W))
    half = max(b // 2, 1)
    cr, cc = (r0 + r1) // 2, (c0 + c1) // 2
    y1, y2, x1, x2 = cr - half, cr + half, cc - half, cc + half
    if y1 < 0:
        y1, y2 = 0, y2 - y1
    if x1 < 0:
        x1, x2 = 0, x2 - x1
    if y2 > H:
        y1, y2 = y1 - (y2 - H), H
    if x2 > W:
        x1, x2 = x1 - (x2 - W), W
    # Only reachable for 1-pixel-wide images with the half-side-1 rule above.
    return max(y1, 0), min(y2, H), max(x1, 0), min(x2, W)


def resize_choose(choose, bbox, size: int = 224):
    """Official ``get_resize_rgb_choose``: flat crop indices -> flat indices in the size x size grid.

    choose (N,) int flat indices ``r * w + c`` into the crop of ``bbox`` = (y1, y2, x1, x2) with
    h = y2 - y1, w = x2 - x1; returns ``floor(r * (size/h)) * size + floor(c * (size/w))`` as int64,
    numpy in -> numpy out, torch in -> torch out (same device). The ratio is computed first, in
    float64, as the official code does (it decides the floor at exact multiples).
    """
    y1, y2, x1, x2 = (int(v) for v in bbox)
    h, w = y2 - y1, x2 - x1
    if h <= 0 or w <= 0:
        raise InputError(f"bbox {tuple(bbox)} is empty; expected (y1, y2, x1, x2) with y2 > y1, x2 > x1")
    is_torch = isinstance(choose, torch.Tensor)
    c = choose.detach().cpu().numpy() if is_torch else np.asarray(choose)
    c = c.astype(np.int64)
    row, col = c // w, c % w
    out = (np.floor(row * (size / h)) * size + np.floor(col * (size / w))).astype(np.int64)
    return torch.from_numpy(out).to(choose.device) if is_torch else out


def sample_indices(n: int, k: int, generator: torch.Generator) -> np.ndarray:
    """k indices into range(n) (int64): with replacement if n <= k (official rule), else without."""
    if n <= 0:
        raise InputError("cannot sample from an empty set of points")
    dev = generator.device
    if n <= k:
        idx = torch.randint(0, n, (k,), generator=generator, device=dev)
    else:
        idx = torch.randperm(n, generator=generator, device=dev)[:k]
    return idx.cpu().numpy().astype(np.int64)


def _crop_bgr_u8(rgb: np.ndarray, mask: np.ndarray, bbox, size: int) -> np.ndarray:
    """Masked BGR crop resized in uint8 (as the official code: the resize rounds to uint8)."""
    y1, y2, x1, x2 = bbox
    crop = rgb[y1:y2, x1:x2, ::-1] * (mask[y1:y2, x1:x2, None] > 0).astype(np.uint8)
    return cv2.resize(np.ascontiguousarray(crop), (size, size), interpolation=cv2.INTER_LINEAR)


def _normalise(crops_u8: np.ndarray) -> torch.Tensor:
    """(..., S, S, 3) uint8 -> (..., 3, S, S) float32: ToTensor (/255) then ImageNet Normalize."""
    t = torch.from_numpy(np.ascontiguousarray(crops_u8)).movedim(-1, -3).to(torch.float32).div(255)
    return imagenet_normalize(t).contiguous()


def crop_rgb(rgb: np.ndarray, mask: np.ndarray, bbox, size: int = 224) -> torch.Tensor:
    """(H, W, 3) uint8 RGB, (H, W) bool mask, bbox (y1, y2, x1, x2) -> (3, size, size) float32
    normalised crop in BGR order, zero (before normalisation) outside the mask."""
    return _normalise(_crop_bgr_u8(rgb, mask, bbox, size))


def prepare_instance(
    obs: Observation,
    mask: np.ndarray,
    model_radius: float,
    *,
    generator: torch.Generator,
    n_points: int = 2048,
    outlier_factor: float = 1.2,
    min_pixels: int = 32,
    min_points: int = 4,
    img_size: int = 224,
) -> PemInstance | None:
    """Points and crop of one detected instance (official ``get_test_data``), or None if unusable.

    mask (H, W) bool detection mask; model_radius in m. Steps: valid = mask AND depth > 0, need
    > ``min_pixels``; square box of ``valid``; camera-frame points at the valid pixels inside the
    box; keep ``||p - mean(p)|| < outlier_factor * model_radius``, need >= ``min_points``; sample
    ``n_points`` with ``generator``; BGR crop of the box times ``valid``.

    Outlier radius: the official demo passes 1.2 x (max norm of CAD surface samples about the CAD
    origin, which is inflated when the origin is off-centre); the BOP evaluation uses
    0.6 x diameter with ``min_pixels = min_points = 8``. Pick ``model_radius``/``outlier_factor``
    accordingly (e.g. ``ObjectModel.radius`` with 1.2, or ``ObjectModel.diameter`` with 0.6).
    Returns None (not an error) when there are too few pixels or points.
    """
    mask = np.asarray(mask)
    if mask.shape != obs.depth.shape:
        raise InputError(
            f"mask has shape {mask.shape} but the image is {obs.depth.shape}; "
            "pass one (H, W) bool mask per detection at the image resolution"
        )
    if not np.isfinite(model_radius) or model_radius <= 0:
        raise InputError(f"model_radius must be a positive number of metres, got {model_radius}")
    valid = mask.astype(bool) & (obs.depth > 0)
    n_valid = int(valid.sum())
    if n_valid <= min_pixels:
        return None
    bbox = square_bbox(valid)
    y1, y2, x1, x2 = bbox
    crop_valid = valid[y1:y2, x1:x2]
    choose = np.flatnonzero(crop_valid)
    # Valid pixels inside the box only (an odd-sized extent loses a row/column, as officially);
    # row-major order over the full image equals row-major order over the crop.
    in_box = np.zeros_like(valid)
    in_box[y1:y2, x1:x2] = crop_valid
    pts = backproject(obs.depth, obs.K, in_box)
    keep = np.linalg.norm(pts - pts.mean(0), axis=1) < outlier_factor * model_radius
    if int(keep.sum()) < min_points:
        return None
    pts, choose = pts[keep], choose[keep]
    idx = sample_indices(len(pts), n_points, generator)
    pts, choose = pts[idx], choose[idx]
    return PemInstance(
        pts=torch.from_numpy(np.ascontiguousarray(pts, dtype=np.float32)),
        rgb=crop_rgb(obs.rgb, valid, bbox, img_size),
        rgb_choose=torch.from_numpy(resize_choose(choose, bbox, img_size)),
        bbox=bbox,
        n_valid_pixels=n_valid,
    )


def prepare_templates(
    templates: ObjectTemplates, *, generator: torch.Generator, n_points: int = 5000, img_size: int = 224
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Template crops and points (official ``_get_template`` for every view, in view order).

    Returns tem_rgb (V, 3, S, S) float32 normalised BGR crops, tem_pts (V, n_points, 3) float32
    object coordinates in m, tem_choose (V, n_points) int64 flat S x S pixel indices.
    Our ``templates.xyz`` is float32 metres already (the official reads float16 mm ``.npy``).
    A view whose mask is empty raises InputError.
    """
    V = templates.rgb.shape[0]
    if V == 0:
        raise InputError("templates have no views; onboard the object first")
    if templates.mask.shape[:3] != templates.rgb.shape[:3] or templates.xyz.shape[:3] != templates.rgb.shape[:3]:
        raise InputError(
            f"template rgb {templates.rgb.shape}, mask {templates.mask.shape} and xyz "
            f"{templates.xyz.shape} must share (V, h, w)"
        )
    crops = np.empty((V, img_size, img_size, 3), np.uint8)
    pts, chooses = [], []
    for v in range(V):
        mask = np.asarray(templates.mask[v]).astype(bool)
        if not mask.any():
            raise InputError(
                f"template view {v} has an empty mask; re-render the templates "
                "(the object must be visible in every view)"
            )
        bbox = square_bbox(mask)
        y1, y2, x1, x2 = bbox
        crop_mask = mask[y1:y2, x1:x2]
        choose = np.flatnonzero(crop_mask)
        choose = choose[sample_indices(len(choose), n_points, generator)]
        xyz = np.asarray(templates.xyz[v, y1:y2, x1:x2], dtype=np.float32).reshape(-1, 3)
        crops[v] = _crop_bgr_u8(np.asarray(templates.rgb[v]), mask, bbox, img_size)
        pts.append(torch.from_numpy(np.ascontiguousarray(xyz[choose])))
        chooses.append(torch.from_numpy(resize_choose(choose, bbox, img_size)))
    return _normalise(crops), torch.stack(pts), torch.stack(chooses)


def stack_instances(instances: list[PemInstance]) -> dict[str, torch.Tensor]:
    """Batch instances -> {pts (B, N, 3), rgb (B, 3, S, S), rgb_choose (B, N)}."""
    if len(instances) == 0:
        raise InputError("no instances to stack; check for an empty detection list before calling the PEM")
    if len({tuple(i.pts.shape) for i in instances}) != 1 or len({tuple(i.rgb.shape) for i in instances}) != 1:
        raise InputError("instances differ in n_points or img_size; prepare them with the same settings")
    return {
        "pts": torch.stack([i.pts for i in instances]),
        "rgb": torch.stack([i.rgb for i in instances]),
        "rgb_choose": torch.stack([i.rgb_choose for i in instances]),
    }
