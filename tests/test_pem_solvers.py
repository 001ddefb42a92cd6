"""PEM pose solvers: weighted Procrustes and coarse hypotheses against the official vectors,
fine pose on synthetic correspondences with a known pose, degenerate inputs."""

from __future__ import annotations

import math

import pytest
import torch

from sam6d.errors import InputError
from sam6d.pose.pem.solvers import _inverse_cdf_sample, coarse_pose, fine_pose, soft_assignment, weighted_procrustes


def _rotation(axis, angle, dtype=torch.float32):
    a = torch.tensor(axis, dtype=torch.float64)
    a = a / a.norm()
    K = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=torch.float64)
    return (torch.eye(3, dtype=torch.float64) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K).to(dtype)


def _model_pts(pem_small):
    return pem_small["in_model"] / (pem_small["radius"] + 1e-6)[:, None, None]


# ---- weighted Procrustes (pem_ops) --------------------------------------------------------------


@pytest.mark.parametrize(
    "case",
    [
        "wp0_weights_thresh0",
        "wp1_weights_thresh0.5",
        "wp2_triplets_unit_weights",
        "wp3_reflection",
        "wp4_tiny_weights_eps_matters",
        "wp5_unbatched",
    ],
)
def test_weighted_procrustes_matches_official(pem_ops, case):
    c = pem_ops["weighted_procrustes"][case]
    R, t = weighted_procrustes(c["src"], c["ref"], c["weights"], weight_thresh=c["weight_thresh"], eps=c["eps"])
    assert R.shape == c["R"].shape and t.shape == c["t"].shape
    assert torch.allclose(R, c["R"], atol=1e-5, rtol=0)
    assert torch.allclose(t, c["t"], atol=1e-5, rtol=0)


def test_weighted_procrustes_recovers_a_pose_and_keeps_leading_dims():
    g = torch.Generator().manual_seed(0)
    src = torch.randn(2, 3, 30, 3, generator=g, dtype=torch.float64)
    R0 = _rotation([1, 2, 3], 0.7, torch.float64)
    ref = src @ R0.T + torch.tensor([0.1, -0.2, 3.0], dtype=torch.float64)
    R, t = weighted_procrustes(src, ref, eps=0.0)
    assert R.shape == (2, 3, 3, 3) and t.shape == (2, 3, 3)
    assert torch.allclose(R, R0.expand_as(R), atol=1e-12)
    with pytest.raises(InputError):
        weighted_procrustes(src, ref[..., :2])


# ---- coarse stage (pem_small) -------------------------------------------------------------------

CDF_ATOL = 1e-6  # the CDF from recomputed logits: softmax differs in the last bit between CPU kernels


def test_soft_assignment_masks_and_sharpened_scores(pem_small):
    out = coarse_pose(
        pem_small["coarse_logits"],
        pem_small["sparse_pm"],
        pem_small["sparse_po"],
        _model_pts(pem_small),
        n_proposal1=30,
        n_proposal2=3,
        generator=torch.Generator().manual_seed(0),
        return_details=True,
    )
    d = out.details
    assert torch.equal(d["w1"], pem_small["coarse_w1"]) and torch.equal(d["w2"], pem_small["coarse_w2"])  # argmax masks
    assert torch.allclose(d["P"], pem_small["coarse_P"], rtol=1e-6, atol=0)
    S = soft_assignment(pem_small["coarse_logits"])
    assert torch.equal(S[:, 1:, :].argmax(2) > 0, pem_small["coarse_w1"])
    assert torch.equal(S[:, :, 1:].argmax(1) > 0, pem_small["coarse_w2"])
    A = pem_small["coarse_logits"]
    assert torch.allclose(S, A.softmax(2) * A.softmax(1), rtol=1e-6, atol=0)


def test_sampler_on_stored_P_reproduces_official_cdf_and_indices(pem_small):
    cdf, idx = _inverse_cdf_sample(pem_small["coarse_P"], uniforms=pem_small["coarse_uniforms"])
    assert torch.allclose(cdf, pem_small["coarse_cdf"], atol=CDF_ATOL, rtol=0)
    _check_draws_against_stored(idx, pem_small)  # searchsorted side left (31 exact ties)


