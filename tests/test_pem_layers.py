"""PEM attention/embedding layers: golden geometric embedding (vectors README §2.5) and hand-made references."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from sam6d.pose.pem.layers import (
    GeometricStructureEmbedding,
    GeometricTransformer,
    LinearAttention,
    MultiHeadAttention,
    RPEMultiHeadAttention,
    SinusoidalPositionalEmbedding,
    SparseToDenseTransformer,
)

KEYS_TSV = Path(__file__).resolve().parent / "data" / "keys" / "pem_state_dict.tsv"


def _official_keys(prefix: str) -> dict[str, tuple[int, ...]]:
    out = {}
    for line in KEYS_TSV.read_text().splitlines():
        name, shape, _ = line.split("\t")
        if name.startswith(prefix):
            out[name[len(prefix) :]] = tuple(int(s) for s in shape.strip("()").split(",") if s.strip())
    return out


def _geo(pem_small) -> GeometricStructureEmbedding:
    g = GeometricStructureEmbedding(32, 0.2, 15, 3, "max")
    sd = {k[len("geo_embedding.") :]: v for k, v in pem_small["state_dict"].items() if k.startswith("geo_embedding.")}
    g.load_state_dict(sd, strict=True)
    return g.eval()


def test_sinusoidal_embedding_interleaved():
    emb = SinusoidalPositionalEmbedding(8)
    assert torch.allclose(emb.div_term, torch.tensor([1.0, 10000**-0.25, 10000**-0.5, 10000**-0.75]))
    x = torch.tensor([0.0, 2.0])
    out = emb(x)
    assert out.shape == (2, 8)
    assert torch.equal(out[0], torch.tensor([0.0, 1, 0, 1, 0, 1, 0, 1]))
    w = emb.div_term
    expect = torch.stack([torch.sin(2 * w), torch.cos(2 * w)], -1).flatten()
    assert torch.allclose(out[1], expect)


@pytest.mark.parametrize("s", ["m", "o"])
def test_geometric_embedding_matches_official(pem_small, s):
    g = _geo(pem_small)
    pts = pem_small[f"geo_{s}_points"]
    rows = pem_small[f"geo_{s}_rows"]
    with torch.no_grad():
        d_idx, knn = g.distance_indices(pts)
        a_idx = g.angle_indices(pts, knn)
        emb = g(pts)
    # The bg point (100,100,100) sits ~843 index units away: there the official BLAS dot product
    # differs from ours by 1-2 ulp, hence the relative tolerance.
    torch.testing.assert_close(d_idx, pem_small[f"geo_{s}_d_indices"], atol=1e-5, rtol=1e-6)
    torch.testing.assert_close(a_idx[:, rows], pem_small[f"geo_{s}_a_indices_rows"], atol=1e-5, rtol=0)
    ref_rows = pem_small[f"geo_{s}_emb_rows"]
    # Real-point entries at 1e-5; bg row/column entries inherit the 1-ulp argument change above
    # through sin(843·w0) (frequency 1), so they get 1e-4.
    torch.testing.assert_close(emb[:, rows[1:], 1:], ref_rows[:, 1:, 1:], atol=1e-5, rtol=0)
    torch.testing.assert_close(emb[:, rows], ref_rows, atol=1e-4, rtol=0)
    torch.testing.assert_close(emb[:, 1:, 0], pem_small[f"geo_{s}_emb_col0"][:, 1:], atol=1e-4, rtol=0)
    torch.testing.assert_close(emb[:, 0, 0], pem_small[f"geo_{s}_emb_col0"][:, 0], atol=1e-5, rtol=0)
    diag = torch.diagonal(emb, dim1=1, dim2=2).transpose(1, 2)
    torch.testing.assert_close(diag, pem_small[f"geo_{s}_emb_diag"], atol=1e-5, rtol=0)
    # Row sums cover every entry: real rows with the bg column swapped for the stored one (a sum of
    # 196 entries, each held to 1e-5 above; float rounding of ~1e-7 per entry adds up, so 1e-4),
    # the bg row (197 bg entries) at 1e-3.
    ref_sum = pem_small[f"geo_{s}_emb_rowsum_f64"]
    ours = emb.double().sum(2)
    real = ours - emb[:, :, 0].double() + pem_small[f"geo_{s}_emb_col0"].double()
    torch.testing.assert_close(real[:, 1:], ref_sum[:, 1:], atol=1e-4, rtol=0)
    torch.testing.assert_close(ours, ref_sum, atol=1e-3, rtol=0)
    ref_emb_sum = pem_small[f"geo_{s}_emb_sum_f64"]
    assert abs(emb.double().sum().item() - ref_emb_sum) < 1e-6 * abs(ref_emb_sum)


def test_geometric_embedding_chunking_is_exact(pem_small):
    g = _geo(pem_small)
    pts = pem_small["geo_m_points"]
    with torch.no_grad():
        whole = GeometricStructureEmbedding(32, row_chunk_elems=1 << 30)
        whole.load_state_dict(g.state_dict())
        a = whole(pts)
        g.row_chunk_elems = 1  # one anchor row per chunk
        b = g(pts)
    torch.testing.assert_close(a, b, atol=1e-6, rtol=0)


def test_geometric_embedding_degenerate_points_finite():
    g = GeometricStructureEmbedding(16)
    pts = torch.cat([torch.full((1, 1, 3), 100.0), torch.full((1, 196, 3), 3.0)], 1)
    with torch.no_grad():
        out = g(pts)
    assert out.shape == (1, 197, 197, 16) and torch.isfinite(out).all()
    with torch.no_grad():
        assert torch.isfinite(g(torch.zeros(2, 5, 3))).all()


def _naive_mha(mod, q_in, k_in, v_in, emb=None):
    h = mod.num_heads
    b, n, c = q_in.shape
    q = mod.proj_q(q_in).view(b, n, h, -1).transpose(1, 2)
    k = mod.proj_k(k_in).view(k_in.shape[0], -1, h, c // h).transpose(1, 2)
    v = mod.proj_v(v_in).view(v_in.shape[0], -1, h, c // h).transpose(1, 2)
    scores = torch.einsum("bhnc,bhmc->bhnm", q, k.expand(b, -1, -1, -1))
    if emb is not None:
        p = mod.proj_p(emb).view(*emb.shape[:3], h, c // h).permute(0, 3, 1, 2, 4)  # (B,h,N,M,c)
        scores = scores + torch.einsum("bhnc,bhnmc->bhnm", q, p.expand(b, -1, -1, -1, -1))
    attn = torch.softmax(scores / math.sqrt(c // h), dim=-1)
    return torch.matmul(attn, v.expand(b, -1, -1, -1)).transpose(1, 2).reshape(b, n, c)


def test_mha_and_rpe_match_naive_formula_with_broadcast():
    torch.manual_seed(0)
    mha, rpe = MultiHeadAttention(32, 4), RPEMultiHeadAttention(32, 4)
    x = torch.randn(3, 11, 32)
    mem = torch.randn(1, 7, 32)  # batch 1 memory broadcasts against batch 3 queries
    emb = torch.randn(1, 11, 7, 32)  # batch 1 embedding
    with torch.no_grad():
        torch.testing.assert_close(mha(x, mem, mem), _naive_mha(mha, x, mem, mem), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(rpe(x, mem, mem, emb), _naive_mha(rpe, x, mem, mem, emb), atol=1e-5, rtol=1e-5)
        emb3 = torch.randn(3, 11, 7, 32)
        torch.testing.assert_close(rpe(x, mem, mem, emb3), _naive_mha(rpe, x, mem, mem, emb3), atol=1e-5, rtol=1e-5)


def _naive_linear_attention(mod, q_in, kv_in):
    s = F.softplus(mod.scale)
    outs = []
    for x in (mod.proj_q(q_in), mod.proj_k(kv_in)):
        x = (torch.relu(x) + 1e-6) / s
        nrm = x.norm(dim=-1, keepdim=True)
        x = x**3
        outs.append(x / x.norm(dim=-1, keepdim=True) * nrm)
    q, k = outs
    v = mod.proj_v(kv_in)
    h, c = mod.num_heads, q.shape[-1] // mod.num_heads
    res = []
    for i in range(h):
        qi, ki, vi = (t[..., i * c : (i + 1) * c] for t in (q, k, v))
        w = torch.einsum("bnc,bmc->bnm", qi, ki.expand(qi.shape[0], -1, -1))
        res.append(torch.matmul(w, vi.expand(qi.shape[0], -1, -1)) / (w.sum(-1, keepdim=True) + 1e-6))
    return torch.cat(res, -1)


@pytest.mark.parametrize("n,m", [(40, 6), (3, 50)])  # kv-first and qk-first branches
def test_linear_attention_matches_formula(n, m):
    torch.manual_seed(1)
    mod = LinearAttention(16, 4, focusing_factor=3)
    with torch.no_grad():
        mod.scale.normal_(0, 0.5)
        q_in, kv = torch.randn(2, n, 16), torch.randn(1, m, 16)
        torch.testing.assert_close(mod(q_in, kv, kv), _naive_linear_attention(mod, q_in, kv), atol=1e-5, rtol=1e-4)


def test_geometric_transformer_sequential_cross_and_broadcast():
    torch.manual_seed(2)
    gt = GeometricTransformer(["self", "cross"], 16, 4).eval()
    f0, e0 = torch.randn(2, 9, 16), torch.randn(2, 9, 9, 16)
    f1, e1 = torch.randn(1, 5, 16), torch.randn(1, 5, 5, 16)
    with torch.no_grad():
        a0, a1 = gt(f0, e0, f1, e1)
        s0 = gt.layers[0](f0, f0, e0)
        s1 = gt.layers[0](f1, f1, e1)
        c0 = gt.layers[1](s0, s1)
        c1 = gt.layers[1](s1, c0)  # sequential: uses the updated f0
        torch.testing.assert_close(a0, c0)
        torch.testing.assert_close(a1, c1)
        b0, b1 = gt(f0, e0, f1.expand(2, -1, -1), e1.expand(2, -1, -1, -1))
        torch.testing.assert_close(a0, b0, atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(a1, b1, atol=1e-6, rtol=1e-6)


def test_sdpt_official_sparse_offset():
    dense = torch.arange(6.0).view(1, 6, 1).expand(1, 6, 4)  # token t has value t; token 0 = bg
    idx = torch.tensor([[0, 3, 1]])
    off = SparseToDenseTransformer(4, 2, official_sparse_offset=True).sample(dense, idx)
    fix = SparseToDenseTransformer(4, 2, official_sparse_offset=False).sample(dense, idx)
    assert off[0, :, 0].tolist() == [0, 0, 3, 1]  # [bg, bg, point 2, point 0]
    assert fix[0, :, 0].tolist() == [0, 1, 4, 2]  # [bg, point 0, point 3, point 1]


def test_sdpt_forward_shapes_broadcast_and_keys():
    torch.manual_seed(3)
    sdpt = SparseToDenseTransformer(16, 4).eval()
    d0, d1 = torch.randn(2, 21, 16), torch.randn(1, 13, 16)
    i0, i1 = torch.randint(0, 20, (2, 6)), torch.arange(6)[None]
    e0, e1 = torch.randn(2, 7, 7, 16), torch.randn(1, 7, 7, 16)
    with torch.no_grad():
        o0, o1 = sdpt(d0, e0, i0, d1, e1, i1)
        r0, r1 = sdpt(d0, e0, i0, d1.expand(2, -1, -1), e1.expand(2, -1, -1, -1), i1.expand(2, -1))
    assert o0.shape == (2, 21, 16) and o1.shape == (2, 13, 16)
    torch.testing.assert_close(o0, r0, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(o1, r1, atol=1e-6, rtol=1e-6)
    full = SparseToDenseTransformer(256, 4)
    got = {k: tuple(v.shape) for k, v in full.state_dict().items()}
    assert got == _official_keys("fine_point_matching.transformers.0.")
