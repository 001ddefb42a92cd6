"""Headless renderers of ObjectModels: RGB, metric depth, object coordinates, masks, instance ids.

Two backends with the same outputs: ``moderngl`` (OpenGL 3.3 through EGL, llvmpipe on a CPU) and
``torch`` (a pure PyTorch z-buffer rasteriser in ``raster_torch.py``).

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

import logging
from collections import OrderedDict
from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np

from ..errors import InputError, RendererUnavailable
from ..types import ObjectModel

log = logging.getLogger(__name__)

__all__ = ["RenderOutput", "Renderer", "ModernGLRenderer", "make_renderer", "render_views", "mesh_arrays"]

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

    def render(self, models: Sequence[ObjectModel], R: np.ndarray, t: np.ndarray, K: np.ndarray,
               width: int, height: int, *, ambient: float = 0.45, light_dir: np.ndarray | None = None,
               background: tuple[int, int, int] = (0, 0, 0)) -> RenderOutput: ...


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
    arr = MeshArrays(key, np.ascontiguousarray(v[f]), _corner_normals(v, f), color,
                     None if model.uv is None else np.ascontiguousarray(model.uv[f]), model.texture,
                     center, float(np.linalg.norm(v - center, axis=1).max()))
    _ARRAYS[key] = arr
    while len(_ARRAYS) > 64:
        _ARRAYS.popitem(last=False)
    return arr


def check_inputs(models: Sequence[ObjectModel], R, t, K, width: int, height: int, ambient: float,
                 light_dir) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Validated float64 R (V, M, 3, 3), t (V, M, 3), K (3, 3) and unit light direction (3,)."""
    M = len(models)
    if M == 0:
        raise InputError("render() needs at least one ObjectModel in `models`")
    R = np.ascontiguousarray(R, np.float64)
    t = np.ascontiguousarray(t, np.float64)
    if R.ndim != 4 or R.shape[1:] != (M, 3, 3) or t.shape != (R.shape[0], M, 3):
        raise InputError(f"poses must be R (V, M, 3, 3) and t (V, M, 3) for M={M} models, got R {R.shape} "
                         f"and t {t.shape}; for one model use render_views(renderer, model, R (V,3,3), t (V,3), ...)")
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


def finish(rgb: np.ndarray, depth: np.ndarray, xyz: np.ndarray, instance: np.ndarray,
           background: tuple[int, int, int]) -> RenderOutput:
    """Apply the background colour outside the mask (the backends leave depth/xyz zero there)."""
    mask = instance >= 0
    if tuple(background) != (0, 0, 0):
        rgb[~mask] = np.asarray(background, np.uint8)
    return RenderOutput(rgb, depth, xyz, mask, instance.astype(np.int32, copy=False))


_VERT = """
#version 330
uniform mat3 R; uniform vec3 t; uniform mat4 P;
in vec3 in_pos; in vec3 in_nrm; in vec3 in_col; in vec2 in_uv;
out vec3 v_obj; out vec3 v_cam; out vec3 v_nrm; out vec3 v_col; out vec2 v_uv;
void main() {
    v_cam = R * in_pos + t; v_obj = in_pos; v_nrm = R * in_nrm; v_col = in_col; v_uv = in_uv;
    gl_Position = P * vec4(v_cam, 1.0);
}
"""
_FRAG = """
#version 330
uniform vec3 light; uniform float ambient; uniform vec2 clip; uniform float inst;
uniform bool use_tex; uniform sampler2D tex;
in vec3 v_obj; in vec3 v_cam; in vec3 v_nrm; in vec3 v_col; in vec2 v_uv;
layout(location = 0) out vec4 o_rgb; layout(location = 1) out vec4 o_xyz;
layout(location = 2) out float o_z; layout(location = 3) out float o_inst;
void main() {
    vec3 n = normalize(v_nrm);
    if (dot(n, v_cam) > 0.0) n = -n;
    float shade = ambient + (1.0 - ambient) * max(dot(n, -light), 0.0);
    vec3 albedo = use_tex ? texture(tex, vec2(v_uv.x, 1.0 - v_uv.y)).rgb : v_col;
    o_rgb = vec4(min(albedo * shade, vec3(1.0)), 1.0);
    o_xyz = vec4(v_obj, 1.0);
    o_z = v_cam.z;
    o_inst = inst;
    gl_FragDepth = (v_cam.z - clip.x) / (clip.y - clip.x);
}
"""


