"""Validation of PEM weights with the `sam6d eval` machinery (the trainer's `val_every` hook).

    from sam6d.training.validate import validate
    res = validate("runs/pem/checkpoint_step0040000.pth", "data/val_bop", "runs/pem/val/step0040000")
    res["ar"], res["ar_vsd"], res["ar_mssd"], res["ar_mspd"]

`validate` runs `sam6d.eval.runner.run_dataset` (onboarding, every target image through the whole
pipeline, the BOP19 CSV, scoring) on a small BOP set with the weights of one checkpoint in the
`sam6d` pose backend (`PemPoseEstimator`), preset `builtin-pem` unless told otherwise, exactly as a
user would: ``--preset builtin-pem --set pose.checkpoint=PATH`` (`load_pem_checkpoint` builds the
architecture preset the checkpoint records).

`trainer.train` calls `validate` every `val_every` steps on rank 0 (the other ranks wait), on a
weights file `OUT/val/step{N:07d}/weights.pth` (removed afterwards), and saves / restores every RNG state around it,
so a run with validation follows the same trajectory as one without.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from ..errors import InputError

__all__ = [
    "WEIGHTS_FORMAT",
    "save_weights",
    "validation_settings",
    "validate",
    "check_val_dataset",
]

WEIGHTS_FORMAT = "sam6d-pem-weights-1"


def save_weights(path: str | Path, net: torch.nn.Module, config: dict[str, Any]) -> Path:
    """`net`'s weights and the training config (its model preset) as a file `load_pem_checkpoint`
    reads (`model` key, and the architecture preset from `config`); written atomically."""
    from .trainer import _save

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu() for k, v in net.state_dict().items()}
    return _save(p, {"format": WEIGHTS_FORMAT, "model": state, "config": dict(config)})


def validation_settings(checkpoint: str | Path, extra: Sequence[str] = ()) -> list[str]:
    """The pipeline settings that put `checkpoint` in the `sam6d` pose stage."""
    return [f"pose.checkpoint={Path(checkpoint).resolve()}", *extra]


def check_val_dataset(root: str | Path, split: str | None = None):
    """The validation BOP dataset (InputError naming what is missing before any training starts)."""
    from ..io.bop_dataset import BopDataset

    ds = BopDataset(root, split) if split else BopDataset(root)
    if not ds.targets():
        raise InputError(
            f"validation dataset '{ds.split_dir}' has no targets (scene_gt.json or test_targets_bop19.json entries)"
        )
    return ds


def validate(
    checkpoint: str | Path,
    dataset: Any,
    out_dir: str | Path,
    preset: str = "builtin-pem",
    settings: Sequence[str] = (),
    split: str | None = None,
    device: str = "cpu",
    metrics: tuple[str, ...] = ("vsd", "mssd", "mspd"),
    progress: bool = False,
) -> dict[str, Any]:
    """`run_dataset` on `dataset` (a `BopDataset` or its folder) with the weights of `checkpoint` in
    the pose stage of `preset`, results and scores in `out_dir` (a new folder per checkpoint).

    Returns {"ar", "ar_vsd", "ar_mssd", "ar_mspd" (BOP19 average recalls in [0, 1]; a metric not
    scored is absent), "n_images", "seconds", "scores" (path of scores.json), "settings"}.
    """
    from ..eval.runner import run_dataset

    ds = dataset if not isinstance(dataset, (str, Path)) else check_val_dataset(dataset, split)
    t0 = time.perf_counter()
    sets = validation_settings(checkpoint, settings)
    paths = run_dataset(
        ds,
        out_dir,
        preset=preset,
        settings=sets,
        overrides={"device": device},
        metrics=tuple(metrics),
        workers=1,
        progress=progress,
    )
    bop = paths["summary"]["bop19"]
    out: dict[str, Any] = {"ar": float(bop["bop19_average_recall"])}
    for m in metrics:
        key = f"bop19_average_recall_{m}"
        if bop.get(key) is not None:
            out[f"ar_{m}"] = float(bop[key])
    out.update(
        n_images=int(paths["n_images"]), seconds=time.perf_counter() - t0, scores=str(paths["scores"]), settings=sets
    )
    return out
