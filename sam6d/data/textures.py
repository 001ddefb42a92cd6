"""Procedural surface textures for synthetic scenes: wood grain, woven fabric, paper, painted wall.

Every function takes a seeded generator and returns a periodic (px, px, 3) uint8 image, so it can
be repeated over a large plane without a visible seam. Nothing is random outside ``rng``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["wood", "fabric", "paper", "wall", "TABLE_KINDS", "table_texture"]


def _periodic_noise(rng: np.random.Generator, px: int, cells: int, channels: int = 1) -> np.ndarray:
    """(px, px, channels) float32 smooth noise in [0, 1] that tiles: a random cells x cells grid,
    wrapped, upsampled with cubic interpolation."""
    import cv2

    grid = rng.random((cells, cells, channels)).astype(np.float32)
    grid = np.concatenate([grid, grid[:3]], 0)
    grid = np.concatenate([grid, grid[:, :3]], 1)  # wrap so the cubic kernel sees the other side
    size = px + 3 * px // cells
    big = cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
    big = big.reshape(size, size, channels)[:px, :px]
    lo, hi = big.min(), big.max()
    return (big - lo) / max(hi - lo, 1e-6)


def wood(rng: np.random.Generator, px: int = 512) -> np.ndarray:
    """Planks of wood: warped growth rings along x, per-plank tone, dark seams between planks."""
    y, x = np.mgrid[0:px, 0:px].astype(np.float32) / px
    n_planks = int(rng.choice([2, 4]))
    warp = _periodic_noise(rng, px, 6)[..., 0]
    fine = _periodic_noise(rng, px, 64)[..., 0]
    plank = np.floor(y * n_planks).astype(int)
    offset = rng.random(n_planks)[plank]
    rings = np.sin(2 * np.pi * (y * n_planks * 6 + 2.5 * warp + offset * 3 + np.sin(2 * np.pi * x) * 0.3))
    tone = 0.62 + 0.16 * rings + 0.14 * fine + 0.12 * (rng.random(n_planks)[plank] - 0.5)
    seam = np.abs((y * n_planks) % 1.0 - 0.5) > 0.49
    tone = np.where(seam, tone * 0.45, tone)
    base = np.array([rng.uniform(150, 200), rng.uniform(100, 140), rng.uniform(55, 90)])
    return np.clip(tone[..., None] * base, 0, 255).astype(np.uint8)


def fabric(rng: np.random.Generator, px: int = 512) -> np.ndarray:
    """A woven tablecloth: over-under threads (period divides px), a coarse check, fibre noise."""
    y, x = np.mgrid[0:px, 0:px].astype(np.float32)
    period = float(rng.choice([4, 8]))
    weave = 0.5 + 0.5 * np.sin(2 * np.pi * x / period) * np.sin(2 * np.pi * y / period)
    check = int(rng.choice([32, 64, 128]))
    band = ((x // check).astype(int) % 2) + ((y // check).astype(int) % 2)
    hue = rng.uniform(60, 220, 3)
    colors = np.stack([hue, 0.55 * hue + 0.45 * hue.mean(), 0.3 * hue + 0.7 * hue.mean() * 1.15])
    col = np.clip(colors, 0, 255).astype(np.float32)[band]  # a gingham of one muted hue
    fibre = rng.normal(0, 0.06, (px, px)).astype(np.float32)
    img = col * (0.78 + 0.22 * weave + fibre)[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def paper(rng: np.random.Generator, px: int = 512) -> np.ndarray:
    """Sheets of off-white paper with fibres, faint ruled lines and a few grey print blocks."""
    y, x = np.mgrid[0:px, 0:px].astype(np.float32)
    base = rng.uniform(200, 245) * np.array([1.0, rng.uniform(0.96, 1.0), rng.uniform(0.88, 0.98)])
    fibre = 0.04 * (_periodic_noise(rng, px, 128)[..., 0] - 0.5) + rng.normal(0, 0.015, (px, px))
    tone = 1.0 + fibre
    ruled = (y.astype(int) % int(rng.choice([16, 32]))) == 0
    tone = np.where(ruled, tone * 0.85, tone)
    img = tone[..., None] * base
    for _ in range(int(rng.integers(2, 6))):  # "print": dark rectangles of text-like stripes
        x0, y0 = rng.integers(0, px - 64, 2)
        w, h = rng.integers(24, 96), rng.integers(8, 40)
        rows = slice(y0, min(y0 + h, px))
        cols = slice(x0, min(x0 + w, px))
        stripes = ((y[rows, cols].astype(int) // 3) % 2 == 0)[..., None]
        img[rows, cols] = np.where(stripes, img[rows, cols] * 0.35, img[rows, cols])
    return np.clip(img, 0, 255).astype(np.uint8)


def wall(rng: np.random.Generator, px: int = 256) -> np.ndarray:
    """Painted plaster: one paint colour, low-frequency shading and fine grain."""
    paint = rng.uniform(120, 235, 3) * rng.uniform(0.85, 1.0, 3)
    low = 0.9 + 0.1 * _periodic_noise(rng, px, 4)[..., 0]
    grain = rng.normal(0, 0.02, (px, px))
    return np.clip((low + grain)[..., None] * paint, 0, 255).astype(np.uint8)


TABLE_KINDS = {"wood": wood, "fabric": fabric, "paper": paper}


def table_texture(kind: str, rng: np.random.Generator, px: int = 512) -> np.ndarray:
    """A table-top texture of ``kind`` ("wood", "fabric", "paper")."""
    return TABLE_KINDS[kind](rng, px)
