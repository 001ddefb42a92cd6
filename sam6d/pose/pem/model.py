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

from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import torch
import torch.nn.functional as F
from torch import nn

from ...errors import InputError
from .config import PemConfig
from .feature_extraction import ViTEncoder
from .layers import GeometricStructureEmbedding, GeometricTransformer, SparseToDenseTransformer, gather_tokens
from .ops import ball_query_multi, furthest_point_sample, group_points, query_and_group
from .solvers import CoarsePose, FinePose, coarse_pose, fine_pose

if TYPE_CHECKING:
    from .train_forward import InitPose, TrainOutput

_PE_CHUNK_ELEMS = 1 << 24  # bound on B * centres * nsample * 128 per positional-encoding chunk


def feature_similarity(f1: torch.Tensor, f2: torch.Tensor, temp: float) -> torch.Tensor:
    """Cosine similarity / temp of L2-normalised features: (B,N,C), (B,M,C) -> (B,N,M)."""
    return torch.matmul(F.normalize(f1, p=2, dim=2), F.normalize(f2, p=2, dim=2).transpose(1, 2)) / temp


class _ConvBNReLU(nn.Sequential):
    """pointnet2 SharedMLP layer: 1x1 Conv2d without bias, BatchNorm2d (`normlayer.bn`), ReLU."""

    conv: nn.Conv2d
    normlayer: nn.Sequential

    def __init__(self, cin: int, cout: int):
        super().__init__(
            OrderedDict(
                conv=nn.Conv2d(cin, cout, 1, bias=False),
                normlayer=nn.Sequential(OrderedDict(bn=nn.BatchNorm2d(cout))),
                activation=nn.ReLU(inplace=True),
            )
        )


class _SharedMLP(nn.Sequential):
    def __init__(self, channels: list[int]):
        super().__init__(
            OrderedDict((f"layer{i}", _ConvBNReLU(a, b)) for i, (a, b) in enumerate(zip(channels[:-1], channels[1:])))
        )


