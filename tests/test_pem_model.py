"""PEM network: key identity with the official checkpoint, stage-by-stage parity with pem_small (vectors README §2)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from sam6d.errors import InputError
from sam6d.pose.pem.matching import PositionalEncoding
from sam6d.pose.pem.model import PemConfig, build_pem

KEYS_TSV = Path(__file__).resolve().parent / "data" / "keys" / "pem_state_dict.tsv"


def _close(a, b, atol, rtol=0.0):
    torch.testing.assert_close(a.float(), b.float(), atol=atol, rtol=rtol)


@pytest.fixture(scope="module")
def small(pem_small_net):
    return pem_small_net


@pytest.fixture(scope="module")
def obj(small, pem_small):
    with torch.no_grad():
        return small.prepare_object(pem_small["in_dense_po"][:1], pem_small["in_dense_fo"][:1])


@pytest.fixture(scope="module")
def official_forward(small, pem_small):
    """The official call: the input dict with the object tensors repeated per instance."""
    d = pem_small
    batch = {
        "pts": d["in_pts"],
        "rgb": d["in_rgb"],
        "rgb_choose": d["in_rgb_choose"],
        "model": d["in_model"],
        "dense_po": d["in_dense_po"],
        "dense_fo": d["in_dense_fo"],
    }
    with torch.no_grad():
        return small(batch, uniforms=d["coarse_uniforms"], return_details=True)


def test_default_state_dict_matches_official_keys():
    rows = [line.split("\t") for line in KEYS_TSV.read_text().splitlines()]
    want = [(k, tuple(int(s) for s in shape.strip("()").split(",") if s.strip())) for k, shape, _ in rows]
    with torch.device("meta"):  # names and shapes only: skip the 100M-parameter init
        model = build_pem()
    got = [(k, tuple(v.shape)) for k, v in model.state_dict().items()]
    assert len(got) == 462
    assert got == want
    assert model.geo_embedding.embedding.div_term.shape == (128,)


def test_from_official_reads_small_config(pem_small):
    cfg = PemConfig.from_official(pem_small["config"])
    assert (cfg.vit_depth, cfg.vit_heads, cfg.vit_embed_dim) == (4, 3, 48)
    assert (cfg.feat_dim, cfg.hidden_dim, cfg.out_dim) == (32, 32, 32)
    assert (cfg.coarse_nblock, cfg.fine_nblock, cfg.num_heads) == (2, 2, 4)
    assert cfg.official_sparse_offset and PemConfig() == PemConfig.from_official({"model": _base_model_cfg()})
    bad = _base_model_cfg()
    bad["fine_point_matching"]["hidden_dim"] = 128
    with pytest.raises(InputError, match="hidden_dim"):
        PemConfig.from_official({"model": bad})


def _base_model_cfg() -> dict:
    match = dict(nblock=3, input_dim=256, hidden_dim=256, out_dim=256, temp=0.1, sim_type="cosine", normalize_feat=True)
    return {
        "coarse_npoint": 196,
        "fine_npoint": 2048,
        "feature_extraction": dict(
            vit_type="vit_base", up_type="linear", embed_dim=768, out_dim=256, use_pyramid_feat=True, pretrained=True
        ),
        "geo_embedding": dict(sigma_d=0.2, sigma_a=15, angle_k=3, reduction_a="max", hidden_dim=256),
        "coarse_point_matching": dict(match, nproposal1=6000, nproposal2=300),
        "fine_point_matching": dict(match, pe_radius1=0.1, pe_radius2=0.2, focusing_factor=3),
    }


def test_prepare_object_matches_official(obj, pem_small):
    d = pem_small
    _close(obj.radius, d["radius"][:1], 1e-7)
    _close(obj.dense_po, d["dense_po_norm"][:1], 1e-6)
    assert torch.equal(obj.fps_idx, d["fps_idx_o"][:1].long())
    _close(obj.sparse_po, d["sparse_po"][:1], 1e-6)
    _close(obj.sparse_fo, d["sparse_fo"][:1], 1e-6)
    _close(obj.fine_pe, d["fine_pe_out_o"][:1], 1e-5)


def test_positional_encoding_fast_path_equals_module_layout(small, pem_small):
    pe = small.fine_point_matching.PE
    pts = pem_small["fine_pe_in_m"][:1, :300]
    with torch.no_grad():
        _close(pe(pts), pe._encode(pts, pts), 1e-5)


@pytest.fixture(scope="module")
def observed(small, pem_small):
    """The observed set built from the stored normalised points, features and FPS indices."""
    d = pem_small
    with torch.no_grad():
        return small.observe(d["dense_pm_norm"], d["dense_fm"], d["fps_idx_m"])


def test_coarse_stage_given_stored_sparse_sets_and_sample_idx(small, obj, observed, pem_small):
    d = pem_small
    assert torch.equal(observed.sparse_pm, d["sparse_pm"]) and torch.equal(observed.sparse_fm, d["sparse_fm"])
    assert torch.equal(obj.sparse_po, d["sparse_po"][:1]) and torch.equal(obj.sparse_fo, d["sparse_fo"][:1])
    assert torch.equal(torch.cat([torch.full((2, 1, 3), 100.0), observed.sparse_pm], 1), d["geo_m_points"])
    model_n = d["in_model"][:1] / (obj.radius[:, None, None] + 1e-6)
    with torch.no_grad():  # the inverse-CDF draws are bit-fragile (README pitfall 2): inject them
        logits, pose = small.coarse(observed, obj, model_n, sample_idx=d["coarse_sample_idx"], return_details=True)
    _close(logits, d["coarse_logits"], 1e-4)
    assert torch.equal(pose.details["w1"], d["coarse_w1"]) and torch.equal(pose.details["w2"], d["coarse_w2"])
    _close(pose.details["triplet_residual"], d["coarse_triplet_residual"], 1e-5, 1e-5)
    assert torch.equal(pose.details["top_idx"], d["coarse_top_idx"])
    _close(pose.R, d["init_R"], 1e-5)
    _close(pose.t, d["init_t"], 1e-5)
    assert pose.valid.all()


def test_fine_stage_given_stored_init(small, obj, observed, pem_small):
    d = pem_small
    model_n = d["in_model"][:1] / (obj.radius[:, None, None] + 1e-6)
    with torch.no_grad():
        logits, pose, extra = small.fine(observed, obj, model_n, d["init_R"], d["init_t"], return_details=True)
    _close(extra["fine_pe_in_m"], d["fine_pe_in_m"], 1e-6)
    _close(extra["fine_pe_out_m"], d["fine_pe_out_m"], 1e-5)
    b, i, j = d["fine_logits_sub_idx"].unbind(1)
    _close(logits[b, i, j], d["fine_logits_sub"], 1e-4)
    _close(logits[:, 0], d["fine_logits_row0"], 1e-4)
    _close(logits[:, :, 0], d["fine_logits_col0"], 1e-4)
    for dim, key in ((2, "fine_logits_rowsum_f64"), (1, "fine_logits_colsum_f64")):
        ref = d[key]
        assert ((logits.double().sum(dim) - ref).abs() / ref.abs().clamp(min=1.0)).max() < 1e-5
    assert torch.equal(pose.details["label1"], d["fine_label1"])
    # The official code itself flips one fine_label2 entry between 1 and 2 threads (README §0).
    assert (pose.details["label2"] != d["fine_label2"]).sum() <= 1
    _close(pose.details["corr_pts"], d["fine_corr_pts"], 1e-5)
    _close(pose.details["corr_weights"], d["fine_corr_weights"], 1e-6, 1e-5)
    _close(pose.R, d["pred_R"], 1e-5)
    _close(pose.t * (obj.radius + 1e-6), d["pred_t"], 1e-6)
    _close(pose.score, d["pred_pose_score"], 1e-6)


def test_forward_end_to_end_official_inputs(official_forward, pem_small):
    out, d = official_forward, pem_small
    _close(out["dense_fm"], d["dense_fm"], 1e-5)
    assert torch.equal(out["fps_idx_m"], d["fps_idx_m"].long())
    assert torch.equal(out["fps_idx_o"], d["fps_idx_o"].long())
    _close(out["coarse_logits"], d["coarse_logits"], 1e-4)
    _close(out["init_R"], d["init_R"], 1e-5)
    _close(out["init_t"], d["init_t"], 1e-5)
    _close(out["pred_R"], d["pred_R"], 1e-5)
    _close(out["pred_t"], d["pred_t"], 1e-6)
    _close(out["pred_pose_score"], d["pred_pose_score"], 1e-6)
    assert out["valid"].all()
    assert out["pred_R"].shape == (2, 3, 3) and out["pred_t"].shape == (2, 3) and out["pred_pose_score"].shape == (2,)


def test_estimate_with_broadcast_object_equals_repeated(small, obj, official_forward, pem_small):
    d = pem_small
    with torch.no_grad():
        out = small.estimate(
            d["in_pts"],
            d["in_rgb"],
            d["in_rgb_choose"],
            d["in_model"][:1],
            obj,
            uniforms=d["coarse_uniforms"],
            return_details=True,
        )
    assert obj.batch == 1
    for key in ("coarse_logits", "init_R", "init_t", "pred_R", "pred_t", "pred_pose_score"):
        _close(out[key], official_forward[key], 1e-5)
    _close(out["fine_logits"], official_forward["fine_logits"], 1e-4)


def test_degenerate_observed_points_give_finite_pose(small, obj, pem_small):
    d = pem_small
    g = torch.Generator().manual_seed(0)
    same = d["in_pts"][:1, :1].expand(1, 2048, 3)  # one distinct point
    few = d["in_pts"][:1, torch.randint(0, 50, (2048,), generator=g)]  # 50 < 196 distinct points
    with torch.no_grad():
        out = small.estimate(
            torch.cat([same, few]), d["in_rgb"], d["in_rgb_choose"], d["in_model"][:1], obj, generator=g
        )
    for key in ("pred_R", "pred_t", "pred_pose_score", "init_R", "init_t"):
        assert torch.isfinite(out[key]).all(), key
    assert ((out["pred_pose_score"] >= 0) & (out["pred_pose_score"] <= 1)).all()
    torch.testing.assert_close(
        out["pred_R"] @ out["pred_R"].transpose(1, 2), torch.eye(3).expand(2, 3, 3), atol=1e-4, rtol=0
    )


def test_bad_inputs_raise_input_error(small, obj, pem_small):
    d = pem_small
    with pytest.raises(InputError, match="pts"):
        small.estimate(d["in_pts"][0], d["in_rgb"], d["in_rgb_choose"], d["in_model"], obj)
    with pytest.raises(InputError, match="batch"):
        small.estimate(d["in_pts"], d["in_rgb"], d["in_rgb_choose"], d["in_model"][:1].expand(3, -1, -1), obj)
    with pytest.raises(InputError, match="lacks"):
        small({"pts": d["in_pts"]})
    with pytest.raises(InputError, match="coarse_npoint"):
        small.observe(d["dense_pm_norm"][:, :100], d["dense_fm"][:, :100])
    assert isinstance(PositionalEncoding(8), torch.nn.Module)
