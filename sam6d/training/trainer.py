"""The PEM training loop: one process (CPU or GPU) or `torchrun` + DistributedDataParallel.

    from sam6d.training.config import TrainConfig
    from sam6d.training.trainer import train
    result = train(TrainConfig(data="synth_out", model="base", init="pem:sam-6d-pem-base.pth"))

* **Batches.** Step s uses items [s·B, (s+1)·B) of its epoch (B = `batch_size`, the global batch),
  cut into W·A micro-batches of B/(W·A) (W ranks, A = `grad_accum`); micro-batch j = a·W + rank.
  The samples and the fine-stage pose noise of micro-batch j are seeded by (seed, step, j) only, so
  2 ranks x 2 and 1 rank with 2 accumulated micro-batches of 2 see the same data and noise, and a
  resumed run continues exactly. BatchNorm statistics are per micro-batch (per GPU, as the
  official DataParallel run): a single process matches DDP when it uses the same micro-batch size.
* **Optimiser.** Adam + warm-up cosine per step (`schedule.py`); gradients averaged over ranks
  (DDP) and micro-batches; optional clipping; AMP (bf16, or fp16 with a GradScaler) on GPU.
* **Checkpoints** (`checkpoint_step{N:07d}.pth`, written to a temporary file then renamed): model
  (loads with `load_pem_checkpoint`), optimiser, scheduler, GradScaler, step, config and the
  torch / CUDA / numpy / python RNG states. `resume` continues from one (or the newest in a
  folder) and refuses a config that changes the trajectory, naming the settings that differ.
* **Logs**: `log.csv` (one row per `log_every` steps: loss, every term, accuracies, lr, replaced
  samples, samples/s), a tqdm bar, TensorBoard when asked and installed.
* **Validation** (`val_every` N > 0): after every N-th step rank 0 writes the weights to
  `OUT/val/step{N:07d}/weights.pth` (removed afterwards) and runs `sam6d eval` on `val_data` with
  them in the `sam6d` pose backend (`validate.validate`, results in `OUT/val/step{N:07d}/eval/`);
  AR and its VSD / MSSD / MSPD parts go to that step's `log.csv` row (`val_ar`, `val_ar_vsd`, ...)
  and TensorBoard (`val/ar`, ...). The other ranks wait; every RNG state is restored afterwards, so
  validation does not change the trajectory. A validation that fails is reported and training goes on.
"""

from __future__ import annotations

import csv
import math
import os
import random
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Sampler

from ..errors import InputError
from .config import TrainConfig, pem_config, resume_mismatch, sample_config
from .data import PemTrainDataset, item_seed, open_train_source
from .loss import PemLoss
from .noise import PoseNoise
from .schedule import WarmupCosineLR, build_optimizer

__all__ = ["StepBatchSampler", "TrainResult", "train", "latest_checkpoint", "build_model"]

CKPT_FORMAT = "sam6d-pem-train-1"
_LOG_KEYS = (
    "loss",
    "coarse_loss0",
    "coarse_loss1",
    "coarse_loss2",
    "fine_loss0",
    "fine_loss1",
    "fine_loss2",
    "coarse_acc",
    "fine_acc",
    "coarse_fg_num",
    "fine_fg_num",
    "coarse_dis",
    "fine_dis",
)
_VAL_KEYS = ("val_ar", "val_ar_vsd", "val_ar_mssd", "val_ar_mspd")


class StepBatchSampler(Sampler):
    """Micro-batches of (epoch, index) for this rank, step by step from `start_step` (see module doc)."""

    def __init__(
        self, n_items: int, batch_size: int, world: int, rank: int, accum: int, start_step: int, max_steps: int
    ):
        if batch_size % (world * accum):
            raise InputError(f"batch_size {batch_size} is not divisible by ranks x grad_accum = {world * accum}")
        self.micro = batch_size // (world * accum)
        self.steps_per_epoch = n_items // batch_size
        if self.steps_per_epoch < 1:
            raise InputError(
                f"the dataset has {n_items} items per epoch, fewer than one batch of {batch_size}; "
                "lower batch_size or raise samples_per_epoch"
            )
        self.B, self.world, self.rank, self.accum = batch_size, world, rank, accum
        self.start, self.stop = int(start_step), int(max_steps)

    def __len__(self) -> int:
        return max(0, self.stop - self.start) * self.accum

    def __iter__(self):
        for step in range(self.start, self.stop):
            epoch, pos = divmod(step, self.steps_per_epoch)
            for a in range(self.accum):
                j = a * self.world + self.rank
                first = pos * self.B + j * self.micro
                yield [(epoch, i) for i in range(first, first + self.micro)]


