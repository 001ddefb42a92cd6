"""The moderngl backend: OpenGL 3.3 through EGL (llvmpipe on a CPU); conventions in ``base.py``."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import InputError, RendererUnavailable
from ..types import ObjectModel
from .base import MeshArrays, RenderOutput, check_inputs, clip_planes, finish, mesh_arrays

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
    return np.array(
        [
            [2 * fx / width, 2 * s / width, 2 * (cx + 0.5) / width - 1, 0],
            [0, 2 * fy / height, 2 * (cy + 0.5) / height - 1, 0],
            [0, 0, (far + near) / (far - near), -2 * far * near / (far - near)],
            [0, 0, 1, 0],
        ]
    )


class ModernGLRenderer:
    """OpenGL 3.3 renderer through EGL (one pass, four render targets, no MSAA; meshes cached on the GPU)."""

    name = "moderngl"

    def __init__(self, max_cached_models: int = 32, max_cached_framebuffers: int = 4):
        self._ctx: Any = None  # moderngl.Context and Program, created on first use
        self._prog: Any = None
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
                    "or use the pure-PyTorch renderer: make_renderer('torch')"
                ) from e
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
        att = [
            ctx.texture(key, 4, dtype="f1"),
            ctx.texture(key, 4, dtype="f4"),
            ctx.texture(key, 1, dtype="f4"),
            ctx.texture(key, 1, dtype="f4"),
            ctx.depth_renderbuffer(key),
        ]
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

    def _start(self, width: int, height: int, light: np.ndarray, ambient: float):
        """(framebuffer, program) of this image size, made current with the lighting set, the whole
        framebuffer as viewport, depth test on, no culling or blending (inside ``with ctx``)."""
        import moderngl

        ctx, fbo, prog = self._ctx, self._fbo(width, height), self._prog
        prog["light"].value = tuple(light)
        prog["ambient"].value = float(ambient)
        prog["tex"].value = 0
        fbo.use()
        ctx.viewport = (0, 0, width, height)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
        return fbo, prog

    @staticmethod
    def _project(prog, K: np.ndarray, width: int, height: int, near: float, far: float) -> None:
        """Set the projection of one view (intrinsics K of a width x height image) and its clip range."""
        prog["P"].write(gl_projection(K, width, height, near, far).T.astype("f4").tobytes())
        prog["clip"].value = (float(near), float(far))

    def _draw(self, prog, mesh, R: np.ndarray, t: np.ndarray, instance: int) -> None:
        """Draw one uploaded mesh (``_mesh``'s tuple) at pose R (3, 3), t (3,) as instance ``instance``."""
        import moderngl

        vao, _, tex, n = mesh
        prog["R"].write(R.T.astype("f4").tobytes())
        prog["t"].write(t.astype("f4").tobytes())
        prog["inst"].value = float(instance)
        prog["use_tex"].value = tex is not None
        (tex or self._white).use(0)
        vao.render(moderngl.TRIANGLES, vertices=n)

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
    ) -> RenderOutput:
        """Render V views of M models (R (V, M, 3, 3), t (V, M, 3)); see the module docstring."""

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
        targets: tuple[tuple[np.ndarray, int, str], ...] = (
            (rgb, 3, "f1"),
            (xyz, 3, "f4"),
            (depth, 1, "f4"),
            (inst, 1, "f4"),
        )
        with ctx:  # make this context current (several renderers may coexist)
            meshes = [self._mesh(a) for a in arrays]
            fbo, prog = self._start(width, height, light, ambient)
            for v in range(V):
                near, far = planes[v]
                fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
                self._project(prog, K, width, height, near, far)
                for m, mesh in enumerate(meshes):
                    self._draw(prog, mesh, R[v, m], t[v, m], m + 1)
                for k, (arr, comp, dt) in enumerate(targets):
                    fbo.read_into(arr[v], components=comp, attachment=k, dtype=dt)
        instance = inst.astype(np.int32)
        instance -= 1
        return finish(rgb, depth, xyz, instance, background)

    def render_crops(
        self,
        model: ObjectModel,
        R: np.ndarray,
        t: np.ndarray,
        Ks: np.ndarray,
        size: int,
        *,
        ambient: float = 0.45,
        light_dir: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """``render.base.render_crops`` (shapes and units there), drawn as tiles of one framebuffer
        and read back once: for small crops the per-view draw and read-back calls of ``render``
        dominate."""

        R = np.asarray(R, np.float64).reshape(-1, 3, 3)
        t = np.asarray(t, np.float64).reshape(-1, 3)
        Ks = np.asarray(Ks, np.float64).reshape(-1, 3, 3)
        V, S = len(R), int(size)
        if V == 0:
            return np.zeros((0, S, S), np.float32), np.zeros((0, S, S, 3), np.uint8)
        if Ks.shape[0] != V or not ((Ks[:, 0, 0] > 0) & (Ks[:, 1, 1] > 0)).all():
            raise InputError(f"render_crops needs one (3, 3) pinhole K with fx, fy > 0 per pose; got Ks {Ks.shape}")
        R4, t4, _, light = check_inputs([model], R[:, None], t[:, None], Ks[0], S, S, ambient, light_dir)
        ctx = self._context()
        arrays = mesh_arrays(model)
        planes = clip_planes([arrays], R4, t4)
        cols = rows = max(1, _ATLAS_PX // S)  # one atlas size per crop size (framebuffers are cached by size)
        per_pass = cols * rows
        depth = np.zeros((V, S, S), np.float32)
        rgb = np.zeros((V, S, S, 3), np.uint8)
        with ctx:
            mesh = self._mesh(arrays)
            fbo, prog = self._start(cols * S, rows * S, light, ambient)
            for v0 in range(0, V, per_pass):
                m = min(V - v0, per_pass)
                used_c, used_r = min(m, cols), -(-m // cols)
                used = (0, 0, used_c * S, used_r * S)  # only the tiles drawn are cleared and read back
                fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=used)
                for k in range(m):
                    v = v0 + k
                    ctx.viewport = ((k % cols) * S, (k // cols) * S, S, S)
                    self._project(prog, Ks[v], S, S, *planes[v])
                    self._draw(prog, mesh, R4[v, 0], t4[v, 0], 1)
                atlas_rgb = np.empty((used_r * S, used_c * S, 3), np.uint8)
                atlas_z = np.empty((used_r * S, used_c * S), np.float32)
                fbo.read_into(atlas_rgb, viewport=used, components=3, attachment=0, dtype="f1")
                fbo.read_into(atlas_z, viewport=used, components=1, attachment=2, dtype="f4")
                tiles_z = atlas_z.reshape(used_r, S, used_c, S).transpose(0, 2, 1, 3).reshape(-1, S, S)
                tiles_rgb = atlas_rgb.reshape(used_r, S, used_c, S, 3).transpose(0, 2, 1, 3, 4).reshape(-1, S, S, 3)
                depth[v0 : v0 + m] = tiles_z[:m]
                rgb[v0 : v0 + m] = tiles_rgb[:m]
        return depth, rgb


_ATLAS_PX = 1024  # side of the tile atlas render_crops draws into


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
