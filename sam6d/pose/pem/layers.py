"""Attention and embedding layers of the PEM (Official: PEM/model/transformer.py, same class names).

Attribute names follow the official state_dict keys. All layers are post-norm (residual, then
LayerNorm), have no dropout and use `num_heads` heads.

Batch broadcasting: the template-side tensors of one object may have batch 1 while the observed
side has batch B (one object, many instances). Every layer here accepts inputs whose batch sizes are
1 or a common B and returns the broadcast batch, so the template-side work is done once.

Exact-equivalent speed-ups (same math as the official code up to float rounding):
* `GeometricStructureEmbedding` builds the (N,N,k,C) angle embedding in row chunks
  (a few anchor rows at a time, `row_chunk_elems`), so its peak memory is bounded.
* `RPEMultiHeadAttention` never projects the (B,N,M,C) embedding through `proj_p`: per head
  q_h·(W_h e + b_h) = (W_hᵀ q_h)·e + q_h·b_h.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .ops import pairwise_sq_distance


def _batch(*xs: torch.Tensor) -> int:
    """The broadcast batch size of tensors whose batch is 1 or a common B."""
    return max(x.shape[0] for x in xs)


def _expand_batch(x: torch.Tensor, b: int) -> torch.Tensor:
    return x if x.shape[0] == b else x.expand(b, *x.shape[1:])


def _split_heads(x: torch.Tensor, h: int) -> torch.Tensor:
    """(B,N,h*c) -> (B,h,N,c)."""
    b, n, d = x.shape
    return x.view(b, n, h, d // h).transpose(1, 2)


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    """(B,h,N,c) -> (B,N,h*c)."""
    b, h, n, c = x.shape
    return x.transpose(1, 2).reshape(b, n, h * c)


class SinusoidalPositionalEmbedding(nn.Module):
    """Scalar -> d_model features, interleaved [sin(x w0), cos(x w0), sin(x w1), ...], w_f = 10000^(-2f/d)."""

    div_term: torch.Tensor  # buffer

    def __init__(self, d_model: int):
        super().__init__()
        if d_model % 2:
            raise ValueError(f"d_model must be even, got {d_model}")
        self.d_model = d_model
        div_term = torch.exp(torch.arange(0, d_model, 2).float() * (-math.log(10000.0) / d_model))
        self.register_buffer("div_term", div_term)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (*) -> (*, d_model), detached."""
        omegas = x.unsqueeze(-1) * self.div_term
        return torch.stack([torch.sin(omegas), torch.cos(omegas)], dim=-1).flatten(-2).detach()


