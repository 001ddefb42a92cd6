"""Built-in pose stage: ICP convergence, nearest-point grid, hypothesis NMS, estimator on rendered depth."""

import numpy as np
import pytest
import torch

from sam6d.geometry.transforms import rotation_about_axis, rotation_angle_deg
from sam6d.pose.builtin import BuiltinPoseEstimator, diverse_top, observed_points, prepare_pose_grid
from sam6d.pose.icp import IcpSchedule, icp_point_to_plane, skew_exp
from sam6d.pose.nn_grid import ModelPointGrid
from sam6d.pose.refiner import DepthIcpRefiner
from sam6d.render import render_views
from sam6d.testing import mssd_reference as mssd
from sam6d.types import Detections, Observation


def _gt_mask(renderer, obj, g, K, w, h):
    return render_views(renderer, obj, g.R[None], g.t[None], K, w, h).mask[0]


def test_skew_exp_matches_rodrigues():
    w = torch.tensor([[0.1, -0.2, 0.3], [0.0, 0.0, 1e-9]], dtype=torch.float64)
    R = skew_exp(w)
    ref = rotation_about_axis(w[0].numpy(), float(w[0].norm()))
    assert np.abs(R[0].numpy() - ref).max() < 1e-12
    assert np.abs(R[1].numpy() - np.eye(3)).max() < 1e-8


def test_grid_lookup_is_nearest_for_points_near_the_surface(tiny_scene):
    objects, _ = tiny_scene
    obj = objects[0]
    from sam6d.geometry.mesh_ops import sample_surface_colored

    pts, nrm, col = sample_surface_colored(obj, 3000, seed=0)
    grid = ModelPointGrid.build(pts, nrm, col, obj.diameter, resolution=64)
    rng = np.random.default_rng(1)
    q = torch.from_numpy(obj.points + rng.normal(0, 0.002, obj.points.shape).astype(np.float32))
    exact = torch.cdist(q, grid.points).argmin(1)
    approx = grid.lookup(q)
    d_exact = (grid.points[exact] - q).norm(dim=1)
    d_approx = (grid.points[approx] - q).norm(dim=1)
    assert (approx == exact).float().mean() > 0.97
    assert float((d_approx - d_exact).max()) < 0.003


@pytest.fixture(params=["compiled", "torch"])
def icp_path(request, monkeypatch):
    """Run a test with the compiled ICP kernel and with the torch code."""
    from sam6d.pose import icp_kernel

    if request.param == "compiled":
        pytest.importorskip("numba")
    else:
        monkeypatch.setenv("SAM6D_ICP_KERNEL", "torch")
    icp_kernel._kernel.cache_clear()
    assert icp_kernel.kernel_available() == (request.param == "compiled")
    yield request.param
    icp_kernel._kernel.cache_clear()


@pytest.mark.parametrize("candidates", [1, 6])
def test_icp_kernel_sums_match_the_torch_code(candidates):
    pytest.importorskip("numba")
    from sam6d.pose.icp import _normal_equations_torch
    from sam6d.pose.icp_kernel import _kernel, normal_equations

    _kernel.cache_clear()
    rng = np.random.default_rng(1)
    pts = rng.normal(0, 0.03, (500, 3)).astype(np.float32)
    nrm = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    grid = ModelPointGrid.build(pts, nrm, np.abs(nrm), 0.15, resolution=16, candidates=6)
    G, H, N = 2, 6, 90
    obs = torch.from_numpy(pts[rng.integers(0, 500, (G, N))] * 0.9 + [0.0, 0.0, 0.5]).float()
    R = skew_exp(torch.from_numpy(rng.normal(0, 0.2, (H, 3))).float())
    t = torch.tensor([0.0, 0.0, 0.5]) + torch.from_numpy(rng.normal(0, 0.01, (H, 3))).float()
    sets = torch.tensor([0, 1, 0, 1, 1, 0])
    centre = obs.mean(1)
    thr, hub = 0.02, 0.002
    A, b, w = normal_equations(
        R.numpy(), t.numpy(), obs.numpy(), sets.numpy(), centre.numpy(), grid, candidates, thr, hub
    )
    lookup = grid.lookup
    grid.lookup = lambda q, candidates=None, _c=candidates: lookup(q, _c)  # same candidates as the kernel
    table = torch.cat([grid.points, grid.normals], 1)
    A_t, b_t, w_t = _normal_equations_torch(R, t, obs[sets], centre[sets], table, grid, thr, hub)
    assert w.min() > 1  # points matched: the sums are not trivially zero
    np.testing.assert_allclose(w, w_t.numpy(), rtol=1e-4)
    np.testing.assert_allclose(A, A_t.numpy(), rtol=1e-3, atol=1e-6 * np.abs(A).max())
    np.testing.assert_allclose(b, b_t.numpy(), rtol=1e-3, atol=1e-6 * np.abs(b).max())