class _TrainStep(nn.Module):
    """DDP needs a forward: (batch, pose noise) -> (loss (), per-sample terms) through `train_forward`."""

    def __init__(self, net: nn.Module, loss: PemLoss):
        super().__init__()
        self.net, self.loss = net, loss

    def forward(self, batch: dict[str, torch.Tensor], noise: PoseNoise):
        lo = self.loss(self.net.train_forward(batch, noise))  # type: ignore[operator]
        return lo.loss, lo


@dataclass
class TrainResult:
    step: int
    checkpoint: Path | None
    history: list[dict[str, float]] = field(default_factory=list)


def _dist() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return world, int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))


def latest_checkpoint(path: str | Path) -> Path:
    p = Path(path)
    if p.is_dir():
        found = sorted(p.glob("checkpoint_step*.pth"))
        if not found:
            raise InputError(f"no checkpoint_step*.pth in '{p}' to resume from")
        return found[-1]
    if not p.is_file():
        raise InputError(f"checkpoint not found: '{p}'")
    return p


def build_model(cfg: TrainConfig) -> nn.Module:
    """The PEM of `cfg.model`, seeded init (cfg.seed), then `cfg.init` weights; the unused ViT head frozen."""
    from ..pose.pem.model import build_pem

    torch.manual_seed(cfg.seed)
    net = build_pem(pem_config(cfg))
    if cfg.init:
        kind, path = cfg.init.split(":", 1)
        from ..pose.pem import checkpoint as ck

        if kind == "mae":
            ck.load_mae_weights(net.feature_extraction, path)
        else:
            ck.load_pem_checkpoint(path, model=net)
    for p in net.feature_extraction.rgb_net.vit.head.parameters():
        p.requires_grad_(False)  # never used: no gradient (the official Adam skips it too)
    return net


def _rng_state() -> dict[str, Any]:
    state: Any = np.random.get_state()
    name, keys, pos, has_gauss, cached = state
    # plain tensors / numbers only, so the checkpoint loads with torch.load(weights_only=True)
    s = {
        "torch": torch.get_rng_state(),
        "numpy": (name, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached)),
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        s["cuda"] = torch.cuda.get_rng_state_all()
    return s


def _set_rng_state(s: dict[str, Any]) -> None:
    torch.set_rng_state(s["torch"])
    name, keys, pos, has_gauss, cached = s["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    random.setstate(s["python"])
    if "cuda" in s and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])


def _save(path: Path, obj: dict[str, Any]) -> Path:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def _to(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)


def _validate(cfg: TrainConfig, net: nn.Module, step: int, out: Path, device: torch.device) -> dict[str, float]:
    """The validation hook (rank 0): {val_ar, val_ar_vsd, ...} of the weights after `step` steps."""
    from .validate import save_weights, validate

    folder = out / "val" / f"step{step:07d}"
    weights = folder / "weights.pth"
    rng = _rng_state()
    try:
        save_weights(weights, net, cfg.to_dict())
        res = validate(
            weights,
            cfg.val_data,
            folder / "eval",
            preset=cfg.val_preset,
            settings=cfg.val_settings,
            split=cfg.val_split,
            device=str(device),
        )
    except Exception as exc:  # a broken validation must not end a long training run
        print(f"sam6d train: validation after step {step} failed: {type(exc).__name__}: {exc}")
        return {}
    finally:
        _set_rng_state(rng)
        weights.unlink(missing_ok=True)  # the checkpoints keep weights; one copy per validation would add up
    parts = " ".join(f"{k[3:]}={res[k]:.4f}" for k in ("ar_vsd", "ar_mssd", "ar_mspd") if k in res)
    print(
        f"sam6d train: validation after step {step}: AR {res['ar']:.4f} ({parts}) on {res['n_images']} images "
        f"in {res['seconds']:.0f} s -> {folder / 'eval'}"
    )
    return {f"val_{k}": float(v) for k, v in res.items() if k.startswith("ar")}


