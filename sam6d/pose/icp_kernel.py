"""The inner loops of batched ICP and of the render-free pose fitness, compiled for the CPU.

Two numba kernels, parallel over the hypotheses and without (H, N, 6) temporaries:

* :func:`normal_equations`: what one iteration of :func:`sam6d.pose.icp.icp_point_to_plane` needs
  for every hypothesis (the 6 x 6 normal matrix, the right-hand side, the weight sum);
* :func:`fitness_terms`: the inlier, free-space-violation and colour terms of
  :func:`sam6d.pose.icp.pose_fitness`.

They follow the torch code step by step (same lookup, trimming, facing test, weights, rounding),
in float64. The torch code stays the path for other devices, and for the CPU without numba or
with ``SAM6D_ICP_KERNEL=torch``.
"""

from __future__ import annotations

import os
from functools import lru_cache

import numpy as np


def kernel_available() -> bool:
    """True when the compiled kernel can run (numba imports and it is not switched off)."""
    return _kernel() is not None


def normal_equations(
    R: np.ndarray,
    t: np.ndarray,
    obs: np.ndarray,
    obs_index: np.ndarray,
    centre: np.ndarray,
    grid,
    candidates: int,
    trim: float,
    huber: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One ICP iteration's sums for H hypotheses.

    R (H, 3, 3), t (H, 3): model -> camera; obs (G, N, 3) camera points, ``obs_index`` (H,) the set
    each hypothesis fits; centre (G, 3) the rotation centre of each set; ``grid`` a
    ``ModelPointGrid`` (numpy views of its tensors are taken); ``candidates`` of each cell tried;
    ``trim`` m the trimming floor (each hypothesis trims at max(trim, 1.5 x its median match
    distance)); ``huber`` m. Returns A (H, 6, 6), b (H, 6) (so that A x = b) and the weight sums (H,).
    """
    kernel = _kernel()[0]
    f64 = lambda a: np.ascontiguousarray(a, np.float64)  # noqa: E731
    return kernel(
        f64(R),
        f64(t),
        f64(obs),
        np.ascontiguousarray(obs_index, np.int64),
        f64(centre),
        *_grid_arrays(grid, candidates, with_colors=False),
        float(trim),
        float(huber),
    )


def fitness_terms(
    R: np.ndarray,
    t: np.ndarray,
    obs: np.ndarray,
    obs_rgb: np.ndarray,
    obs_index: np.ndarray,
    grid,
    candidates: int,
    inlier_m: float,
    surface_step: int,
    depth: np.ndarray,
    K: np.ndarray,
    margin_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inlier fraction, free-space violation and colour agreement (each (H,)) of H poses.

    R (H, 3, 3), t (H, 3); obs / obs_rgb (G, N, 3) camera points and colours in [0, 1],
    ``obs_index`` (H,) the set of each hypothesis; ``inlier_m`` the inlier distance; every
    ``surface_step``-th model point is tested against the depth image (H, W) m with intrinsics
    K (3, 3) and the margin ``margin_m``.
    """
    f64 = lambda a: np.ascontiguousarray(a, np.float64)  # noqa: E731
    return _kernel()[1](
        f64(R),
        f64(t),
        f64(obs),
        f64(obs_rgb),
        np.ascontiguousarray(obs_index, np.int64),
        *_grid_arrays(grid, candidates, with_colors=True),
        float(inlier_m),
        int(surface_step),
        np.ascontiguousarray(depth, np.float32),
        f64(K),
        float(margin_m),
    )


def _grid_arrays(grid, candidates: int, with_colors: bool) -> tuple:
    """A ``ModelPointGrid`` as the kernels take it: points, normals, (colours,) float64, the cell
    index, origin, cell size, and the number of each cell's candidates to try."""
    f64 = lambda a: np.ascontiguousarray(a.numpy(), np.float64)  # noqa: E731
    colours = (f64(grid.colors),) if with_colors else ()
    return (
        f64(grid.points),
        f64(grid.normals),
        *colours,
        np.ascontiguousarray(grid.index.numpy()),
        f64(grid.origin),
        float(grid.cell),
        int(min(candidates, grid.index.shape[-1])),
    )


@lru_cache(maxsize=1)
def _kernel():
    """The compiled kernels (normal equations, fitness), or None without numba (or with
    SAM6D_ICP_KERNEL=torch)."""
    if os.environ.get("SAM6D_ICP_KERNEL", "").lower() == "torch":
        return None
    try:
        from . import icp_numba
    except ImportError:
        return None
    return icp_numba.normal_equations, icp_numba.fitness
