"""Built-in RGB-D segmenter on analytic ray-cast scenes (table at an angle, boxes, cylinders)."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from sam6d.errors import InputError
from sam6d.segmentation import depth_ops as ops
from sam6d.segmentation.builtin import BuiltinSegmenter, BuiltinSegmenterConfig
from sam6d.types import Observation

H, W = 480, 640
K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])


# ---------------------------------------------------------------- analytic ray casting
def _rays(eye: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-frame ray directions (H*W, 3) whose parameter t equals camera depth (m)."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R_wc = np.stack([x, np.cross(z, x), z], 1)  # OpenCV camera: y points down in the world
    return eye, d_cam.reshape(-1, 3) @ R_wc.T


def _hit_plane(o, d, point, normal, inside=None):
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((np.asarray(point) - o) @ normal) / (d @ normal)
    t = np.where(t > 0, t, np.inf)
    if inside is not None:
        t = np.where(inside(o + np.where(np.isfinite(t), t, 0)[:, None] * d), t, np.inf)
    return t


def _hit_box(o, d, centre, size, yaw):
    """Box standing on z=0 (centre is x, y), size (sx, sy, sz), rotated by yaw about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    half = np.asarray(size) / 2
    ol = (o - np.array([centre[0], centre[1], half[2]])) @ R
    dl = d @ R
    dl = np.where(np.abs(dl) < 1e-12, 1e-12, dl)
    t1, t2 = (-half - ol) / dl, (half - ol) / dl
    tmin, tmax = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
    return np.where((tmax >= tmin) & (tmin > 0), tmin, np.inf)


def _hit_cylinder(o, d, centre, radius, height):
    """Vertical cylinder on z=0 with a top cap."""
    ox, oy = o[0] - centre[0], o[1] - centre[1]
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (ox * d[:, 0] + oy * d[:, 1])
    disc = b * b - 4 * a * (ox * ox + oy * oy - radius**2)
    ts = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    z = o[2] + ts * d[:, 2]
    ts = np.where((disc >= 0) & (ts > 0) & (z >= 0) & (z <= height), ts, np.inf)
    tc = _hit_plane(
        o,
        d,
        [0, 0, height],
        np.array([0, 0, 1.0]),
        lambda p: (p[:, 0] - centre[0]) ** 2 + (p[:, 1] - centre[1]) ** 2 <= radius**2,
    )
    return np.minimum(ts, tc)


def make_scene(objects: list, eye, target, table=True, wall_y=None, seed=0, noise=0.001):
    """Ray-cast a scene: returns rgb, depth (noisy, with holes), K, object masks, table mask."""
    rng = np.random.default_rng(seed)
    o, d = _rays(np.asarray(eye, float), np.asarray(target, float))
    surfaces = [_hit_plane(o, d, [0, 0, -0.75], np.array([0, 0, 1.0]))]
    colours = [(90, 90, 95)]
    if table:
        surfaces.append(
            _hit_plane(
                o, d, [0, 0, 0], np.array([0, 0, 1.0]), lambda p: (np.abs(p[:, 0]) < 0.5) & (np.abs(p[:, 1]) < 0.4)
            )
        )
        colours.append((150, 110, 70))
    if wall_y is not None:
        surfaces.append(_hit_plane(o, d, [0, wall_y, 0], np.array([0, -1.0, 0])))
        colours.append((200, 200, 190))
    n_bg = len(surfaces)
    for kind, args, colour in objects:
        surfaces.append(_hit_box(o, d, *args) if kind == "box" else _hit_cylinder(o, d, *args))
        colours.append(colour)
    T = np.stack(surfaces)
    label = T.argmin(0).reshape(H, W)
    depth = T.min(0).reshape(H, W)
    depth = np.where(np.isfinite(depth), depth, 0)
    rgb = np.asarray(colours, np.float64)[label]
    rgb += 12 * np.sin(np.arange(W) / 7.0)[None, :, None] * (label == 1)[..., None]  # table texture
    rgb = np.clip(rgb + rng.normal(0, 3, rgb.shape), 0, 255).astype(np.uint8)
    depth = depth + rng.normal(0, noise, depth.shape) * (depth > 0)
    depth[rng.random(depth.shape) < 0.01] = 0
    vv, uu = np.mgrid[:H, :W]
    for cu, cv, r in rng.uniform([40, 40, 3], [W - 40, H - 40, 7], (4, 3)):
        depth[(uu - cu) ** 2 + (vv - cv) ** 2 < r * r] = 0
    masks = [label == n_bg + k for k in range(len(objects))]
    return SimpleNamespace(
        rgb=rgb, depth=depth.astype(np.float32), K=K, masks=masks, table=(label == 1) if table else None
    )


