"""The point-matching blocks of the SAM-6D Pose Estimation Model (Official:
PEM/model/coarse_point_matching.py, fine_point_matching.py and the positional encoding of
PEM/model/pose_estimation_model.py); ``model.py`` assembles them. Attribute names follow the
official modules, so the checkpoint keys map one to one."""

from __future__ import annotations

from collections import OrderedDict
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from .config import PemConfig
from .layers import GeometricTransformer, SparseToDenseTransformer
from .ops import ball_query_multi, group_points, query_and_group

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
