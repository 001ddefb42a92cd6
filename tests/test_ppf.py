"""Point-pair-feature hypotheses: feature / alpha maths, the model table, scene clouds, voting."""

import io
import math

import cv2
import numpy as np
import pytest

from sam6d.geometry.mesh_ops import sample_surface
from sam6d.geometry.transforms import look_at_rotation, rotation_about_axis, rotation_angle_deg
from sam6d.pose.ppf import (
    PpfConfig,
    PpfModel,
    _cluster,
    _quantise,
    _rot_x,
    pair_alpha,
    pair_features,
    point_frames,
    ppf_hypotheses,
)
from sam6d.pose.scene_cloud import SceneClouds, scene_cloud, voxel_downsample

W, H = 320, 240
K = np.array([[286.2, 0, 161.3], [0, 286.8, 117.4], [0, 0, 1.0]])


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _random_pose(rng):
    return rotation_about_axis(rng.normal(size=3), rng.uniform(0.3, 3.0)), rng.normal(0, 0.2, 3)


def test_feature_is_invariant_under_rigid_motion():
    rng = np.random.default_rng(0)
    p1, p2 = rng.normal(0, 0.05, (50, 3)), rng.normal(0, 0.05, (50, 3))
    n1, n2 = _unit(rng.normal(size=(50, 3))), _unit(rng.normal(size=(50, 3)))
    f = pair_features(p1, n1, p2, n2)
    assert f.shape == (50, 4)
    assert np.allclose(f[:, 0], np.linalg.norm(p2 - p1, axis=1), atol=1e-6)
    assert np.allclose(f[:, 3], np.arccos(np.clip((n1 * n2).sum(1), -1, 1)), atol=1e-5)
    R, t = _random_pose(rng)
    g = pair_features(p1 @ R.T + t, n1 @ R.T, p2 @ R.T + t, n2 @ R.T)
    assert np.abs(f - g).max() < 1e-5
    model = PpfModel.build(np.zeros((0, 3)), np.zeros((0, 3)), 0.2)  # only the quantisation settings
    k1, frac = _quantise(f, model)
    k2, _ = _quantise(g, model)
    safe = ((frac > 1e-3) & (frac < 1 - 1e-3)).all(1)  # not on a bin edge (round-off may cross it)
    assert safe.sum() > 45
    assert np.array_equal(k1[safe], k2[safe])
    # the key is mixed-radix over (distance bin, three angle bins)
    b = np.floor(f[0] / np.array([model.step] + [model.angle_step] * 3)).astype(int)
    na = model.n_angle
    assert na == 15 and model.step == pytest.approx(0.01)
    assert k1[0] == ((b[0] * na + b[1]) * na + b[2]) * na + b[3]


def test_frames_align_normals_with_x():
    n = _unit(np.random.default_rng(1).normal(size=(20, 3)))
    n = np.concatenate([n, [[0, 0, 1], [0, 0, -1], [1, 0, 0], [-1, 0, 0]]])
    G = point_frames(n)
    assert np.allclose(np.einsum("nij,nj->ni", G, n), [1, 0, 0], atol=1e-5)
    assert np.allclose(G @ np.transpose(G, (0, 2, 1)), np.eye(3), atol=1e-5)
    assert np.allclose(np.linalg.det(G), 1, atol=1e-5)


