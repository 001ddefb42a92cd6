"""Optimiser and learning-rate schedule of the PEM training
(Official: gorilla build_optimizer + WarmupCosineLR as PEM/train.py uses them).

Adam over every trainable parameter (lr 1e-4, betas (0.5, 0.999), eps 1e-6, no weight decay) and
gorilla's `WarmupCosineLR`, stepped once per iteration after `optimizer.step()`:

    wf(k) = 1 if k >= warmup_iters else warmup_factor * (1 - k / warmup_iters) + k / warmup_iters
    lr(k) = base_lr * (wf(k) * 0.5 * (1 + cos(pi * cycle_factor * k / max_iters)))

The cosine runs from iteration 0 (it does not restart after the warm-up), so iteration 0 uses
1e-7 and the warm-up ends at 9.99993e-5. ``k`` is the optimiser step, not the micro-batch: with
gradient accumulation the schedule advances once per accumulated step.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from torch.optim.lr_scheduler import LRScheduler

__all__ = ["warmup_cosine_factor", "WarmupCosineLR", "build_optimizer"]


def warmup_cosine_factor(
    k: int, max_iters: int = 600_000, warmup_iters: int = 1000, warmup_factor: float = 0.001, cycle_factor: float = 1.0
) -> float:
    """lr(k) / base_lr of the official schedule (python float, the official operation order)."""
    if k >= warmup_iters:
        wf = 1.0
    else:
        alpha = k / warmup_iters
        wf = warmup_factor * (1 - alpha) + alpha
    return wf * 0.5 * (1.0 + math.cos(math.pi * cycle_factor * k / max_iters))


class WarmupCosineLR(LRScheduler):
    """gorilla `WarmupCosineLR` (linear warm-up, `start_cos_after_warmup=False`) as a torch scheduler.

    Its state_dict holds `last_epoch` (= the next iteration) and the settings, so a resumed run
    continues on the same curve.
    """

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        max_iters: int = 600_000,
        warmup_iters: int = 1000,
        warmup_factor: float = 0.001,
        cycle_factor: float = 1.0,
        last_epoch: int = -1,
    ):
        self.max_iters = int(max_iters)
        self.warmup_iters = int(warmup_iters)
        self.warmup_factor = float(warmup_factor)
        self.cycle_factor = float(cycle_factor)
        super().__init__(optimizer, last_epoch)

    def factor(self, k: int) -> float:
        return warmup_cosine_factor(k, self.max_iters, self.warmup_iters, self.warmup_factor, self.cycle_factor)

    def get_lr(self) -> list[float]:  # type: ignore[override]
        f = self.factor(self.last_epoch)
        return [float(base) * f for base in self.base_lrs]

    def lr_at(self, k: int) -> list[float]:
        """The learning rates that iteration k uses, without stepping."""
        f = self.factor(k)
        return [float(base) * f for base in self.base_lrs]


def build_optimizer(
    params: Iterable[torch.nn.Parameter],
    lr: float = 1e-4,
    betas: tuple[float, float] = (0.5, 0.999),
    eps: float = 1e-6,
    weight_decay: float = 0.0,
) -> torch.optim.Adam:
    """The official Adam: one group of every parameter that requires grad."""
    return torch.optim.Adam(
        [p for p in params if p.requires_grad],
        lr=lr,
        betas=(float(betas[0]), float(betas[1])),
        eps=eps,
        weight_decay=weight_decay,
    )