def gl_projection(K: np.ndarray, width: int, height: int, near: float, far: float) -> np.ndarray:
    """(4, 4) clip matrix for OpenCV camera points such that pixel centre u (integer) lands on GL
    window x = u + 0.5, and image row v on framebuffer row v (the image is rendered y-flipped, so the
    framebuffer read back needs no flip)."""
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    return np.array([
        [2 * fx / width, 2 * s / width, 2 * (cx + 0.5) / width - 1, 0],
        [0, 2 * fy / height, 2 * (cy + 0.5) / height - 1, 0],
        [0, 0, (far + near) / (far - near), -2 * far * near / (far - near)],
        [0, 0, 1, 0]])


class ModernGLRenderer:
    """OpenGL 3.3 renderer through EGL (one pass, four render targets, no MSAA; meshes cached on the GPU)."""

    name = "moderngl"

    def __init__(self, max_cached_models: int = 32, max_cached_framebuffers: int = 4):
        self._ctx = None
        self._prog = None
        self._fbos: OrderedDict[tuple[int, int], tuple] = OrderedDict()
        self._meshes: OrderedDict[str, tuple] = OrderedDict()
        self._max_cached = max_cached_models
        self._max_fbos = max(1, int(max_cached_framebuffers))

    def _context(self):
        """Create the EGL context on first use; RendererUnavailable if it cannot start."""
        if self._ctx is None:
            _load_llvm_users_first()
            try:
                import moderngl
                ctx = moderngl.create_standalone_context(backend="egl", require=330)
            except Exception as e:  # noqa: BLE001 - any failure means EGL is unusable here
                raise RendererUnavailable(
                    f"the moderngl/EGL renderer cannot start ({type(e).__name__}: {e}); install the EGL and "
                    "Mesa drivers (apt-get install -y libegl1 libgl1-mesa-dri) and `pip install moderngl`, "
                    "or use the pure-PyTorch renderer: make_renderer('torch')") from e
            self._prog = ctx.program(vertex_shader=_VERT, fragment_shader=_FRAG)
            self._white = ctx.texture((1, 1), 3, data=bytes([255, 255, 255]))
            self._ctx = ctx
        return self._ctx

    def _fbo(self, width: int, height: int):
        """Framebuffer of one image size; the least recently used sizes beyond the limit are released."""
        key = (width, height)
        if key in self._fbos:
            self._fbos.move_to_end(key)
            return self._fbos[key][0]
        ctx = self._ctx
        att = [ctx.texture(key, 4, dtype="f1"), ctx.texture(key, 4, dtype="f4"),
               ctx.texture(key, 1, dtype="f4"), ctx.texture(key, 1, dtype="f4"), ctx.depth_renderbuffer(key)]
        self._fbos[key] = (ctx.framebuffer(color_attachments=att[:4], depth_attachment=att[4]), att)
        while len(self._fbos) > self._max_fbos:
            _, (old_fbo, old_att) = self._fbos.popitem(last=False)
            for obj in (old_fbo, *old_att):
                obj.release()
        return self._fbos[key][0]

    def _mesh(self, arrays: MeshArrays):
        """(vao, n_vertices, texture or None) uploaded once per model content."""
        if arrays.key in self._meshes:
            self._meshes.move_to_end(arrays.key)
            return self._meshes[arrays.key]
        F = len(arrays.pos)
        uv = arrays.uv if arrays.uv is not None else np.zeros((F, 3, 2), np.float32)
        data = np.concatenate([arrays.pos, arrays.normal, arrays.color, uv], axis=2).astype("f4")
        vbo = self._ctx.buffer(np.ascontiguousarray(data).tobytes())
        vao = self._ctx.vertex_array(self._prog, [(vbo, "3f 3f 3f 2f", "in_pos", "in_nrm", "in_col", "in_uv")])
        tex = None
        if arrays.texture is not None:
            h, w = arrays.texture.shape[:2]
            tex = self._ctx.texture((w, h), 3, data=np.ascontiguousarray(arrays.texture).tobytes(), alignment=1)
            tex.repeat_x = tex.repeat_y = True
        self._meshes[arrays.key] = (vao, vbo, tex, 3 * F)
        while len(self._meshes) > self._max_cached:
            _, (old_vao, old_vbo, old_tex, _) = self._meshes.popitem(last=False)
            for obj in (old_vao, old_vbo, old_tex):
                if obj is not None:
                    obj.release()
        return self._meshes[arrays.key]

    def render(self, models: Sequence[ObjectModel], R: np.ndarray, t: np.ndarray, K: np.ndarray,
               width: int, height: int, *, ambient: float = 0.45, light_dir: np.ndarray | None = None,
               background: tuple[int, int, int] = (0, 0, 0)) -> RenderOutput:
        """Render V views of M models (R (V, M, 3, 3), t (V, M, 3)); see the module docstring."""
        import moderngl
        R, t, K, light = check_inputs(models, R, t, K, width, height, ambient, light_dir)
        width, height = int(width), int(height)
        ctx = self._context()
        arrays = [mesh_arrays(m) for m in models]
        planes = clip_planes(arrays, R, t)
        V = R.shape[0]
        rgb = np.empty((V, height, width, 3), np.uint8)
        xyz = np.empty((V, height, width, 3), np.float32)
        depth = np.empty((V, height, width), np.float32)
        inst = np.empty((V, height, width), np.float32)
        with ctx:  # make this context current (several renderers may coexist)
            meshes = [self._mesh(a) for a in arrays]
            fbo, prog = self._fbo(width, height), self._prog
            prog["light"].value = tuple(light)
            prog["ambient"].value = float(ambient)
            prog["tex"].value = 0
            fbo.use()
            ctx.viewport = (0, 0, width, height)
            ctx.enable(moderngl.DEPTH_TEST)
            ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
            for v in range(V):
                near, far = planes[v]
                fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
                prog["P"].write(gl_projection(K, width, height, near, far).T.astype("f4").tobytes())
                prog["clip"].value = (float(near), float(far))
                for m, (vao, _, tex, n) in enumerate(meshes):
                    prog["R"].write(R[v, m].T.astype("f4").tobytes())
                    prog["t"].write(t[v, m].astype("f4").tobytes())
                    prog["inst"].value = float(m + 1)
                    prog["use_tex"].value = tex is not None
                    (tex or self._white).use(0)
                    vao.render(moderngl.TRIANGLES, vertices=n)
                for k, (arr, comp, dt) in enumerate(((rgb, 3, "f1"), (xyz, 3, "f4"), (depth, 1, "f4"),
                                                     (inst, 1, "f4"))):
                    fbo.read_into(arr[v], components=comp, attachment=k, dtype=dt)
        instance = inst.astype(np.int32)
        instance -= 1
        return finish(rgb, depth, xyz, instance, background)