def test_alpha_difference_recovers_rotation_about_the_normal_and_the_pose():
    rng = np.random.default_rng(2)
    p1, n1 = np.array([[0.01, -0.02, 0.03]]), _unit([[0.3, -0.5, 0.8]])
    p2 = np.array([[0.07, 0.01, -0.02]])
    G = point_frames(n1)
    a0 = pair_alpha(G, p1, p2)[0]
    for theta in (0.4, -1.3, 2.9):
        Rn = rotation_about_axis(n1[0], theta)  # spin the second point about the first's normal
        a1 = pair_alpha(G, p1, p1 + (p2 - p1) @ Rn.T)[0]
        assert math.remainder(a1 - a0 - theta, 2 * math.pi) == pytest.approx(0, abs=1e-5)
    # a rigidly moved pair: R = G_s^T Rx(alpha_s - alpha_m) G_m and t = s1 - R m1 give the motion back
    R, t = _random_pose(rng)
    s1, s2, sn = p1 @ R.T + t, p2 @ R.T + t, n1 @ R.T
    Gs = point_frames(sn)
    alpha = pair_alpha(Gs, s1, s2) - pair_alpha(G, p1, p2)
    R_est = Gs[0].T.astype(np.float64) @ _rot_x(alpha)[0] @ G[0]
    assert rotation_angle_deg(R_est, R) < 0.05  # float32 frames
    assert np.allclose(s1[0] - R_est @ p1[0], t, atol=1e-5)


def test_clustering_merges_nearby_poses_and_sums_votes():
    base = rotation_about_axis([1, 1, 0], 0.8)
    R = np.stack(
        [
            base,
            rotation_about_axis([0, 0, 1], math.radians(6)) @ base,
            rotation_about_axis([0, 0, 1], math.radians(90)) @ base,
            base,
        ]
    )
    t = np.array([[0, 0, 0.5], [0.002, 0, 0.5], [0, 0, 0.5], [0.05, 0, 0.5]])
    votes = np.array([30.0, 10.0, 25.0, 5.0])
    Rc, tc, score = _cluster(R, t, votes, PpfConfig(cluster_rot_deg=15, cluster_trans=0.1), diameter=0.1)
    assert np.array_equal(score, [40.0, 25.0, 5.0])  # by score; the 5 cm-away pose stays apart
    # vote-weighted mean rotation: 6 deg * 10 / 40 from the first pose; mean translation
    assert rotation_angle_deg(Rc[0], base) == pytest.approx(1.5, abs=0.05)
    assert np.allclose(tc[0], [0.001, 0, 0.5])
    assert rotation_angle_deg(Rc[1], R[2]) < 1e-6


def test_voxel_downsample_keeps_one_point_per_face():
    # 20 points on each of two faces meeting in one 1 cm voxel, plus 20 with nearly equal normals
    rng = np.random.default_rng(3)
    pts = rng.uniform(0.0001, 0.0099, (60, 3))
    nrm = np.repeat(np.array([[0, 0, 1.0], [1, 0, 0], [0, 0.2, 1]]), 20, 0)
    nrm = _unit(nrm)
    p, n = voxel_downsample(pts, nrm, 0.01, split_deg=30)
    assert len(p) == 2
    assert np.allclose(np.sort(np.abs(n[:, 0])), [0, 1], atol=1e-6)
    p1, _ = voxel_downsample(pts[:20], nrm[:20], 0.01)
    assert len(p1) == 1 and np.allclose(p1[0], pts[:20].mean(0), atol=1e-6)


def test_scene_cloud_of_a_tilted_plane():
    # plane through (0, 0, 0.7) with normal towards the camera, tilted 40 deg about x
    n = np.array([0.0, -math.sin(math.radians(40)), -math.cos(math.radians(40))])
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    depth = (0.7 * n[2] / (ray @ n)).astype(np.float32)
    voxel = 0.01
    p, nr = scene_cloud(depth, K, voxel)
    assert np.abs((p - [0, 0, 0.7]) @ n).max() < 1e-3  # on the plane
    assert np.degrees(np.arccos(np.clip(nr @ n, -1, 1))).max() < 1.0  # correct, camera-facing normals
    # surface area seen by each pixel: z^2 cos(ray angle) / (fx fy |cos(incidence)|)
    r = np.linalg.norm(ray, axis=-1)
    area = float((depth**2 / r / (K[0, 0] * K[1, 1]) / np.abs(ray @ n / r)).sum())
    # one point per voxel holding samples: between area / voxel^2 (measured 0.9 of it, the 2-pixel
    # border is dropped) and the count of voxels the plane crosses, area * |n|_1 / voxel^2
    assert 0.8 * area / voxel**2 < len(p) < area * np.abs(n).sum() / voxel**2
    clouds = SceneClouds(depth, K)
    assert clouds.get(0.0100) is clouds.get(0.0102)  # similar voxel sizes share one cloud
    assert clouds.get(0.02)[0].shape[0] < len(p) / 2


