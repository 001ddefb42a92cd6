"""PEM point ops against the official pointnet2 semantics (vectors/pem_ops.pt) and hand-made cases."""

from __future__ import annotations

import pytest
import torch

from sam6d.errors import InputError
from sam6d.pose.pem import ops
from sam6d.pose.pem.fps_cpu import furthest_point_sample_blocked
from sam6d.pose.pem.ops import ball_query, furthest_point_sample, gather_points, pairwise_sq_distance, query_and_group

# ---- golden vectors ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "case", ["fps0_uniform", "fps1_gauss_metres", "fps2_shell", "fps3_m_equals_N", "fps4_camera_frame_offset"]
)
def test_fps_matches_official(pem_ops, case):
    c = pem_ops["fps"][case]
    idx = furthest_point_sample(c["xyz"], c["npoint"])
    assert idx.dtype == torch.int64 and idx.shape == c["idx"].shape
    assert torch.equal(idx, c["idx"].long())


@pytest.mark.parametrize(
    "case", ["bq_centres_r0.1_ns32", "bq_centres_r0.2_ns64", "bq_self_r0.1_ns32", "bq_self_r0.2_ns64"]
)
def test_ball_query_matches_official(pem_ops, case):
    c = pem_ops["ball_query"][case]
    idx = ball_query(c["new_xyz"], c["xyz"], c["radius"], c["nsample"])
    assert idx.dtype == torch.int64
    assert torch.equal(idx, c["idx"].long())
    if "grouped" in c:
        grouped = query_and_group(c["xyz"], c["new_xyz"], c["radius"], c["nsample"])
        assert grouped.shape == c["grouped"].shape
        assert torch.equal(grouped, c["grouped"])


def test_ball_query_covers_empty_single_and_overflowing_balls(pem_ops):
    c = pem_ops["ball_query"]["bq_centres_r0.2_ns64"]
    idx = ball_query(c["new_xyz"], c["xyz"], c["radius"], c["nsample"])
    assert (idx[:, 64:68] == 0).all()  # far-away centres: no neighbour
    assert (c["n_inside"] > c["nsample"]).sum() == 39  # overflowing balls are exercised


def test_pairwise_sq_distance_matches_official_expansion(pem_ops):
    c = pem_ops["pairwise_distance"]["pd0_camera_frame_with_bg_point"]
    d = pairwise_sq_distance(c["x"], c["y"])
    assert d.dtype == torch.float32
    # same float32 formula: equal up to rounding of the matmul (the last bits depend on the CPU kernels)
    assert torch.allclose(d, c["sq_dist"], rtol=1e-6, atol=1e-6 * c["sq_dist"].abs().max().item())
    # The expansion is not the exact distance far from the origin: that is the point of the case.
    assert (d.double() - c["sq_dist_float64_exact"]).abs().max() > 1e-4


# ---- hand-made cases --------------------------------------------------------------------------


def test_fps_known_order_on_a_line():
    xyz = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [10, 0, 0]]])
    assert furthest_point_sample(xyz, 4).tolist() == [[0, 3, 2, 1]]


def test_fps_npoint_larger_than_n_repeats_index_zero():
    xyz = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [3, 0, 0]]])
    idx = furthest_point_sample(xyz, 6)
    assert idx.tolist() == [[0, 2, 1, 0, 0, 0]]


def test_fps_batches_are_independent_and_dtype_follows_input():
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(3, 500, 3, generator=g, dtype=torch.float64)
    idx = furthest_point_sample(xyz, 50)
    for b in range(3):
        assert torch.equal(idx[b : b + 1], furthest_point_sample(xyz[b : b + 1], 50))
    assert len(set(idx[0].tolist())) == 50


def _dense_fps(xyz, npoint, monkeypatch):
    """The reference step-by-step loop, whatever the size."""
    with monkeypatch.context() as m:
        m.setattr(ops, "_FPS_BLOCKED_MIN_POINTS", 1 << 62)
        return furthest_point_sample(xyz, npoint)


def _template_like(g, views=6, per_view=3000):
    """Points of a box surface seen from several views (overlapping, some exact duplicates)."""
    pts = (torch.rand(views * per_view, 3, generator=g) - 0.5) * torch.tensor([0.16, 0.1, 0.06])
    side = torch.randint(0, 3, (len(pts),), generator=g)
    rows = torch.arange(len(pts))
    pts[rows, side] = torch.sign(pts[rows, side]) * torch.tensor([0.08, 0.05, 0.03])[side]
    pts[per_view : 2 * per_view] = pts[:per_view]  # a view repeated exactly: ties
    return pts


