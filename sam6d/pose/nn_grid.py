"""Nearest-model-point lookup on a voxel grid: O(1) per query, built once per object.

The grid covers the model's bounding box plus a margin; each cell stores the indices of the
``candidates`` model points nearest to the cell centre, and a query takes the closest of its
cell's candidates (exact in practice for queries near the surface). Queries outside the grid
clamp to the border cell, and callers always compute the true distance to the returned point, so
far-away queries are never mistaken for close ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class ModelPointGrid:
    """points (P, 3) m, normals (P, 3), colors (P, 3) in [0, 1]; index (D, D, D, C) cell -> point ids."""

    points: torch.Tensor
    normals: torch.Tensor
    colors: torch.Tensor
    index: torch.Tensor
    origin: torch.Tensor
    cell: float

    @classmethod
    def build(
        cls,
        points: np.ndarray,
        normals: np.ndarray,
        colors: np.ndarray,
        diameter: float,
        resolution: int = 48,
        margin: float = 0.35,
        candidates: int = 6,
    ) -> ModelPointGrid:
        from scipy.spatial import cKDTree

        lo = points.min(0) - margin * diameter
        hi = points.max(0) + margin * diameter
        cell = float((hi - lo).max() / resolution)
        axes = [lo[i] + cell * (np.arange(resolution) + 0.5) for i in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        _, idx = cKDTree(points).query(centres, k=candidates, workers=1)
        idx = idx.reshape(resolution, resolution, resolution, candidates).astype(np.int32)
        return cls(
            torch.from_numpy(points.astype(np.float32)),
            torch.from_numpy(normals.astype(np.float32)),
            torch.from_numpy(colors.astype(np.float32)),
            torch.from_numpy(idx),
            torch.from_numpy(lo.astype(np.float32)),
            cell,
        )

    def to_arrays(self) -> dict[str, np.ndarray | np.generic]:
        return {
            "points": self.points.numpy(),
            "normals": self.normals.numpy(),
            "colors": self.colors.numpy(),
            "index": self.index.numpy(),
            "origin": self.origin.numpy(),
            "cell": np.float32(self.cell),
        }

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> ModelPointGrid:
        points, normals, colors, index, origin = (
            torch.from_numpy(np.asarray(a[k])) for k in ("points", "normals", "colors", "index", "origin")
        )
        return cls(points, normals, colors, index, origin, float(a["cell"]))

    def to(self, device: str | torch.device) -> ModelPointGrid:
        """The grid with all its tensors on ``device`` (this grid itself when they already are)."""
        device = torch.device(device)
        if self.points.device == device:
            return self
        return ModelPointGrid(
            self.points.to(device),
            self.normals.to(device),
            self.colors.to(device),
            self.index.to(device),
            self.origin.to(device),
            self.cell,
        )

    def lookup(self, q: torch.Tensor, candidates: int | None = None) -> torch.Tensor:
        """Model-frame queries (..., 3) -> index (...,) of the nearest of the cell's candidate points.

        ``candidates=1`` is the fastest (the point nearest to the cell centre, within a cell of
        the true nearest); None uses all the stored candidates.
        """
        d = self.index.shape[0]
        c = self.index.shape[-1] if candidates is None else min(candidates, self.index.shape[-1])
        ijk = ((q - self.origin.to(q)) / self.cell).floor().long().clamp_(0, d - 1)
        flat = (ijk[..., 0] * d + ijk[..., 1]) * d + ijk[..., 2]
        table = self.index.to(q.device).reshape(-1, self.index.shape[-1])
        if c == 1:
            return table[flat, 0].long()
        cand = table[flat, :c].long()  # (..., C)
        dist = ((self.points.to(q)[cand] - q[..., None, :]) ** 2).sum(-1)
        return cand.gather(-1, dist.argmin(-1, keepdim=True))[..., 0]
