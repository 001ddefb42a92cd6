"""Initial-pose noise for training the fine stage (Official: PEM/utils/model_utils.py:aug_pose_noise).

The fine stage is trained from a perturbed ground-truth pose, not from the coarse prediction. Per
batch one rotation standard deviation is drawn from `std_rots` (degrees); each sample gets three
angles ~ N(0, std) clamped to ±`max_rot`, composed on the object side as
``init_R = gt_R @ Rz(a0) @ Rx(a1) @ Ry(a2)``, and a translation offset ~ N(0, std_trans) per axis
clamped to ±`max_trans`, in **normalised units** (metres / (radius + 1e-6)); z stays >= 1e-6.

Unlike the official code (numpy global RNG for the std, torch global RNG for the rest, so runs are
not reproducible), every draw comes from one explicit `torch.Generator`, in the order: std index,
angles (B,3), translation (B,3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["PoseNoise", "noisy_pose", "rotation_zxy"]


def rotation_zxy(angles_deg: torch.Tensor) -> torch.Tensor:
    """(B,3) degrees (a0, a1, a2) -> (B,3,3) = Rz(a0) @ Rx(a1) @ Ry(a2), as the official matrices."""
    a = angles_deg * math.pi / 180.0
    c, s = torch.cos(a), torch.sin(a)
    one, zero = torch.ones_like(a[:, 0]), torch.zeros_like(a[:, 0])
    rz = torch.stack([c[:, 0], -s[:, 0], zero, s[:, 0], c[:, 0], zero, zero, zero, one], 1).view(-1, 3, 3)
    rx = torch.stack([one, zero, zero, zero, c[:, 1], -s[:, 1], zero, s[:, 1], c[:, 1]], 1).view(-1, 3, 3)
    ry = torch.stack([c[:, 2], zero, s[:, 2], zero, one, zero, -s[:, 2], zero, c[:, 2]], 1).view(-1, 3, 3)
    return rz @ rx @ ry


def noisy_pose(
    gt_R: torch.Tensor,
    gt_t: torch.Tensor,
    std_rot: float,
    angles_raw: torch.Tensor,
    trans_raw: torch.Tensor,
    max_rot: float = 45.0,
    max_trans: float = 0.8,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The official perturbation from given draws (parity with stored draws).

    gt_R (B,3,3), gt_t (B,3) normalised; angles_raw (B,3) degrees and trans_raw (B,3) normalised,
    before their clamps (std_rot only documents the draw). Returns detached (init_R, init_t).
    """
    del std_rot
    R = gt_R @ rotation_zxy(angles_raw.to(gt_R).clamp(-max_rot, max_rot))
    t = gt_t + trans_raw.to(gt_t).clamp(-max_trans, max_trans)
    t = torch.cat([t[:, :2], t[:, 2:].clamp(min=1e-6)], dim=1)
    return R.detach(), t.detach()


@dataclass
class PoseNoise:
    """Callable `(gt_R (B,3,3), gt_t (B,3) normalised) -> (init_R, init_t)` drawing from `generator`.

    Defaults are the official ones. The generator may live on any device; draws are moved to the
    pose's device. `last_draws` keeps (std_rot, angles_raw, trans_raw) of the latest call.
    """

    generator: torch.Generator
    std_rots: tuple[float, ...] = (15.0, 10.0, 5.0, 1.25, 1.0)
    max_rot: float = 45.0
    std_trans: tuple[float, float, float] = (0.2, 0.2, 0.2)
    max_trans: float = 0.8

    def __post_init__(self) -> None:
        self.last_draws: tuple[float, torch.Tensor, torch.Tensor] | None = None

    def __call__(self, gt_R: torch.Tensor, gt_t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        g, b = self.generator, gt_R.shape[0]
        dev = g.device
        std_rot = float(self.std_rots[int(torch.randint(len(self.std_rots), (1,), generator=g, device=dev))])
        angles = torch.randn(b, 3, generator=g, device=dev) * std_rot
        trans = torch.randn(b, 3, generator=g, device=dev) * torch.tensor(self.std_trans, device=dev)
        self.last_draws = (std_rot, angles, trans)
        return noisy_pose(
            gt_R, gt_t, std_rot, angles.to(gt_R.device), trans.to(gt_R.device), self.max_rot, self.max_trans
        )