class PositionalEncoding(nn.Module):
    """Two-scale PointNet++ set abstraction without down-sampling: points (B,N,3) -> (B,N,out_dim).

    Each point is its own centre: ball query (r, nsample), features [nbr - centre, nbr], SharedMLP
    6->32->64->128, max over neighbours; the two scales are concatenated and mixed by `mlp3`
    (Conv1d 256->out_dim with bias). In eval mode the centres are processed in chunks, channel-last,
    with each conv + BatchNorm folded into one affine map (same math, ~1e-6 rounding).
    """

    def __init__(self, out_dim: int, r1: float = 0.1, r2: float = 0.2, nsample1: int = 32, nsample2: int = 64):
        super().__init__()
        self.scales = ((r1, nsample1), (r2, nsample2))
        self.mlp1 = _SharedMLP([6, 32, 64, 128])
        self.mlp2 = _SharedMLP([6, 32, 64, 128])
        self.mlp3 = nn.Sequential(OrderedDict(conv=nn.Conv1d(256, out_dim, 1, bias=True)))

    def _encode(self, pts: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
        """Training path: the official module layout, (B,6,M,ns) channel-first through the SharedMLPs."""
        feats = []
        for (radius, nsample), mlp in zip(self.scales, (self.mlp1, self.mlp2)):
            with torch.autocast(pts.device.type, enabled=False):
                grouped = query_and_group(pts.float(), centres.float(), radius, nsample)  # (B,6,M,ns)
            y = mlp(grouped.to(pts.dtype))  # (B,128,M,ns)
            # max_pool2d, not amax: same values, but the gradient goes to one maximum as in the
            # official pointnet2 code (amax splits it among ties, which moves the gradients ~1e-4)
            feats.append(F.max_pool2d(y, kernel_size=(1, y.shape[3])).squeeze(3))  # (B,128,M)
        return self.mlp3(torch.cat(feats, dim=1)).transpose(1, 2)

    @staticmethod
    def _folded(layer: _ConvBNReLU) -> tuple[torch.Tensor, torch.Tensor]:
        """Eval-mode conv + BatchNorm as one affine map: (W·s, β - μ·s) with s = γ / sqrt(σ² + eps)."""
        bn = cast(nn.BatchNorm2d, layer.normlayer.bn)
        assert bn.running_var is not None and bn.running_mean is not None  # eval-mode statistics
        s = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        return layer.conv.weight.flatten(1) * s[:, None], bn.bias - bn.running_mean * s

    def _encode_eval(self, pts: torch.Tensor, centres: torch.Tensor, folded: list) -> torch.Tensor:
        """Same math channel-last (matmuls instead of 1x1 convs): centres (B,M,3) -> (B,M,out_dim)."""
        feats = []
        with torch.autocast(pts.device.type, enabled=False):
            p32, c32 = pts.float(), centres.float()
            idx = ball_query_multi(c32, p32, list(self.scales))  # both scales, one distance pass
        for i, layers in zip(idx, folded):
            with torch.autocast(pts.device.type, enabled=False):
                x = group_points(p32, c32, i)  # (B,M,ns,6)
            x = x.to(pts.dtype)
            for w, b in layers[:-1]:
                x = torch.relu_(F.linear(x, w, b))
            # max_n relu(W x_n + b) = relu(max_n(W x_n) + b) exactly (rounding is monotonic)
            w, b = layers[-1]
            feats.append(torch.relu_(torch.matmul(x, w.t()).amax(dim=2) + b))  # (B,M,128)
        conv = cast(nn.Conv1d, self.mlp3.conv)
        return F.linear(torch.cat(feats, dim=-1), conv.weight.squeeze(-1), conv.bias)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        b, n, _ = points.shape
        if self.training:  # BatchNorm batch statistics need every point at once
            return self._encode(points, points)
        folded = [[self._folded(cast(_ConvBNReLU, layer)) for layer in mlp] for mlp in (self.mlp1, self.mlp2)]
        step = max(1, _PE_CHUNK_ELEMS // (b * max(ns for _, ns in self.scales) * 128))
        return torch.cat([self._encode_eval(points, points[:, s : s + step], folded) for s in range(0, n, step)], dim=1)


class CoarsePointMatching(nn.Module):
    """Coarse matching of the sparse sets: tokens (B,1+S,H) + geo (B,1+S,1+S,H) -> logits (B,1+S,1+S)."""

    def __init__(self, cfg: PemConfig):
        super().__init__()
        self.temp = cfg.coarse_temp
        self.bg_token = nn.Parameter(torch.randn(1, 1, cfg.hidden_dim) * 0.02)
        self.in_proj = nn.Linear(cfg.feat_dim, cfg.hidden_dim)
        self.out_proj = nn.Linear(cfg.hidden_dim, cfg.out_dim)
        self.transformers = nn.ModuleList(
            GeometricTransformer(["self", "cross"], cfg.hidden_dim, cfg.num_heads) for _ in range(cfg.coarse_nblock)
        )

    def tokens(self, feats: torch.Tensor) -> torch.Tensor:
        """Sparse features (B,S,C) -> [bg, in_proj(feats)] (B,1+S,H)."""
        f = self.in_proj(feats)
        return torch.cat([self.bg_token.expand(f.shape[0], -1, -1).to(f.dtype), f], dim=1)

    def forward(
        self, tokens_m: torch.Tensor, geo_m: torch.Tensor, tokens_o: torch.Tensor, geo_o: torch.Tensor
    ) -> torch.Tensor:
        return self.block_logits(tokens_m, geo_m, tokens_o, geo_o, every_block=False)[0]

    def block_logits(
        self,
        tokens_m: torch.Tensor,
        geo_m: torch.Tensor,
        tokens_o: torch.Tensor,
        geo_o: torch.Tensor,
        every_block: bool = True,
    ) -> list[torch.Tensor]:
        """The similarity (B,1+S,1+S) after every block (training), or only after the last one."""
        f1, f2, out = tokens_m, tokens_o, []
        for k, block in enumerate(self.transformers):
            f1, f2 = block(f1, geo_m, f2, geo_o)
            if every_block or k == len(self.transformers) - 1:
                out.append(feature_similarity(self.out_proj(f1), self.out_proj(f2), self.temp))
        return out


class FinePointMatching(nn.Module):
    """Fine matching of the dense sets: tokens (B,1+N,H), geo/fps of the sparse sets -> logits (B,1+N,1+N)."""

    def __init__(self, cfg: PemConfig):
        super().__init__()
        self.temp = cfg.fine_temp
        self.bg_token = nn.Parameter(torch.randn(1, 1, cfg.hidden_dim) * 0.02)
        self.in_proj = nn.Linear(cfg.feat_dim, cfg.hidden_dim)
        self.out_proj = nn.Linear(cfg.hidden_dim, cfg.out_dim)
        self.PE = PositionalEncoding(cfg.hidden_dim, cfg.pe_radius1, cfg.pe_radius2, cfg.pe_nsample1, cfg.pe_nsample2)
        self.transformers = nn.ModuleList(
            SparseToDenseTransformer(
                cfg.hidden_dim, cfg.num_heads, ("self", "cross"), cfg.focusing_factor, cfg.official_sparse_offset
            )
            for _ in range(cfg.fine_nblock)
        )

    def tokens(self, feats: torch.Tensor, pe: torch.Tensor) -> torch.Tensor:
        """Dense features (B,N,C) and their PE (B,N,H) -> [bg, in_proj(feats) + pe] (B,1+N,H)."""
        f = self.in_proj(feats) + pe
        return torch.cat([self.bg_token.expand(f.shape[0], -1, -1).to(f.dtype), f], dim=1)

    def forward(
        self,
        tokens_m: torch.Tensor,
        geo_m: torch.Tensor,
        fps_idx_m: torch.Tensor,
        tokens_o: torch.Tensor,
        geo_o: torch.Tensor,
        fps_idx_o: torch.Tensor,
    ) -> torch.Tensor:
        return self.block_logits(tokens_m, geo_m, fps_idx_m, tokens_o, geo_o, fps_idx_o, every_block=False)[0]

    def block_logits(
        self,
        tokens_m: torch.Tensor,
        geo_m: torch.Tensor,
        fps_idx_m: torch.Tensor,
        tokens_o: torch.Tensor,
        geo_o: torch.Tensor,
        fps_idx_o: torch.Tensor,
        every_block: bool = True,
    ) -> list[torch.Tensor]:
        """The similarity (B,1+N,1+N) after every block (training), or only after the last one."""
        f1, f2, out = tokens_m, tokens_o, []
        for k, block in enumerate(self.transformers):
            f1, f2 = block(f1, geo_m, fps_idx_m, f2, geo_o, fps_idx_o)
            if every_block or k == len(self.transformers) - 1:
                out.append(feature_similarity(self.out_proj(f1), self.out_proj(f2), self.temp))
        return out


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
