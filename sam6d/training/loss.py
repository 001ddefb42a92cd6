"""The PEM training loss (Official: PEM/utils/loss_utils.py).

For each stage (coarse: the FPS-196 sparse sets; fine: the dense sets) and each block b with
similarity logits A_b (B, 1+N1, 1+N2) (row/column 0 = background token):

* ground truth in the object frame, normalised units: ``g = (P1 - t) @ R`` (i.e. Rᵀ(p - t));
* ``D = sqrt(|g|² - 2 g·P2 + |P2|²)`` (the official expansion, clamped at 0);
* ``label1[i] = argmin_j D[i, j] + 1`` if ``min_j D[i, j] <= thresh`` (inclusive) else 0 (bg);
  ``label2[j]`` likewise over i;
* ``l1 = mean_i CE(A_b[:, 1+i, :], label1[i])`` (softmax over the N2+1 columns),
  ``l2 = mean_j CE(A_b[:, :, 1+j], label2[j])`` (softmax over the N1+1 rows);
* ``{stage}_loss{b} = 0.5 (l1 + l2)`` per sample.

The total is ``clamp(Σ_terms loss[sample], max=100).mean()``: a sample at or above 100 contributes
100 and no gradient. Logged (not in the loss): ``{stage}_acc`` (raw-logit argmax of the last block's
observed rows, bg column included, == label1), ``{stage}_fg_num`` and ``{stage}_dis`` (mean
distance of the predicted foreground correspondences, normalised units).

All loss math runs in float32, also under autocast.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

if TYPE_CHECKING:
    from ..pose.pem.train_forward import TrainOutput

__all__ = ["StageLabels", "correspondence_labels", "stage_loss", "clamp_total", "PemLoss", "LossOutput"]


@dataclass
class StageLabels:
    """gt_pts (B,N1,3) normalised object frame; dis1 (B,N1), dis2 (B,N2); label1 (B,N1), label2 (B,N2) int64."""

    gt_pts: torch.Tensor
    dis1: torch.Tensor
    dis2: torch.Tensor
    label1: torch.Tensor
    label2: torch.Tensor


@torch.no_grad()
def correspondence_labels(
    p1: torch.Tensor, p2: torch.Tensor, gt_R: torch.Tensor, gt_t: torch.Tensor, thresh: float = 0.15
) -> StageLabels:
    """CE targets of one stage: p1 (B,N1,3) observed (camera frame), p2 (B,N2,3) template (object
    frame), gt_R (B,3,3), gt_t (B,3), all normalised; thresh in normalised units (inclusive)."""
    from ..pose.pem.ops import pairwise_sq_distance

    p1, p2 = p1.float(), p2.float()
    gt_pts = (p1 - gt_t.float().unsqueeze(1)) @ gt_R.float()
    d = torch.sqrt(pairwise_sq_distance(gt_pts, p2))
    dis1, idx1 = d.min(dim=2)
    dis2, idx2 = d.min(dim=1)
    label1 = torch.where(dis1 <= thresh, idx1 + 1, torch.zeros_like(idx1))
    label2 = torch.where(dis2 <= thresh, idx2 + 1, torch.zeros_like(idx2))
    return StageLabels(gt_pts, dis1, dis2, label1, label2)


def stage_loss(logits: list[torch.Tensor], labels: StageLabels, p2: torch.Tensor, name: str) -> dict[str, torch.Tensor]:
    """Per-sample terms of one stage: {name}_loss{b} (B,) for every block, {name}_acc, _fg_num, _dis (B,)."""
    out: dict[str, torch.Tensor] = {}
    for b, a in enumerate(logits):
        a = a.float()
        l1 = F.cross_entropy(a.transpose(1, 2)[:, :, 1:], labels.label1, reduction="none").mean(1)
        l2 = F.cross_entropy(a[:, :, 1:], labels.label2, reduction="none").mean(1)
        out[f"{name}_loss{b}"] = 0.5 * (l1 + l2)
    with torch.no_grad():
        pred = logits[-1][:, 1:, :].float().argmax(dim=2)  # (B,N1), 0 = bg
        out[f"{name}_acc"] = (pred == labels.label1).float().mean(1)
        fg = (pred > 0).float()
        out[f"{name}_fg_num"] = fg.sum(1)
        idx = (pred - 1).clamp(min=0)
        pred_pts = torch.gather(p2.float(), 1, idx.unsqueeze(2).expand(-1, -1, 3))
        dist = torch.norm(pred_pts - labels.gt_pts, dim=2)
        out[f"{name}_dis"] = (dist * fg).sum(1) / (fg.sum(1) + 1e-8)
    return out


def clamp_total(terms: list[torch.Tensor], clamp: float = 100.0) -> torch.Tensor:
    """Official total: per-sample sum of the (B,) terms, clamped at `clamp` (no gradient there), batch mean."""
    total = terms[0]
    for t in terms[1:]:
        total = total + t
    return torch.clamp(total, max=clamp).mean()


@dataclass
class LossOutput:
    """loss () the clamped batch mean; terms {key: (B,)} every per-sample value; labels per stage."""

    loss: torch.Tensor
    terms: dict[str, torch.Tensor]
    labels: dict[str, StageLabels] = field(default_factory=dict)

    def log_dict(self) -> dict[str, float]:
        """The official `Loss` dict as python floats: loss and every term's batch mean."""
        d = {"loss": float(self.loss.detach())}
        d.update({k: float(v.detach().float().mean()) for k, v in self.terms.items()})
        return d

    @property
    def loss_keys(self) -> list[str]:
        return [k for k in self.terms if "_loss" in k]


@dataclass
class PemLoss:
    """Callable TrainOutput -> LossOutput. Defaults are the paper's (0.15 / 0.15, clamp 100)."""

    coarse_thresh: float = 0.15
    fine_thresh: float = 0.15
    clamp: float = 100.0

    def __call__(self, out: TrainOutput) -> LossOutput:
        coarse = correspondence_labels(out.sparse_pm, out.sparse_po, out.gt_R, out.gt_t, self.coarse_thresh)
        fine = correspondence_labels(out.dense_pm, out.dense_po, out.gt_R, out.gt_t, self.fine_thresh)
        terms = stage_loss(out.coarse_logits, coarse, out.sparse_po, "coarse")
        terms.update(stage_loss(out.fine_logits, fine, out.dense_po, "fine"))
        loss_terms = [v for k, v in terms.items() if "_loss" in k]
        loss = clamp_total(loss_terms, self.clamp)
        terms["total_unclamped"] = torch.stack(loss_terms).detach().sum(0)  # (B,)
        return LossOutput(loss=loss, terms=terms, labels={"coarse": coarse, "fine": fine})
