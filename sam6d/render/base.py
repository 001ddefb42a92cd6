"""Headless renderers of ObjectModels: RGB, metric depth, object coordinates, masks, instance ids.

Two backends with the same outputs: ``moderngl`` (OpenGL 3.3 through EGL, llvmpipe on a CPU) and
``torch`` (a pure PyTorch z-buffer rasteriser in ``torch_backend.py``).

Conventions shared by both backends:

* OpenCV pinhole K; a pixel (u, v) is covered when its centre (integer u, v) is inside a triangle.
* Pose per (view, model): ``p_cam = R p_obj + t`` in metres. Depth is camera z (0 where empty).
* Shading: albedo x (ambient + (1 - ambient) max(0, n . -light_dir)), clamped to 255. ``light_dir``
  is the direction the light *travels*, in camera coordinates (default: a headlight slightly from
  above, (0, 0.3, 1)). Normals are smooth (angle-weighted) except at creases > 45 degrees, and are
  turned towards the camera, so open or inverted meshes are lit too.
* Albedo: texture (uv with v up, bilinear, repeat) if given, else vertex colours, else grey 200.
* Clipping planes per view come from the models' bounding spheres (near >= 0.1 mm); depth testing
  uses linear depth, so objects from millimetres to hundreds of metres render correctly.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..errors import InputError
from ..types import ObjectModel

DEFAULT_LIGHT = (0.0, 0.3, 1.0)
UNTEXTURED_GREY = 200
CREASE_COS = float(np.cos(np.radians(45.0)))
NEAR_FLOOR = 1e-4


@dataclass
class RenderOutput:
    """A batch of V views: rgb (V,H,W,3) uint8, depth (V,H,W) float32 m, xyz (V,H,W,3) float32
    object coordinates (m) of the visible model, mask (V,H,W) bool, instance (V,H,W) int32 index into
    the ``models`` list (-1 = empty)."""

    rgb: np.ndarray
    depth: np.ndarray
    xyz: np.ndarray
    mask: np.ndarray
    instance: np.ndarray


class Renderer(Protocol):
    name: str

    def render(
        self,
        models: Sequence[ObjectModel],
        R: np.ndarray,
        t: np.ndarray,
        K: np.ndarray,
        width: int,
        height: int,
        *,
        ambient: float = 0.45,
        light_dir: np.ndarray | None = None,
        background: tuple[int, int, int] = (0, 0, 0),
    ) -> RenderOutput: ...


@dataclass(frozen=True)
class MeshArrays:
    """Per-face-corner arrays of one model: pos/normal/color (F, 3, 3) float32 (object frame, colour
    in [0, 1]), uv (F, 3, 2) or None, texture (h, w, 3) uint8 or None, bounding sphere centre/radius."""

    key: str
    pos: np.ndarray
    normal: np.ndarray
    color: np.ndarray
    uv: np.ndarray | None
    texture: np.ndarray | None
    center: np.ndarray
    radius: float


_ARRAYS: OrderedDict[str, MeshArrays] = OrderedDict()


def _corner_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F, 3, 3) unit normals: angle-weighted vertex normals, face normals across creases > 45 deg."""
    tri = v[f].astype(np.float64)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    vn = np.zeros((len(v), 3))
    for k in range(3):
        e1, e2 = tri[:, (k + 1) % 3] - tri[:, k], tri[:, (k + 2) % 3] - tri[:, k]
        lens = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
        cos = np.einsum("fc,fc->f", e1, e2) / np.maximum(lens, 1e-300)
        np.add.at(vn, f[:, k], fn * np.arccos(np.clip(cos, -1, 1))[:, None])
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
    cn = vn[f]
    crease = np.einsum("fkc,fc->fk", cn, fn) < CREASE_COS
    cn[crease] = np.broadcast_to(fn[:, None], cn.shape)[crease]
    return cn.astype(np.float32)


def mesh_arrays(model: ObjectModel) -> MeshArrays:
    """Corner arrays of ``model`` (cached by content hash, 64 models at most)."""
    key = model.content_hash()
    if key in _ARRAYS:
        _ARRAYS.move_to_end(key)
        return _ARRAYS[key]
    v, f = model.vertices, model.faces
    if model.uv is not None:
        color = np.ones((len(f), 3, 3), np.float32)
    elif model.vertex_colors is not None:
        color = (model.vertex_colors.astype(np.float32) / 255.0)[f]
    else:
        color = np.full((len(f), 3, 3), UNTEXTURED_GREY / 255.0, np.float32)
    lo, hi = v.min(0).astype(np.float64), v.max(0).astype(np.float64)
    center = (lo + hi) / 2
    arr = MeshArrays(
        key,
        np.ascontiguousarray(v[f]),
        _corner_normals(v, f),
        color,
        None if model.uv is None else np.ascontiguousarray(model.uv[f]),
        model.texture,
        center,
        float(np.linalg.norm(v - center, axis=1).max()),
    )
    _ARRAYS[key] = arr
    while len(_ARRAYS) > 64:
        _ARRAYS.popitem(last=False)
    return arr


