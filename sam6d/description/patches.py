"""Patch-level helpers shared by the descriptors: which patches a crop mask covers, normalised tokens."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def patch_validity(crop_masks: torch.Tensor, patch: int = 14, thresh: float = 0.5) -> torch.Tensor:
    """(N, S, S) crop masks in [0, 1] -> (N, (S/patch)²) bool: mean of each patch > thresh."""
    pooled = F.avg_pool2d(crop_masks.float()[:, None], patch, patch)
    return pooled.flatten(1) > thresh


def normalize_patches(raw: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(N, P, C) raw patch tokens, (N, P) bool -> L2-normalised rows, zero rows where invalid."""
    return F.normalize(raw * valid[..., None].to(raw.dtype), dim=-1)
