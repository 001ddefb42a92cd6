"""Colour augmentation of the PEM training crops
(Official: the gdrnpp-style imgaug pipeline of PEM/provider/training_dataset.py).

The official code runs 13 imgaug augmenters in random order, each inside `Sometimes(p)`. imgaug is
unmaintained; here the image operations are kornia's (`kornia.enhance`, `kornia.filters`,
`kornia.color`; the optional `train` extra) and the parameters are drawn from an explicit
`torch.Generator`, so a sample is reproducible from its seed alone.

| official (imgaug)                                  | here                                                  |
|----------------------------------------------------|-------------------------------------------------------|
| Sometimes(0.5, CoarseDropout(p=0.2, size_percent=0.05)) | 5 % cells dropped with p 0.2 |
| Sometimes(0.4, GaussianBlur((0, 3))) | `gaussian_blur2d`, σ U(0,3), kernel 2·ceil(3σ)+1, none below σ 0.1 |
| Sometimes(0.3, EnhanceSharpness((0, 50)))           | `kornia.enhance.sharpness` (PIL's 3x3 smoothing blend) |
| Sometimes(0.3, EnhanceContrast((0.2, 50))) | `adjust_contrast_with_mean_subtraction` (PIL: blend with the mean grey) |
| Sometimes(0.5, EnhanceBrightness((0.1, 6)))         | x · f, clipped (PIL's brightness)                      |
| Sometimes(0.3, EnhanceColor((0, 20))) | `adjust_saturation_with_gray_subtraction` (PIL: blend with grey) |
| Sometimes(0.5, Add((-25, 25), per_channel=0.3))     | the same, in 0..255 units                              |
| Sometimes(0.3, Invert(0.2, per_channel=True))       | each channel inverted with p 0.2                       |
| Sometimes(0.5, Multiply((0.6, 1.4), per_channel=0.5)) and Sometimes(0.5, Multiply((0.6, 1.4))) | the same |
| Sometimes(0.1, AdditiveGaussianNoise(scale=10, per_channel=True)) | N(0, 10/255) per pixel and channel |
| Sometimes(0.5, LinearContrast((0.5, 2.2), per_channel=0.3)) | (x - 0.5)·a + 0.5 (imgaug's centre 128)          |
| Sometimes(0.5, Grayscale(alpha=(0.0, 1.0)))         | blend with `kornia.color.rgb_to_grayscale`            |

Every result is rounded back to uint8 after the chain (imgaug rounds after each augmenter, so the
values differ by rounding). The crop is BGR; grey values use the RGB weights on the flipped channels.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

__all__ = ["color_augment"]


def _kornia():
    try:
        import kornia
    except ImportError as exc:
        raise ImportError("PEM training colour augmentation needs kornia: pip install 'sam6d[train]'") from exc
    return kornia


def _u(g: torch.Generator, lo: float, hi: float, n: int = 1) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=g)


def _per_channel(g: torch.Generator, p: float, lo: float, hi: float) -> torch.Tensor:
    """(3,1,1) factors: one per channel with probability p, else one shared."""
    if float(torch.rand(1, generator=g)) < p:
        return _u(g, lo, hi, 3).view(3, 1, 1)
    return _u(g, lo, hi).expand(3).reshape(3, 1, 1)


def _ops(k) -> list[tuple[float, Callable[[torch.Tensor, torch.Generator], torch.Tensor]]]:
    """(probability, op) for each official augmenter; ops map (3,H,W) float BGR in [0,1] -> same."""
    E, Fi = k.enhance, k.filters

    def dropout(x, g):
        h, w = x.shape[1:]
        gh, gw = max(1, round(h * 0.05)), max(1, round(w * 0.05))
        keep = (torch.rand(1, 1, gh, gw, generator=g) >= 0.2).float()
        return x * torch.nn.functional.interpolate(keep, size=(h, w), mode="nearest")[0]

    def blur(x, g):
        s = float(_u(g, 0.0, 3.0))
        if s < 0.1:
            return x
        ks = 2 * math.ceil(3 * s) + 1
        return Fi.gaussian_blur2d(x[None], (ks, ks), (s, s), border_type="reflect")[0]

    def gray(x):
        return k.color.rgb_to_grayscale(x.flip(0)[None])[0]

    ops = [
        (0.5, dropout),
        (0.4, blur),
        (0.3, lambda x, g: E.sharpness(x[None], float(_u(g, 0.0, 50.0)))[0]),
        (0.3, lambda x, g: E.adjust_contrast_with_mean_subtraction(x[None], float(_u(g, 0.2, 50.0)))[0]),
        (0.5, lambda x, g: x * float(_u(g, 0.1, 6.0))),
        (
            0.3,
            lambda x, g: E.adjust_saturation_with_gray_subtraction(x.flip(0)[None], float(_u(g, 0.0, 20.0)))[0].flip(0),
        ),
        (0.5, lambda x, g: x + _per_channel(g, 0.3, -25.0, 25.0) / 255.0),
        (0.3, lambda x, g: torch.where((torch.rand(3, 1, 1, generator=g) < 0.2), 1.0 - x, x)),
        (0.5, lambda x, g: x * _per_channel(g, 0.5, 0.6, 1.4)),
        (0.5, lambda x, g: x * float(_u(g, 0.6, 1.4))),
        (0.1, lambda x, g: x + torch.randn(x.shape, generator=g) * (10.0 / 255.0)),
        (0.5, lambda x, g: (x - 0.5) * _per_channel(g, 0.3, 0.5, 2.2) + 0.5),
        (0.5, lambda x, g: (lambda a: x * (1 - a) + gray(x) * a)(float(_u(g, 0.0, 1.0)))),
    ]
    return ops


def color_augment(img: np.ndarray, generator: torch.Generator) -> np.ndarray:
    """(H,W,3) uint8 BGR crop -> augmented uint8 crop: the 13 augmenters in a random order, each with its p."""
    k = _kornia()
    x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float() / 255.0
    ops = _ops(k)
    for i in torch.randperm(len(ops), generator=generator).tolist():
        p, op = ops[i]
        if float(torch.rand(1, generator=generator)) < p:
            x = op(x, generator).clamp(0.0, 1.0)
    return (x * 255.0).round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).numpy()