def check_inputs(
    models: Sequence[ObjectModel], R, t, K, width: int, height: int, ambient: float, light_dir
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Validated float64 R (V, M, 3, 3), t (V, M, 3), K (3, 3) and unit light direction (3,)."""
    M = len(models)
    if M == 0:
        raise InputError("render() needs at least one ObjectModel in `models`")
    R = np.ascontiguousarray(R, np.float64)
    t = np.ascontiguousarray(t, np.float64)
    if R.ndim != 4 or R.shape[1:] != (M, 3, 3) or t.shape != (R.shape[0], M, 3):
        raise InputError(
            f"poses must be R (V, M, 3, 3) and t (V, M, 3) for M={M} models, got R {R.shape} "
            f"and t {t.shape}; for one model use render_views(renderer, model, R (V,3,3), t (V,3), ...)"
        )
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"K must be a (3, 3) pinhole matrix with fx, fy > 0, got {K.tolist()}")
    if int(width) < 1 or int(height) < 1:
        raise InputError(f"image size must be positive, got width={width}, height={height}")
    if not 0.0 <= ambient <= 1.0:
        raise InputError(f"ambient must be in [0, 1], got {ambient}")
    light = np.asarray(DEFAULT_LIGHT if light_dir is None else light_dir, np.float64).reshape(3)
    if not np.linalg.norm(light) > 0:
        raise InputError("light_dir must be a non-zero 3-vector (direction the light travels, camera frame)")
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise InputError("poses contain NaN or infinite values")
    return R, t, K, light / np.linalg.norm(light)


def clip_planes(arrays: Sequence[MeshArrays], R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(V, 2) near/far planes (m) per view from the models' bounding spheres."""
    c = np.stack([a.center for a in arrays])
    r = np.array([a.radius for a in arrays])
    cz = np.einsum("vmj,mj->vm", R[:, :, 2, :], c) + t[:, :, 2]
    near = np.maximum((cz - r).min(1) * 0.999, NEAR_FLOOR)
    far = (cz + r).max(1) * 1.001 + NEAR_FLOOR
    bad = far <= near * 1.01
    far[bad] = near[bad] * 2.0
    return np.stack([near, far], 1)


def finish(
    rgb: np.ndarray, depth: np.ndarray, xyz: np.ndarray, instance: np.ndarray, background: tuple[int, int, int]
) -> RenderOutput:
    """Apply the background colour outside the mask (the backends leave depth/xyz zero there)."""
    mask = instance >= 0
    if tuple(background) != (0, 0, 0):
        rgb[~mask] = np.asarray(background, np.uint8)
    return RenderOutput(rgb, depth, xyz, mask, instance.astype(np.int32, copy=False))


def render_views(
    renderer: Renderer, model: ObjectModel, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int, **kw
) -> RenderOutput:
    """V poses of one model: R (V, 3, 3), t (V, 3) -> RenderOutput with V views."""
    from ..geometry.transforms import pose_batch

    R, t = pose_batch(R, t, "render_views poses")
    return renderer.render([model], R[:, None], t[:, None], K, width, height, **kw)


def render_crops(
    renderer: Renderer, model: ObjectModel, R: np.ndarray, t: np.ndarray, Ks: np.ndarray, size: int, **kw
) -> tuple[np.ndarray, np.ndarray]:
    """V square crops of one model, each with its own intrinsics: R (V, 3, 3), t (V, 3) m, Ks
    (V, 3, 3) -> depth (V, S, S) float32 m (0 = empty), rgb (V, S, S, 3) uint8. A renderer with
    its own ``render_crops`` (moderngl: all crops in one framebuffer) draws them; any other one
    renders them one view at a time."""
    own = getattr(renderer, "render_crops", None)
    if own is not None:
        return own(model, R, t, Ks, size, **kw)
    R = np.asarray(R, np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, np.float64).reshape(-1, 3)
    S = int(size)
    depth = np.zeros((len(R), S, S), np.float32)
    rgb = np.zeros((len(R), S, S, 3), np.uint8)
    for v in range(len(R)):
        out = renderer.render([model], R[v][None, None], t[v][None, None], Ks[v], S, S, **kw)
        depth[v], rgb[v] = out.depth[0], out.rgb[0]
    return depth, rgb
