"""Farthest point sampling for large CPU point sets, with exactly the reference result.

The reference loop (`ops.furthest_point_sample`) updates every point's running distance at every
step: O(npoint · N) work and a dozen passes over N floats per step, 0.7 s for the 42 x 5000
template points here. This version groups the points into small spatial blocks (consecutive
points along a Morton curve) and skips, at each step, the blocks whose bounding box is farther
from the new centre than their farthest point's running distance: no distance in them can
shrink. The distances it does compute use the reference's float32 operations in the reference's
order, and ties go to the lowest original index, so the indices are identical (tested).
"""

from __future__ import annotations

import numpy as np

_BLOCK = 512  # points per block
_MORTON_BITS = 10  # grid resolution per axis for the Morton order
# A block is skipped when its box lower bound exceeds its largest running distance; the bound is
# shrunk by this factor first so that float rounding of the bound can never skip a needed update.
_BOUND_SAFETY = 1.0 - 1e-5


def _morton_order(pts: np.ndarray) -> np.ndarray:
    """Indices sorting pts (N, 3) along a 3-D Z-order curve (spatially compact runs)."""
    lo, hi = pts.min(0), pts.max(0)
    scale = (2**_MORTON_BITS - 1) / np.maximum(hi - lo, 1e-30)
    q = ((pts - lo) * scale).astype(np.uint64)
    code = np.zeros(len(pts), dtype=np.uint64)
    for bit in range(_MORTON_BITS):
        for axis in range(3):
            code |= ((q[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return np.argsort(code, kind="stable")


def furthest_point_sample_blocked(pts: np.ndarray, npoint: int) -> np.ndarray:
    """Reference farthest point sampling of one finite cloud pts (N, 3) float -> (npoint,) int64.

    Same semantics as `ops.furthest_point_sample`: start at 0, running minimum squared distance
    initialised to 1e10, each step the first (lowest-index) maximum.
    """
    n = len(pts)
    order = _morton_order(pts)
    nblocks = -(-n // _BLOCK)
    pad = nblocks * _BLOCK - n
    padded = np.concatenate([order, np.repeat(order[-1:], pad)]).reshape(nblocks, _BLOCK)
    coords = np.ascontiguousarray(pts[padded].transpose(0, 2, 1))  # (B, 3, S) planes per block
    lo, hi = coords.min(2), coords.max(2)  # (B, 3) boxes
    temp = np.full((nblocks, _BLOCK), 1e10, dtype=pts.dtype)
    if pad:
        temp[-1, _BLOCK - pad :] = -np.inf  # padding never wins or changes
    block_max = temp.max(1)
    idx = np.zeros(npoint, dtype=np.int64)
    last = 0
    for i in range(1, npoint):
        c = pts[last]
        gap = np.maximum(np.maximum(lo - c, c - hi), 0)
        gap *= gap
        bound = gap.sum(1) * _BOUND_SAFETY
        active = np.flatnonzero(bound < block_max)
        if len(active):
            d = coords[active] - c[None, :, None]  # (A, 3, S)
            d *= d
            dist = d[:, 0] + d[:, 1]  # reference order: (dx² + dy²) + dz²
            dist += d[:, 2]
            t = np.minimum(temp[active], dist)
            temp[active] = t
            block_max[active] = t.max(1)
        best = block_max.max()
        winners = np.flatnonzero(block_max == best)
        rows, cols = np.nonzero(temp[winners] == best)
        last = int(padded[winners[rows], cols].min())
        idx[i] = last
    return idx
