"""Square crops of boxes (the official ``CropResizePad``) and the ImageNet normalisation constants.

The ImageNet statistics live here and nowhere else in sam6d; every descriptor backend imports them.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..errors import InputError

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "imagenet_normalize",
    "crop_resize_pad",
    "crop_resize_pad_masked",
    "integer_box",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def imagenet_normalize(x: torch.Tensor) -> torch.Tensor:
    """(…, 3, H, W) RGB in [0, 1] -> ImageNet-normalised tensor of the same shape and dtype."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype, device=x.device).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=x.dtype, device=x.device).view(3, 1, 1)
    return (x - mean) / std


def integer_box(box, height: int, width: int) -> tuple[int, int, int, int]:
    """xyxy (exclusive max) float box -> integer (x1, y1, x2, y2) inside the image, at least 1 px.

    x1/y1 are floored and x2/y2 ceiled, so integer boxes pass through unchanged.
    """
    x1, y1, x2, y2 = (float(v) for v in box)
    if not all(math.isfinite(v) for v in (x1, y1, x2, y2)):
        raise InputError(f"box {box} has NaN or infinite coordinates; pass finite xyxy pixel boxes")
    x1 = min(max(int(math.floor(x1)), 0), width - 1)
    y1 = min(max(int(math.floor(y1)), 0), height - 1)
    x2 = min(max(int(math.ceil(x2)), x1 + 1), width)
    y2 = min(max(int(math.ceil(y2)), y1 + 1), height)
    return x1, y1, x2, y2


def _official_one(image: torch.Tensor, size: int) -> torch.Tensor:
    """Official CropResizePad on an already cropped (C, h, w) image: nearest scale so the longest
    side is ``size`` (``F.interpolate(scale_factor=...)``), centred zero pad, nearest to size²."""
    h, w = image.shape[1:]
    # official: ``size / box_sizes.max()`` on an int64 tensor, i.e. Tensor.__rtruediv__, which
    # computes reciprocal() * size in float32; then .item(). Reproduced bit for bit.
    scale = float(torch.tensor(float(max(h, w)), dtype=torch.float32).reciprocal() * size)
    out = F.interpolate(image[None], scale_factor=scale, mode="nearest")[0]
    oh, ow = out.shape[1:]
    if ow / oh != 1.0:
        top = max((size - oh) // 2, 0)
        left = max((size - ow) // 2, 0)
        out = F.pad(out, (left, size - ow - left, top, size - oh - top))
    if out.shape[1] != out.shape[2]:
        raise InputError(
            f"crop of shape {tuple(out.shape)} is not square after padding; "
            "this happens only for degenerate boxes, pass boxes of at least 1x1 px"
        )
    out = F.interpolate(out[None], scale_factor=size / out.shape[1], mode="nearest")[0]
    if out.shape[1:] != (size, size):  # float round-off of the scale factor (never for the official sizes)
        out = F.interpolate(out[None], size=(size, size), mode="nearest")[0]
    return out


def _bilinear_one(image: torch.Tensor, size: int) -> torch.Tensor:
    """Resize (C, h, w) so the longest side is ``size`` (bilinear, antialiased when shrinking),
    then zero-pad to a centred square."""
    h, w = image.shape[1:]
    s = size / max(h, w)
    nh, nw = max(1, min(size, round(h * s))), max(1, min(size, round(w * s)))
    out = F.interpolate(image[None], size=(nh, nw), mode="bilinear", align_corners=False, antialias=s < 1.0)[0]
    top, left = (size - nh) // 2, (size - nw) // 2
    return F.pad(out, (left, size - nw - left, top, size - nh - top))


def crop_resize_pad(images: torch.Tensor, boxes, size: int = 224, mode: str = "nearest") -> torch.Tensor:
    """Crop each box, scale its longest side to ``size`` and zero-pad to a centred square.

    images (N, C, H, W) float, or (1, C, H, W) shared by all boxes (no per-box copy of the full
    image); boxes (N, 4) xyxy pixels, exclusive max (the crop is ``[y1:y2, x1:x2]``).
    mode "nearest" reproduces the official crop exactly (Official: ISM/utils/bbox_utils.py:CropResizePad);
    "bilinear" is the antialiased variant used by the built-in descriptor.
    Returns (N, C, size, size) in the images' dtype and device.
    """
    return _crops(images, None, boxes, size, mode)[0]


def crop_resize_pad_masked(
    images: torch.Tensor, masks: torch.Tensor, boxes, size: int = 224, mode: str = "nearest"
) -> tuple[torch.Tensor, torch.Tensor]:
    """``crop_resize_pad`` of the images and of masks (N, H, W) float in one pass over the boxes.

    Returns crops (N, C, size, size) and mask crops (N, size, size), each exactly what
    ``crop_resize_pad`` gives for it alone.
    """
    crops, mask_crops = _crops(images, masks, boxes, size, mode)
    assert mask_crops is not None  # masks were given
    return crops, mask_crops


def _crops(
    images: torch.Tensor, masks: torch.Tensor | None, boxes, size: int, mode: str
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Crops of images (N or 1, C, H, W) and, when given, masks (N, H, W) at boxes (N, 4)."""
    if images.ndim != 4:
        raise InputError(f"images must be (N, C, H, W), got shape {tuple(images.shape)}; add a batch dim")
    boxes = torch.as_tensor(boxes).reshape(-1, 4).cpu()
    n = boxes.shape[0]
    if images.shape[0] not in (1, n):
        raise InputError(f"{images.shape[0]} images for {n} boxes; pass one image per box or a single image")
    if mode not in ("nearest", "bilinear"):
        raise InputError(f"crop mode must be 'nearest' or 'bilinear', got {mode!r}")
    C, H, W = images.shape[1:]
    if masks is not None and tuple(masks.shape) != (n, H, W):
        raise InputError(f"masks must be ({n}, {H}, {W}), one per box at the images' size; got {tuple(masks.shape)}")
    if n == 0:
        return images.new_zeros((0, C, size, size)), None if masks is None else masks.new_zeros((0, size, size))
    one = _official_one if mode == "nearest" else _bilinear_one
    out, out_m = [], []
    for i in range(n):
        x1, y1, x2, y2 = integer_box(boxes[i].tolist(), H, W)
        out.append(one(images[i if images.shape[0] == n else 0, :, y1:y2, x1:x2], size))
        if masks is not None:
            out_m.append(one(masks[i, None, y1:y2, x1:x2], size)[0])
    return torch.stack(out), None if masks is None else torch.stack(out_m)
