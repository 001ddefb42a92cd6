"""Real meshes for synthetic scenes, from the ``pybullet_data`` package that ships with pybullet.

``load_asset`` reads one of the named meshes (duck, teddy, soccer ball, jenga block, domino, lego
brick, bunny, mug, cube, random blobs), centres it on its bounding box and scales it to a size in
metres. Targets must look the same in the scene as in the BOP model file written for them, which
stores vertex colours, so ``as_target`` subdivides a mesh and bakes its texture (or a painted
pattern) into vertex colours; distractors keep their textures. ``low_texture`` and ``darkened``
recolour a mesh (T-LESS-like uniform plastic, YCB-V-like dark surfaces). Deterministic throughout.
"""

from __future__ import annotations

from pathlib import Path
from typing import cast

import numpy as np

from ..errors import InputError
from ..types import ObjectModel

__all__ = [
    "ASSETS",
    "DISTRACTOR_ASSETS",
    "pybullet_data_dir",
    "load_asset",
    "as_target",
    "painted",
    "low_texture",
    "darkened",
    "mesh_distractor",
]

# name -> (file under pybullet_data, extents the mesh is scaled to (m): one number keeps its aspect,
# three scale each axis; albedo (RGB) used when the file has no texture)
ASSETS: dict[str, tuple[str, tuple[float, ...], tuple[int, int, int]]] = {
    "duck": ("duck.obj", (0.09,), (230, 200, 40)),
    "teddy": ("teddy2_VHACD_CHs.obj", (0.12,), (150, 100, 60)),
    "soccerball": ("soccerball.obj", (0.07,), (230, 230, 230)),
    "jenga": ("jenga/jenga.obj", (0.075, 0.025, 0.015), (200, 160, 110)),
    "domino": ("domino/domino.obj", (0.05,), (30, 30, 30)),
    "lego": ("lego/lego.obj", (0.064,), (200, 30, 30)),
    "bunny": ("bunny.obj", (0.1,), (190, 170, 150)),
    "mug": ("objects/mug.obj", (0.11,), (230, 60, 50)),
    "cube": ("cube.obj", (0.05,), (120, 120, 200)),
    "tray": ("tray/tray_textured.obj", (0.15,), (160, 160, 160)),
}
# what ``mesh_distractor`` draws from (``blob`` = one of pybullet_data/random_urdfs/*)
DISTRACTOR_ASSETS = ("duck", "teddy", "soccerball", "jenga", "domino", "lego", "bunny", "mug", "cube", "blob")


def pybullet_data_dir() -> Path:
    """The ``pybullet_data`` folder (installed with pybullet)."""
    try:
        import pybullet_data
    except ImportError as e:
        raise InputError(
            "the mesh assets come from pybullet_data; install pybullet "
            "(`pip install sam6d[synth]` or `pip install pybullet`)"
        ) from e
    return Path(pybullet_data.getDataPath())


def _normalised(
    model: ObjectModel, extents: tuple[float, ...], object_id: int, label: str, albedo: tuple[int, int, int]
) -> ObjectModel:
    """Centre on the bounding box and scale to ``extents`` (m); untextured meshes get ``albedo``."""
    v = model.vertices.astype(np.float64)
    lo, hi = v.min(0), v.max(0)
    v = v - (lo + hi) / 2
    size = np.maximum(hi - lo, 1e-9)
    if len(extents) == 1:
        v = v * (extents[0] / size.max())
    else:
        v = v * (np.asarray(extents, np.float64) / size)
    colors = model.vertex_colors
    if colors is None and model.texture is None:
        colors = np.tile(np.asarray(albedo, np.uint8), (len(v), 1))
    return ObjectModel(
        v,
        model.faces,
        object_id=object_id,
        label=label,
        vertex_colors=colors,
        uv=model.uv,
        texture=model.texture,
        n_points=model.n_points,
    )


def load_asset(name: str, object_id: int = 1, size_m: float | None = None, label: str | None = None) -> ObjectModel:
    """The named pybullet_data mesh (see ``ASSETS``), centred, scaled to its extents or ``size_m``
    (largest side, m)."""
    from ..io.mesh import load_mesh

    if name not in ASSETS:
        raise InputError(f"unknown asset {name!r}; known: {', '.join(sorted(ASSETS))}")
    rel, extents, albedo = ASSETS[name]
    if size_m is not None:
        extents = (size_m,) if len(extents) == 1 else tuple(np.asarray(extents) * size_m / max(extents))
    path = pybullet_data_dir() / rel
    return _normalised(load_mesh(path, units="m", object_id=object_id), extents, object_id, label or name, albedo)


def blob(index: int, object_id: int, size_m: float, albedo: tuple[int, int, int]) -> ObjectModel:
    """One of pybullet_data's 1000 random convex-ish blobs (random_urdfs/NNN), scaled to ``size_m``."""
    from ..io.mesh import load_mesh

    path = pybullet_data_dir() / "random_urdfs" / f"{index:03d}" / f"{index:03d}.obj"
    return _normalised(
        load_mesh(path, units="m", object_id=object_id), (size_m,), object_id, f"blob{index:03d}", albedo
    )


def _subdivided(model: ObjectModel, max_edge_m: float, max_faces: int = 60000):
    """(vertices, faces, uv | None) split in 4 until no edge is longer than ``max_edge_m``."""
    import trimesh

    v, f = model.vertices.astype(np.float64), model.faces
    uv = None if model.uv is None else model.uv.astype(np.float64)
    while len(f) * 4 <= max_faces:
        e = np.linalg.norm(v[f[:, [1, 2, 0]]] - v[f], axis=-1).max()
        if e <= max_edge_m:
            break
        if uv is None:
            v, f = trimesh.remesh.subdivide(v, f)
        else:
            v, f, attr = trimesh.remesh.subdivide(v, f, vertex_attributes={"uv": uv})
            uv = attr["uv"]
    return v, f, uv


