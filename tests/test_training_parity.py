"""Training parity with the official step (`pem_train.pt`, vectors README §6): loss, gradients, Adam, schedule.

The vectors are `tests/data/vectors/pem_train_subset.pt` (a 3 MB part of the shared 14 MB file; the
weights come from `pem_small.pt`, bit-identical per the README), so a bare clone runs these.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from sam6d.training.golden import compare_train_step, load_train_vectors, run_train_step
from sam6d.training.loss import PemLoss, clamp_total
from sam6d.training.noise import PoseNoise, noisy_pose
from sam6d.training.schedule import WarmupCosineLR, build_optimizer, warmup_cosine_factor

VECTORS = Path(__file__).resolve().parent / "data" / "vectors"


@pytest.fixture(scope="module")
def train_vectors():
    if not (VECTORS / "pem_train_subset.pt").exists():
        pytest.fail(f"training vectors not found in {VECTORS}; they are tracked in git")
    return load_train_vectors(VECTORS)


@pytest.fixture(scope="module")
def step(train_vectors):
    return run_train_step(train_vectors)


def test_lr_schedule_is_the_official_one(train_vectors):
    lrs = train_vectors["optimizer"]["lr_schedule"]["lr_at_iteration"]
    for k, want in lrs.items():
        assert abs(1e-4 * warmup_cosine_factor(int(k)) - want) <= 1e-12, k
    # the torch scheduler walks the same curve, one step per iteration
    opt = build_optimizer([torch.nn.Parameter(torch.zeros(1))])
    sched = WarmupCosineLR(opt)
    seen = {}
    for k in range(1002):
        seen[k] = opt.param_groups[0]["lr"]
        opt.step()
        sched.step()
    for k in ("0", "1", "2", "10", "100", "500", "999", "1000", "1001"):
        assert abs(seen[int(k)] - lrs[k]) <= 1e-12, k
    assert opt.defaults["betas"] == (0.5, 0.999) and opt.defaults["eps"] == 1e-6


def test_pose_noise_reproduces_the_stored_draws(train_vectors):
    r = train_vectors["rng"]
    R, t = noisy_pose(r["gt_R"], r["gt_t_norm"], r["std_rot"], r["angles_deg_raw"], r["trans_noise_raw"])
    torch.testing.assert_close(R, r["init_R"], atol=1e-6, rtol=0)
    torch.testing.assert_close(t, r["init_t"], atol=1e-6, rtol=0)
    err_deg = torch.rad2deg(torch.arccos(((r["gt_R"].transpose(1, 2) @ R).diagonal(dim1=1, dim2=2).sum(1) - 1) / 2))
    assert 5 < float(err_deg.min()) and float(err_deg.max()) < 45  # README: about 19 and 15 degrees


def test_pose_noise_generator_is_explicit_and_reproducible():
    gt_R, gt_t = torch.eye(3).expand(4, 3, 3), torch.tensor([[0.0, 0.0, 5.0]]).expand(4, 3)
    a = PoseNoise(torch.Generator().manual_seed(3))(gt_R, gt_t)
    torch.manual_seed(123)  # the global RNG plays no part
    b = PoseNoise(torch.Generator().manual_seed(3))(gt_R, gt_t)
    c = PoseNoise(torch.Generator().manual_seed(4))(gt_R, gt_t)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]) and not torch.equal(a[0], c[0])
    assert float((a[1] - gt_t).abs().max()) <= 0.8 and bool((a[1][:, 2] >= 1e-6).all())
    noise = PoseNoise(torch.Generator().manual_seed(0), std_rots=(60.0,))
    R, _ = noise(gt_R, gt_t)
    ang = noise.last_draws[1]
    assert float(ang.abs().max()) > 45  # raw draws exceed the clamp ...
    torch.testing.assert_close(R, noisy_pose(gt_R, gt_t, 60.0, ang, noise.last_draws[2])[0])  # ... which is applied


def test_clamp_at_100_per_sample_before_the_mean(train_vectors):
    cc = train_vectors["loss_clamp_case"]
    terms = [cc["end_points"][k].clone().requires_grad_(True) for k in ("coarse_loss0", "fine_loss0")]
    loss = clamp_total(terms)
    loss.backward()
    assert float(loss.detach()) == pytest.approx(float(cc["out"]["loss"]), rel=1e-6)
    assert torch.equal(terms[0].grad, cc["grad_coarse_loss0"]) and torch.equal(terms[1].grad, cc["grad_fine_loss0"])


def test_train_step_losses_match_official(step, train_vectors):
    ld, got = train_vectors["loss"]["loss_dict"], step.loss.log_dict()
    assert step.loss.loss_keys == train_vectors["loss"]["loss_term_keys"]
    for k in train_vectors["loss"]["loss_term_keys"] + ["loss"]:
        assert got[k] == pytest.approx(float(ld[k]), rel=1e-5), k
    assert got["loss"] == pytest.approx(30.942678, rel=1e-6)
    for k in ("coarse_acc", "coarse_fg_num", "fine_fg_num", "coarse_dis", "fine_dis"):
        assert got[k] == pytest.approx(float(ld[k]), rel=1e-5), k


def test_train_step_labels_and_sampling_are_exact(step, train_vectors):
    li, f = train_vectors["loss_internals"], train_vectors["features"]
    for s in ("coarse", "fine"):
        assert torch.equal(step.loss.labels[s].label1, li[s]["label1"])
        assert torch.equal(step.loss.labels[s].label2, li[s]["label2"])
        assert int((step.loss.labels[s].label2 == 0).sum()) == int(li[s]["n_bg_label2"].sum()) > 0
    for k in ("tem_fps_idx", "fps_idx_m", "fps_idx_o"):
        assert torch.equal(step.out.details[k], f[k].long()), k


def test_train_step_gradients_match_official(step, train_vectors):
    glob = train_vectors["grad_global_norm_f64"]
    assert len(train_vectors["grads"]) == 260
    for k, g_ref in train_vectors["grads"].items():
        tol = 1e-4 * max(float(g_ref.abs().max()), 1e-4 * glob)
        assert float((step.grads[k] - g_ref).abs().max()) <= tol, k
    assert sorted(k for k, g in step.grads.items() if g is None) == sorted(train_vectors["grad_none"])
    assert step.grad_norm == pytest.approx(train_vectors["grad_global_norm_f32"], rel=1e-5)


def test_train_step_adam_and_batchnorm_match_official(step, train_vectors):
    params = dict(step.net.named_parameters())
    for k, want in train_vectors["optimizer"]["params_after_step"].items():
        assert float((params[k].detach() - want).abs().max()) <= 1e-6, k
        assert not torch.equal(params[k].detach(), step.params_before[k]) or k.endswith("proj_k.bias"), k
    for k, want in train_vectors["bn_buffers_after_forward"].items():
        torch.testing.assert_close(step.bn_after_forward[k].double(), want.double(), atol=1e-6, rtol=1e-6)
    assert step.lr_used == train_vectors["optimizer"]["lr_used_iter0"]
    assert abs(step.lr_next - train_vectors["optimizer"]["lr_after_one_scheduler_step"]) <= 1e-12


def test_every_parity_check_passes(step, train_vectors):
    checks = compare_train_step(train_vectors, step)
    assert len(checks) >= 50
    assert [c.name for c in checks if not c.ok] == []


def test_block_logits_end_with_the_inference_logits(step, train_vectors):
    """The training forward's last-block similarity is the inference forward's (the same modules)."""
    net = step.net
    out = step.out
    cpm = net.coarse_point_matching
    obs = net.observe(out.dense_pm, out.details["dense_fm"], out.details["fps_idx_m"])
    with torch.no_grad():
        t_o = cpm.tokens(out.details["sparse_fo"])
        blocks = cpm.block_logits(cpm.tokens(obs.sparse_fm), obs.geo, t_o, out.details["geo_o"])
        last = cpm(cpm.tokens(obs.sparse_fm), obs.geo, t_o, out.details["geo_o"])
    assert len(blocks) == net.config.coarse_nblock and torch.equal(blocks[-1], last)


def test_loss_runs_under_autocast_in_float32(step):
    out = step.out
    half = type(out)(
        **{
            **out.__dict__,
            "coarse_logits": [a.detach().bfloat16() for a in out.coarse_logits],
            "fine_logits": [a.detach().bfloat16() for a in out.fine_logits],
        }
    )
    lo = PemLoss()(half)
    assert lo.loss.dtype == torch.float32
    assert float(lo.loss) == pytest.approx(float(step.loss.loss), rel=2e-2)