def test_blocked_fps_equals_reference_loop(monkeypatch):
    """The block-skipping CPU FPS gives the reference indices, ties and degenerate clouds included."""
    g = torch.Generator().manual_seed(3)
    lattice = torch.stack(torch.meshgrid(*[torch.arange(28.0)] * 3, indexing="ij"), -1).reshape(-1, 3) * 0.01
    flat = torch.rand(20000, 3, generator=g)
    flat[:, 2] = 0.25  # zero extent along z
    clouds = {
        "template_like": (_template_like(g), 2048),
        "lattice_with_ties": (lattice[torch.randperm(len(lattice), generator=g)], 1500),
        "flat": (flat, 700),
        "camera_frame_offset": (torch.randn(20000, 3, generator=g) * 0.05 + torch.tensor([0.1, -0.2, 1.5]), 1024),
        "float64": (torch.rand(17000, 3, generator=g, dtype=torch.float64), 300),
    }
    for name, (xyz, npoint) in clouds.items():
        assert len(xyz) >= ops._FPS_BLOCKED_MIN_POINTS, name
        ours = furthest_point_sample(xyz[None], npoint)
        assert torch.equal(ours, _dense_fps(xyz[None], npoint, monkeypatch)), name
    few = torch.rand(40, 3, generator=g)  # npoint > N: the tail repeats index 0
    blocked = torch.from_numpy(furthest_point_sample_blocked(few.numpy(), 60))
    assert torch.equal(blocked, _dense_fps(few[None], 60, monkeypatch)[0])
    assert blocked[40:].eq(0).all()


def test_fps_with_non_finite_points_uses_the_reference_loop(monkeypatch):
    xyz = torch.rand(1, 20000, 3, generator=torch.Generator().manual_seed(0))
    xyz[0, 7, 1] = float("nan")
    assert torch.equal(furthest_point_sample(xyz, 64), _dense_fps(xyz, 64, monkeypatch))


def test_fps_rejects_bad_input():
    with pytest.raises(InputError):
        furthest_point_sample(torch.zeros(10, 3), 4)
    with pytest.raises(InputError):
        furthest_point_sample(torch.zeros(1, 10, 3), 0)
    with pytest.raises(InputError):
        furthest_point_sample(torch.zeros(1, 0, 3), 1)


def test_ball_query_empty_padding_and_strict_radius():
    xyz = torch.tensor([[[5.0, 0, 0], [0.1, 0, 0], [0.5, 0, 0], [0.2, 0, 0], [-0.3, 0, 0]]])
    centres = torch.tensor([[[0.0, 0, 0], [100.0, 0, 0]]])
    idx = ball_query(centres, xyz, 0.5, 6)
    # point 2 lies exactly at r (0.25 == 0.25 in float32): not inside; pad with the first hit (1)
    assert idx[0, 0].tolist() == [1, 3, 4, 1, 1, 1]
    assert idx[0, 1].tolist() == [0] * 6  # empty ball -> zeros
    assert ball_query(centres, xyz, 0.5, 2)[0, 0].tolist() == [1, 3]  # first nsample in index order


def test_ball_query_nsample_larger_than_n_and_chunking(monkeypatch):
    import sam6d.pose.pem.ops as ops

    g = torch.Generator().manual_seed(1)
    xyz = torch.rand(2, 40, 3, generator=g)
    full = ball_query(xyz, xyz, 0.3, 64)
    assert full.shape == (2, 40, 64)
    monkeypatch.setattr(ops, "_BALL_QUERY_CHUNK_ELEMENTS", 100)  # force chunks of one centre
    assert torch.equal(ops.ball_query(xyz, xyz, 0.3, 64), full)
    # brute force reference
    d = ((xyz[:, :, None] - xyz[:, None]) ** 2).sum(-1) < torch.tensor(0.09, dtype=torch.float32)
    for b in range(2):
        for m in range(40):
            hits = torch.nonzero(d[b, m]).flatten().tolist()
            assert full[b, m].tolist() == hits + [hits[0]] * (64 - len(hits))


def test_query_and_group_channels():
    xyz = torch.tensor([[[0.0, 0, 0], [0.05, 0, 0], [1, 1, 1]]])
    g = query_and_group(xyz, xyz, 0.1, 2)
    assert g.shape == (1, 6, 3, 2)
    assert torch.allclose(g[0, :, 0, 1], torch.tensor([0.05, 0, 0, 0.05, 0, 0]))  # centre 0, nbr 1
    assert torch.allclose(g[0, :, 2, 0], torch.tensor([0.0, 0, 0, 1, 1, 1]))  # centre 2 alone


def test_gather_points():
    x = torch.arange(12.0).reshape(1, 4, 3)
    assert gather_points(x, torch.tensor([[3, 0, 3]])).tolist() == [[[9, 10, 11], [0, 1, 2], [9, 10, 11]]]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_ops_on_cuda_match_cpu(pem_ops):
    c = pem_ops["fps"]["fps2_shell"]
    assert torch.equal(furthest_point_sample(c["xyz"].cuda(), c["npoint"]).cpu(), c["idx"].long())
    c = pem_ops["ball_query"]["bq_self_r0.2_ns64"]
    assert torch.equal(
        ball_query(c["new_xyz"].cuda(), c["xyz"].cuda(), c["radius"], c["nsample"]).cpu(), c["idx"].long()
    )
