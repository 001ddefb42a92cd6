"""Mesh-level helpers: diameter, seeded surface sampling and vertex clustering (numpy, metres)."""

from __future__ import annotations

import numpy as np


def mesh_diameter(vertices: np.ndarray, max_exact: int = 1500) -> float:
    """Largest distance between two vertices (m).

    Exact when the convex hull has at most ``max_exact`` vertices; beyond that, the best of an
    exact pass on a subsample and alternating farthest-point walks (a tight lower bound).
    """
    v = np.asarray(vertices, dtype=np.float64)
    if len(v) > max_exact:
        try:
            from scipy.spatial import ConvexHull

            v = v[ConvexHull(v).vertices]
        except Exception:  # degenerate (flat) point sets keep every vertex
            pass
    if len(v) <= max_exact:
        d = ((v[:, None, :] - v[None, :, :]) ** 2).sum(-1)
        return float(np.sqrt(d.max()))
    rng = np.random.default_rng(0)
    best = mesh_diameter(v[rng.choice(len(v), max_exact, replace=False)], max_exact)
    for start in rng.choice(len(v), 4, replace=False):
        p = v[start]
        for _ in range(6):
            dist = np.linalg.norm(v - p, axis=1)
            best = max(best, float(dist.max()))
            p = v[dist.argmax()]
    return best


def face_normals_areas(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit face normals (F, 3) and areas (F,)."""
    tri = vertices[faces].astype(np.float64)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(cross, axis=1)
    return (cross / np.maximum(norm, 1e-20)[:, None]).astype(np.float32), 0.5 * norm


def sample_surface_barycentric(faces_areas: np.ndarray, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted face indices (n,) and barycentric weights (n, 3), seeded."""
    rng = np.random.default_rng(seed)
    total = faces_areas.sum()
    p = faces_areas / total if total > 0 else None
    fi = rng.choice(len(faces_areas), size=n, p=p)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    return fi, np.stack([1 - s, s * (1 - r2), s * r2], 1)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted random surface points (n, 3) and their face normals (n, 3), seeded."""
    normals, areas = face_normals_areas(vertices, faces)
    fi, w = sample_surface_barycentric(areas, n, seed)
    tri = vertices[faces[fi]].astype(np.float64)
    pts = (w[:, :, None] * tri).sum(1)
    return pts.astype(np.float32), normals[fi]


def sample_surface_colored(model, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface points (n, 3) m, face normals (n, 3) and albedo colours (n, 3) float in [0, 1].

    Colours come from vertex colours, or the texture at the interpolated uv, or mid grey.
    """
    normals, areas = face_normals_areas(model.vertices, model.faces)
    fi, w = sample_surface_barycentric(areas, n, seed)
    f = model.faces[fi]
    pts = (w[:, :, None] * model.vertices[f].astype(np.float64)).sum(1).astype(np.float32)
    if model.vertex_colors is not None:
        col = (w[:, :, None] * model.vertex_colors[f].astype(np.float64)).sum(1) / 255.0
    elif model.texture is not None:
        uv = (w[:, :, None] * model.uv[f].astype(np.float64)).sum(1)
        th, tw = model.texture.shape[:2]
        x = np.clip((uv[:, 0] % 1.0) * (tw - 1), 0, tw - 1).round().astype(int)
        y = np.clip((1 - uv[:, 1] % 1.0) * (th - 1), 0, th - 1).round().astype(int)
        col = model.texture[y, x].astype(np.float64) / 255.0
    else:
        col = np.full((n, 3), 0.6)
    return pts, normals[fi], col.astype(np.float32)


def cluster_vertices(
    vertices: np.ndarray, faces: np.ndarray, cell: float, colors: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A lighter mesh by vertex clustering: vertices (V, 3) m that share a ``cell`` (m) grid cell merge
    into their mean (colours (V, 3) uint8 too); faces (F, 3) that collapse are dropped, duplicates
    kept once. Returns (vertices (V', 3) float32, faces (F', 3) int64, colours (V', 3) uint8 or None).
    Meant for renders where one cell is under a pixel: the silhouette and depth do not change."""
    v = np.asarray(vertices, np.float64)
    q = np.floor((v - v.min(0)) / cell).astype(np.int64)
    _, inverse, counts = np.unique(q, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    n = len(counts)
    out_v = np.stack([np.bincount(inverse, v[:, k], n) for k in range(3)], 1) / counts[:, None]
    out_c = None
    if colors is not None:
        c = np.asarray(colors, np.float64)[:, :3]
        out_c = np.rint(np.stack([np.bincount(inverse, c[:, k], n) for k in range(3)], 1) / counts[:, None])
        out_c = out_c.astype(np.uint8)
    f = inverse[np.asarray(faces, np.int64)]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    if len(f):  # several source faces that became the same triangle: keep the first
        _, first = np.unique(np.sort(f, 1), axis=0, return_index=True)
        f = f[np.sort(first)]
    return out_v.astype(np.float32), f.astype(np.int64), out_c
