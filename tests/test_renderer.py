"""Renderers: exact depth and pixel coverage, xyz consistency, occlusion, colour, backend agreement."""

import numpy as np
import pytest
import torch
import trimesh

from sam6d.errors import InputError, RendererUnavailable
from sam6d.render import make_renderer, render_views
from sam6d.types import ObjectModel

torch.set_num_threads(1)


def _moderngl():
    r = make_renderer("moderngl")
    try:
        r._context()
    except RendererUnavailable as e:
        pytest.skip(f"moderngl/EGL not available here: {e}")
    return r


@pytest.fixture(params=["moderngl", "torch"])
def renderer(request):
    return _moderngl() if request.param == "moderngl" else make_renderer("torch")


def quad(half: float, **kw) -> ObjectModel:
    """Square of side 2*half in the object z = 0 plane; uv with v up (top-left corner = uv (0, 1))."""
    v = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], np.float32)
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)
    if "texture" in kw:
        kw["uv"] = uv
    return ObjectModel(v, np.array([[0, 1, 2], [0, 2, 3]]), n_points=64, **kw)


def K_of(f=100.0, cx=32.0, cy=32.0):
    return np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def test_plane_depth_exact(renderer):
    out = render_views(renderer, quad(5.0), np.eye(3)[None], np.array([[0, 0, 1.0]]), K_of(), 64, 48)
    assert out.mask.all() and (out.instance == 0).all()
    assert np.array_equal(out.depth, np.ones((1, 48, 64), np.float32))
    assert out.rgb.dtype == np.uint8 and out.xyz.dtype == np.float32 and out.depth.dtype == np.float32