_LOGGED: set[str] = set()


def _load_llvm_users_first() -> None:
    """Import triton (if installed) before Mesa's llvmpipe loads its LLVM into the process.

    triton ships its own LLVM; loading it *after* an EGL/llvmpipe context exists segfaults the
    process (measured here: `import triton` -> SIGSEGV). torch pulls triton in lazily through
    torch._dynamo, which timm, torchvision, ultralytics and torch.compile import, so a pipeline
    that renders templates first and runs a ViT second would crash. The other order is safe.
    """
    import importlib.util
    if importlib.util.find_spec("triton") is not None:
        try:
            import triton  # noqa: F401
        except Exception:  # noqa: BLE001 - a broken triton only matters to code that needs it
            pass


def make_renderer(backend: str = "auto") -> Renderer:
    """A renderer: "moderngl" (EGL, context created on first render), "torch", or "auto" (moderngl
    if its context starts here, else torch; the choice is logged once)."""
    if backend == "moderngl":
        return ModernGLRenderer()
    if backend == "torch":
        from .raster_torch import TorchRenderer
        return TorchRenderer()
    if backend != "auto":
        raise InputError(f"unknown renderer backend {backend!r}; use 'auto', 'moderngl' or 'torch'")
    r = ModernGLRenderer()
    try:
        r._context()
        chosen: Renderer = r
    except RendererUnavailable as e:
        from .raster_torch import TorchRenderer
        chosen = TorchRenderer()
        if chosen.name not in _LOGGED:
            log.warning("renderer: moderngl unavailable (%s); using the PyTorch rasteriser", e)
    if chosen.name not in _LOGGED:
        _LOGGED.add(chosen.name)
        log.info("renderer: using the %s backend", chosen.name)
    return chosen


def render_views(renderer: Renderer, model: ObjectModel, R: np.ndarray, t: np.ndarray, K: np.ndarray,
                 width: int, height: int, **kw) -> RenderOutput:
    """V poses of one model: R (V, 3, 3), t (V, 3) -> RenderOutput with V views."""
    from ..geometry.transforms import pose_batch
    R, t = pose_batch(R, t, "render_views poses")
    return renderer.render([model], R[:, None], t[:, None], K, width, height, **kw)
