"""The official SAM-6D Pose Estimation Model (Official: PEM/model/pose_estimation_model.py:Net).

Units: inputs in metres; inside, points are divided by `radius + 1e-6` (radius = max norm of the
template points, per object); `init_t` is in those normalised units, `pred_t` in metres.
Poses map object to camera: `p_cam = R p_obj + t`.

Entry points
* `build_pem(config)` -> `PoseEstimationModel`; `PemConfig.from_official(pem_small['config'])`.
* `model.prepare_object(dense_po (1,N,3) m, dense_fo (1,N,C)) -> PreparedObject`: everything that
  depends only on the object (radius, normalised points, FPS, sparse set, geometric embedding,
  coarse tokens, fine PE + in_proj tokens). Batch 1 broadcasts against any number of instances.
  Tokens depend on the weights: prepare again after loading new weights.
* `model.estimate(pts, rgb, rgb_choose, model_pts, obj, *, generator, uniforms, return_details)`
  -> dict pred_R (B,3,3), pred_t (B,3) m, pred_pose_score (B,), init_R, init_t (normalised), valid (B,).
* `model(batch)`: the official input dict {pts, rgb, rgb_choose, model, dense_po, dense_fo}.
* `model.train_forward(batch, init_pose)` -> `TrainOutput`: the official train-mode forward
  (Official: PEM/model/pose_estimation_model.py:Net.forward in training mode): templates re-encoded
  from `tem{k}_*`, the similarity after every coarse and fine block, the fine stage run from a noisy
  GT pose (`init_pose`, see `sam6d.training.noise`); implemented in `train_forward.py`.
  The loss lives in `sam6d.training.loss`. Inference is unchanged.

Stage hooks (used by the parity tests and `benchmarks/parity.py`)
* `model.observe(dense_pm_norm, dense_fm, fps_idx=None) -> ObservedSet` (FPS, sparse set, geo_m).
* `model.coarse(observed, obj, model_pts_norm, *, generator, uniforms, sample_idx, return_details)`
  -> (coarse logits (B,1+S,1+S), `solvers.CoarsePose`).
* `model.fine(observed, obj, model_pts_norm, init_R, init_t, *, return_details)`
  -> (fine logits (B,1+N,1+N), `solvers.FinePose`, details: fine_pe_in_m, fine_pe_out_m).
* Module level: `model.geo_embedding(points_with_bg)`, `model.coarse_point_matching(tokens_m, geo_m,
  tokens_o, geo_o)`, `model.fine_point_matching.PE(points)`, `...fine_point_matching(tokens_m, geo_m,
  fps_idx_m, tokens_o, geo_o, fps_idx_o)`; `.tokens(...)` builds the bg-prefixed input tokens.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from ...errors import InputError
from .config import PemConfig
from .feature_extraction import ViTEncoder
from .layers import GeometricStructureEmbedding, gather_tokens
from .matching import CoarsePointMatching, FinePointMatching
from .ops import furthest_point_sample
from .solvers import CoarsePose, FinePose, coarse_pose, fine_pose

if TYPE_CHECKING:
    from .train_forward import InitPose, TrainOutput


@dataclass
class ObservedSet:
    """One batch of observed point sets, normalised units: dense (B,N,3)/(B,N,C), sparse (B,S,·), geo (B,1+S,1+S,H)."""

    dense_pm: torch.Tensor
    dense_fm: torch.Tensor
    fps_idx: torch.Tensor
    sparse_pm: torch.Tensor
    sparse_fm: torch.Tensor
    geo: torch.Tensor


@dataclass
class PreparedObject:
    """Object-side tensors (batch 1, or B for one object per instance), computed once by `prepare_object`.

    radius (Bo,) m; dense_po (Bo,N,3) normalised; dense_fo (Bo,N,C); fps_idx (Bo,S) int64; sparse_po
    (Bo,S,3); sparse_fo (Bo,S,C); geo (Bo,1+S,1+S,H); coarse_tokens (Bo,1+S,H); fine_pe (Bo,N,H);
    fine_tokens (Bo,1+N,H).
    """

    radius: torch.Tensor
    dense_po: torch.Tensor
    dense_fo: torch.Tensor
    fps_idx: torch.Tensor
    sparse_po: torch.Tensor
    sparse_fo: torch.Tensor
    geo: torch.Tensor
    coarse_tokens: torch.Tensor
    fine_pe: torch.Tensor
    fine_tokens: torch.Tensor

    @property
    def batch(self) -> int:
        return self.dense_po.shape[0]


def _check(name: str, x: Any, shape: tuple) -> None:
    """shape entries: int = exact, None = any."""
    ok = torch.is_tensor(x) and x.dim() == len(shape) and all(s is None or d == s for d, s in zip(x.shape, shape))
    if not ok:
        got = tuple(x.shape) if torch.is_tensor(x) else type(x).__name__
        want = "(" + ",".join("*" if s is None else str(s) for s in shape) + ")"
        raise InputError(f"{name} must have shape {want}, got {got}")


class PoseEstimationModel(nn.Module):
    """The PEM network: children feature_extraction, geo_embedding, coarse_point_matching, fine_point_matching."""

    def __init__(self, cfg: PemConfig = PemConfig()):
        super().__init__()
        self.config = cfg
        self.feature_extraction = ViTEncoder(
            cfg.vit_depth,
            cfg.vit_heads,
            cfg.vit_embed_dim,
            cfg.feat_dim,
            cfg.patch_size,
            cfg.img_size,
            cfg.use_pyramid_feat,
        )
        self.geo_embedding = GeometricStructureEmbedding(
            cfg.hidden_dim, cfg.sigma_d, cfg.sigma_a, cfg.angle_k, cfg.reduction_a
        )
        self.coarse_point_matching = CoarsePointMatching(cfg)
        self.fine_point_matching = FinePointMatching(cfg)

    # --- stages ----------------------------------------------------------------------------
    def sparse_geo(self, sparse_pts: torch.Tensor) -> torch.Tensor:
        """Geometric embedding of [bg point, sparse points]: (B,S,3) -> (B,1+S,1+S,H)."""
        bg = torch.full_like(sparse_pts[:, :1], self.config.bg_point)
        return self.geo_embedding(torch.cat([bg, sparse_pts], dim=1))

    def _sample(self, pts: torch.Tensor, fps_idx: torch.Tensor | None) -> torch.Tensor:
        n, s = pts.shape[1], self.config.coarse_npoint
        if n < s:
            raise InputError(f"need at least coarse_npoint={s} points per set, got {n}")
        if fps_idx is None:
            with torch.autocast(pts.device.type, enabled=False):
                fps_idx = furthest_point_sample(pts.float(), s)
        return fps_idx.long()

    def observe(
        self, dense_pm: torch.Tensor, dense_fm: torch.Tensor, fps_idx: torch.Tensor | None = None
    ) -> ObservedSet:
        """Normalised observed points (B,N,3) and features (B,N,C) -> sparse set and its embedding."""
        idx = self._sample(dense_pm, fps_idx)
        sparse_pm, sparse_fm = gather_tokens(dense_pm, idx), gather_tokens(dense_fm, idx)
        return ObservedSet(dense_pm, dense_fm, idx, sparse_pm, sparse_fm, self.sparse_geo(sparse_pm))

    def prepare_object(
        self, dense_po: torch.Tensor, dense_fo: torch.Tensor, fps_idx: torch.Tensor | None = None
    ) -> PreparedObject:
        """Object-side work, once per object: dense_po (Bo,N,3) metres, dense_fo (Bo,N,C) -> PreparedObject."""
        _check("dense_po", dense_po, (None, None, 3))
        _check("dense_fo", dense_fo, (dense_po.shape[0], dense_po.shape[1], self.config.feat_dim))
        radius = torch.linalg.norm(dense_po.float(), dim=2).amax(dim=1)  # (Bo,)
        po = dense_po.float() / (radius[:, None, None] + 1e-6)
        idx = self._sample(po, fps_idx)
        sparse_po, sparse_fo = gather_tokens(po, idx), gather_tokens(dense_fo, idx)
        fpm = self.fine_point_matching
        pe = fpm.PE(po)
        return PreparedObject(
            radius=radius,
            dense_po=po,
            dense_fo=dense_fo,
            fps_idx=idx,
            sparse_po=sparse_po,
            sparse_fo=sparse_fo,
            geo=self.sparse_geo(sparse_po),
            coarse_tokens=self.coarse_point_matching.tokens(sparse_fo),
            fine_pe=pe,
            fine_tokens=fpm.tokens(dense_fo, pe),
        )

    def coarse(
        self,
        obs: ObservedSet,
        obj: PreparedObject,
        model_pts: torch.Tensor,
        *,
        generator: torch.Generator | None = None,
        uniforms: torch.Tensor | None = None,
        sample_idx: torch.Tensor | None = None,
        return_details: bool = False,
    ) -> tuple[torch.Tensor, CoarsePose]:
        """Coarse logits (B,1+S,1+S) and hypothesis pose (normalised units); model_pts normalised."""
        cpm = self.coarse_point_matching
        logits = cpm(cpm.tokens(obs.sparse_fm), obs.geo, obj.coarse_tokens, obj.geo)
        cfg = self.config
        with torch.autocast(logits.device.type, enabled=False):
            pose = coarse_pose(
                logits.float(),
                obs.sparse_pm.float(),
                obj.sparse_po.float(),
                model_pts.float(),
                cfg.n_proposal1,
                cfg.n_proposal2,
                generator=generator,
                uniforms=uniforms,
                sample_idx=sample_idx,
                return_details=return_details,
            )
        return logits, pose

    def fine(
        self,
        obs: ObservedSet,
        obj: PreparedObject,
        model_pts: torch.Tensor,
        init_R: torch.Tensor,
        init_t: torch.Tensor,
        *,
        return_details: bool = False,
    ) -> tuple[torch.Tensor, FinePose, dict]:
        """Fine logits (B,1+N,1+N), pose (normalised units) and PE details; model_pts normalised."""
        fpm = self.fine_point_matching
        p1_ = (obs.dense_pm - init_t.unsqueeze(1)) @ init_R  # observed points in the model frame
        pe_m = fpm.PE(p1_)
        logits = fpm(fpm.tokens(obs.dense_fm, pe_m), obs.geo, obs.fps_idx, obj.fine_tokens, obj.geo, obj.fps_idx)
        with torch.autocast(logits.device.type, enabled=False):
            pose = fine_pose(
                logits.float(),
                obs.dense_pm.float(),
                obj.dense_po.float(),
                model_pts.float(),
                self.config.fine_dist_thresh,
                return_details=return_details,
            )
        details = {"fine_pe_in_m": p1_, "fine_pe_out_m": pe_m} if return_details else {}
        return logits, pose, details

    # --- end to end --------------------------------------------------------------------------
    def estimate(
        self,
        pts: torch.Tensor,
        rgb: torch.Tensor,
        rgb_choose: torch.Tensor,
        model_pts: torch.Tensor,
        obj: PreparedObject,
        *,
        generator: torch.Generator | None = None,
        uniforms: torch.Tensor | None = None,
        coarse_sample_idx: torch.Tensor | None = None,
        dense_fm: torch.Tensor | None = None,
        return_details: bool = False,
    ) -> dict[str, Any]:
        """Poses of B instances of one object.

        pts (B,N,3) camera frame m; rgb (B,3,224,224) BGR ImageNet-normalised crops; rgb_choose (B,N)
        flat pixel indices; model_pts (B or 1,M,3) CAD samples, object frame m; obj from
        `prepare_object`. `uniforms` (B,3·n_proposal1) / `coarse_sample_idx` replace the hypothesis
        sampling; `dense_fm` (B,N,C) replaces the ViT features (rgb is then ignored).
        Returns pred_R (B,3,3), pred_t (B,3) m, pred_pose_score (B,), init_R (B,3,3), init_t (B,3)
        normalised, valid (B,) bool, plus stage outputs when `return_details`.
        """
        _check("pts", pts, (None, None, 3))
        b, n = pts.shape[:2]
        _check("model_pts", model_pts, (None, None, 3))
        if model_pts.shape[0] not in (1, b) or obj.batch not in (1, b):
            raise InputError(f"model_pts batch {model_pts.shape[0]} and object batch {obj.batch} must be 1 or B={b}")
        if dense_fm is None:
            _check("rgb", rgb, (b, 3, None, None))
            _check("rgb_choose", rgb_choose, (b, n))
            dense_fm = self.feature_extraction.point_features(rgb, rgb_choose)
        _check("dense_fm", dense_fm, (b, n, self.config.feat_dim))
        scale = obj.radius + 1e-6  # (Bo,)
        dense_pm = pts.float() / scale[:, None, None]
        model_n = model_pts.float() / scale[:, None, None]
        obs = self.observe(dense_pm, dense_fm)
        c_logits, cp = self.coarse(
            obs,
            obj,
            model_n,
            generator=generator,
            uniforms=uniforms,
            sample_idx=coarse_sample_idx,
            return_details=return_details,
        )
        f_logits, fp, f_extra = self.fine(obs, obj, model_n, cp.R, cp.t, return_details=return_details)
        valid = cp.valid & fp.valid
        # no fine foreground: keep the coarse hypothesis (its score stays the fine score, 0)
        pred_R = torch.where(fp.valid[:, None, None], fp.R, cp.R)
        pred_t = torch.where(fp.valid[:, None], fp.t, cp.t) * scale[:, None]
        out: dict[str, Any] = {
            "pred_R": pred_R,
            "pred_t": pred_t,
            "pred_pose_score": fp.score,
            "init_R": cp.R,
            "init_t": cp.t,
            "valid": valid,
        }
        if return_details:
            out.update(
                radius=obj.radius,
                dense_pm=dense_pm,
                dense_fm=dense_fm,
                dense_po=obj.dense_po,
                fps_idx_m=obs.fps_idx,
                fps_idx_o=obj.fps_idx,
                sparse_pm=obs.sparse_pm,
                sparse_po=obj.sparse_po,
                geo_m=obs.geo,
                geo_o=obj.geo,
                coarse_logits=c_logits,
                coarse_score=cp.score,
                fine_logits=f_logits,
                fine_R=fp.R,
                fine_t_norm=fp.t,
                fine_pe_out_o=obj.fine_pe,
                **f_extra,
            )
            out.update({f"coarse_{k}": v for k, v in (cp.details or {}).items()})
            out.update({f"fine_{k}": v for k, v in (fp.details or {}).items()})
        return out

    def forward(
        self,
        batch: dict[str, torch.Tensor],
        *,
        generator: torch.Generator | None = None,
        uniforms: torch.Tensor | None = None,
        return_details: bool = False,
    ) -> dict[str, Any]:
        """Official input dict {pts, rgb, rgb_choose, model, dense_po, dense_fo} (object tensors batch B or 1)."""
        missing = {"pts", "rgb", "rgb_choose", "model", "dense_po", "dense_fo"} - set(batch)
        if missing:
            raise InputError(f"PEM input dict lacks {sorted(missing)}")
        obj = self.prepare_object(batch["dense_po"], batch["dense_fo"])
        return self.estimate(
            batch["pts"],
            batch["rgb"],
            batch["rgb_choose"],
            batch["model"],
            obj,
            generator=generator,
            uniforms=uniforms,
            return_details=return_details,
        )

    # --- training ----------------------------------------------------------------------------
    def train_forward(
        self,
        batch: dict[str, torch.Tensor],
        init_pose: InitPose | tuple[torch.Tensor, torch.Tensor],
        *,
        return_details: bool = False,
    ) -> TrainOutput:
        """The official train-mode forward (see `sam6d.pose.pem.train_forward.train_forward`)."""
        from .train_forward import train_forward

        return train_forward(self, batch, init_pose, return_details=return_details)


def build_pem(config: PemConfig = PemConfig()) -> PoseEstimationModel:
    """The PEM with random weights (load a checkpoint with `checkpoint.load_pem_checkpoint`)."""
    return PoseEstimationModel(config)
