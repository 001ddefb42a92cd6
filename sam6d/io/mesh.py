"""Mesh files (.ply/.obj/.stl/.glb/...) <-> ObjectModel, via trimesh.

Units are converted once, here: ``units="mm"`` divides by 1000, ``units="m"`` keeps the values.
Appearance: vertex colours (ColorVisuals, face colours averaged to vertices) or a texture
(TextureVisuals uv + material image). ``uv`` follows trimesh/OpenGL: u right, v **up**, so texel
row = (1 - v) * (h - 1). A material whose image failed to load falls back to its main colour.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import cast

import numpy as np

from ..errors import InputError, MeshError
from ..types import ObjectModel
from .atomic import atomic_write_bytes
from .images import as_rgb_uint8

__all__ = ["load_mesh", "save_mesh_ply", "units_divisor"]

_CONVERT_HINT = "convert it to .ply/.obj/.glb (e.g. with MeshLab or Blender)"


def units_divisor(units: str) -> float:
    """What to divide file coordinates by to get metres: "mm" -> 1000, "m" -> 1."""
    u = str(units).strip().lower()
    if u == "mm":
        return 1000.0
    if u == "m":
        return 1.0
    raise InputError(f'units={units!r} is not supported; pass units="mm" (BOP/SAM-6D models) or units="m"')


def _mtl_maps(obj_path: Path) -> dict[str, str]:
    """material name -> map_Kd path, from the .mtl files an .obj references."""
    maps: dict[str, str] = {}
    try:
        lines = obj_path.read_text(errors="replace").splitlines()
    except OSError:
        return maps
    for line in lines:
        if not line.startswith("mtllib"):
            continue
        mtl = obj_path.parent / line[6:].strip().replace("\\", "/")
        if not mtl.is_file():
            mtl = obj_path.parent / Path(line[6:].strip().replace("\\", "/")).name
        if not mtl.is_file():
            continue
        name = None
        for m in mtl.read_text(errors="replace").splitlines():
            m = m.strip()
            if m.startswith("newmtl"):
                name = m[6:].strip()
            elif re.match(r"map_Kd\s", m) and name is not None:
                maps[name] = m.split()[-1]  # options such as "-s 1 1 1" come before the file
    return maps


def _material_image(mat):
    """The colour image of a SimpleMaterial (``image``) or PBRMaterial (``baseColorTexture``)."""
    if mat is None:
        return None
    img = getattr(mat, "image", None)
    return img if img is not None else getattr(mat, "baseColorTexture", None)


def _resolve_texture(geom, obj_path: Path, maps: dict[str, str]) -> None:
    """Load a missing map_Kd image from a path relative to the .obj, or from the .obj's folder."""
    from PIL import Image

    mat = getattr(geom.visual, "material", None)
    if mat is None or _material_image(mat) is not None or not hasattr(mat, "image"):
        return
    ref = maps.get(getattr(mat, "name", None) or "")
    if ref is None and len(maps) == 1:
        ref = next(iter(maps.values()))
    if ref is None:
        return
    ref = ref.replace("\\", "/")
    for cand in (obj_path.parent / ref, obj_path.parent / Path(ref).name):
        if cand.is_file():
            try:
                img = Image.open(cand)
                img.load()
            except OSError:
                continue
            mat.image = img
            return


def _main_color(mat) -> np.ndarray:
    c = getattr(mat, "main_color", None) if mat is not None else None
    return np.array([128, 128, 128], np.uint8) if c is None else np.asarray(c, np.uint8)[:3]


def _fill_missing_images(geoms: list) -> None:
    """Materials without an image get their main colour: as a solid texture when another part of
    the mesh is textured (so the merged atlas is right), else as vertex colours."""
    import trimesh
    from PIL import Image

    tex = [g for g in geoms if isinstance(g.visual, trimesh.visual.TextureVisuals)]
    has_image = [_material_image(g.visual.material) is not None and g.visual.uv is not None for g in tex]
    for g, ok in zip(tex, has_image):
        if ok:
            continue
        color = _main_color(g.visual.material)
        if any(has_image):
            solid = Image.new("RGB", (8, 8), tuple(int(c) for c in color))  # 8 px: packing pads
            mat = trimesh.visual.material.SimpleMaterial(image=solid)
            g.visual = trimesh.visual.TextureVisuals(uv=np.full((len(g.vertices), 2), 0.5), material=mat)
        else:
            rgba = np.tile(np.append(color, 255), (len(g.vertices), 1))
            g.visual = trimesh.visual.ColorVisuals(g, vertex_colors=rgba)


