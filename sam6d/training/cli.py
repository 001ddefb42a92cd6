"""``sam6d train pem``: the command-line entry of `sam6d.training.trainer.train`.

    sam6d train pem --data DIR --out runs/pem [--config train.toml] [--set key=value ...]
                    [--model base|small|tiny] [--init pem:PATH|mae:PATH] [--batch-size 28]
                    [--grad-accum 1] [--steps 600000] [--amp bf16] [--workers 4] [--resume PATH]
                    [--val-every N --val-dataset BOP_DIR [--val-split S] [--val-preset P] [--val-set K=V]]

Run it under ``torchrun --nproc_per_node N`` for N processes (DDP). Settings: the config file
first, then the named options, then ``--set`` (names of `TrainConfig`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["_add_train_parser", "cmd_train"]


def _add_train_parser(sub) -> None:
    """Adds ``train`` (with the ``pem`` target) to the ``sam6d`` subcommands."""
    t = sub.add_parser("train", help="train or fine-tune a network (the SAM-6D pose estimation model)")
    tsub = t.add_subparsers(dest="train_target", required=True)
    s = tsub.add_parser(
        "pem",
        help="train the PEM on BOP (e.g. `sam6d synth`) or MegaPose data; torchrun for DDP",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    s.add_argument("--data", default=None, help="BOP folder (models/ + train_pbr/...) or MegaPose shard folder")
    s.add_argument("--split", default=None, help="BOP split folder (default: train_pbr, train or test)")
    s.add_argument("--out", default=None, help="run folder: checkpoints, log.csv (default runs/pem)")
    s.add_argument("--config", type=Path, default=None, help="JSON or TOML file of TrainConfig settings")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any TrainConfig setting")
    s.add_argument("--model", default=None, help="architecture preset: base (released), small, tiny")
    s.add_argument("--init", default=None, help="pem:PATH (released checkpoint, fine-tuning) or mae:PATH")
    s.add_argument("--batch-size", type=int, default=None, help="global batch per step (paper: 28)")
    s.add_argument("--grad-accum", type=int, default=None, help="micro-batches accumulated per step")
    s.add_argument("--steps", type=int, default=None, help="total optimiser steps = schedule length (paper 600000)")
    s.add_argument("--warmup", type=int, default=None, help="warm-up steps (paper 1000)")
    s.add_argument("--lr", type=float, default=None, help="base learning rate (paper 1e-4)")
    s.add_argument("--amp", default=None, choices=["none", "bf16", "fp16"], help="mixed precision on GPU")
    s.add_argument("--workers", type=int, default=None, help="data loading processes per rank")
    s.add_argument("--device", default=None, help="torch device (default cuda:LOCAL_RANK if available, else cpu)")
    s.add_argument("--seed", type=int, default=None)
    s.add_argument("--resume", default=None, help="checkpoint file, or a run folder (its newest checkpoint)")
    s.add_argument("--tensorboard", action="store_true", help="also log to OUT/tensorboard")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument(
        "--val-every", type=int, default=None, help="run `sam6d eval` on --val-dataset every N steps, log AR (rank 0)"
    )
    s.add_argument("--val-dataset", default=None, help="small BOP folder to validate on (models/ + a split with GT)")
    s.add_argument("--val-split", default=None, help="its split folder (default: the BOP reader's)")
    s.add_argument("--val-preset", default=None, help="pipeline preset of the validation (default builtin-pem)")
    s.add_argument(
        "--val-set", action="append", default=None, metavar="KEY=VALUE", help="pipeline setting of the validation"
    )


def cmd_train(args) -> int:
    from ..errors import InputError
    from .config import TrainConfig
    from .trainer import train

    named = {
        "data": args.data,
        "split": args.split,
        "out": args.out,
        "model": args.model,
        "init": args.init,
        "batch_size": args.batch_size,
        "grad_accum": args.grad_accum,
        "max_steps": args.steps,
        "warmup_iters": args.warmup,
        "lr": args.lr,
        "amp": args.amp,
        "num_workers": args.workers,
        "device": args.device,
        "seed": args.seed,
        "val_every": args.val_every,
        "val_data": args.val_dataset,
        "val_split": args.val_split,
        "val_preset": args.val_preset,
        "val_settings": args.val_set,
    }
    if args.tensorboard:
        named["tensorboard"] = True
    if args.no_progress:
        named["progress"] = False
    for item in args.set:
        if "=" not in item:
            raise InputError(f"--set expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        named[k.strip()] = v.split(",") if "," in v else v
    cfg = TrainConfig.load(args.config, **named)
    result = train(cfg, resume=args.resume)
    if result.checkpoint is not None:
        last = result.history[-1] if result.history else {}
        print(f"step {result.step}: loss {last.get('loss', float('nan')):.4f} -> {result.checkpoint}")
    return 0