def test_fitness_kernel_matches_the_torch_code(renderer, tiny_scene):
    pytest.importorskip("numba")
    from sam6d.pose.icp import _fitness_terms_torch
    from sam6d.pose.icp_kernel import _kernel, fitness_terms

    _kernel.cache_clear()
    objects, img = tiny_scene
    obj, g = objects[1], img.gt[1]
    obs = Observation(img.rgb, img.depth, img.K)
    mask = _gt_mask(renderer, obj, g, img.K, 320, 240) & (obs.depth > 0)
    from sam6d.pose.builtin import BuiltinPoseConfig

    pts, rgb = observed_points(obs, mask, obj.diameter, BuiltinPoseConfig())
    grid = prepare_pose_grid(type("T", (), {"extras": {}, "object": obj})())
    rng = np.random.default_rng(0)
    H = 8
    R = torch.from_numpy(np.stack([rotation_about_axis(rng.normal(size=3), a) @ g.R for a in np.linspace(0, 0.6, H)]))
    t = torch.from_numpy(g.t + rng.normal(0, 0.004, (H, 3)) * (np.arange(H) > 0)[:, None])
    R, t = R.float(), t.float()
    o, c = torch.from_numpy(pts)[None], torch.from_numpy(rgb)[None]
    sets = torch.zeros(H, dtype=torch.long)
    depth, K = torch.from_numpy(obs.depth), torch.from_numpy(obs.K.astype(np.float32))
    inlier_m, margin = 0.02 * obj.diameter, 0.01
    got = fitness_terms(
        R.numpy(), t.numpy(), o.numpy(), c.numpy(), sets.numpy(), grid, 6, inlier_m, 6, obs.depth, obs.K, margin
    )
    want = _fitness_terms_torch(R, t, o[sets], c[sets], grid, inlier_m, 6, depth, K, margin)
    assert got[0][0] > 0.8 and got[0][-1] < got[0][0]  # the true pose fits, the turned ones less
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b.numpy(), atol=2e-3)


def test_icp_converges_from_a_perturbed_pose(renderer, tiny_scene, icp_path):
    objects, img = tiny_scene
    obj, g = objects[1], img.gt[1]
    obs = Observation(img.rgb, img.depth, img.K)
    mask = _gt_mask(renderer, obj, g, img.K, 320, 240) & (obs.depth > 0)
    from sam6d.pose.builtin import BuiltinPoseConfig

    pts, _ = observed_points(obs, mask, obj.diameter, BuiltinPoseConfig())
    grid_tpl = type("T", (), {"extras": {}, "object": obj})()
    grid = prepare_pose_grid(grid_tpl)
    dR = rotation_about_axis([0.3, 1.0, 0.2], np.radians(8))
    R0 = torch.from_numpy((dR @ g.R)[None]).float()
    t0 = torch.from_numpy((g.t + [0.012, -0.008, 0.01])[None]).float()
    o = torch.from_numpy(pts)[torch.randperm(len(pts), generator=torch.Generator().manual_seed(0))[:800]]
    R, t = icp_point_to_plane(R0, t0, o, grid, obj.diameter, IcpSchedule(iterations=20, start=0.2, end=0.01))
    assert float(rotation_angle_deg(R[0].numpy(), g.R)) < 0.5
    assert np.linalg.norm(t[0].numpy() - g.t) < 0.006  # sliding along the visible planes is weakly observed