def train(cfg: TrainConfig, resume: str | Path | None = None, source=None) -> TrainResult:
    """Train (or continue) the PEM as `cfg` says; returns the final step, checkpoint and the logged rows.

    `source`: a training source (`data.open_train_source`) instead of `cfg.data`.
    Run under `torchrun --nproc_per_node N` for N processes (NCCL on GPU, gloo on CPU).
    """
    import torch.distributed as dist

    world, rank, local = _dist()
    if cfg.device:
        device = torch.device(cfg.device)
    else:
        device = torch.device(f"cuda:{local}" if torch.cuda.is_available() else "cpu")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    out = Path(cfg.out)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)

    ckpt = None
    start = 0
    if resume:
        path = latest_checkpoint(resume)
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        if ckpt.get("format") != CKPT_FORMAT:
            raise InputError(f"'{path}' is not a sam6d training checkpoint (format {ckpt.get('format')!r})")
        diff = resume_mismatch(ckpt["config"], cfg)
        if diff:
            raise InputError(f"cannot resume from '{path}': its settings differ: " + "; ".join(diff))
        start = int(ckpt["step"])

    net = build_model(cfg if ckpt is None else TrainConfig.from_dict({**cfg.to_dict(), "init": ""}))
    if ckpt is not None:
        net.load_state_dict(ckpt["model"])
    net.to(device).train()
    step_mod: nn.Module = _TrainStep(net, PemLoss(cfg.coarse_thresh, cfg.fine_thresh, cfg.loss_clamp))
    if world > 1:
        step_mod = nn.parallel.DistributedDataParallel(
            step_mod, device_ids=[device.index] if device.type == "cuda" else None
        )
    opt = build_optimizer(net.parameters(), cfg.lr, cfg.betas, cfg.eps, cfg.weight_decay)
    sched = WarmupCosineLR(opt, cfg.max_steps, cfg.warmup_iters, cfg.warmup_factor)
    amp = cfg.amp if device.type == "cuda" else "none"
    scaler = torch.amp.GradScaler("cuda", enabled=amp == "fp16")
    if ckpt is not None:
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        if "scaler" in ckpt:
            scaler.load_state_dict(ckpt["scaler"])
        _set_rng_state(ckpt["rng"])

    # data
    if source is None:
        if not cfg.data:
            raise InputError(
                "no training data: set data (a BOP folder such as `sam6d synth` output, or MegaPose shards)"
            )
        source = open_train_source(cfg.data, cfg.split)
    if cfg.val_every:
        from .validate import check_val_dataset

        check_val_dataset(cfg.val_data, cfg.val_split)  # before any training: a bad folder fails at once
    if hasattr(source.templates, "prepare"):
        if rank == 0:
            source.templates.prepare()
        if world > 1:
            dist.barrier()
        source.templates.prepare()
    dataset = PemTrainDataset(source, sample_config(cfg), seed=cfg.seed, length=cfg.samples_per_epoch or None)
    stop = cfg.max_steps if not cfg.stop_after else min(cfg.max_steps, start + cfg.stop_after)
    sampler = StepBatchSampler(len(dataset), cfg.batch_size, world, rank, cfg.grad_accum, start, stop)
    loader = DataLoader(
        dataset,
        batch_sampler=sampler,
        num_workers=cfg.num_workers,
        pin_memory=device.type == "cuda",
        worker_init_fn=_worker_init if cfg.num_workers else None,
    )

    # logs
    log_path = out / "log.csv"
    history: list[dict[str, float]] = []
    writer = tb = None
    if rank == 0:
        rows = []
        if start and log_path.exists():  # drop rows past the checkpoint (a run killed after it)
            with open(log_path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) < start]
        f_log = open(log_path, "w", newline="")
        writer = csv.DictWriter(
            f_log,
            fieldnames=["step", "epoch", "lr", *_LOG_KEYS, "n_replaced", "samples_per_s", *_VAL_KEYS],
            extrasaction="ignore",
        )
        writer.writeheader()
        writer.writerows(rows)
        if cfg.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                tb = SummaryWriter(str(out / "tensorboard"))
            except ImportError:
                print("sam6d train: tensorboard is not installed; logging to log.csv only")
    bar = None
    if rank == 0 and cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=stop - start, initial=0, desc="train pem", unit="step", dynamic_ncols=True)

    autocast = (
        (lambda: torch.autocast("cuda", dtype=torch.bfloat16 if amp == "bf16" else torch.float16))
        if amp != "none"
        else nullcontext
    )
    it = iter(loader)
    last_ckpt = None
    t_last, n_last = time.perf_counter(), 0
    for step in range(start, stop):
        opt.zero_grad(set_to_none=True)
        sums = torch.zeros(len(_LOG_KEYS) + 1, dtype=torch.float64)
        for a in range(cfg.grad_accum):
            batch = _to(next(it), device)
            n_rep = float(batch.pop("n_replaced").sum())
            j = a * world + rank
            noise = PoseNoise(
                torch.Generator().manual_seed(item_seed(cfg.seed, step, j)),
                cfg.noise_std_rots,
                cfg.noise_max_rot,
                (cfg.noise_std_trans,) * 3,
                cfg.noise_max_trans,
            )
            sync = a == cfg.grad_accum - 1 or world == 1
            ctx = step_mod.no_sync() if (world > 1 and not sync) else nullcontext()  # type: ignore[operator]
            with ctx:
                with autocast():
                    loss, lo = step_mod(batch, noise)
                scaler.scale(loss / cfg.grad_accum).backward()
            logd = lo.log_dict()
            sums[:-1] += torch.tensor([logd.get(k, float("nan")) for k in _LOG_KEYS], dtype=torch.float64)
            sums[-1] += n_rep
        if cfg.grad_clip > 0:
            scaler.unscale_(opt)
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
        lr = opt.param_groups[0]["lr"]
        scaler.step(opt)
        scaler.update()
        sched.step()
        if world > 1:
            dist.all_reduce(sums)
        means = sums[:-1] / (cfg.grad_accum * world)
        n_last += cfg.batch_size
        row = {
            "step": step,
            "epoch": step // sampler.steps_per_epoch,
            "lr": lr,
            **{k: float(v) for k, v in zip(_LOG_KEYS, means) if not math.isnan(float(v))},
            "n_replaced": int(sums[-1]),
        }
        history.append(row)
        done = step + 1
        validated = bool(cfg.val_every) and done % cfg.val_every == 0
        if validated:
            if rank == 0:
                t_val = time.perf_counter()
                row.update(_validate(cfg, net, done, out, device))
                t_last += time.perf_counter() - t_val  # samples/s counts training only
            if world > 1:
                dist.barrier()
        if rank == 0:
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{row['loss']:.3f}", fine_acc=f"{row.get('fine_acc', 0):.3f}", lr=f"{lr:.2e}")
            if done % cfg.log_every == 0 or done == stop or validated:
                now = time.perf_counter()
                row["samples_per_s"] = n_last / max(now - t_last, 1e-9)
                t_last, n_last = now, 0
                assert writer is not None
                writer.writerow(row)
                f_log.flush()
                if tb is not None:
                    for k, v in row.items():
                        if k not in ("step", "epoch"):
                            tb.add_scalar(f"val/{k[4:]}" if k.startswith("val_") else f"train/{k}", v, step)
        if done % cfg.ckpt_every == 0 or done == stop:
            if rank == 0:
                last_ckpt = _save(
                    out / f"checkpoint_step{done:07d}.pth",
                    {
                        "format": CKPT_FORMAT,
                        "model": net.state_dict(),
                        "optimizer": opt.state_dict(),
                        "scheduler": sched.state_dict(),
                        "scaler": scaler.state_dict(),
                        "step": done,
                        "config": cfg.to_dict(),
                        "rng": _rng_state(),
                    },
                )
            if world > 1:
                dist.barrier()
    if rank == 0:
        f_log.close()
        if bar is not None:
            bar.close()
        if tb is not None:
            tb.close()
    if dataset.replaced and rank == 0:
        print(f"sam6d train: replaced unusable samples in the main process: {dict(dataset.replaced)}")
    return TrainResult(step=stop, checkpoint=last_ckpt if rank == 0 else None, history=history)
