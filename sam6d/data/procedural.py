"""Procedurally made, textured, asymmetric household-like meshes (metres) for demos and tests.

Every object is built from trimesh primitives, un-welded so that each face carries its own vertex
colours, and painted with a position-dependent pattern so that no two views look alike.
"""

from __future__ import annotations

from typing import cast

import numpy as np
import trimesh

from ..types import ObjectModel


def _paint(mesh: trimesh.Trimesh, color_fn, max_edge: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Subdivide, un-weld and colour each face by ``color_fn(centroids (F,3), normals (F,3)) -> (F,3) uint8``."""
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=max_edge)
    m = trimesh.Trimesh(v, f, process=False)
    colors = np.asarray(color_fn(m.triangles_center, m.face_normals), np.uint8)
    verts = m.vertices[m.faces].reshape(-1, 3)
    faces = np.arange(len(verts)).reshape(-1, 3)
    return verts.astype(np.float32), faces, np.repeat(colors, 3, axis=0)


def _stack(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]]):
    verts, faces, cols, off = [], [], [], 0
    for v, f, c in parts:
        verts.append(v)
        faces.append(f + off)
        cols.append(c)
        off += len(v)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(cols)


def _box(extents, center) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(center))


def toolbox(object_id: int = 1) -> ObjectModel:
    """A 12 x 8 x 6 cm box with a side handle; orange with a blue band and a dark lid."""

    def body_color(c, n):
        col = np.tile([235, 120, 30], (len(c), 1))
        col[np.abs(c[:, 2] - 0.01) < 0.008] = [40, 70, 200]
        col[c[:, 2] > 0.027] = [50, 50, 50]
        col[(c[:, 0] > 0.03) & (c[:, 1] > 0.0) & (n[:, 2] > 0.9)] = [240, 240, 240]
        return col

    body = _paint(_box([0.12, 0.08, 0.06], [0, 0, 0]), body_color)
    handle = _paint(_box([0.03, 0.02, 0.04], [0.075, 0.0, 0.005]), lambda c, n: np.tile([30, 160, 60], (len(c), 1)))
    v, f, c = _stack([body, handle])
    return ObjectModel(v, f, object_id=object_id, label="toolbox", vertex_colors=c)


def mug(object_id: int = 2) -> ObjectModel:
    """A 9 cm tall mug (r 4 cm) with a handle set high; red, white band, navy base, a yellow dot."""
    cyl = trimesh.creation.cylinder(radius=0.04, height=0.09, sections=48)

    def cup_color(c, n):
        col = np.tile([200, 30, 40], (len(c), 1))
        col[np.abs(c[:, 2] - 0.01) < 0.01] = [245, 245, 245]
        col[c[:, 2] < -0.025] = [30, 40, 120]
        ang = np.arctan2(c[:, 1], c[:, 0])
        col[(np.abs(ang - 1.2) < 0.35) & (c[:, 2] > 0.02)] = [250, 210, 40]
        return col

    cup = _paint(cyl, cup_color)
    ring = trimesh.creation.annulus(r_min=0.018, r_max=0.026, height=0.012, sections=24)
    ring.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    ring.apply_translation([0.052, 0.0, 0.012])
    handle = _paint(ring, lambda c, n: np.tile([60, 60, 200], (len(c), 1)), max_edge=0.006)
    v, f, c = _stack([cup, handle])
    return ObjectModel(v, f, object_id=object_id, label="mug", vertex_colors=c)


def bracket(object_id: int = 3) -> ObjectModel:
    """An L-shaped bracket 10 x 7 x 7 cm; green and white stripes, purple end caps."""
    a = _box([0.10, 0.05, 0.02], [0.0, 0.0, -0.025])
    b = _box([0.02, 0.05, 0.07], [0.04, 0.0, 0.01])
    mesh = cast(trimesh.Trimesh, trimesh.util.concatenate([a, b]))  # stub: Geometry

    def color(c, n):
        stripe = (np.floor((c[:, 0] + c[:, 2]) / 0.015).astype(int) % 2) == 0
        col = np.where(stripe[:, None], [40, 170, 90], [235, 235, 220])
        col[np.abs(n[:, 1]) > 0.9] = [130, 50, 160]
        return col

    v, f, c = _paint(mesh, color)
    return ObjectModel(v, f, object_id=object_id, label="bracket", vertex_colors=c)


def distractor(rng: np.random.Generator, object_id: int = 100) -> ObjectModel:
    """A random uniformly coloured sphere, capsule or cone (clutter, never a target)."""
    kind = rng.integers(3)
    if kind == 0:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.025, 0.04))
    elif kind == 1:
        mesh = trimesh.creation.capsule(height=rng.uniform(0.04, 0.08), radius=rng.uniform(0.015, 0.025))
    else:
        mesh = trimesh.creation.cone(radius=rng.uniform(0.03, 0.045), height=rng.uniform(0.05, 0.09))
    color = rng.integers(40, 230, size=3)
    v, f, c = _paint(mesh, lambda cc, n: np.tile(color, (len(cc), 1)), max_edge=0.02)
    return ObjectModel(v, f, object_id=object_id, label=f"distractor{object_id}", vertex_colors=c, n_points=256)


def table(size: float = 1.2, seed: int = 0, texture_px: int = 512) -> ObjectModel:
    """A square table top at z = 0 (normal +z) with a procedural wood-like texture."""
    rng = np.random.default_rng(seed)
    h = size / 2
    verts = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    y, x = np.mgrid[0:texture_px, 0:texture_px] / texture_px
    grain = np.sin((x * 40 + 3 * np.sin(y * 7)) * np.pi) * 0.5 + 0.5
    noise: np.ndarray = rng.random((texture_px // 8, texture_px // 8))
    noise = np.kron(noise, np.ones((8, 8)))
    tone = 0.55 + 0.25 * grain + 0.2 * noise
    tex = np.stack([170 * tone, 125 * tone, 80 * tone], -1).clip(0, 255).astype(np.uint8)
    return ObjectModel(verts, faces, object_id=0, label="table", uv=uv, texture=tex, n_points=64)


def demo_objects() -> list[ObjectModel]:
    """The three target objects of the bundled demo (ids 1, 2, 3)."""
    return [toolbox(1), mug(2), bracket(3)]
