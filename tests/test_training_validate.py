"""The training validation hook: `sam6d eval` on a small BOP set every N steps, AR in log.csv."""

from __future__ import annotations

import csv

import pytest
import torch

from sam6d.errors import InputError
from sam6d.training.config import TrainConfig


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    """A 4-image training set and a separate 2-image validation set of the same object (other seed)."""
    pytest.importorskip("pybullet")
    from sam6d.data import procedural
    from sam6d.data.synth import SynthConfig, synthesize
    from sam6d.training.data import open_train_source

    root = tmp_path_factory.mktemp("val_hook")
    small = dict(n_distractors=1, width=320, height=240)
    train = synthesize(
        [procedural.toolbox(1)],
        root / "train",
        SynthConfig(images_per_scene=4, split="train_pbr", seed=0, **small),
        progress=False,
    )
    val = synthesize(
        [procedural.toolbox(1)], root / "val", SynthConfig(images_per_scene=2, seed=11, **small), progress=False
    )
    open_train_source(train).templates.prepare()
    return train, val


def test_validation_hook_logs_ar(sets, tmp_path):
    """2 steps through `sam6d train pem --val-every 2 --val-dataset`: one validation, AR in [0, 1] logged."""
    from sam6d.cli import main

    train, val = sets
    torch.set_num_threads(1)  # robust on a shared 2-core machine
    out = tmp_path / "run"
    argv = [
        "train",
        "pem",
        "--data",
        str(train),
        "--out",
        str(out),
        "--model",
        "tiny",
        "--batch-size",
        "2",
        "--steps",
        "2",
        "--warmup",
        "1",
        "--lr",
        "1e-3",
        "--workers",
        "0",
        "--no-progress",
        "--set",
        "color_augment=false",
        "--set",
        "log_every=1",
        "--val-every",
        "2",
        "--val-dataset",
        str(val),
    ]
    assert main(argv) == 0
    with open(out / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["step"] for r in rows] == ["0", "1"]
    assert rows[0]["val_ar"] == ""  # validated after the 2nd step only
    last = rows[-1]
    for key in ("val_ar", "val_ar_vsd", "val_ar_mssd", "val_ar_mspd"):
        assert 0.0 <= float(last[key]) <= 1.0, key
    parts = [float(last[k]) for k in ("val_ar_vsd", "val_ar_mssd", "val_ar_mspd")]
    assert float(last["val_ar"]) == pytest.approx(sum(parts) / 3)
    ev = out / "val" / "step0000002"
    assert (ev / "eval" / "scores.json").is_file() and not (ev / "weights.pth").exists()
    # the hook does not change the trajectory: the same run without it ends with the same weights
    from sam6d.training.trainer import train as run

    plain = run(
        TrainConfig(
            data=str(train),
            out=str(tmp_path / "plain"),
            model="tiny",
            batch_size=2,
            max_steps=2,
            warmup_iters=1,
            lr=1e-3,
            num_workers=0,
            progress=False,
            color_augment=False,
        )
    )
    a = torch.load(out / "checkpoint_step0000002.pth", weights_only=True)["model"]
    b = torch.load(plain.checkpoint, weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_trained_checkpoint_runs_in_the_stock_backend(sets, tmp_path):
    """A weights file of any architecture preset goes through the stock `sam6d` backend
    (pose.checkpoint=): load_pem_checkpoint builds the preset the file records."""
    from sam6d.pose.pem.checkpoint import load_pem_checkpoint
    from sam6d.pose.pem.config import PEM_PRESETS, PemConfig
    from sam6d.pose.pem.model import build_pem
    from sam6d.stages import POSE_ESTIMATORS, StageSpec
    from sam6d.training.validate import save_weights, validation_settings

    net = build_pem(PemConfig(**PEM_PRESETS["tiny"]))
    tiny = save_weights(tmp_path / "tiny.pth", net, TrainConfig(model="tiny").to_dict())
    assert validation_settings(tiny, ["pose.chunk_size=4"]) == [
        f"pose.checkpoint={tiny.resolve()}",
        "pose.chunk_size=4",
    ]
    loaded = load_pem_checkpoint(tiny)
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in net.state_dict().items())
    stage = POSE_ESTIMATORS.build(StageSpec("sam6d", (("checkpoint", str(tiny)),)))
    assert sum(p.numel() for p in stage.model.parameters()) == sum(p.numel() for p in net.parameters())
    wrong = save_weights(tmp_path / "wrong.pth", net, TrainConfig().to_dict())  # says base, holds tiny
    with pytest.raises(InputError, match="does not match the PEM model"):
        load_pem_checkpoint(wrong)


def test_validation_settings_are_checked_before_training(sets, tmp_path):
    train, _ = sets
    with pytest.raises(InputError, match="val_every needs val_data"):
        TrainConfig(data=str(train), val_every=5).validate()
    cfg = TrainConfig.load(None, val_settings="pose.chunk_size=4", val_every="3", val_data=str(tmp_path))
    assert cfg.val_settings == ("pose.chunk_size=4",) and cfg.val_every == 3
    from sam6d.training.trainer import train as run

    with pytest.raises(InputError):
        run(
            TrainConfig(
                data=str(train),
                out=str(tmp_path / "r"),
                model="tiny",
                batch_size=2,
                max_steps=1,
                num_workers=0,
                progress=False,
                val_every=1,
                val_data=str(tmp_path / "missing"),
            )
        )