def test_diverse_top_skips_near_duplicates():
    R = torch.eye(3).repeat(4, 1, 1)
    R[2] = torch.from_numpy(rotation_about_axis([0, 0, 1], np.radians(90))).float()
    t = torch.tensor([[0, 0, 1.0], [0, 0, 1.001], [0, 0, 1.0], [0.5, 0, 1.0]])
    score = torch.tensor([0.9, 0.8, 0.7, 0.6])
    keep = diverse_top(R, t, score, 3, min_deg=10, min_trans=0.01)
    assert keep.tolist() == [0, 2, 3]  # 1 duplicates 0
    if torch.cuda.is_available():  # hypotheses on the GPU: same choice, on their device
        on_gpu = diverse_top(R.cuda(), t.cuda(), score.cuda(), 3, min_deg=10, min_trans=0.01)
        assert on_gpu.device.type == "cuda" and on_gpu.tolist() == [0, 2, 3]


def test_grid_to_moves_every_tensor_once():
    rng = np.random.default_rng(0)
    pts = rng.normal(0, 0.05, (200, 3)).astype(np.float32)
    grid = ModelPointGrid.build(pts, pts, np.abs(pts), 0.2, resolution=8)
    assert grid.to("cpu") is grid
    moved = grid.to("meta")
    assert all(getattr(moved, k).device.type == "meta" for k in ("points", "normals", "colors", "index", "origin"))
    assert moved.cell == grid.cell and grid.points.device.type == "cpu"


def test_estimator_recovers_pose_from_a_true_mask(renderer, tiny_scene, tiny_templates):
    objects, img = tiny_scene
    obs = Observation(img.rgb, img.depth, img.K)
    est = BuiltinPoseEstimator()
    for obj, g, tpl in zip(objects, img.gt, tiny_templates):
        mask = _gt_mask(renderer, obj, g, img.K, 320, 240)
        R, t, score = est.estimate_one(
            obs, mask, tpl, torch.from_numpy(obs.depth), torch.from_numpy(obs.K.astype(np.float32))
        )
        assert mssd(R, t, g.R, g.t, obj.points) < 0.05 * obj.diameter, obj.label
        assert 0.3 < score <= 1.0


def test_estimator_gives_no_pose_for_empty_or_tiny_masks(tiny_scene, tiny_templates):
    _, img = tiny_scene
    obs = Observation(img.rgb, img.depth, img.K)
    H, W = obs.depth.shape
    masks = np.zeros((2, H, W), bool)
    masks[1, 10:13, 10:13] = True  # 9 pixels < min_points
    det = Detections.empty(H, W)
    det = Detections(
        np.array([1, 1]),
        masks,
        np.zeros((2, 4), np.float32),
        *(np.ones(2, np.float32),) * 5,
        np.zeros(2, np.int64),
        np.arange(2),
    )
    poses = BuiltinPoseEstimator()(obs, det, {1: tiny_templates[0]})
    assert len(poses) == 0 and poses.R.shape == (0, 3, 3)


def test_refiner_improves_a_perturbed_pose(renderer, tiny_scene, tiny_templates):
    objects, img = tiny_scene
    obj, g, tpl = objects[0], img.gt[0], tiny_templates[0]
    obs = Observation(img.rgb, img.depth, img.K)
    mask = _gt_mask(renderer, obj, g, img.K, 320, 240)
    from sam6d.types import PoseEstimates

    R0 = rotation_about_axis([1, 0, 0], np.radians(5)) @ g.R
    poses = PoseEstimates(
        np.array([1]),
        R0[None].astype(np.float32),
        (g.t + [0.006, 0, 0])[None].astype(np.float32),
        np.array([0.5], np.float32),
        np.array([0.5], np.float32),
        np.array([0]),
        mask[None],
    )
    out = DepthIcpRefiner()(obs, poses, {1: tpl})
    before = mssd(poses.R[0], poses.t[0], g.R, g.t, obj.points)
    after = mssd(out.R[0], out.t[0], g.R, g.t, obj.points)
    assert after < 0.7 * before and after < 0.006
    assert out.scores[0] > 0.3