def _load_trimesh(path: Path):
    """Read with trimesh, fix unresolved .obj textures, merge a scene into one Trimesh."""
    import trimesh

    quiet = logging.getLogger("trimesh")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)  # our one-line error replaces trimesh's own log noise
    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as e:  # trimesh raises many exception types for bad files
        raise MeshError(
            f"cannot read mesh '{path}': the file is truncated or corrupt ({type(e).__name__}: {e}); "
            f"export it again as a valid {path.suffix or 'mesh'} file, or {_CONVERT_HINT}"
        ) from e
    finally:
        quiet.setLevel(level)
    geoms = list(loaded.geometry.values()) if isinstance(loaded, trimesh.Scene) else [loaded]
    if path.suffix.lower() == ".obj":
        maps = _mtl_maps(path)
        for g in geoms:
            if isinstance(g, trimesh.Trimesh) and isinstance(g.visual, trimesh.visual.TextureVisuals):
                _resolve_texture(g, path, maps)
    meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh) and len(g.faces) > 0]
    if not meshes:
        kind = "a point cloud" if any(len(getattr(g, "vertices", [])) for g in geoms) else "empty"
        raise MeshError(
            f"mesh '{path}' has no triangle faces ({kind}); sam6d needs a surface mesh: "
            "reconstruct one (e.g. Poisson reconstruction in MeshLab/Open3D) and save it as .ply"
        )
    _fill_missing_images(meshes)
    if isinstance(loaded, trimesh.Scene):
        if len(meshes) < len(geoms):  # drop point clouds / paths before merging
            for name in [k for k, g in loaded.geometry.items() if all(g is not m for m in meshes)]:
                loaded.delete_geometry(name)
        mesh = loaded.to_mesh() if hasattr(loaded, "to_mesh") else loaded.dump(concatenate=True)
    else:
        mesh = loaded
    return mesh


def _appearance(mesh) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """(vertex_colors (V,3) uint8 | None, uv (V,2) | None, texture (h,w,3) uint8 | None)."""
    import trimesh

    vis = mesh.visual
    if isinstance(vis, trimesh.visual.TextureVisuals):
        mat = vis.material
        img = _material_image(mat)
        uv = vis.uv
        if img is not None and uv is not None and len(uv) == len(mesh.vertices):
            if img.mode in ("P", "PA", "L", "LA", "RGBA", "RGB", "CMYK", "YCbCr", "1"):
                tex = np.asarray(img.convert("RGB"))
            else:  # 16-bit / float images
                tex = as_rgb_uint8(np.asarray(img), name="texture")
            return None, np.asarray(uv, np.float32), tex
        color = getattr(mat, "main_color", None) if mat is not None else None
        if color is None:
            return None, None, None
        return np.tile(np.asarray(color, np.uint8)[:3], (len(mesh.vertices), 1)), None, None
    if isinstance(vis, trimesh.visual.ColorVisuals) and vis.kind in ("vertex", "face"):
        return np.asarray(vis.vertex_colors)[:, :3].astype(np.uint8), None, None
    return None, None, None


def load_mesh(
    path: str | Path,
    units: str = "mm",
    object_id: int = 1,
    label: str | None = None,
    n_points: int = 2048,
    seed: int = 0,
) -> ObjectModel:
    """Load a mesh file as an ObjectModel in metres.

    ``units`` is the unit of the file ("mm" or "m"). Colours come from vertex colours or a texture;
    scenes (.glb, multi-material .obj) are merged into one mesh. ``label`` defaults to the file stem.
    """
    divisor = units_divisor(units)
    p = Path(path)
    if not p.is_file():
        raise MeshError(f"mesh file not found: '{p}'; check the path (e.g. obj_000005.ply)")
    mesh = _load_trimesh(p)
    colors, uv, tex = _appearance(mesh)
    vertices = np.asarray(mesh.vertices, dtype=np.float64) / divisor
    return ObjectModel(
        vertices=vertices,
        faces=np.asarray(mesh.faces),
        object_id=int(object_id),
        label=label if label is not None else p.stem,
        vertex_colors=colors,
        uv=uv,
        texture=tex,
        n_points=n_points,
        seed=seed,
    )


def _bake_texture(uv: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """Nearest texel colour at each vertex uv (wrapping), (V, 3) uint8."""
    h, w = texture.shape[:2]
    u = np.mod(uv[:, 0], 1.0)
    v = np.mod(uv[:, 1], 1.0)
    col = np.clip(np.round(u * (w - 1)).astype(np.int64), 0, w - 1)
    row = np.clip(np.round((1.0 - v) * (h - 1)).astype(np.int64), 0, h - 1)
    return texture[row, col, :3]


def save_mesh_ply(path: str | Path, model: ObjectModel, units: str = "mm", ascii: bool = False) -> Path:
    """Write ``model`` as PLY in ``units`` ("mm" for BOP/SAM-6D models), atomic.

    Vertex colours are kept; a texture is baked to per-vertex colours (nearest texel).
    """
    import trimesh

    divisor = units_divisor(units)
    colors = model.vertex_colors
    if colors is None and model.texture is not None:
        assert model.uv is not None  # ObjectModel keeps uv and texture together
        colors = _bake_texture(model.uv, model.texture)
    mesh = trimesh.Trimesh(
        vertices=model.vertices.astype(np.float64) * divisor, faces=model.faces, vertex_colors=colors, process=False
    )
    data = mesh.export(file_type="ply", encoding="ascii" if ascii else "binary")
    return atomic_write_bytes(path, data if isinstance(data, bytes) else cast(str, data).encode())  # ply: no dict