def _sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture colour (V, 3) uint8 at uv (v up, repeating), as the renderers sample it."""
    h, w = texture.shape[:2]
    x = np.mod(uv[:, 0], 1.0) * w - 0.5
    y = np.mod(1.0 - uv[:, 1], 1.0) * h - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    tex = texture.astype(np.float64)
    g = lambda yy, xx: tex[np.mod(yy, h), np.mod(xx, w)]  # noqa: E731
    c = (
        g(y0, x0) * (1 - fx) * (1 - fy)
        + g(y0, x0 + 1) * fx * (1 - fy)
        + g(y0 + 1, x0) * (1 - fx) * fy
        + g(y0 + 1, x0 + 1) * fx * fy
    )
    return np.clip(np.round(c), 0, 255).astype(np.uint8)


def painted(
    vertices: np.ndarray, colors: np.ndarray, seed: int, variation: float = 0.18, period_m: float = 0.03
) -> np.ndarray:
    """(V, 3) uint8: ``colors`` (V, 3) times a smooth, position-dependent tone (+-``variation``) so
    that views of an untextured mesh differ, as on a real (scanned) object."""
    rng = np.random.default_rng(seed)
    v = np.asarray(vertices, np.float64)
    waves = np.zeros(len(v))
    for _ in range(3):
        d = rng.normal(size=3)
        waves += np.sin(v @ (d / np.linalg.norm(d)) * 2 * np.pi / period_m + rng.uniform(0, 2 * np.pi))
    tone = 1 + variation * waves / 3
    return np.clip(np.asarray(colors, np.float64) * tone[:, None], 0, 255).astype(np.uint8)


def as_target(
    model: ObjectModel,
    max_edge_m: float = 0.004,
    seed: int = 0,
    variation: float = 0.18,
    colour: tuple[int, int, int] | None = None,
) -> ObjectModel:
    """A vertex-coloured copy of ``model`` that renders like its saved BOP model: subdivided to
    ``max_edge_m``, texture baked per vertex, or (untextured, or ``colour`` given) its colour
    painted with a smooth tone pattern of +-``variation`` (0: one uniform colour)."""
    v, f, uv = _subdivided(model, max_edge_m)
    if colour is not None:
        colors = painted(v, np.tile(np.asarray(colour, np.float64), (len(v), 1)), seed, variation)
    elif model.texture is not None:
        colors = _sample_texture(model.texture, uv)
    else:
        import trimesh

        base = model.vertex_colors if model.vertex_colors is not None else np.full((len(model.vertices), 3), 200)
        # subdivision adds midpoints: give every new vertex the colour of the nearest old one
        idx = trimesh.Trimesh(model.vertices, model.faces, process=False).kdtree.query(v)[1]
        colors = painted(v, base[idx], seed, variation)
    return ObjectModel(
        v, f, object_id=model.object_id, label=model.label, vertex_colors=colors, n_points=model.n_points
    )


def low_texture(model: ObjectModel, grey: int = 185, tint: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> ObjectModel:
    """A uniformly coloured copy (T-LESS-like plastic): no texture, one grey level times ``tint``."""
    col = np.clip(np.asarray(tint) * grey, 0, 255).astype(np.uint8)
    return ObjectModel(
        model.vertices,
        model.faces,
        object_id=model.object_id,
        label=model.label,
        vertex_colors=np.tile(col, (len(model.vertices), 1)),
        n_points=model.n_points,
    )


def darkened(model: ObjectModel, factor: float = 0.2) -> ObjectModel:
    """A copy with vertex colours scaled by ``factor`` (dark surfaces: weak sensor return)."""
    col = model.vertex_colors if model.vertex_colors is not None else np.full((len(model.vertices), 3), 200)
    col = np.clip(col.astype(np.float64) * factor, 0, 255).astype(np.uint8)
    return ObjectModel(
        model.vertices,
        model.faces,
        object_id=model.object_id,
        label=model.label,
        vertex_colors=col,
        uv=None,
        texture=None,
        n_points=model.n_points,
    )


def mesh_distractor(
    rng: np.random.Generator,
    object_id: int,
    names: tuple[str, ...] = DISTRACTOR_ASSETS,
    size_m: tuple[float, float] = (0.04, 0.15),
    untextured: bool = False,
) -> ObjectModel:
    """A real mesh as clutter: a random asset of ``names`` at a random size, random colour when it has
    no texture (``untextured``: always one uniform colour, for low-texture scenes)."""
    name = str(names[int(rng.integers(len(names)))])
    size = float(rng.uniform(*size_m))
    albedo = cast(tuple[int, int, int], tuple(int(c) for c in rng.integers(30, 235, 3)))
    if name == "blob":
        m = blob(int(rng.integers(1000)), object_id, size, albedo)
    else:
        m = load_asset(name, object_id, size_m=size)
        if m.texture is None:
            m = ObjectModel(
                m.vertices,
                m.faces,
                object_id=object_id,
                label=m.label,
                vertex_colors=np.tile(np.asarray(albedo, np.uint8), (len(m.vertices), 1)),
            )
    if untextured:
        grey = int(rng.integers(90, 230))
        m = low_texture(m, grey)
    return ObjectModel(
        m.vertices,
        m.faces,
        object_id=object_id,
        label=f"distractor{object_id}_{m.label}",
        vertex_colors=m.vertex_colors,
        uv=m.uv,
        texture=m.texture,
        n_points=256,
    )
