"""The train-mode forward of the PEM (Official: PEM/model/pose_estimation_model.py:Net.forward in
training mode): templates re-encoded from `tem{k}_*`, the similarity after every coarse and fine
block, the fine stage run from a noisy GT pose. The loss is `sam6d.training.loss`; inference
(`PoseEstimationModel.estimate`) never runs this.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch

from ...errors import InputError
from .layers import gather_tokens
from .model import _check
from .ops import furthest_point_sample

if TYPE_CHECKING:
    from .model import PoseEstimationModel

__all__ = ["InitPose", "TrainOutput", "template_views", "train_forward"]


InitPose = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


@dataclass
class TrainOutput:
    """What the train-mode forward computes (B samples, one object each; normalised units = m / scale).

    scale (B,) = radius + 1e-6 with radius (m) the max norm of all template points of the sample;
    dense_pm (B,N,3) observed points, camera frame; dense_po (B,Nf,3) template points after FPS,
    object frame; sparse_pm / sparse_po (B,S,3) the coarse FPS subsets; gt_R (B,3,3), gt_t (B,3)
    normalised; init_R / init_t the noisy pose the fine stage started from (detached);
    coarse_logits / fine_logits: one (B,1+S,1+S) / (B,1+N,1+Nf) similarity per block, row/col 0 = bg.
    details (only with return_details): intermediate features for parity checks.
    """

    scale: torch.Tensor
    dense_pm: torch.Tensor
    dense_po: torch.Tensor
    sparse_pm: torch.Tensor
    sparse_po: torch.Tensor
    gt_R: torch.Tensor
    gt_t: torch.Tensor
    init_R: torch.Tensor
    init_t: torch.Tensor
    coarse_logits: list[torch.Tensor]
    fine_logits: list[torch.Tensor]
    details: dict[str, torch.Tensor]


def template_views(batch: dict[str, Any]) -> list[int]:
    """The template view numbers k present as `tem{k}_rgb/_choose/_pts` (official: 1 and 2)."""
    views, k = [], 1
    while f"tem{k}_rgb" in batch:
        views.append(k)
        k += 1
    return views


def train_forward(
    net: PoseEstimationModel,
    batch: dict[str, torch.Tensor],
    init_pose: InitPose | tuple[torch.Tensor, torch.Tensor],
    *,
    return_details: bool = False,
) -> TrainOutput:
    """The official train-mode forward (`Net.forward` in `model.train()`), per-block similarities out.

    batch: pts (B,N,3) camera frame m; rgb (B,3,224,224) BGR-normalised crop; rgb_choose (B,N);
    rotation_label (B,3,3) and translation_label (B,3) m (object -> camera); for each template
    view k = 1, 2, ...: tem{k}_rgb (B,3,224,224), tem{k}_choose (B,P), tem{k}_pts (B,P,3) object
    frame m. init_pose: a callable (gt_R, gt_t normalised) -> (init_R, init_t) drawing the
    fine-stage start pose (`sam6d.training.noise.PoseNoise`), or the two tensors themselves.

    Steps as the official code: radius from all template points; every point / (radius + 1e-6);
    the template views' features at their chosen pixels, FPS of the V·P template points to
    fine_npoint; the coarse stage on the FPS-196 subsets; the fine stage on the observed points
    moved into the object frame by init_pose (PE of the observed side first, then the template
    side: the BatchNorm running statistics update in that order). No pose is solved.
    """
    cfg = net.config
    views = template_views(batch)
    missing = {"pts", "rgb", "rgb_choose", "rotation_label", "translation_label"} - set(batch)
    missing |= {f"tem{k}_{s}" for k in views for s in ("choose", "pts")} - set(batch)
    if missing or not views:
        raise InputError(f"PEM training batch lacks {sorted(missing) or ['tem1_rgb']}")
    pts = batch["pts"].float()
    _check("pts", pts, (None, None, 3))
    b, n = pts.shape[:2]
    tem_pts = torch.cat([batch[f"tem{k}_pts"].float() for k in views], dim=1)  # (B,V·P,3)
    tem_choose = torch.cat([batch[f"tem{k}_choose"] for k in views], dim=1).long()  # (B,V·P)
    p = batch[f"tem{views[0]}_pts"].shape[1]
    if tem_pts.shape[1] != p * len(views):
        raise InputError("every template view must have the same number of points")
    radius = torch.linalg.norm(tem_pts, dim=2).amax(dim=1)  # (B,) m
    scale = radius + 1e-6
    dense_pm = pts / scale[:, None, None]
    tem_norm = tem_pts / scale[:, None, None]
    gt_R = batch["rotation_label"].float()
    gt_t = batch["translation_label"].float() / scale[:, None]
    with torch.autocast(pts.device.type, enabled=False):
        fps_t = furthest_point_sample(tem_norm, cfg.fine_npoint)  # (B,Nf)
    dense_po = gather_tokens(tem_norm, fps_t)
    # one ViT pass over the observed and template crops; features only where they are used
    fe = net.feature_extraction
    images = torch.cat([batch["rgb"]] + [batch[f"tem{k}_rgb"] for k in views], dim=0)  # ((1+V)·B,3,H,W)
    fe._check_choose(batch["rgb"], batch["rgb_choose"])
    ar = torch.arange(b, device=pts.device)
    view = torch.div(fps_t, p, rounding_mode="floor")  # 0-based view
    image = torch.cat([ar.repeat_interleave(n), ((1 + view) * b + ar[:, None]).reshape(-1)])
    pix = torch.cat([batch["rgb_choose"].long().reshape(-1), torch.gather(tem_choose, 1, fps_t).reshape(-1)])
    feats = fe.rgb_net.features_at(images, image, pix)
    dense_fm = feats[: b * n].view(b, n, -1)
    dense_fo = feats[b * n :].view(b, fps_t.shape[1], -1)
    # coarse stage, similarity after every block
    obs = net.observe(dense_pm, dense_fm)
    fps_o = net._sample(dense_po, None)
    sparse_po, sparse_fo = gather_tokens(dense_po, fps_o), gather_tokens(dense_fo, fps_o)
    geo_o = net.sparse_geo(sparse_po)
    cpm = net.coarse_point_matching
    coarse_logits = cpm.block_logits(cpm.tokens(obs.sparse_fm), obs.geo, cpm.tokens(sparse_fo), geo_o)
    # fine stage from the noisy GT pose
    if callable(init_pose):
        init_R, init_t = init_pose(gt_R, gt_t)
    else:
        init_R, init_t = init_pose
    init_R, init_t = init_R.to(pts).detach(), init_t.to(pts).detach()
    fpm = net.fine_point_matching
    p1_ = (dense_pm - init_t.unsqueeze(1)) @ init_R
    pe_m = fpm.PE(p1_)
    pe_o = fpm.PE(dense_po)
    fine_logits = fpm.block_logits(
        fpm.tokens(dense_fm, pe_m), obs.geo, obs.fps_idx, fpm.tokens(dense_fo, pe_o), geo_o, fps_o
    )
    details: dict[str, torch.Tensor] = {}
    if return_details:
        details = {
            "radius": radius,
            "dense_fm": dense_fm,
            "dense_fo": dense_fo,
            "tem_fps_idx": fps_t,
            "fps_idx_m": obs.fps_idx,
            "fps_idx_o": fps_o,
            "sparse_fm": obs.sparse_fm,
            "sparse_fo": sparse_fo,
            "geo_m": obs.geo,
            "geo_o": geo_o,
            "fine_pe_in_m": p1_,
            "fine_pe_out_m": pe_m,
            "fine_pe_out_o": pe_o,
        }
    return TrainOutput(
        scale=scale,
        dense_pm=dense_pm,
        dense_po=dense_po,
        sparse_pm=obs.sparse_pm,
        sparse_po=sparse_po,
        gt_R=gt_R,
        gt_t=gt_t,
        init_R=init_R,
        init_t=init_t,
        coarse_logits=coarse_logits,
        fine_logits=fine_logits,
        details=details,
    )