def test_tilted_plane_analytic_depth(renderer):
    R, t, K = rot_x(np.radians(35)), np.array([0.02, -0.01, 0.8]), K_of(90.0, 31.3, 30.6)
    out = render_views(renderer, quad(3.0), R[None], t[None], K, 64, 64)
    n = R[:, 2]
    u, v = np.meshgrid(np.arange(64), np.arange(64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    z = (n @ t) / (rays @ n)
    assert out.mask.all()
    assert np.abs(out.depth[0] - z).max() < 2e-6


def test_xyz_matches_backprojected_depth(renderer):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    model = ObjectModel(mesh.vertices + [0.01, 0.0, -0.02], mesh.faces, n_points=64)
    R, t, K = rot_x(0.7) @ rot_x(0.2).T, np.array([0.01, 0.02, 0.3]), K_of(150.0, 40.2, 33.7)
    out = render_views(renderer, model, R[None], t[None], K, 80, 72)
    m = out.mask[0]
    assert 1500 < m.sum() < 3000
    v, u = np.nonzero(m)
    z = out.depth[0][m].astype(np.float64)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    obj = (cam - t) @ R
    assert np.abs(obj - out.xyz[0][m]).max() < 1e-4
    assert np.abs(np.linalg.norm(out.xyz[0][m] - [0.01, 0, -0.02], axis=1) - 0.05).max() < 2e-3
    assert (out.depth[0][~m] == 0).all() and (out.xyz[0][~m] == 0).all() and (out.instance[0][~m] == -1).all()


@pytest.mark.parametrize("cx,cy", [(32.0, 32.0), (31.5, 30.25), (27.9, 33.6)])
def test_pixel_centre_convention(renderer, cx, cy):
    """A square whose corners project to the pixel boundaries u = 9.5 / 19.5, v = 29.5 / 39.5 covers
    exactly columns 10..19 and rows 30..39, whatever the principal point."""
    f = 100.0
    X0, X1, Y0, Y1 = (9.5 - cx) / f, (19.5 - cx) / f, (29.5 - cy) / f, (39.5 - cy) / f
    v = np.array([[X0, Y0, 0], [X1, Y0, 0], [X1, Y1, 0], [X0, Y1, 0]], np.float32)
    model = ObjectModel(v, np.array([[0, 1, 2], [0, 2, 3]]), n_points=16)
    out = render_views(renderer, model, np.eye(3)[None], np.array([[0, 0, 1.0]]), K_of(f, cx, cy), 64, 64)
    expected = np.zeros((64, 64), bool)
    expected[30:40, 10:20] = True
    assert np.array_equal(out.mask[0], expected)
    # the same square 2 m away and twice as large covers the same pixels
    big = ObjectModel(v * 2, model.faces, n_points=16)
    out2 = render_views(renderer, big, np.eye(3)[None], np.array([[0, 0, 2.0]]), K_of(f, cx, cy), 64, 64)
    assert np.array_equal(out2.mask[0], expected)


def test_two_model_occlusion(renderer):
    back = quad(2.0, label="wall")
    box = ObjectModel(
        trimesh.creation.box((0.1, 0.1, 0.1)).vertices,
        trimesh.creation.box((0.1, 0.1, 0.1)).faces,
        n_points=64,
        label="box",
    )
    K, W, H = K_of(100.0, 31.5, 31.5), 64, 64
    R = np.stack([np.eye(3), rot_x(0.3)])[None]
    t = np.array([[[0, 0, 2.0], [0.0, 0.0, 1.0]]])
    out = renderer.render([back, box], R, t, K, W, H)
    inst = out.instance[0]
    assert out.mask[0].all() and set(np.unique(inst)) == {0, 1}
    assert inst[31, 31] == 1 and inst[0, 0] == 0 and inst[63, 63] == 0
    assert 100 <= (inst == 1).sum() <= 140
    assert np.all(out.depth[0][inst == 1] < 1.1) and np.allclose(out.depth[0][inst == 0], 2.0)
    # box coordinates are in the box's own frame, wall coordinates in the wall's
    assert np.abs(out.xyz[0][inst == 1]).max() <= 0.0501
    assert np.allclose(out.xyz[0][inst == 0][:, 2], 0.0, atol=1e-6)
    swapped = renderer.render([box, back], R[:, ::-1], t[:, ::-1], K, W, H)
    assert np.array_equal(swapped.instance[0], 1 - inst)


def test_vertex_colour_texture_and_lighting(renderer):
    K, eye, t = K_of(100.0, 31.5, 31.5), np.eye(3)[None], np.array([[0, 0, 1.0]])
    red = quad(0.1, vertex_colors=np.tile([[255, 0, 0]], (4, 1)).astype(np.uint8))
    lit = render_views(renderer, red, eye, t, K, 64, 64, light_dir=np.array([0, 0, 1.0]), background=(0, 0, 255))
    assert np.array_equal(lit.rgb[0, 32, 32], [255, 0, 0]) and np.array_equal(lit.rgb[0, 0, 0], [0, 0, 255])
    side = render_views(renderer, red, eye, t, K, 64, 64, light_dir=np.array([1.0, 0, 0]), ambient=0.45)
    assert abs(int(side.rgb[0, 32, 32, 0]) - 115) <= 1 and side.rgb[0, 32, 32, 1] == 0
    grey = render_views(renderer, quad(0.1), eye, t, K, 64, 64, light_dir=np.array([0, 0, 1.0]))
    assert np.array_equal(grey.rgb[0, 32, 32], [200, 200, 200])
    tex = np.zeros((16, 16, 3), np.uint8)
    tex[:8, :8], tex[:8, 8:], tex[8:, :8], tex[8:, 8:] = [255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0]
    out = render_views(renderer, quad(0.1, texture=tex), eye, t, K, 64, 64, light_dir=np.array([0, 0, 1.0]))
    # image top-left shows the texture's top-left quadrant, and so on
    for (r, c), colour in {
        (25, 25): [255, 0, 0],
        (25, 38): [0, 255, 0],
        (38, 25): [0, 0, 255],
        (38, 38): [255, 255, 0],
    }.items():
        assert np.abs(out.rgb[0, r, c].astype(int) - colour).max() <= 2


def test_backends_agree():
    gl, th = _moderngl(), make_renderer("torch")
    mesh = trimesh.creation.capsule(height=0.06, radius=0.03, count=[24, 24])
    obj = ObjectModel(mesh.vertices, mesh.faces, n_points=64)
    floor = ObjectModel(
        np.array([[-3, 0, -3], [3, 0, -3], [3, 0, 3], [-3, 0, 3]], np.float32),
        np.array([[0, 1, 2], [0, 2, 3]]),
        n_points=16,
    )  # plane through the camera: near clipping
    rng = np.random.default_rng(0)
    V = 4
    R = np.stack([[rot_x(a), np.eye(3)] for a in rng.uniform(0, np.pi, V)])
    t = np.stack([[[rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.3], [0, 0.04, 0.0]] for _ in range(V)])
    K = K_of(180.0, 63.3, 62.8)
    a = gl.render([obj, floor], R, t, K, 128, 128)
    b = th.render([obj, floor], R, t, K, 128, 128)
    assert (a.instance == b.instance).mean() > 0.995
    assert (a.mask == b.mask).mean() > 0.995 and a.mask.mean() > 0.3
    both = a.mask & b.mask
    err = np.abs(a.depth - b.depth)[both]
    assert np.mean(err < 1e-4) > 0.995 and np.median(err) < 1e-6
    assert np.mean(np.abs(a.xyz - b.xyz).max(-1)[both] < 1e-4) > 0.995
    assert np.mean(np.abs(a.rgb.astype(int) - b.rgb)[both].max(-1) <= 2) > 0.99


def test_bad_inputs_and_auto():
    r = make_renderer("torch")
    with pytest.raises(InputError, match="R \\(V, M, 3, 3\\)"):
        r.render([quad(1.0)], np.eye(3)[None], np.zeros((1, 3)), K_of(), 8, 8)
    with pytest.raises(InputError, match="K must be"):
        render_views(r, quad(1.0), np.eye(3)[None], np.zeros((1, 3)), np.eye(3) * 0, 8, 8)
    with pytest.raises(InputError, match="backend"):
        make_renderer("vulkan")
    assert make_renderer("auto").name in ("moderngl", "torch")
    # object behind the camera: empty output, no error
    out = render_views(r, quad(0.1), np.eye(3)[None], np.array([[0, 0, -1.0]]), K_of(), 16, 16)
    assert not out.mask.any() and (out.instance == -1).all()


def test_flat_faces_shade_uniformly(renderer):
    """Cube faces meet at 90 degrees (> the 45 degree crease): each face is shaded flat."""
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    cube = ObjectModel(box.vertices, box.faces, n_points=64)
    R = rot_x(0.5)
    out = render_views(
        renderer,
        cube,
        R[None],
        np.array([[0, 0, 0.6]]),
        K_of(150.0, 31.5, 31.5),
        64,
        64,
        light_dir=np.array([0.3, 0.5, 1.0]),
    )
    assert out.mask[0].sum() > 400
    shades = np.unique(out.rgb[0][out.mask[0]][:, 0])
    assert len(shades) == 2 and shades.min() > 90  # two visible faces, each one uniform grey


def test_auto_falls_back_to_torch_without_egl(monkeypatch):
    import moderngl

    def broken(*args, **kwargs):
        raise RuntimeError("eglGetDisplay failed")

    monkeypatch.setattr(moderngl, "create_standalone_context", broken)
    r = make_renderer("moderngl")
    with pytest.raises(RendererUnavailable, match="libegl1 libgl1-mesa-dri.*torch"):
        render_views(r, quad(0.1), np.eye(3)[None], np.array([[0, 0, 1.0]]), K_of(), 8, 8)
    assert make_renderer("auto").name == "torch"


def test_framebuffer_cache_is_bounded():
    """Crops of ever-changing sizes (VSD) keep at most max_cached_framebuffers framebuffers alive."""
    r = _moderngl()
    r._max_fbos = 3
    first = None
    for k, size in enumerate(range(8, 20)):
        out = render_views(
            r, quad(5.0), np.eye(3)[None], np.array([[0, 0, 1.0]]), K_of(100.0, 4.0, 4.0), size, size + 1
        )
        assert out.mask.shape == (1, size + 1, size) and out.mask.all()
        if k == 0:
            first = r._fbos[(size, size + 1)][0]
        assert len(r._fbos) <= 3
    assert list(r._fbos) == [(17, 18), (18, 19), (19, 20)]
    assert type(first.mglo).__name__ == "InvalidObject"  # dropped framebuffers are released
    out = render_views(r, quad(5.0), np.eye(3)[None], np.array([[0, 0, 1.0]]), K_of(100.0, 4.0, 4.0), 8, 9)
    assert out.mask.all() and list(r._fbos)[-1] == (8, 9) and len(r._fbos) == 3


def test_content_hash_is_memoised():
    m = quad(1.0)
    h = m.content_hash()
    assert m._content_hash == h and m.content_hash() is h
    assert quad(1.0).content_hash() == h and quad(2.0).content_hash() != h
    assert "_content_hash" not in repr(m)


@pytest.mark.parametrize("scale", [0.05, 1.0, 300.0])
def test_scale_invariance(renderer, scale):
    """A 1 cm object 2 cm away ... a 60 m object 120 m away: same mask, depth and xyz scaled."""
    mesh = trimesh.creation.capsule(height=0.1, radius=0.05, count=[12, 12])
    R, t, K = rot_x(1.1), np.array([0.01, -0.02, 0.4]), K_of(120.0, 31.5, 31.5)
    ref = render_views(renderer, ObjectModel(mesh.vertices, mesh.faces, n_points=16), R[None], t[None], K, 64, 64)
    out = render_views(
        renderer, ObjectModel(mesh.vertices * scale, mesh.faces, n_points=16), R[None], t[None] * scale, K, 64, 64
    )
    assert (out.mask == ref.mask).mean() > 0.998 and ref.mask.sum() > 500
    both = out.mask & ref.mask
    assert np.abs(out.depth[both] / scale - ref.depth[both]).max() < 1e-5
    assert np.abs(out.xyz[both] / scale - ref.xyz[both]).max() < 1e-5


def test_rendering_first_then_importing_triton_does_not_crash():
    """triton's LLVM loaded after Mesa's llvmpipe segfaulted the process (timm/torchvision import it)."""
    import subprocess
    import sys

    code = (
        "from sam6d.render import make_renderer\n"
        "r = make_renderer('auto'); r.name\n"
        "import torch._dynamo\n"
        "import importlib.util\n"
        "if importlib.util.find_spec('triton'): import triton\n"
        "print('alive')\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "alive" in res.stdout, res.stderr[-2000:]


def test_verification_renders_a_clustered_mesh_that_looks_the_same():
    """An 82k-face sphere drawn by the verification as a vertex-clustered mesh: far fewer faces, the
    same crop silhouette and depth; small or textured meshes are drawn as they are."""
    from sam6d.pose.verify import FrameEvidence, render_hypotheses, render_mesh

    sphere = trimesh.creation.icosphere(subdivisions=6, radius=0.05)
    colors = np.tile(np.array([[200, 40, 40]], np.uint8), (len(sphere.vertices), 1))
    colors[sphere.vertices[:, 2] > 0] = (40, 40, 200)
    model = ObjectModel(np.asarray(sphere.vertices), np.asarray(sphere.faces), vertex_colors=colors, n_points=64)
    light = render_mesh(model)
    assert len(model.faces) == 81920 and len(light.faces) < 0.8 * len(model.faces)
    assert render_mesh(quad(0.05)) is not None and len(render_mesh(quad(0.05)).faces) == 2
    textured = ObjectModel(
        np.asarray(sphere.vertices),
        np.asarray(sphere.faces),
        uv=np.zeros((len(sphere.vertices), 2)),
        texture=np.full((4, 4, 3), 128, np.uint8),
        n_points=64,
    )
    assert render_mesh(textured) is textured

    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    frame = FrameEvidence(
        np.zeros((480, 640), np.float32),
        np.zeros((480, 640, 3), np.float32),
        np.zeros((480, 640), bool),
        np.zeros((480, 640), bool),
        K,
    )
    R = np.eye(3)[None].repeat(2, 0)
    t = np.array([[0.0, 0.0, 0.5], [0.03, -0.02, 0.9]])
    ren = make_renderer("auto")
    full = render_hypotheses(ren, model, R, t, frame)
    lite = render_hypotheses(ren, model, R, t, frame, render_model=light)
    np.testing.assert_array_equal(full.origin, lite.origin)  # crops are placed by the model itself
    assert (full.mask != lite.mask).mean() < 0.003  # a few outline pixels at most
    both = full.mask & lite.mask
    assert np.abs(full.depth[both] - lite.depth[both]).max() < 0.002  # m
    assert np.abs(full.rgb[both] - lite.rgb[both]).mean() < 0.05


def test_crops_in_one_framebuffer_equal_one_view_at_a_time(monkeypatch):
    """moderngl's render_crops (tiles of one framebuffer, each crop with its own intrinsics) draws
    what the generic per-view loop draws, also over several atlas passes."""
    import sam6d.render.moderngl_backend as mgl
    from sam6d.render.base import render_crops

    gl = _moderngl()
    mesh = trimesh.creation.capsule(height=0.06, radius=0.03, count=[16, 16])
    colours = np.tile([200, 90, 30], (len(mesh.vertices), 1))
    obj = ObjectModel(mesh.vertices, mesh.faces, n_points=64, vertex_colors=colours)
    rng = np.random.default_rng(1)
    V, S = 11, 40
    R = np.stack([rot_x(a) for a in rng.uniform(0, np.pi, V)])
    t = np.c_[rng.uniform(-0.02, 0.02, (V, 2)), rng.uniform(0.25, 0.4, V)]
    Ks = np.stack([K_of(f, cx, cy) for f, cx, cy in rng.uniform([60, 12, 12], [140, 28, 28], (V, 3))])
    monkeypatch.setattr(mgl, "_ATLAS_PX", 3 * S)  # 9 tiles a pass: two passes
    depth, rgb = render_crops(gl, obj, R, t, Ks, S)

    class OneAtATime:  # the generic path: no render_crops of its own
        render = gl.render

    d1, c1 = render_crops(OneAtATime(), obj, R, t, Ks, S)
    assert depth.shape == (V, S, S) and rgb.shape == (V, S, S, 3) and (depth > 0).mean() > 0.1
    assert ((depth > 0) == (d1 > 0)).mean() > 0.999
    both = (depth > 0) & (d1 > 0)
    assert np.abs(depth - d1)[both].max() < 1e-4
    assert np.mean(np.abs(rgb.astype(int) - c1)[both].max(-1) <= 2) > 0.999
    assert not rgb[depth == 0].any()  # black outside the model
    with pytest.raises(InputError, match="per pose"):
        gl.render_crops(obj, R, t, Ks[:3], S)  # fewer intrinsics than poses