class GeometricStructureEmbedding(nn.Module):
    """Distance + angle embedding of a point set: points (B,N,3) -> (B,N,N,hidden_dim).

    Distance index = |p_i - p_j| / sigma_d; angle index (degrees / sigma_a) between the anchor
    vector p_j - p_i and the vectors to the k nearest neighbours of p_i, max-reduced over k.
    """

    def __init__(
        self,
        hidden_dim: int = 256,
        sigma_d: float = 0.2,
        sigma_a: float = 15.0,
        angle_k: int = 3,
        reduction_a: str = "max",
        row_chunk_elems: int = 1 << 15,
    ):
        super().__init__()
        if reduction_a not in ("max", "mean"):
            raise ValueError(f"reduction_a must be 'max' or 'mean', got {reduction_a!r}")
        self.sigma_d = sigma_d
        self.sigma_a = sigma_a
        self.factor_a = 180.0 / (sigma_a * math.pi)
        self.angle_k = angle_k
        self.reduction_a = reduction_a
        self.row_chunk_elems = row_chunk_elems  # bound on B*rows*N*k per angle chunk
        self.embedding = SinusoidalPositionalEmbedding(hidden_dim)
        self.proj_d = nn.Linear(hidden_dim, hidden_dim)
        self.proj_a = nn.Linear(hidden_dim, hidden_dim)

    @torch.no_grad()
    def distance_indices(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """points (B,N,3) float32 -> (d_indices (B,N,N), knn indices (B,N,k) excluding self)."""
        dist = torch.sqrt(pairwise_sq_distance(points, points))
        k = min(self.angle_k, points.shape[1] - 1)
        knn = dist.topk(k=k + 1, dim=2, largest=False).indices[:, :, 1:]
        return dist / self.sigma_d, knn

    @torch.no_grad()
    def angle_indices(self, points: torch.Tensor, knn: torch.Tensor) -> torch.Tensor:
        """points (B,N,3), knn (B,N,k) -> angle indices (B,N,N,k), degrees / sigma_a.

        Entry (i,j,n) is the angle between p_knn(i,n) - p_i and the anchor vector p_j - p_i.
        """
        b, n, _ = points.shape
        k = knn.shape[2]
        nbrs = torch.gather(points, 1, knn.reshape(b, -1, 1).expand(-1, -1, 3)).view(b, n, k, 3)
        ref = (nbrs - points.unsqueeze(2)).unsqueeze(2).expand(-1, -1, n, -1, -1)  # (B,N,N,k,3)
        anc = (points.unsqueeze(1) - points.unsqueeze(2)).unsqueeze(3).expand_as(ref)
        sin = torch.linalg.norm(torch.cross(ref, anc, dim=-1), dim=-1)
        cos = torch.sum(ref * anc, dim=-1)
        return torch.atan2(sin, cos) * self.factor_a

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points (B,N,3) -> embedding (B,N,N,hidden_dim)."""
        b, n, _ = points.shape
        if n < 2:
            raise ValueError(f"GeometricStructureEmbedding needs at least 2 points, got {n}")
        # Indices stay float32 under autocast: normalised camera-frame points reach |p| ~ 100.
        with torch.autocast(points.device.type, enabled=False):
            points = points.float()
            d_idx, knn = self.distance_indices(points)
            a_idx = self.angle_indices(points, knn)
        # The (B,R,N,k,C) angle embedding is built R anchor rows at a time (bounded memory). Each
        # Linear is applied as sin(x w) @ W_sin^T + cos(x w) @ W_cos^T: the same sum as on the
        # official interleaved [sin0, cos0, sin1, ...] layout, without building that tensor.
        step = max(1, self.row_chunk_elems // max(1, b * n * knn.shape[2]))
        w_a, w_d = self._halves(self.proj_a.weight), self._halves(self.proj_d.weight)
        out = None
        for r0 in range(0, n, step):
            a = self._project(a_idx[:, r0 : r0 + step], *w_a)  # (B,R,N,k,C)
            # the bias commutes with the reduction (max exactly: rounding is monotonic)
            a = (a.amax(dim=3) if self.reduction_a == "max" else a.mean(dim=3)) + self.proj_a.bias
            rows = self._project(d_idx[:, r0 : r0 + step], *w_d).add_(self.proj_d.bias).add_(a)
            if out is None:
                out = rows.new_empty(b, n, n, rows.shape[-1])
            out[:, r0 : r0 + step] = rows
        assert out is not None  # n >= 2: the loop ran
        return out

    @staticmethod
    def _halves(weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(W_sin^T, W_cos^T), contiguous: the columns acting on the sin and on the cos entries."""
        return weight[:, 0::2].t().contiguous(), weight[:, 1::2].t().contiguous()

    def _project(self, x: torch.Tensor, w_sin: torch.Tensor, w_cos: torch.Tensor) -> torch.Tensor:
        """x (*) -> (*, C): the sinusoidal embedding of x times W^T, bias not added."""
        omegas = (x.unsqueeze(-1) * self.embedding.div_term).flatten(0, -2)
        out = torch.matmul(torch.sin(omegas), w_sin)
        if out.dtype == omegas.dtype:
            out.addmm_(torch.cos(omegas), w_cos)
        else:  # autocast: the matmul ran in the lower precision
            out = out + torch.matmul(torch.cos(omegas), w_cos)
        return out.view(*x.shape, -1)


class MultiHeadAttention(nn.Module):
    """Scaled dot-product attention: q (B,N,C), k/v (B,M,C) -> (B,N,C)."""

    def __init__(self, d_model: int, num_heads: int):
        super().__init__()
        if d_model % num_heads:
            raise ValueError(f"d_model {d_model} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.proj_q = nn.Linear(d_model, d_model)
        self.proj_k = nn.Linear(d_model, d_model)
        self.proj_v = nn.Linear(d_model, d_model)

    def forward(self, input_q: torch.Tensor, input_k: torch.Tensor, input_v: torch.Tensor) -> torch.Tensor:
        bb = _batch(input_q, input_k, input_v)
        h = self.num_heads
        q = _expand_batch(_split_heads(self.proj_q(input_q), h), bb)
        k = _expand_batch(_split_heads(self.proj_k(input_k), h), bb)
        v = _expand_batch(_split_heads(self.proj_v(input_v), h), bb)
        return _merge_heads(F.scaled_dot_product_attention(q, k, v))


class RPEMultiHeadAttention(MultiHeadAttention):
    """Attention with relative position embedding: score = (q·k + q·proj_p(e)) / sqrt(c).

    input_q (B,N,C), input_k/v (B,M,C), embed_qk (B,N,M,C) (batch 1 broadcasts).
    """

    def __init__(self, d_model: int, num_heads: int):
        super().__init__(d_model, num_heads)
        self.proj_p = nn.Linear(d_model, d_model)

    def position_scores(self, q: torch.Tensor, embed_qk: torch.Tensor) -> torch.Tensor:
        """q (B,h,N,c) projected queries, embed_qk (B',N,M,C) -> q_h·proj_p(e)_h (B,h,N,M)."""
        b, h, n, c = q.shape
        w = self.proj_p.weight.view(h, c, -1)  # (h,c,C)
        qw = torch.matmul(q.transpose(0, 1).reshape(h, b * n, c), w)  # (h,B*N,C) = W_hᵀ q_h
        qb = torch.matmul(q, self.proj_p.bias.view(h, c, 1))  # (B,h,N,1) = q_h·b_h
        if embed_qk.shape[0] == 1 and b > 1:  # one embedding for all queries: fold B into the heads
            qw = qw.view(h, b, n, -1).permute(2, 3, 1, 0).reshape(n, -1, b * h)  # (N,C,B*h)
            scores = torch.matmul(embed_qk[0], qw).view(n, -1, b, h)  # (N,M,B,h)
            return scores.permute(2, 3, 0, 1) + qb
        qw = qw.view(h, b, n, -1).permute(1, 2, 3, 0)  # (B,N,C,h)
        scores = torch.matmul(embed_qk, qw)  # (B,N,M,h)
        return scores.permute(0, 3, 1, 2) + qb

    def forward(  # type: ignore[override]
        self,
        input_q: torch.Tensor,
        input_k: torch.Tensor,
        input_v: torch.Tensor,
        embed_qk: torch.Tensor,
    ) -> torch.Tensor:
        h = self.num_heads
        q = _split_heads(self.proj_q(input_q), h)
        bb = _batch(q, input_k, input_v, embed_qk)
        k = _expand_batch(_split_heads(self.proj_k(input_k), h), bb)
        v = _expand_batch(_split_heads(self.proj_v(input_v), h), bb)
        c = q.shape[-1]
        bias = _expand_batch(self.position_scores(q, embed_qk), bb) / math.sqrt(c)
        return _merge_heads(F.scaled_dot_product_attention(_expand_batch(q, bb), k, v, attn_mask=bias))


class AttentionLayer(nn.Module):
    """out = LayerNorm(linear(MHA(x, mem, mem)) + x)."""

    def __init__(self, d_model: int, num_heads: int):
        super().__init__()
        self.attention = MultiHeadAttention(d_model, num_heads)
        self.linear = nn.Linear(d_model, d_model)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, input_states: torch.Tensor, memory_states: torch.Tensor) -> torch.Tensor:
        hidden = self.attention(input_states, memory_states, memory_states)
        return self.norm(self.linear(hidden) + input_states)


class RPEAttentionLayer(nn.Module):
    """out = LayerNorm(linear(RPE-MHA(x, mem, mem, e)) + x)."""

    def __init__(self, d_model: int, num_heads: int):
        super().__init__()
        self.attention = RPEMultiHeadAttention(d_model, num_heads)
        self.linear = nn.Linear(d_model, d_model)
        self.norm = nn.LayerNorm(d_model)

    def forward(
        self, input_states: torch.Tensor, memory_states: torch.Tensor, position_states: torch.Tensor
    ) -> torch.Tensor:
        hidden = self.attention(input_states, memory_states, memory_states, position_states)
        return self.norm(self.linear(hidden) + input_states)


class AttentionOutput(nn.Module):
    """Feed-forward block: out = LayerNorm(x + squeeze(ReLU(expand(x)))), hidden width 2·d_model."""

    def __init__(self, d_model: int):
        super().__init__()
        self.expand = nn.Linear(d_model, d_model * 2)
        self.activation = nn.ReLU()
        self.squeeze = nn.Linear(d_model * 2, d_model)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, input_states: torch.Tensor) -> torch.Tensor:
        return self.norm(input_states + self.squeeze(self.activation(self.expand(input_states))))


