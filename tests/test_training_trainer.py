"""The training loop: torchrun DDP (gloo) == one process, exact resume, config checks, a tiny run that learns."""

from __future__ import annotations

import csv
import os
import subprocess
import sys

import pytest
import torch

from sam6d.errors import InputError
from sam6d.training.config import TrainConfig, pem_config
from sam6d.training.data import open_train_source
from sam6d.training.trainer import StepBatchSampler, train


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    pytest.importorskip("pybullet")
    from sam6d.data import procedural
    from sam6d.data.synth import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("synth_train")
    synthesize(
        [procedural.toolbox(1)],
        root,
        SynthConfig(n_scenes=1, images_per_scene=4, n_distractors=2, width=320, height=240, split="train_pbr", seed=0),
        progress=False,
    )
    open_train_source(root).templates.prepare()  # rendered once, cached under root/train_templates
    return root


def _cfg(root, out, **kw) -> TrainConfig:
    base = dict(
        data=str(root),
        out=str(out),
        model="tiny",
        batch_size=2,
        max_steps=4,
        warmup_iters=2,
        lr=1e-3,
        num_workers=0,
        log_every=1,
        progress=False,
        ckpt_every=1000,
    )
    base.update(kw)
    return TrainConfig(**base)


def _params(path):
    return torch.load(path, map_location="cpu", weights_only=True)["model"]


def test_step_sampler_splits_the_global_batch_the_same_for_any_world():
    one = list(StepBatchSampler(16, 4, world=1, rank=0, accum=2, start_step=1, max_steps=3))
    r0 = list(StepBatchSampler(16, 4, world=2, rank=0, accum=1, start_step=1, max_steps=3))
    r1 = list(StepBatchSampler(16, 4, world=2, rank=1, accum=1, start_step=1, max_steps=3))
    assert one == [r0[0], r1[0], r0[1], r1[1]]
    assert one[0] == [(0, 4), (0, 5)] and one[2] == [(0, 8), (0, 9)]
    assert list(StepBatchSampler(8, 4, 1, 0, 1, 2, 3))[0] == [(1, 0), (1, 1), (1, 2), (1, 3)]  # next epoch
    with pytest.raises(InputError, match="not divisible"):
        StepBatchSampler(16, 4, world=3, rank=0, accum=1, start_step=0, max_steps=1)


def test_ddp_two_gloo_processes_equal_one_process(synth_root, tmp_path):
    """torchrun, 2 ranks x micro-batch 2 (global 4) == 1 process, 2 accumulated micro-batches of 2, 3 steps."""
    common = [
        "--data",
        str(synth_root),
        "--model",
        "tiny",
        "--batch-size",
        "4",
        "--steps",
        "3",
        "--warmup",
        "1",
        "--lr",
        "1e-3",
        "--workers",
        "0",
        "--no-progress",
        "--set",
        "log_every=1",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node=2",
        "-m",
        "sam6d.cli",
        "train",
        "pem",
        "--out",
        str(tmp_path / "ddp"),
        *common,
    ]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    torch.set_num_threads(1)
    single = train(_cfg(synth_root, tmp_path / "one", batch_size=4, grad_accum=2, max_steps=3, warmup_iters=1))
    a, b = _params(tmp_path / "ddp" / "checkpoint_step0000003.pth"), _params(single.checkpoint)
    init = train.__globals__["build_model"](_cfg(synth_root, tmp_path / "x", batch_size=4)).state_dict()
    moved = max(float((b[k].float() - init[k].float()).abs().max()) for k in b if b[k].is_floating_point())
    worst = max(
        float((a[k].float() - b[k].float()).abs().max()) for k in b if b[k].is_floating_point() and "running_" not in k
    )
    assert moved > 1e-3  # the 3 steps changed the weights ...
    assert worst <= 1e-5  # ... identically in both runs
    with open(tmp_path / "ddp" / "log.csv") as f:
        ddp_loss = [float(r["loss"]) for r in csv.DictReader(f)]
    assert ddp_loss == pytest.approx([h["loss"] for h in single.history], rel=1e-5)


def test_resume_continues_exactly(synth_root, tmp_path):
    full = train(_cfg(synth_root, tmp_path / "full"))
    part = train(_cfg(synth_root, tmp_path / "part", stop_after=2))  # "killed" after step 2
    assert part.step == 2 and part.checkpoint.name == "checkpoint_step0000002.pth"
    rest = train(_cfg(synth_root, tmp_path / "part"), resume=tmp_path / "part")
    assert rest.step == 4
    curve = [h["loss"] for h in part.history + rest.history]
    assert curve == [h["loss"] for h in full.history]
    a, b = _params(full.checkpoint), _params(rest.checkpoint)
    assert all(torch.equal(a[k], b[k]) for k in a)
    with open(tmp_path / "part" / "log.csv") as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [0, 1, 2, 3]
    with pytest.raises(InputError, match=r"settings differ: lr: checkpoint 0\.001, now 0\.002"):
        train(_cfg(synth_root, tmp_path / "part", lr=2e-3), resume=tmp_path / "part")