def _check_draws_against_stored(idx, pem_small, tol=CDF_ATOL):
    """Draws whose uniform is more than ``tol`` from the stored CDF's bin edges pick the stored index;
    the few others (a CDF a few ulp away may move them) pick a bin whose edges are within ``tol``."""
    cdf, u = pem_small["coarse_cdf"].double(), pem_small["coarse_uniforms"].double()
    ref = pem_small["coarse_sample_idx"]
    lower = torch.cat([torch.zeros_like(cdf[:, :1]), cdf], 1)  # lower[:, i] = cdf[:, i - 1]
    robust = (u - lower.gather(1, ref) > tol) & (cdf.gather(1, ref.clamp(max=cdf.shape[1] - 1)) - u > tol)
    assert robust.float().mean() > 0.95  # ~2 % lie within tol of an edge; 3-4 of them move
    assert torch.equal(idx[robust], ref[robust])
    mine = idx[~robust][:, None]
    rows = torch.nonzero(~robust)[:, 0]
    assert (cdf[rows].gather(1, mine)[:, 0] >= u[~robust] - tol).all()
    assert (lower[rows].gather(1, mine)[:, 0] <= u[~robust] + tol).all()


def test_coarse_pose_sampling_end_to_end(pem_small):
    out = coarse_pose(
        pem_small["coarse_logits"],
        pem_small["sparse_pm"],
        pem_small["sparse_po"],
        _model_pts(pem_small),
        uniforms=pem_small["coarse_uniforms"],
        return_details=True,
    )
    assert torch.allclose(out.details["cdf"], pem_small["coarse_cdf"], atol=CDF_ATOL, rtol=0)
    _check_draws_against_stored(out.details["sample_idx"], pem_small)
    assert torch.allclose(out.R, pem_small["init_R"], atol=1e-5, rtol=0)
    # A generator seeded like the official run draws the same uniforms.
    again = coarse_pose(
        pem_small["coarse_logits"],
        pem_small["sparse_pm"],
        pem_small["sparse_po"],
        _model_pts(pem_small),
        generator=torch.Generator().manual_seed(1234),
        return_details=True,
    )
    assert torch.equal(again.details["sample_idx"], out.details["sample_idx"])
    assert torch.allclose(again.R, pem_small["init_R"], atol=1e-5, rtol=0)


def test_hypotheses_from_stored_samples_match_official(pem_small):
    out = coarse_pose(
        pem_small["coarse_logits"],
        pem_small["sparse_pm"],
        pem_small["sparse_po"],
        _model_pts(pem_small),
        sample_idx=pem_small["coarse_sample_idx"],
        return_details=True,
    )
    d = out.details
    assert torch.allclose(d["triplet_residual"], pem_small["coarse_triplet_residual"], atol=1e-5, rtol=1e-5)
    assert torch.equal(d["top_idx"], pem_small["coarse_top_idx"])
    assert torch.allclose(out.R, pem_small["init_R"], atol=1e-5, rtol=0)
    assert torch.allclose(out.t, pem_small["init_t"], atol=1e-5, rtol=0)
    assert out.valid.all() and (out.score > 0).all()
    assert d["scores"].argmax(1).tolist() == [91, 22]  # README §2.6: selected ranks


def _synthetic(N1=60, N2=80, n_bg_rows=0, dtype=torch.float32, seed=0):
    """Template points p2, observed p1 = R p2[match] + t, logits peaked at the true matches."""
    g = torch.Generator().manual_seed(seed)
    p2 = (torch.rand(N2, 3, generator=g, dtype=torch.float64) - 0.5) * 2
    match = torch.randperm(N2, generator=g)[:N1]
    R0 = _rotation([0.3, -1, 0.5], 1.1, torch.float64)
    t0 = torch.tensor([0.2, -0.1, 8.0], dtype=torch.float64)
    p1 = p2[match] @ R0.T + t0
    logits = torch.zeros(N1 + 1, N2 + 1, dtype=torch.float64)
    logits[torch.arange(1, N1 + 1), match + 1] = 30.0
    logits[0, 1:] = 5.0  # unmatched template points lean to the bg row
    logits[0, match + 1] = 0.0
    if n_bg_rows:  # outlier observed points: bg column wins, far away
        logits[N1 + 1 - n_bg_rows :, :] = 0.0
        logits[N1 + 1 - n_bg_rows :, 0] = 30.0
        p1[N1 - n_bg_rows :] += 50.0
    return (logits[None].to(dtype), p1[None].to(dtype), p2[None].to(dtype), R0.to(dtype), t0.to(dtype))


