"""Training settings with the paper's defaults
(Official: `PEM/config/base.yaml`, `PEM/train.py`), from a JSON/TOML file.

`TrainConfig` is flat so that a file, the CLI (`--set key=value`) and a checkpoint all use the same
names. `TrainConfig.load(path)` reads JSON or TOML (a `[train]` table or the top level);
`resume_mismatch(a, b)` lists the settings that differ between a checkpoint and a new run.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..pose.pem.config import PEM_PRESETS

__all__ = ["TrainConfig", "pem_config", "sample_config", "resume_mismatch"]

_TINY_POINTS = {"n_sample_observed_point": 256, "n_sample_template_point": 500}

# Settings that may change on --resume (they do not change the trajectory).
_RESUME_FREE = {
    "out",
    "num_workers",
    "log_every",
    "ckpt_every",
    "stop_after",
    "tensorboard",
    "progress",
    "device",
    "init",
    "val_every",
    "val_data",
    "val_split",
    "val_preset",
    "val_settings",
}


@dataclass
class TrainConfig:
    """Every training setting (units: metres, iterations = optimiser steps). Defaults: the paper's."""

    data: str = ""  # BOP folder (e.g. `sam6d synth` output) or MegaPose shard folder
    split: str | None = None  # BOP split (default: train_pbr, train, test, first present)
    out: str = "runs/pem"
    model: str = "base"  # architecture: a sam6d.pose.pem.config.PEM_PRESETS key
    init: str = ""  # "", "mae:PATH" (MAE ViT-B) or "pem:PATH" (released PEM, fine-tuning)
    seed: int = 1
    # optimisation (Official: PEM/config/base.yaml optimizer / lr_scheduler)
    batch_size: int = 28  # global batch per optimiser step (all ranks x accumulation)
    grad_accum: int = 1
    max_steps: int = 600_000  # schedule horizon and run length
    lr: float = 1e-4
    betas: tuple[float, float] = (0.5, 0.999)
    eps: float = 1e-6
    weight_decay: float = 0.0
    warmup_iters: int = 1000
    warmup_factor: float = 0.001
    grad_clip: float = 0.0  # 0 = none (official)
    amp: str = "none"  # none | bf16 | fp16 (GPU)
    # loss and pose noise (Official: PEM/utils/loss_utils.py, PEM/utils/model_utils.py:aug_pose_noise)
    coarse_thresh: float = 0.15
    fine_thresh: float = 0.15
    loss_clamp: float = 100.0
    noise_std_rots: tuple[float, ...] = (15.0, 10.0, 5.0, 1.25, 1.0)
    noise_max_rot: float = 45.0
    noise_std_trans: float = 0.2
    noise_max_trans: float = 0.8
    # data (Official: PEM/provider/training_dataset.py)
    samples_per_epoch: int = 0  # 0: one per image; official 1,120,000 (40,000 steps x 28)
    n_sample_observed_point: int = 2048
    n_sample_template_point: int = 5000
    color_augment: bool = True
    num_workers: int = 4
    # bookkeeping
    log_every: int = 10
    ckpt_every: int = 40_000  # official: one checkpoint per epoch of 40,000 steps
    stop_after: int = 0  # stop (with a checkpoint) after this many steps of this run
    tensorboard: bool = False
    progress: bool = True
    device: str = ""  # "" = cuda if available else cpu
    # validation: `sam6d eval` (sam6d.eval.runner.run_dataset) on a small BOP set, rank 0 (validate.py)
    val_every: int = 0  # every N steps; 0 = never
    val_data: str = ""  # BOP folder (models/ + a split with ground truth)
    val_split: str | None = None  # its split (default: the BopDataset default)
    val_preset: str = "builtin-pem"  # pipeline preset; its pose stage gets the current weights
    val_settings: tuple[str, ...] = ()  # extra dotted pipeline settings, e.g. ("pose.chunk_size=4",)

    @classmethod
    def load(cls, path: str | Path | None = None, **overrides: Any) -> TrainConfig:
        raw: dict[str, Any] = {}
        if path:
            p = Path(path)
            if not p.is_file():
                raise InputError(f"training config file not found: '{p}'")
            text = p.read_text()
            if p.suffix == ".toml":
                import tomllib

                raw = tomllib.loads(text)
            else:
                raw = json.loads(text)
            raw = raw.get("train", raw)
        raw.update({k: v for k, v in overrides.items() if v is not None})
        return cls.from_dict(raw)

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> TrainConfig:
        names = {f.name: f for f in fields(cls)}
        bad = sorted(set(raw) - set(names))
        if bad:
            raise InputError(f"unknown training settings {bad}; known: {sorted(names)}")
        cfg = cls()
        vals = {}
        for k, v in raw.items():
            default = getattr(cfg, k)
            if isinstance(default, tuple) and isinstance(v, (list, tuple, str)):
                items = [v] if isinstance(v, str) else v  # one value from the CLI (`--set key=value`)
                v = tuple(type(default[0])(x) for x in items) if default else tuple(items)
            elif isinstance(default, bool) and isinstance(v, str):
                v = v.lower() in ("1", "true", "yes", "on")
            elif isinstance(default, (int, float)) and not isinstance(default, bool) and isinstance(v, str):
                v = type(default)(v)
            vals[k] = v
        out = replace(cfg, **vals)
        out.validate()
        return out

    def validate(self) -> None:
        if self.model not in PEM_PRESETS:
            raise InputError(f"unknown model preset {self.model!r}; use one of {sorted(PEM_PRESETS)}")
        if self.amp not in ("none", "bf16", "fp16"):
            raise InputError(f"amp must be none, bf16 or fp16, got {self.amp!r}")
        if self.batch_size < 1 or self.grad_accum < 1 or self.max_steps < 1:
            raise InputError("batch_size, grad_accum and max_steps must be positive")
        if self.val_every < 0:
            raise InputError(f"val_every must be >= 0, got {self.val_every}")
        if self.val_every and not self.val_data:
            raise InputError("val_every needs val_data: a small BOP dataset folder to validate on")
        if self.init and self.init.split(":", 1)[0] not in ("mae", "pem"):
            raise InputError(f"init must be 'mae:PATH' or 'pem:PATH', got {self.init!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def pem_config(cfg: TrainConfig):
    from ..pose.pem.config import PemConfig

    return PemConfig(**PEM_PRESETS[cfg.model])


def sample_config(cfg: TrainConfig):
    from .samples import SampleConfig

    n_obs, n_tem = cfg.n_sample_observed_point, cfg.n_sample_template_point
    if cfg.model == "tiny" and (n_obs, n_tem) == (2048, 5000):
        n_obs, n_tem = _TINY_POINTS["n_sample_observed_point"], _TINY_POINTS["n_sample_template_point"]
    return SampleConfig(n_sample_observed_point=n_obs, n_sample_template_point=n_tem, color_augment=cfg.color_augment)


def resume_mismatch(saved: dict[str, Any], now: TrainConfig) -> list[str]:
    """'name: checkpoint X, now Y' for every trajectory-changing setting that differs."""
    cur = now.to_dict()
    out = []
    for k, v in saved.items():
        if k in _RESUME_FREE or k not in cur:
            continue
        a, b = (list(v) if isinstance(v, (list, tuple)) else v), (list(cur[k]) if isinstance(cur[k], tuple) else cur[k])
        if a != b:
            out.append(f"{k}: checkpoint {v!r}, now {cur[k]!r}")
    return out
