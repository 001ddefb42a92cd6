"""Boxes of binary masks (numpy only): the one place masks become xyxy or BOP/COCO xywh boxes."""

from __future__ import annotations

from typing import cast

import numpy as np


def mask_boxes(masks: np.ndarray) -> np.ndarray:
    """(N, H, W) bool -> (N, 4) float32 tight xyxy boxes, max exclusive (zeros for empty masks)."""
    masks = np.asarray(masks, bool)
    out = np.zeros((len(masks), 4), np.float32)
    if masks.size == 0:
        return out
    rows, cols = cast(np.ndarray, masks.any(2)), cast(np.ndarray, masks.any(1))  # (N, H), (N, W)
    found = rows.any(1)
    H, W = masks.shape[1:]
    y0, y1 = rows.argmax(1), H - rows[:, ::-1].argmax(1)
    x0, x1 = cols.argmax(1), W - cols[:, ::-1].argmax(1)
    out[found] = np.stack([x0, y0, x1, y1], 1)[found]
    return out


def mask_bbox_xywh(mask: np.ndarray) -> list[int]:
    """[x, y, w, h] of the True pixels of one (H, W) mask (BOP / COCO); [-1, -1, -1, -1] when empty."""
    x0, y0, x1, y1 = (int(v) for v in mask_boxes(np.asarray(mask, bool)[None])[0])
    return [x0, y0, x1 - x0, y1 - y0] if x1 > x0 else [-1, -1, -1, -1]