def test_coarse_pose_recovers_known_pose_and_generator_is_reproducible():
    logits, p1, p2, R0, t0 = _synthetic()
    kw = dict(n_proposal1=300, n_proposal2=40, return_details=True)
    a = coarse_pose(logits, p1, p2, p2, generator=torch.Generator().manual_seed(5), **kw)
    assert a.valid.item()
    assert torch.allclose(a.R[0], R0, atol=1e-5) and torch.allclose(a.t[0], t0, atol=1e-5)
    b = coarse_pose(logits, p1, p2, p2, generator=torch.Generator().manual_seed(5), **kw)
    c = coarse_pose(logits, p1, p2, p2, generator=torch.Generator().manual_seed(6), **kw)
    assert torch.equal(a.details["sample_idx"], b.details["sample_idx"]) and torch.equal(a.R, b.R)
    assert not torch.equal(a.details["sample_idx"], c.details["sample_idx"])


def test_coarse_pose_without_foreground_is_invalid_and_finite():
    logits, p1, p2, _, _ = _synthetic()
    logits = torch.zeros_like(logits)
    logits[:, :, 0] = 30.0  # every observed point picks bg
    logits[:, 0, :] = 30.0  # every template point picks bg
    out = coarse_pose(logits, p1, p2, p2, n_proposal1=90, n_proposal2=10, generator=torch.Generator().manual_seed(0))
    assert not out.valid.item() and out.score.item() == 0.0
    assert torch.equal(out.R[0], torch.eye(3))
    assert torch.allclose(out.t[0], p1[0].mean(0) - p2[0].mean(0))


@pytest.mark.parametrize("kind", ["collinear", "duplicate"])
def test_coarse_pose_degenerate_triplets_give_finite_invalid_pose(kind):
    logits, p1, p2, _, _ = _synthetic(N1=20, N2=20)
    if kind == "collinear":
        s = torch.linspace(-1, 1, 20)[:, None]
        p1, p2 = (s * torch.tensor([1.0, 2, 3]) + 5)[None], (s * torch.tensor([0.0, 1, 0]))[None]
    else:
        p1, p2 = torch.ones(1, 20, 3), torch.zeros(1, 20, 3)
    out = coarse_pose(logits, p1, p2, p2, n_proposal1=60, n_proposal2=10, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(out.R).all() and torch.isfinite(out.t).all() and torch.isfinite(out.score).all()
    assert not out.valid.item()


def test_coarse_pose_rejects_mismatched_shapes(pem_small):
    with pytest.raises(InputError):
        coarse_pose(
            pem_small["coarse_logits"], pem_small["sparse_pm"][:, :10], pem_small["sparse_po"], _model_pts(pem_small)
        )
    with pytest.raises(InputError):
        coarse_pose(
            pem_small["coarse_logits"],
            pem_small["sparse_pm"],
            pem_small["sparse_po"],
            _model_pts(pem_small),
            uniforms=torch.rand(2, 10),
        )


# ---- fine stage ---------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fine_pose_recovers_known_pose(dtype):
    logits, p1, p2, R0, t0 = _synthetic(dtype=dtype)
    out = fine_pose(logits, p1, p2, p2, return_details=True)
    assert out.valid.item()
    assert torch.allclose(out.R[0], R0, atol=1e-5) and torch.allclose(out.t[0], t0, atol=1e-5)
    assert out.score.item() == pytest.approx(1.0, abs=1e-6)
    assert (out.details["label1"] > 0).all() and torch.allclose(
        out.details["corr_weights"], torch.ones(1, 60, dtype=dtype), atol=1e-6
    )


def test_fine_pose_score_counts_foreground_fraction_and_inliers():
    logits, p1, p2, R0, t0 = _synthetic(n_bg_rows=15)
    out = fine_pose(logits.expand(3, -1, -1), p1.expand(3, -1, -1), p2, p2, return_details=True)
    assert torch.allclose(out.R, R0.expand(3, 3, 3), atol=1e-5)
    assert torch.allclose(out.score, torch.full((3,), 45 / 60), atol=1e-6)  # all foreground inliers x 45/60
    assert (out.details["label1"][:, 45:] == 0).all()
    tight = fine_pose(
        logits, p1 + 0.1 * torch.randn(p1.shape, generator=torch.Generator().manual_seed(0)), p2, p2, dist_thresh=1e-9
    )
    assert tight.score.item() == 0.0


def test_fine_pose_all_background_scores_zero_with_finite_pose():
    logits, p1, p2, _, _ = _synthetic()
    logits = torch.zeros_like(logits)
    logits[:, :, 0] = 30.0
    out = fine_pose(logits, p1, p2, p2)
    assert out.score.item() == 0.0 and not out.valid.item()
    assert torch.isfinite(out.R).all() and torch.isfinite(out.t).all()
    assert torch.equal(out.R[0], torch.eye(3))