def realsense_artefacts(depth: np.ndarray, seed: int = 0) -> np.ndarray:
    """Stereo shadows right of near->far jumps, flying / dropped edge pixels, z^2 noise, 1 mm steps."""
    rng = np.random.default_rng(seed)
    d = depth.copy()
    v = d > 0
    jump = np.zeros_like(v)
    jump[:, 1:] = (d[:, 1:] - d[:, :-1] > 0.02) & v[:, 1:] & v[:, :-1]
    shadow = cv2.dilate(jump.astype(np.uint8), np.ones((1, 12), np.uint8), anchor=(11, 0)) > 0
    d[shadow & (rng.random(d.shape) < 0.9)] = 0
    v = d > 0
    e = np.zeros_like(v)
    e[:, 1:] |= (np.abs(d[:, 1:] - d[:, :-1]) > 0.02) & v[:, 1:] & v[:, :-1]
    e[1:] |= (np.abs(d[1:] - d[:-1]) > 0.02) & v[1:] & v[:-1]
    r = rng.random(d.shape)
    d = np.where(e & (r < 0.3), cv2.blur(d, (5, 5)), d)  # flying pixels between the two surfaces
    d[e & (r > 0.7)] = 0
    d = d + rng.normal(0, 0.0015, d.shape) * (d / 0.7) ** 2 * (d > 0)
    return (np.round(d * 1000) / 1000).astype(np.float32)


