"""One PEM training sample from one image (Official: PEM/provider/training_dataset.py:Dataset.read_data).

`make_sample(image, templates, cfg, generator)` -> (sample dict, None) or (None, reason). Steps:

1. instances with `px_count_valid >= 512` and `visib_fract >= 0.1`; one picked at random;
2. two templates (views `cfg.template_views`): square box of the mask, BGR crop, colour
   augmentation with p 0.8, × mask, resize 224, ImageNet-normalise; 5000 mask pixels sampled
   (with replacement when fewer), their object coordinates (m);
3. the observed visible mask, dilated with p 0.5 (3×3 cross, 4 iterations: background pixels enter
   on purpose), its square box, the camera-frame points of its pixels (depth in m);
4. outlier filter with the GT pose: keep ‖Rᵀ(p − t)‖ < 1.2 · r, r = max norm of the template points;
   at least 32 points, then 2048 sampled (with replacement when fewer);
5. BGR crop, colour augmentation with p 0.8, × mask, resize 224, normalise;
6. rotation augmentation R_aug = Rx(a)Ry(b)Rz(c), a,b,c ~ U[0, 2π): template points ← points·R_aug,
   R_gt ← R_gt·R_aug (the observed points do not move); translation augmentation Δ ~ U(±0.01 m)³
   added to t_gt and to every observed point, then N(0, 1 mm) per point on the points only.

All random draws come from `generator` (the official code uses the numpy global RNG). Units: m.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import torch

__all__ = ["SampleConfig", "TrainImage", "TrainInstance", "TemplateViews", "make_sample", "SAMPLE_KEYS"]

SAMPLE_KEYS = (
    "pts",
    "rgb",
    "rgb_choose",
    "translation_label",
    "rotation_label",
    "tem1_rgb",
    "tem1_choose",
    "tem1_pts",
    "tem2_rgb",
    "tem2_choose",
    "tem2_pts",
    "K",
)


@dataclass(frozen=True)
class SampleConfig:
    """Per-sample settings; defaults are the official `train_dataset` of base.yaml."""

    img_size: int = 224
    n_sample_observed_point: int = 2048
    n_sample_template_point: int = 5000
    min_visib_fract: float = 0.1
    min_px_count_visib: int = 512
    min_points: int = 32
    outlier_factor: float = 1.2
    shift_range: float = 0.01  # m, translation augmentation U(±shift_range)
    point_noise: float = 0.001  # m, per-point Gaussian noise
    dilate_mask_prob: float = 0.5
    dilate_iterations: int = 4
    color_aug_prob: float = 0.8
    color_augment: bool = True
    rgb_mask_flag: bool = True
    rotation_augment: bool = True
    template_views: tuple[int, int] = (0, 1)


@dataclass
class TrainInstance:
    """obj_id; R (3,3), t (3,) m object -> camera; visib_fract; px_count_valid; mask_visib() -> (H,W) bool."""

    obj_id: int
    R: np.ndarray
    t: np.ndarray
    visib_fract: float
    px_count_valid: int
    mask_visib: Callable[[], np.ndarray | None]


@dataclass
class TrainImage:
    """rgb() (H,W,3) uint8 RGB; depth() (H,W) float32 m (0 = missing); K (3,3); instances; key (for logs)."""

    key: str
    K: np.ndarray
    rgb: Callable[[], np.ndarray]
    depth: Callable[[], np.ndarray]
    instances: list[TrainInstance] = field(default_factory=list)


@dataclass
class TemplateViews:
    """Templates of one object: rgb (V,h,w,3) uint8 RGB, mask (V,h,w) bool, xyz (V,h,w,3) float32 m."""

    rgb: np.ndarray
    mask: np.ndarray
    xyz: np.ndarray


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    from ..pose.pem.preprocess import square_bbox

    return square_bbox(mask)


def _sample(n: int, k: int, g: torch.Generator) -> np.ndarray:
    from ..pose.pem.preprocess import sample_indices

    return sample_indices(n, k, g)


def _finish_rgb(crop_bgr: np.ndarray, mask: np.ndarray, cfg: SampleConfig, g: torch.Generator) -> torch.Tensor:
    """BGR uint8 crop (h,w,3), crop mask (h,w) -> (3,S,S) normalised tensor (official order)."""
    from ..pose.pem.preprocess import _normalise

    if cfg.color_augment and float(torch.rand(1, generator=g)) < cfg.color_aug_prob:
        from .augment import color_augment

        crop_bgr = color_augment(crop_bgr, g)
    if cfg.rgb_mask_flag:
        crop_bgr = crop_bgr * (mask[:, :, None] > 0).astype(np.uint8)
    s = cfg.img_size
    return _normalise(cv2.resize(np.ascontiguousarray(crop_bgr), (s, s), interpolation=cv2.INTER_LINEAR))


def _template(t: TemplateViews, view: int, cfg: SampleConfig, g: torch.Generator):
    from ..pose.pem.preprocess import resize_choose

    mask = np.asarray(t.mask[view]).astype(bool)
    if not mask.any():
        return None
    y1, y2, x1, x2 = bbox = _bbox(mask)
    m = mask[y1:y2, x1:x2]
    rgb = _finish_rgb(np.ascontiguousarray(t.rgb[view][:, :, ::-1][y1:y2, x1:x2]), m, cfg, g)
    choose = np.flatnonzero(m)
    choose = choose[_sample(len(choose), cfg.n_sample_template_point, g)]
    xyz = np.asarray(t.xyz[view][y1:y2, x1:x2], np.float32).reshape(-1, 3)[choose]
    return rgb, torch.from_numpy(resize_choose(choose, bbox, cfg.img_size)), xyz


def _rotation_xyz(angles: np.ndarray) -> np.ndarray:
    """Official `get_random_rotation`: Rx(a) @ Ry(b) @ Rz(c)."""
    a, b, c = angles
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rx @ ry @ rz


def make_sample(
    image: TrainImage, templates: Any, cfg: SampleConfig, generator: torch.Generator
) -> tuple[dict[str, torch.Tensor] | None, str | None]:
    """The official sample of one random valid instance of `image`, or (None, reason) when unusable.

    `templates` maps obj_id -> TemplateViews (a dict or anything with `get(obj_id)`). Reasons:
    'no valid instance', 'no templates', 'empty template mask', 'empty mask', 'missing depth',
    'too few points'.
    """
    from ..geometry.camera import backproject
    from ..pose.pem.preprocess import resize_choose

    g = generator
    valid = [
        i
        for i in image.instances
        if i.px_count_valid >= cfg.min_px_count_visib and i.visib_fract >= cfg.min_visib_fract
    ]
    if not valid:
        return None, "no valid instance"
    inst = valid[int(torch.randint(len(valid), (1,), generator=g))]
    tpl = templates.get(inst.obj_id)
    if tpl is None:
        return None, "no templates"
    R, t = np.asarray(inst.R, np.float64), np.asarray(inst.t, np.float64)
    tems = [_template(tpl, v, cfg, g) for v in cfg.template_views]
    if any(x is None for x in tems):
        return None, "empty template mask"
    mask = inst.mask_visib()
    if mask is None or not np.any(mask):
        return None, "empty mask"
    mask = np.asarray(mask).astype(np.uint8)
    if float(torch.rand(1, generator=g)) < cfg.dilate_mask_prob:
        kernel = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
        mask = cv2.dilate(mask, kernel, iterations=cfg.dilate_iterations)
    y1, y2, x1, x2 = bbox = _bbox(mask > 0)
    crop_mask = mask[y1:y2, x1:x2] > 0
    choose = np.flatnonzero(crop_mask)
    depth = image.depth()
    if depth is None or not np.any(depth[y1:y2, x1:x2][crop_mask] > 0):
        return None, "missing depth"
    in_box = np.zeros(mask.shape, bool)
    in_box[y1:y2, x1:x2] = crop_mask
    pts = backproject(np.asarray(depth, np.float32), image.K, in_box).astype(np.float64)  # row-major
    # missing depth back-projects to the camera centre, which the outlier filter removes (official)
    tem_pts = np.concatenate([x[2] for x in tems], axis=0)
    radius = float(np.linalg.norm(tem_pts, axis=1).max())
    keep = np.linalg.norm((pts - t[None]) @ R, axis=1) < radius * cfg.outlier_factor
    pts, choose = pts[keep], choose[keep]
    if len(choose) < cfg.min_points:
        return None, "too few points"
    idx = _sample(len(choose), cfg.n_sample_observed_point, g)
    pts, choose = pts[idx].astype(np.float64), choose[idx]
    rgb = _finish_rgb(np.ascontiguousarray(image.rgb()[:, :, ::-1][y1:y2, x1:x2]), crop_mask, cfg, g)
    if cfg.rotation_augment:
        rand_R = _rotation_xyz(torch.rand(3, generator=g, dtype=torch.float64).numpy() * 2 * np.pi)
    else:
        rand_R = np.eye(3)
    R = R @ rand_R
    shift = (torch.rand(3, generator=g, dtype=torch.float64).numpy() * 2 - 1) * cfg.shift_range
    t = t + shift
    pts = pts + shift[None] + torch.randn(pts.shape, generator=g, dtype=torch.float64).numpy() * cfg.point_noise
    f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    out = {
        "pts": f32(pts),
        "rgb": rgb,
        "rgb_choose": torch.from_numpy(resize_choose(choose, bbox, cfg.img_size)),
        "translation_label": f32(t),
        "rotation_label": f32(R),
        "K": f32(image.K),
    }
    for k, (trgb, tchoose, txyz) in zip((1, 2), tems):
        out[f"tem{k}_rgb"], out[f"tem{k}_choose"], out[f"tem{k}_pts"] = trgb, tchoose, f32(txyz @ rand_R)
    return out, None