def test_scene_cloud_keeps_creases_and_a_thin_jump_margin():
    # a roof: two planes at +-30 deg meeting in a ridge along the image column u = W / 2 (z = 0.7 m
    # there), and the right third stepped 10 cm back (a depth jump at u = 2W/3)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    x_ray = (u - K[0, 2]) / K[0, 0]
    s = math.tan(math.radians(30))
    depth = 0.7 / (1 + s * np.abs(x_ray))  # z = 0.7 - s |x| on the ray x = x_ray z
    depth[:, 2 * W // 3 :] += 0.1
    depth = depth.astype(np.float32)
    voxel = 0.01

    def near(p, x0, z, band):  # points within ``band`` m of the line x = x0 at depth z
        return int((np.abs(p[:, 0] - x0 * z / 0.7) < band).sum())

    kept, _ = scene_cloud(depth, K, voxel)
    cut, _ = scene_cloud(depth, K, voxel, crease_deg=20.0)
    assert near(kept, 0.0, 0.7, 0.006) >= 10  # the ridge is kept by default ...
    assert near(cut, 0.0, 0.7, 0.006) == 0  # ... and dropped with a crease angle
    x_jump = float(x_ray[0, 2 * W // 3]) * float(depth[0, 2 * W // 3 - 1])
    thin, _ = scene_cloud(depth, K, voxel, jump_margin_px=1)
    wide, _ = scene_cloud(depth, K, voxel, jump_margin_px=3)
    gap = lambda p: np.abs(p[:, 0] - x_jump).min()  # noqa: E731
    assert gap(thin) < gap(wide)  # a wider margin leaves a wider gap at the jump
    assert len(thin) > len(wide)


def _render_scene(renderer, target, with_target: bool = True, seed: int = 0):
    """Table + two distractors (+ the upright target); returns (depth, R_gt, t_gt, visible mask)."""
    from sam6d.data import procedural

    rng = np.random.default_rng(seed)
    table = procedural.table(seed=seed)
    clutter = [procedural.distractor(rng, 100 + k) for k in range(2)]
    R_t = rotation_about_axis([0, 0, 1], 0.7)
    world = [(np.eye(3), np.zeros(3)), (R_t, np.array([0.0, 0.0, -target.vertices[:, 2].min()]))]
    for k, m in enumerate(clutter):
        world.append((np.eye(3), np.array([0.13 * (1 - 2 * k), 0.09, -m.vertices[:, 2].min()])))
    elev, azim, dist = math.radians(50), 0.4, 0.62
    eye = dist * np.array([math.cos(azim) * math.cos(elev), math.sin(azim) * math.cos(elev), math.sin(elev)])
    R_wc = look_at_rotation(-eye, up=[0, 0, 1])
    models = [table, target] + clutter
    keep = [k for k in range(len(models)) if with_target or k != 1]
    R = np.stack([R_wc.T @ world[k][0] for k in keep])[None]
    t = np.stack([R_wc.T @ (world[k][1] - eye) for k in keep])[None]
    out = renderer.render([models[k] for k in keep], R, t, K, W, H)
    R_gt, t_gt = R_wc.T @ world[1][0], R_wc.T @ (world[1][1] - eye)
    return out.depth[0], R_gt, t_gt, out.instance[0] == 1


@pytest.fixture(scope="module")
def toolbox_case(renderer):
    from sam6d.data import procedural

    obj = procedural.toolbox(1)
    pts, nrm = sample_surface(obj.vertices, obj.faces, 20000, seed=0)
    model = PpfModel.build(pts, nrm, obj.diameter, PpfConfig())
    depth, R_gt, t_gt, visible = _render_scene(renderer, obj)
    empty_depth, _, _, _ = _render_scene(renderer, obj, with_target=False)
    return obj, model, depth, empty_depth, R_gt, t_gt, visible


def _masks(points, mask):
    """(N,) bool: points projecting into ``mask`` (H, W)."""
    uv = points @ K.T
    uv = np.round(uv[:, :2] / uv[:, 2:]).astype(int)
    return mask[np.clip(uv[:, 1], 0, H - 1), np.clip(uv[:, 0], 0, W - 1)]


def _run(model, depth, region, config=PpfConfig()):
    pts, nrm = scene_cloud(depth, K, config.sampling * model.diameter)
    sel = _masks(pts, region)
    return ppf_hypotheses(model, pts, nrm, config, ref_mask=sel, pair_mask=sel)


@pytest.mark.parametrize("noise", [0.0, 0.001])
def test_hypotheses_find_the_rendered_object(toolbox_case, noise):
    from sam6d.data.demo_scene import noisy_depth

    obj, model, depth, _, R_gt, t_gt, visible = toolbox_case
    if noise:
        depth = noisy_depth(depth, np.random.default_rng(5), noise, 0.01)
    region = cv2.dilate(visible.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    R, t, votes = _run(model, depth, region)
    assert 5 <= len(R) <= PpfConfig().max_hypotheses
    assert np.all(np.diff(votes) <= 0)
    assert np.allclose(np.linalg.det(R), 1, atol=1e-6)
    rot = rotation_angle_deg(R[:5], R_gt[None])
    trans = np.linalg.norm(t[:5] - t_gt, axis=1) / obj.diameter
    good = (rot < 10) & (trans < 0.1)
    assert good.any(), (rot, trans)
    best = int(np.argmax(good))
    assert rot[best] < 6 and trans[best] < 0.05


def test_grouped_references_cluster_each_region_apart(toolbox_case):
    obj, model, depth, _, R_gt, t_gt, visible = toolbox_case
    cfg = PpfConfig(mask_ref_stride=4)
    pts, nrm = scene_cloud(depth, K, cfg.sampling * model.diameter)
    on_obj = _masks(pts, cv2.dilate(visible.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0)
    around = _masks(pts, cv2.dilate(visible.astype(np.uint8), np.ones((61, 61), np.uint8)) > 0)
    rest = around & ~on_obj  # the table and clutter around it: another, larger region
    assert rest.sum() > on_obj.sum()
    everywhere = on_obj | rest

    def run(groups, per_group):
        return ppf_hypotheses(
            model, pts, nrm, cfg, ref_mask=everywhere, pair_mask=everywhere, ref_groups=groups, per_group=per_group
        )

    R, t, votes = run(np.stack([on_obj, rest]), 2)
    assert 2 <= len(R) <= 4  # each region gives at most its 2 best clusters
    first = slice(0, 2)  # round-robin: the best cluster of each region comes first
    rot, trans = rotation_angle_deg(R[first], R_gt[None]), np.linalg.norm(t[first] - t_gt, axis=1)
    good = (rot < 10) & (trans < 0.1 * obj.diameter)
    assert good.any()  # the object's own region keeps its best cluster whatever the table votes
    assert np.linalg.norm(t[0] - t[1]) > 0.1 * obj.diameter  # ... and the other region its own
    assert np.all(votes > 0)
    # a region without references contributes nothing
    R1, _, _ = run(np.stack([np.zeros(len(pts), bool), on_obj]), 3)
    assert 1 <= len(R1) <= 3


def test_absent_object_gets_fewer_votes(toolbox_case):
    obj, model, depth, empty_depth, _, _, visible = toolbox_case
    region = cv2.dilate(visible.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0
    _, _, v_present = _run(model, depth, region)
    _, _, v_absent = _run(model, empty_depth, region)
    assert len(v_present) and v_present[0] > 100
    # measured: the absent region's (table, clutter) best cluster has 0.12 of the present one's votes
    assert (v_absent[0] if len(v_absent) else 0) < 0.3 * v_present[0]


def test_round_trip_through_arrays_gives_identical_hypotheses(toolbox_case):
    obj, model, depth, _, _, _, visible = toolbox_case
    buf = io.BytesIO()
    np.savez(buf, **model.to_arrays())
    buf.seek(0)
    with np.load(buf) as z:
        loaded = PpfModel.from_arrays(dict(z))
    region = cv2.dilate(visible.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    a, b = _run(model, depth, region), _run(loaded, depth, region)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    assert len(a[0]) > 0


def test_degenerate_inputs_give_empty_arrays(toolbox_case):
    _, model, _, _, _, _, _ = toolbox_case
    cfg = PpfConfig()
    checks = [
        ppf_hypotheses(model, np.zeros((0, 3)), np.zeros((0, 3)), cfg),
        ppf_hypotheses(model, np.array([[0, 0, 0.5]]), np.array([[0, 0, -1.0]]), cfg),
        ppf_hypotheses(
            model,
            np.array([[0, 0, 0.5], [0, 0.01, 0.5]]),
            np.array([[0, 0, -1.0]] * 2),
            cfg,
            ref_mask=np.zeros(2, bool),
        ),
        ppf_hypotheses(
            model,
            np.array([[0, 0, 0.5], [0, 0.01, 0.5]]),
            np.array([[0, 0, -1.0]] * 2),
            cfg,
            ref_mask=np.ones(2, bool),
            pair_mask=np.zeros(2, bool),
        ),
        ppf_hypotheses(
            PpfModel.build(np.zeros((1, 3)), np.array([[0, 0, 1.0]]), 0.1),
            np.zeros((5, 3)),
            np.tile([0, 0, -1.0], (5, 1)),
            cfg,
        ),
    ]
    for R, t, v in checks:
        assert R.shape == (0, 3, 3) and t.shape == (0, 3) and v.shape == (0,)
    assert all(len(a) == 0 for a in scene_cloud(np.zeros((H, W), np.float32), K, 0.01))


def _brute_force_peaks(model, r_u, key_u, a_u, n_refs, peaks):
    """Accumulators filled one vote at a time, peaks found with Python loops (the definition)."""
    M, nA = len(model.points), model.alpha_bins
    acc = np.zeros((n_refs, M, nA), np.int64)
    for r, k, a in zip(r_u, key_u, a_u):
        for e in model.entries[model.start[k] : model.start[k] + model.count[k]]:
            acc[r, e // nA, (a - e % nA) % nA] += 1
    m_out, a_out = np.zeros((peaks, n_refs), np.int64), np.zeros((peaks, n_refs), np.int64)
    v_out = np.zeros((peaks, n_refs, 3), np.int64)
    for r in range(n_refs):
        flat = acc[r].reshape(-1).copy()
        for p in range(peaks):
            c = int(np.argmax(flat))
            m, a = divmod(c, nA)
            m_out[p, r], a_out[p, r] = m, a
            for j, da in enumerate((-1, 0, 1)):
                v_out[p, r, j] = max(flat[m * nA + (a + da) % nA], 0)
            for da in (-1, 0, 1):
                flat[m * nA + (a + da) % nA] = -1
    return m_out, a_out, v_out


@pytest.mark.parametrize("kernel", ["numpy", "compiled"])
def test_vote_accumulation_matches_the_definition(toolbox_case, kernel, monkeypatch):
    from sam6d.pose import ppf_accumulate

    if kernel == "compiled":
        pytest.importorskip("numba")
    else:
        monkeypatch.setenv("SAM6D_PPF_KERNEL", "numpy")
    ppf_accumulate._kernel.cache_clear()
    try:
        assert (ppf_accumulate._kernel() is None) == (kernel == "numpy")
        _, model, _, _, _, _, _ = toolbox_case
        rng = np.random.default_rng(3)
        n_refs, U = 5, 400
        keys = model.keys[rng.integers(0, len(model.keys), U)].astype(np.int64)
        r_u = np.sort(rng.integers(0, n_refs - 1, U))  # the last reference gets no votes at all
        a_u = rng.integers(0, model.alpha_bins, U)
        got = ppf_accumulate.vote_peaks(model, r_u, keys, a_u, n_refs, 2)
        want = _brute_force_peaks(model, r_u, keys, a_u, n_refs, 2)
        for g, w in zip(got, want):
            assert np.array_equal(g, w)
        assert want[2][0, :-1, 1].min() >= 2 and want[2][:, -1].max() == 0
    finally:
        ppf_accumulate._kernel.cache_clear()


def _object_and_surroundings(toolbox_case):
    """The toolbox case's scene cloud with two regions: the object (its dilated mask) and the table and
    clutter around it; returns (model, pts, nrm, config, on_obj, around)."""
    obj, model, depth, _, _, _, visible = toolbox_case
    cfg = PpfConfig(mask_ref_stride=4)
    pts, nrm = scene_cloud(depth, K, cfg.sampling * model.diameter)
    on_obj = _masks(pts, cv2.dilate(visible.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0)
    around = _masks(pts, cv2.dilate(visible.astype(np.uint8), np.ones((61, 61), np.uint8)) > 0) & ~on_obj
    return model, pts, nrm, cfg, on_obj, around


def _grouped(case, groups, **kw):
    """PPF over both regions of ``_object_and_surroundings``, references grouped as ``groups``."""
    model, pts, nrm, cfg, on_obj, around = case
    both = on_obj | around
    return ppf_hypotheses(model, pts, nrm, cfg, ref_mask=both, pair_mask=both, ref_groups=groups, per_group=3, **kw)


def test_pairs_within_a_segment_ignore_the_neighbouring_segment(toolbox_case):
    obj, _, _, _, R_gt, t_gt, _ = toolbox_case
    case = _object_and_surroundings(toolbox_case)
    _, _, _, _, on_obj, around = case
    both = on_obj | around

    def run(within, ref_groups):
        return _grouped(case, ref_groups, generator=np.random.default_rng(1), pairs_within_group=within)

    within, mixed = run(True, np.stack([on_obj, around])), run(False, np.stack([on_obj, around]))
    assert not np.array_equal(within[2], mixed[2])  # the other region's partners no longer vote
    near = np.linalg.norm(within[1] - t_gt, axis=1) < 0.1 * obj.diameter
    assert near.any() and rotation_angle_deg(within[0][near], R_gt[None]).min() < 10
    # one region holding everything: within-region pairs are all pairs
    one = np.stack([both])
    for x, y in zip(run(True, one), run(False, one)):
        assert np.array_equal(x, y)


def test_max_groups_keeps_the_regions_that_match_the_model_best(toolbox_case):
    obj, _, _, _, R_gt, t_gt, _ = toolbox_case
    case = _object_and_surroundings(toolbox_case)
    _, _, _, _, on_obj, around = case

    def run(details, **choice):
        # the larger table-and-clutter region first: its size must not win it the place
        return _grouped(case, np.stack([around, on_obj]), pairs_within_group=True, details=details, **choice)

    details: dict = {}
    R, t, _ = run(details, max_groups=1)
    q = details["group_quality"]
    assert q.shape == (2,) and 0 < q[0] < q[1] <= 1  # a share of the region's pairs
    assert np.all(details["cluster_group"] == 1) and 1 <= len(R) <= 3
    near = np.linalg.norm(t - t_gt, axis=1) < 0.1 * obj.diameter
    assert near[0] and rotation_angle_deg(R[:1], R_gt[None])[0] < 10
    # the first keep_groups regions stay whatever their quality (an object's own-label segments)
    kept: dict = {}
    run(kept, max_groups=0, keep_groups=1)
    assert np.all(kept["cluster_group"] == 0)