def _observation(rgb, depth, K_):
    """Observation when the io validator is available, else a duck-typed stand-in."""
    try:
        return Observation(rgb, depth, K_)
    except ImportError:
        return SimpleNamespace(rgb=rgb, depth=depth, K=K_)


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of masks a (N, H, W) with mask b (H, W) -> (N,)."""
    inter = (a & b).sum((1, 2))
    return inter / np.maximum((a | b).sum((1, 2)), 1)


TABLE_OBJECTS = [
    ("box", ((-0.13, 0.02), (0.08, 0.06, 0.05), 0.35), (200, 40, 40)),
    # touches the first box along its +x face (same yaw, centre offset 0.04 + 0.03 along local x)
    ("box", ((-0.13 + 0.07 * np.cos(0.35), 0.02 + 0.07 * np.sin(0.35)), (0.06, 0.05, 0.09), 0.35), (40, 60, 200)),
    ("cyl", ((0.12, 0.06), 0.035, 0.07), (40, 170, 60)),
    ("box", ((0.03, -0.09), (0.05, 0.05, 0.025), -0.3), (220, 200, 40)),
]
EYE = np.array([0.0, -0.45, 0.54])  # 0.7 m from the table centre, 50 degrees elevation


@pytest.fixture(scope="module")
def table_scene():
    return make_scene(TABLE_OBJECTS, EYE, [0, 0, 0.02])


@pytest.fixture(scope="module")
def table_props(table_scene):
    return BuiltinSegmenter()(_observation(table_scene.rgb, table_scene.depth, table_scene.K))


def _recall_report(scene, props, name):
    best = [float(_iou(props.masks, m).max()) if len(props) else 0.0 for m in scene.masks]
    print(
        f"\n[{name}] {len(props)} proposals; best IoU per object: {np.round(best, 3).tolist()}; "
        f"recall@0.5={np.mean(np.array(best) >= 0.5):.2f} recall@0.8={np.mean(np.array(best) >= 0.8):.2f}"
    )
    return best


def test_every_object_found(table_scene, table_props):
    best = _recall_report(table_scene, table_props, "table scene")
    assert all(m.sum() > 800 for m in table_scene.masks)  # every object is well visible
    assert min(best) >= 0.8, best


def test_touching_objects_split_and_merged(table_scene, table_props):
    union = table_scene.masks[0] | table_scene.masks[1]
    assert _iou(table_props.masks, union).max() >= 0.8  # merged proposal exists too
    assert _iou(table_props.masks, table_scene.masks[0]).max() >= 0.8
    assert _iou(table_props.masks, table_scene.masks[1]).max() >= 0.8


def test_plane_not_proposed(table_scene, table_props):
    on_table = (table_props.masks & table_scene.table).sum((1, 2)) / table_props.masks.sum((1, 2))
    assert _iou(table_props.masks, table_scene.table).max() < 0.1
    assert on_table.max() < 0.5, on_table.max()


def test_output_contract(table_scene, table_props):
    p = table_props
    n = len(p)
    assert 4 <= n <= BuiltinSegmenterConfig().max_proposals
    assert p.masks.shape == (n, H, W) and p.masks.dtype == bool
    assert p.boxes.shape == (n, 4) and p.boxes.dtype == np.float32
    assert p.scores.shape == (n,) and p.scores.dtype == np.float32
    assert np.all((p.scores >= 0) & (p.scores <= 1)) and np.all(np.diff(p.scores) <= 0)
    for m, b in zip(p.masks, p.boxes):
        ys, xs = np.nonzero(m)
        assert m.sum() >= BuiltinSegmenterConfig().min_area_frac * H * W
        np.testing.assert_array_equal(b, [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
    # objects' best proposals are confident ones
    for m in table_scene.masks:
        assert p.scores[np.argmax(_iou(p.masks, m))] > 0.5


def test_deterministic(table_scene, table_props):
    again = BuiltinSegmenter()(_observation(table_scene.rgb, table_scene.depth, table_scene.K))
    np.testing.assert_array_equal(again.masks, table_props.masks)
    np.testing.assert_array_equal(again.boxes, table_props.boxes)
    np.testing.assert_array_equal(again.scores, table_props.scores)


def test_empty_table_gives_no_confident_proposal():
    scene = make_scene([], EYE, [0, 0, 0.02], seed=1)
    props = BuiltinSegmenter()(_observation(scene.rgb, scene.depth, scene.K))
    print(f"\n[empty table] {len(props)} proposals, max score {props.scores.max() if len(props) else 0:.3f}")
    assert len(props) == 0 or props.scores.max() < 0.3


def test_objects_in_front_of_wall_without_table():
    objects = [
        ("box", ((-0.08, 0.0), (0.07, 0.07, 0.10), 0.5), (200, 40, 40)),
        ("cyl", ((0.09, -0.05), 0.04, 0.12), (40, 170, 60)),
    ]
    scene = make_scene(objects, [0.0, -0.7, 0.12], [0, 0, 0.05], table=False, wall_y=0.35, seed=2)
    props = BuiltinSegmenter()(_observation(scene.rgb, scene.depth, scene.K))
    best = _recall_report(scene, props, "wall scene")
    assert min(best) >= 0.8, best


def test_invalid_depth_gives_empty():
    depth = np.zeros((H, W), np.float32)
    depth[:5, :5] = 0.7  # fewer valid pixels than the minimum proposal area
    rgb = np.zeros((H, W, 3), np.uint8)
    props = BuiltinSegmenter()(SimpleNamespace(rgb=rgb, depth=depth, K=K))
    assert len(props) == 0 and props.masks.shape == (0, H, W)


def test_realsense_like_artefacts(table_scene):
    depth = realsense_artefacts(table_scene.depth)
    props = BuiltinSegmenter()(_observation(table_scene.rgb, depth, table_scene.K))
    best = _recall_report(table_scene, props, "realsense-like artefacts")
    assert min(best) >= 0.8, best
    on_table = (props.masks & table_scene.table).sum((1, 2)) / props.masks.sum((1, 2))
    assert np.all(props.scores[on_table > 0.5] < 0.3)  # shadow blobs may be proposed, unconfidently


def test_ransac_plane_and_concave_edges():
    rng = np.random.default_rng(0)
    n_true = np.array([0.0, -0.8, -0.6])  # table normal seen from a camera looking down
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    depth = (0.5 / -(ray @ n_true)).astype(np.float32)  # n . p + 0.5 = 0
    pts = ops.backproject_planes(depth + rng.normal(0, 0.001, depth.shape).astype(np.float32), K)
    plane = ops.ransac_plane(pts.reshape(3, -1).T, rng, 100, 2000, 0.006, 1.0)
    assert np.degrees(np.arccos(min(1.0, float(plane.normal @ n_true)))) < 0.5
    assert abs(plane.offset - 0.5) < 0.002
    # a valley (concave: centre far) and a ridge (convex: centre near), 45 deg slopes
    x = (np.arange(W) - K[0, 2]) / K[0, 0]
    for sign, concave in ((-1, True), (1, False)):
        z = 0.7 / (1 - sign * np.abs(x))  # surface z = 0.7 + sign |X| (exact along each ray)
        depth = np.repeat(z[None].astype(np.float32), H, 0)
        n, ok = ops.estimate_normals(depth, K, 2)
        any_edge = ops.normal_edges(n, ok, 30.0, 3)
        concave_edge = ops.normal_edges(n, ok, 30.0, 3, ops.backproject_planes(depth, K))
        assert any_edge[H // 2, 318:322].all() and not any_edge[H // 2, :300].any()
        assert concave_edge[H // 2, 318:322].all() == concave and not concave_edge[H // 2, 330:].any()


def test_config_is_validated():
    with pytest.raises(InputError):
        BuiltinSegmenterConfig(levels=())
    with pytest.raises(InputError):
        BuiltinSegmenterConfig(min_area_frac=0.6, max_area_frac=0.5)


def test_precomputed_points_and_noise_change_nothing(table_scene):
    depth = np.asarray(table_scene.depth, np.float32)
    depth = np.where(ops.valid_depth(depth), depth, 0).astype(np.float32)
    P = ops.backproject_planes(depth, K)
    n0, ok0 = ops.estimate_normals(depth, K, 2)
    n1, ok1 = ops.estimate_normals(depth, K, 2, P)
    assert np.array_equal(n0, n1) and np.array_equal(ok0, ok1)
    fg = depth > 0
    noise = ops.depth_noise_scale(depth, 1.0)[fg]
    a = ops.ransac_plane(P[:, fg].T, np.random.default_rng(3), 50, 1000, 0.004, 1.0)
    b = ops.ransac_plane(P[:, fg].T, np.random.default_rng(3), 50, 1000, 0.004, 1.0, noise=noise)
    assert np.array_equal(a.normal, b.normal) and a.offset == b.offset
