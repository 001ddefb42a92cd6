"""PEM feature extractor: official key layout, pyramid rule, pixel shuffle, and parity with pem_small.pt."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from sam6d.errors import InputError
from sam6d.pose.pem import feature_extraction as fe_module
from sam6d.pose.pem.feature_extraction import ViTEncoder, level_indices
from sam6d.pose.pem.ops import furthest_point_sample

KEYS_TSV = Path(__file__).resolve().parent / "data" / "keys" / "pem_state_dict.tsv"
PREFIX = "feature_extraction."


def small_encoder_from(pem_small) -> ViTEncoder:
    cfg, vit = pem_small["config"]["model"]["feature_extraction"], pem_small["config"]["vit_overrides"]
    enc = ViTEncoder(
        vit_depth=vit["depth"],
        vit_heads=vit["num_heads"],
        embed_dim=cfg["embed_dim"],
        out_dim=cfg["out_dim"],
        patch_size=vit["patch_size"],
        img_size=vit["img_size"],
        use_pyramid_feat=cfg["use_pyramid_feat"],
    )
    state = {k[len(PREFIX) :]: v for k, v in pem_small["state_dict"].items() if k.startswith(PREFIX)}
    enc.load_state_dict(state, strict=True)
    return enc.eval()


@pytest.fixture(scope="module")
def enc(pem_small):
    return small_encoder_from(pem_small)


def test_default_keys_and_shapes_match_official():
    with torch.device("meta"):
        enc = ViTEncoder()
    ours = {PREFIX + k: tuple(v.shape) for k, v in enc.state_dict().items()}
    official = {}
    for line in KEYS_TSV.read_text().splitlines():
        key, shape, _ = line.split("\t")
        if key.startswith(PREFIX):
            official[key] = tuple(int(s) for s in shape.strip("()").split(",") if s.strip())
    assert len(official) == 154
    assert ours == official
    assert list(ours) == list(official)  # same order too
    assert sum(v.numel() for v in enc.state_dict().values()) == 99_154_664


def test_level_indices():
    assert level_indices(12) == [2, 5, 8, 11]
    assert level_indices(4) == [0, 1, 2, 3]
    assert level_indices(24) == [5, 11, 17, 23]
    with pytest.raises(ValueError):
        level_indices(6)


def test_pixel_shuffle_layout():
    """Linear channel (sr*4+sc)*C + c lands at pixel (4*pr+sr, 4*pc+sc) of the 56x56 map."""
    C = 8
    enc = ViTEncoder(vit_depth=4, vit_heads=2, embed_dim=16, out_dim=C).eval()
    with torch.no_grad():
        enc.rgb_net.output_upscaling.weight.zero_()
        enc.rgb_net.output_upscaling.bias.copy_(torch.arange(16 * C, dtype=torch.float32))
        cm = enc.rgb_net.coarse_map(torch.randn(1, 3, 224, 224))
    assert cm.shape == (1, 56, 56, C)
    rows, cols = torch.meshgrid(torch.arange(56), torch.arange(56), indexing="ij")
    expected = ((rows % 4) * 4 + cols % 4)[..., None] * C + torch.arange(C)
    assert torch.equal(cm[0], expected.float())


def test_levels_parity(enc, pem_small):
    with torch.no_grad():
        levels = enc.levels(pem_small["in_rgb"])
    assert levels.shape == pem_small["vit_levels"].shape == (4, 2, 197, 48)
    torch.testing.assert_close(levels, pem_small["vit_levels"], atol=1e-5, rtol=1e-5)


def test_dense_fm_parity(enc, pem_small):
    rgb, choose = pem_small["in_rgb"], pem_small["in_rgb_choose"]
    with torch.no_grad():
        fm = enc.feature_map(rgb)
        pf = enc.point_features(rgb, choose)
    assert fm.shape == (2, 32, 224, 224)
    gathered = torch.gather(fm.flatten(2), 2, choose[:, None].expand(-1, 32, -1)).transpose(1, 2)
    torch.testing.assert_close(gathered, pem_small["dense_fm"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(pf, pem_small["dense_fm"], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("dense_fraction", [0.0, 1.1])  # always the whole map / always only touched cells
def test_features_at_equals_full_upsampling(monkeypatch, dense_fraction):
    """Features at chosen pixels equal the full map upsampled then gathered, on both paths, borders included."""
    monkeypatch.setattr(fe_module, "_DENSE_CELL_FRACTION", dense_fraction)
    g = torch.Generator().manual_seed(0)
    enc = ViTEncoder(vit_depth=4, vit_heads=2, embed_dim=16, out_dim=5).eval()
    rgb = torch.randn(2, 3, 224, 224, generator=g)
    border = torch.tensor([0, 1, 2, 223, 224, 225, 224 * 223, 224 * 224 - 1, 224 * 112 + 113])
    choose = torch.stack([torch.cat([border, torch.randint(0, 224 * 224, (500,), generator=g)]) for _ in range(2)])
    dense = torch.arange(0, 224 * 224, 3).repeat(2, 1)
    with torch.no_grad():
        full = enc.feature_map(rgb).flatten(2).transpose(1, 2)  # (2, 224², 5)
        image = torch.tensor([1, 0, 1])  # any image order, repeats allowed
        some = enc.rgb_net.features_at(rgb, image, torch.tensor([5, 5, 224 * 224 - 1]))
        none = enc.rgb_net.features_at(rgb, image[:0], image[:0])
        for pix in (choose, dense):
            ref = torch.gather(full, 1, pix[..., None].expand(-1, -1, 5))
            torch.testing.assert_close(enc.point_features(rgb, pix), ref, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(some, torch.stack([full[1, 5], full[0, 5], full[1, -1]]), atol=1e-6, rtol=1e-6)
    assert none.shape == (0, 5)


def test_tokens_at_equals_all_tokens():
    """The last block's MLP on selected rows only gives those rows of the full forward."""
    enc = ViTEncoder(vit_depth=4, vit_heads=2, embed_dim=16, out_dim=5).eval()
    rgb = torch.randn(2, 3, 224, 224, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        rows = enc.rgb_net.tokens_at(rgb, torch.tensor([1, 0, 1]), torch.tensor([0, 195, 7]))
        tokens = enc.rgb_net.tokens(rgb)
    torch.testing.assert_close(rows, torch.stack([tokens[1, 0], tokens[0, 195], tokens[1, 7]]), atol=1e-6, rtol=1e-6)


def test_object_features_parity(enc, pem_small):
    rgb, pts, choose = (pem_small[k][:, 0] for k in ("tem_rgb", "tem_pts", "tem_choose"))  # (3,...) views
    with torch.no_grad():
        po, fo = enc.object_features(rgb, pts, choose, npoint=2048, chunk=2)
        po1, fo1 = enc.object_features(rgb, pts, choose, npoint=2048, chunk=1)
    assert po.shape == (1, 2048, 3) and fo.shape == (1, 2048, 32)
    idx = furthest_point_sample(pts.reshape(1, -1, 3), 2048)
    assert idx.dtype == torch.int64
    assert torch.equal(idx, pem_small["tem_fps_idx"].long())
    assert torch.equal(po, pem_small["tem_dense_po"])
    torch.testing.assert_close(fo, pem_small["tem_dense_fo"], atol=1e-5, rtol=1e-5)
    assert torch.equal(po1, po)
    torch.testing.assert_close(fo1, fo, atol=1e-6, rtol=0)


def test_object_features_progress_bar(enc, capsys):
    g = torch.Generator().manual_seed(1)
    rgb = torch.randn(2, 3, 224, 224, generator=g)
    pts = torch.rand(2, 40, 3, generator=g)
    choose = torch.randint(0, 224 * 224, (2, 40), generator=g)
    with torch.no_grad():
        po, fo = enc.object_features(rgb, pts, choose, npoint=16, chunk=1, progress=False)
        assert "template features" not in capsys.readouterr().err
        enc.object_features(rgb, pts, choose, npoint=16, chunk=1, progress=True)
        assert "template features" in capsys.readouterr().err
    assert po.shape == (1, 16, 3) and fo.shape == (1, 16, 32)
    flat = pts.reshape(-1, 3)
    assert torch.equal(po[0, 0], flat[0])  # FPS starts at point 0
    assert all(any(torch.equal(p, q) for q in flat) for p in po[0])  # every output is an input point


def test_bad_inputs(enc):
    rgb = torch.zeros(1, 3, 224, 224)
    with pytest.raises(InputError, match="choose indices"):
        enc.point_features(rgb, torch.tensor([[0, 224 * 224]]))
    with pytest.raises(InputError, match="choose must be"):
        enc.point_features(rgb, torch.zeros(2, 5, dtype=torch.long))
    with pytest.raises(InputError, match="at least npoint"):
        enc.object_features(rgb, torch.zeros(1, 10, 3), torch.zeros(1, 10, dtype=torch.long), npoint=2048)