def test_checkpoint_loads_in_the_pose_backend(synth_root, tmp_path):
    from sam6d.pose.pem.checkpoint import load_pem_checkpoint

    r = train(_cfg(synth_root, tmp_path / "ck", max_steps=1))
    net = load_pem_checkpoint(r.checkpoint, config=pem_config(_cfg(synth_root, tmp_path)))
    ck = _params(r.checkpoint)
    assert all(torch.equal(v, ck[k]) for k, v in net.state_dict().items() if "num_batches" not in k)
    assert not net.training


def test_config_file_and_bad_settings(tmp_path):
    p = tmp_path / "train.toml"
    p.write_text('[train]\nbatch_size = 8\nbetas = [0.9, 0.99]\nmodel = "small"\n')
    cfg = TrainConfig.load(p, lr="3e-4")
    assert (cfg.batch_size, cfg.betas, cfg.model, cfg.lr) == (8, (0.9, 0.99), "small", 3e-4)
    d = TrainConfig()
    assert (d.lr, d.betas, d.eps, d.batch_size, d.max_steps, d.warmup_iters) == (
        1e-4,
        (0.5, 0.999),
        1e-6,
        28,
        600_000,
        1000,
    )
    with pytest.raises(InputError, match="unknown training settings"):
        TrainConfig.load(None, lr_typo=1)
    with pytest.raises(InputError, match="model preset"):
        TrainConfig(model="huge").validate()


def test_tiny_run_loss_falls_fast(synth_root, tmp_path):
    """The default suite's version of the smoke run: 8 steps on 2 images, the loss goes down."""
    r = train(
        _cfg(
            synth_root,
            tmp_path / "fast",
            max_steps=8,
            warmup_iters=1,
            lr=2e-3,
            color_augment=False,
            samples_per_epoch=2,
            batch_size=2,
        )
    )
    assert sum(h["loss"] for h in r.history[-2:]) < sum(h["loss"] for h in r.history[:2])


@pytest.mark.slow
def test_tiny_run_learns(synth_root, tmp_path):
    """Slow smoke run (~100 s on 2 busy cores): the loss falls and the fine accuracy rises within 16 steps."""
    torch.set_num_threads(2)
    r = train(
        _cfg(
            synth_root,
            tmp_path / "learn",
            max_steps=16,
            warmup_iters=1,
            lr=2e-3,
            color_augment=False,
            samples_per_epoch=4,
            batch_size=4,
        )
    )
    first = sum(h["loss"] for h in r.history[:3]) / 3
    last = sum(h["loss"] for h in r.history[-3:]) / 3
    assert last < 0.85 * first
    acc0 = sum(h["fine_acc"] for h in r.history[:3]) / 3
    acc1 = sum(h["fine_acc"] for h in r.history[-3:]) / 3
    assert acc1 > acc0


def test_init_from_mae_weights(tmp_path):
    """--init mae:PATH: the ViT gets the MAE encoder tensors (random ones in MAE's layout here), the rest
    keeps its seeded init, and the unused head is frozen."""
    from sam6d.training.trainer import build_model

    cfg = TrainConfig(model="tiny", data=str(tmp_path), out=str(tmp_path / "o"))
    plain = build_model(cfg)
    vit = plain.feature_extraction.rgb_net.vit
    g = torch.Generator().manual_seed(3)
    mae = {k: torch.randn(v.shape, generator=g) for k, v in vit.state_dict().items() if not k.startswith("head.")}
    torch.save({"model": mae}, tmp_path / "mae.pth")
    net = build_model(
        TrainConfig(model="tiny", data=str(tmp_path), out=str(tmp_path / "o"), init=f"mae:{tmp_path / 'mae.pth'}")
    )
    got = net.feature_extraction.rgb_net.vit.state_dict()
    assert all(torch.equal(got[k], v) for k, v in mae.items())
    rest = [k for k in net.state_dict() if not k.startswith("feature_extraction.rgb_net.vit.")]
    assert rest and all(torch.equal(net.state_dict()[k], plain.state_dict()[k]) for k in rest)
    assert not any(p.requires_grad for p in net.feature_extraction.rgb_net.vit.head.parameters())