class TransformerLayer(nn.Module):
    """Cross-attention layer (`attention` + `output`): x (B,N,C), memory (B,M,C) -> (B,N,C)."""

    def __init__(self, d_model: int, num_heads: int):
        super().__init__()
        self.attention = AttentionLayer(d_model, num_heads)
        self.output = AttentionOutput(d_model)

    def forward(self, input_states: torch.Tensor, memory_states: torch.Tensor) -> torch.Tensor:
        return self.output(self.attention(input_states, memory_states))


class RPETransformerLayer(nn.Module):
    """Self-attention layer with geometric embedding: x (B,N,C), memory (B,M,C), e (B,N,M,C) -> (B,N,C)."""

    def __init__(self, d_model: int, num_heads: int):
        super().__init__()
        self.attention = RPEAttentionLayer(d_model, num_heads)
        self.output = AttentionOutput(d_model)

    def forward(
        self, input_states: torch.Tensor, memory_states: torch.Tensor, position_states: torch.Tensor
    ) -> torch.Tensor:
        return self.output(self.attention(input_states, memory_states, position_states))


class GeometricTransformer(nn.Module):
    """Blocks of geometric self-attention and cross-attention over two point sets (weights shared by both).

    'self': f0 = self(f0, e0), f1 = self(f1, e1); 'cross' (sequential): f0 = cross(f0, f1), then
    f1 = cross(f1, f0). feats (B,N,C)/(B,M,C), embeddings (B,N,N,C)/(B,M,M,C).
    """

    def __init__(self, blocks: tuple[str, ...] | list[str], d_model: int = 256, num_heads: int = 4):
        super().__init__()
        for b in blocks:
            if b not in ("self", "cross"):
                raise ValueError(f"unknown block type {b!r}; use 'self' or 'cross'")
        self.blocks = list(blocks)
        self.layers = nn.ModuleList(
            RPETransformerLayer(d_model, num_heads) if b == "self" else TransformerLayer(d_model, num_heads)
            for b in self.blocks
        )

    def forward(
        self, feats0: torch.Tensor, embeddings0: torch.Tensor, feats1: torch.Tensor, embeddings1: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        for block, layer in zip(self.blocks, self.layers):
            if block == "self":
                feats0 = layer(feats0, feats0, embeddings0)
                feats1 = layer(feats1, feats1, embeddings1)
            else:
                feats0 = layer(feats0, feats1)
                feats1 = layer(feats1, feats0)
        return feats0, feats1


class LinearAttention(nn.Module):
    """Focused linear attention (FLatten style, no depth-wise conv): q (B,N,C), k/v (B,M,C) -> (B,N,C).

    phi(x) = ReLU(x)+1e-6, divided by softplus(scale), raised to `focusing_factor` and rescaled to
    the norm it had before; out_i = phi(q_i)(Σ_j phi(k_j)ᵀ v_j) / (phi(q_i)·Σ_j phi(k_j) + 1e-6) per head.
    """

    def __init__(self, d_model: int, num_heads: int, focusing_factor: float = 3):
        super().__init__()
        if d_model % num_heads:
            raise ValueError(f"d_model {d_model} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.focusing_factor = focusing_factor
        self.proj_q = nn.Linear(d_model, d_model)
        self.proj_k = nn.Linear(d_model, d_model)
        self.proj_v = nn.Linear(d_model, d_model)
        self.scale = nn.Parameter(torch.zeros(1, 1, d_model))

    def _focus(self, x: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        x = (F.relu(x) + 1e-6) / scale
        norm = x.norm(dim=-1, keepdim=True)
        if float(self.focusing_factor) <= 6:
            x = x**self.focusing_factor
        else:
            x = (x / x.amax(dim=-1, keepdim=True)) ** self.focusing_factor
        return x / x.norm(dim=-1, keepdim=True) * norm

    def forward(self, input_q: torch.Tensor, input_k: torch.Tensor, input_v: torch.Tensor) -> torch.Tensor:
        scale = F.softplus(self.scale)
        h = self.num_heads
        q = _split_heads(self._focus(self.proj_q(input_q), scale), h)  # (Bq,h,N,c)
        k = _split_heads(self._focus(self.proj_k(input_k), scale), h)  # (Bk,h,M,c)
        v = _split_heads(self.proj_v(input_v), h)
        n, m, c, d = q.shape[2], k.shape[2], k.shape[3], v.shape[3]
        z = 1.0 / (torch.matmul(q, k.sum(dim=2).unsqueeze(-1)) + 1e-6)  # (B,h,N,1)
        if n * m * (c + d) > c * d * (n + m):
            out = torch.matmul(q, torch.matmul(k.transpose(-1, -2), v)) * z
        else:
            out = torch.matmul(torch.matmul(q, k.transpose(-1, -2)), v) * z
        return _merge_heads(out)


class LinearAttentionLayer(nn.Module):
    """out = LayerNorm(linear(LinearAttention(x, mem, mem)) + x)."""

    def __init__(self, d_model: int, num_heads: int, focusing_factor: float = 3):
        super().__init__()
        self.attention = LinearAttention(d_model, num_heads, focusing_factor)
        self.linear = nn.Linear(d_model, d_model)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, input_states: torch.Tensor, memory_states: torch.Tensor) -> torch.Tensor:
        hidden = self.attention(input_states, memory_states, memory_states)
        return self.norm(self.linear(hidden) + input_states)


class LinearTransformerLayer(nn.Module):
    """Linear cross-attention (`attention`) + feed-forward (`output`): x (B,N,C), memory (B,M,C) -> (B,N,C)."""

    def __init__(self, d_model: int, num_heads: int, focusing_factor: float = 3):
        super().__init__()
        self.attention = LinearAttentionLayer(d_model, num_heads, focusing_factor)
        self.output = AttentionOutput(d_model)

    def forward(self, input_states: torch.Tensor, memory_states: torch.Tensor) -> torch.Tensor:
        return self.output(self.attention(input_states, memory_states))


def gather_tokens(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B,N,C), idx (B,M) int -> (B,M,C); batch 1 on either side broadcasts."""
    bb = _batch(x, idx)
    idx = _expand_batch(idx.long(), bb)
    return torch.gather(_expand_batch(x, bb), 1, idx.unsqueeze(-1).expand(-1, -1, x.shape[-1]))


class SparseToDenseTransformer(nn.Module):
    """Sparse-to-dense point transformer, shared by both point sets
    (Official: PEM/model/transformer.py:SparseToDenseTransformer).

    dense feats (B,1+N,C) with the bg token first; fps_idx (B,S) indexes the N points *without* the
    bg token; embeddings (B,1+S,1+S,C). Sparse tokens = [bg, dense gathered at fps_idx], processed by
    `sparse_layer` (geometric self + cross attention); then the dense points attend to the sparse
    points with `dense_layer` (linear attention) and the dense bg token is replaced by the sparse one.

    `official_sparse_offset=True` reproduces the released model: the gather indexes the dense
    tensor that still holds the bg token, so sparse token k carries point fps_idx[k]-1 (and the
    bg token where fps_idx[k] = 0). False gathers the intended points.
    """

    def __init__(
        self,
        d_model: int = 256,
        num_heads: int = 4,
        sparse_blocks: tuple[str, ...] = ("self", "cross"),
        focusing_factor: float = 3,
        official_sparse_offset: bool = True,
    ):
        super().__init__()
        self.official_sparse_offset = official_sparse_offset
        self.sparse_layer = GeometricTransformer(sparse_blocks, d_model, num_heads)
        self.dense_layer = LinearTransformerLayer(d_model, num_heads, focusing_factor)

    def sample(self, dense: torch.Tensor, fps_idx: torch.Tensor) -> torch.Tensor:
        """(B,1+N,C), (B,S) -> sparse tokens (B,1+S,C) with the bg token first."""
        offset = 0 if self.official_sparse_offset else 1
        sparse = gather_tokens(dense, fps_idx.long() + offset)
        return torch.cat([_expand_batch(dense[:, :1], sparse.shape[0]), sparse], dim=1)

    def forward(
        self,
        dense_feats0: torch.Tensor,
        embeddings0: torch.Tensor,
        fps_idx0: torch.Tensor,
        dense_feats1: torch.Tensor,
        embeddings1: torch.Tensor,
        fps_idx1: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        sparse0, sparse1 = self.sparse_layer(
            self.sample(dense_feats0, fps_idx0), embeddings0, self.sample(dense_feats1, fps_idx1), embeddings1
        )
        out = []
        for dense, sparse in ((dense_feats0, sparse0), (dense_feats1, sparse1)):
            new = self.dense_layer(dense[:, 1:], sparse[:, 1:])
            out.append(torch.cat([_expand_batch(sparse[:, :1], new.shape[0]), new], dim=1))
        return out[0], out[1]
