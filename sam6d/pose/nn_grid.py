"""Nearest-model-point lookup on a voxel grid: O(1) per query, built once per object.

The grid covers the model's bounding box plus a margin; each cell stores the index of the model
point nearest to the cell centre. Queries outside the grid clamp to the border cell, and callers
always compute the true distance to the returned point, so far-away queries are never mistaken
for close ones.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class ModelPointGrid:
    """points (P, 3) m, normals (P, 3), colors (P, 3) in [0, 1]; index (D, D, D) int64 cell -> point."""

    points: torch.Tensor
    normals: torch.Tensor
    colors: torch.Tensor
    index: torch.Tensor
    origin: torch.Tensor
    cell: float

    @classmethod
    def build(cls, points: np.ndarray, normals: np.ndarray, colors: np.ndarray,
              diameter: float, resolution: int = 48, margin: float = 0.35) -> "ModelPointGrid":
        from scipy.spatial import cKDTree
        lo = points.min(0) - margin * diameter
        hi = points.max(0) + margin * diameter
        cell = float((hi - lo).max() / resolution)
        axes = [lo[i] + cell * (np.arange(resolution) + 0.5) for i in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        _, idx = cKDTree(points).query(centres, workers=1)
        return cls(torch.from_numpy(points.astype(np.float32)), torch.from_numpy(normals.astype(np.float32)),
                   torch.from_numpy(colors.astype(np.float32)),
                   torch.from_numpy(idx.reshape(resolution, resolution, resolution).astype(np.int64)),
                   torch.from_numpy(lo.astype(np.float32)), cell)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"points": self.points.numpy(), "normals": self.normals.numpy(), "colors": self.colors.numpy(),
                "index": self.index.numpy(), "origin": self.origin.numpy(), "cell": np.float32(self.cell)}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> "ModelPointGrid":
        return cls(*(torch.from_numpy(np.asarray(a[k])) for k in ("points", "normals", "colors", "index", "origin")),
                   float(a["cell"]))

    def lookup(self, q: torch.Tensor) -> torch.Tensor:
        """Model-frame queries (..., 3) -> index (...,) of a nearby model point."""
        d = self.index.shape[0]
        ijk = ((q - self.origin.to(q)) / self.cell).floor().long().clamp_(0, d - 1)
        flat = (ijk[..., 0] * d + ijk[..., 1]) * d + ijk[..., 2]
        return self.index.to(q.device).reshape(-1)[flat]
