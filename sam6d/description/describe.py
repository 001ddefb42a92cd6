"""Turn an image + masks + boxes into Descriptors with any descriptor backend.

Queries (proposals in the observed image) and templates (rendered views) go through the SAME
preprocessing: square crop of the box (``crop_resize_pad``), background set to 0, RGB in [0, 1].
(The official custom demo normalised only the query crops, Official:
ISM/run_inference_custom.py:run_inference; here any normalisation is the
descriptor's own business, applied identically to both.)

A descriptor is any callable ``(crops (n,3,S,S) float [0,1], masks (n,S,S) float) -> Descriptors``
with optional ``device`` attribute; crops are handed to it ``config.chunk`` at a time when it
has a config with a chunk (else 16).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from ..errors import InputError
from ..geometry.boxes import mask_boxes
from ..types import Descriptors
from .crops import crop_resize_pad_masked

__all__ = ["describe_crops", "describe_templates", "prepare_crops", "concat_descriptors", "mask_boxes"]

_CHUNK = 16


def _device(descriptor, device):
    return torch.device(device if device is not None else getattr(descriptor, "device", "cpu"))


def _chunk(descriptor, chunk: int | None) -> int:
    """Crops per descriptor call: ``chunk``, else the descriptor's ``config.chunk``, else 16."""
    if chunk is None:
        chunk = getattr(getattr(descriptor, "config", None), "chunk", None) or _CHUNK
    if chunk < 1:
        raise InputError(f"chunk must be >= 1, got {chunk}")
    return int(chunk)


def concat_descriptors(parts: list[Descriptors]) -> Descriptors:
    """Concatenate Descriptors along N."""
    return Descriptors(
        torch.cat([p.global_ for p in parts]),
        torch.cat([p.patches for p in parts]),
        torch.cat([p.patch_valid for p in parts]),
    )


def prepare_crops(
    images: torch.Tensor, masks: torch.Tensor, boxes, size: int = 224, mode: str = "bilinear"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Masked square crops and their masks.

    images (n or 1, 3, H, W) float RGB [0, 1]; masks (n, H, W) bool/float; boxes (n, 4) xyxy.
    "nearest" is the official path (image x mask, nearest CropResizePad; identical to masking
    before cropping). "bilinear" resizes image and mask bilinearly and zeroes pixels whose resized
    mask is < 0.5. Returns crops (n, 3, size, size) and masks (n, size, size) float in [0, 1].
    """
    c, m = crop_resize_pad_masked(images, masks.to(images.dtype), boxes, size, mode)
    keep = m if mode == "nearest" else (m >= 0.5).to(c.dtype)
    return c * keep[:, None], m


def _check(rgb: np.ndarray, masks: np.ndarray, boxes, batched: bool):
    rgb, masks = np.asarray(rgb), np.asarray(masks)
    want = 4 if batched else 3
    if rgb.ndim != want or rgb.shape[-1] != 3:
        raise InputError(f"rgb must be {'(V, h, w, 3)' if batched else '(H, W, 3)'} uint8, got {rgb.shape}")
    hw = rgb.shape[-3:-1]
    if masks.ndim != 3 or masks.shape[1:] != hw or (batched and len(masks) != len(rgb)):
        raise InputError(f"masks must be (N, {hw[0]}, {hw[1]}) matching the image(s), got {masks.shape}")
    boxes = mask_boxes(masks) if boxes is None else np.asarray(boxes, np.float32).reshape(-1, 4)
    if len(boxes) != len(masks):
        raise InputError(f"{len(boxes)} boxes for {len(masks)} masks; pass one xyxy box per mask")
    return rgb, masks, boxes


def _to_float_rgb(rgb: np.ndarray, device) -> torch.Tensor:
    """(…, H, W, 3) uint8 (or float in [0, 1]) -> (…, 3, H, W) float32 [0, 1]."""
    t = torch.as_tensor(np.ascontiguousarray(rgb), device=device)
    t = t.float() / 255.0 if t.dtype == torch.uint8 else t.float()
    return t.movedim(-1, -3)


def describe_crops(
    descriptor: Callable[..., Descriptors],
    rgb: np.ndarray,
    masks: np.ndarray,
    boxes=None,
    size: int = 224,
    chunk: int | None = None,
    mode: str = "bilinear",
    device=None,
) -> Descriptors:
    """Describe N proposals of one image.

    rgb (H, W, 3) uint8; masks (N, H, W) bool; boxes (N, 4) xyxy exclusive max (None: tight mask
    boxes). The image is shared by all crops (never copied per proposal). ``chunk`` crops per
    descriptor call (None: the descriptor's ``config.chunk``, else 16). Returns Descriptors (N, …).
    """
    rgb, masks, boxes = _check(rgb, masks, boxes, batched=False)
    dev, chunk = _device(descriptor, device), _chunk(descriptor, chunk)
    image = _to_float_rgb(rgb, dev)[None]
    parts = []
    for i in range(0, len(masks), chunk):
        m = torch.as_tensor(masks[i : i + chunk], device=dev)
        crops, cm = prepare_crops(image, m, boxes[i : i + chunk], size, mode)
        parts.append(descriptor(crops, cm))
    if not parts:
        return descriptor(image.new_zeros((0, 3, size, size)), image.new_zeros((0, size, size)))
    return concat_descriptors(parts)


def describe_templates(
    descriptor: Callable[..., Descriptors],
    templates_rgb: np.ndarray,
    masks: np.ndarray,
    boxes=None,
    size: int = 224,
    chunk: int | None = None,
    mode: str = "bilinear",
    device=None,
) -> Descriptors:
    """Describe V template views with the same preprocessing as ``describe_crops``.

    templates_rgb (V, h, w, 3) uint8; masks (V, h, w) bool; boxes (V, 4) xyxy (None: from masks).
    """
    rgb, masks, boxes = _check(templates_rgb, masks, boxes, batched=True)
    dev, chunk = _device(descriptor, device), _chunk(descriptor, chunk)
    parts = []
    for i in range(0, len(masks), chunk):
        images = _to_float_rgb(rgb[i : i + chunk], dev)
        m = torch.as_tensor(masks[i : i + chunk], device=dev)
        crops, cm = prepare_crops(images, m, boxes[i : i + chunk], size, mode)
        parts.append(descriptor(crops, cm))
    if not parts:
        z = torch.zeros((0, 3, size, size), device=dev)
        return descriptor(z, z[:, 0])
    return concat_descriptors(parts)
