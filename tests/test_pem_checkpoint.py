"""PEM checkpoint loading (official layouts, strict key check) and MAE ViT init."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import torch

from sam6d.errors import InputError
from sam6d.pose.pem.checkpoint import (
    check_state_dict,
    load_mae_weights,
    load_pem_checkpoint,
    official_state_dict,
    resize_pos_embed,
)
from sam6d.pose.pem.feature_extraction import ViTEncoder
from sam6d.pose.pem.model import PemConfig, build_pem

KEYS_TSV = Path(__file__).resolve().parent / "data" / "keys" / "pem_state_dict.tsv"
HEAD = ("feature_extraction.rgb_net.vit.head.weight", "feature_extraction.rgb_net.vit.head.bias")


@pytest.fixture(scope="module")
def small(pem_small):
    """(config dict, official small state_dict, model loaded with it, its observed features)."""
    cfg = pem_small["config"]
    model = load_pem_checkpoint(pem_small["state_dict"], config=cfg)
    return cfg, pem_small["state_dict"], model, features(model, pem_small)


def features(model, pem_small) -> torch.Tensor:
    with torch.no_grad():
        return model.feature_extraction.point_features(pem_small["in_rgb"], pem_small["in_rgb_choose"])


def assert_same_state(model, state):
    own = model.state_dict()
    assert set(own) == set(state)
    for k, v in state.items():
        assert torch.equal(own[k], v), k


def test_official_small_state_dict_loads(small, pem_small):
    _, sd, model, feats = small
    assert not model.training
    assert len(sd) == 281
    assert_same_state(model, sd)
    torch.testing.assert_close(feats, pem_small["dense_fm"], atol=1e-5, rtol=1e-5)


def test_official_key_list_passes_check_at_full_size():
    """The 462 published keys/shapes (incl. the unused head) fit the default model 1:1."""
    with torch.device("meta"):
        model = build_pem()
        state = {}
        for line in KEYS_TSV.read_text().splitlines():
            key, shape, dtype = line.split("\t")
            dims = tuple(int(s) for s in shape.strip("()").split(",") if s.strip())
            state[key] = torch.empty(dims, dtype=getattr(torch, dtype))
    report = check_state_dict(model, state)
    assert report.ok and report.matched == 462 and not report.tolerated
    del state["feature_extraction.rgb_net.vit.norm.bias"]
    assert check_state_dict(model, state).missing == ["feature_extraction.rgb_net.vit.norm.bias"]


@pytest.mark.parametrize("layout", ["gorilla", "state_dict", "raw", "module"])
def test_round_trip_official_layouts(layout, small, pem_small, tmp_path):
    cfg, sd, _, feats = small
    wrapped = {
        "gorilla": {
            "meta": {"iter": 600000, "epoch": 15, "time": "Mon Jan  1 00:00:00 2024"},
            "model": sd,
            "optimizer": {"state": {}, "param_groups": [{"lr": 1e-4}]},
            "scheduler": {"last_epoch": 3},
        },
        "state_dict": {"state_dict": sd},
        "raw": sd,
        "module": {"model": {"module." + k: v for k, v in sd.items()}},
    }[layout]
    path = tmp_path / "pem.pth"
    torch.save(wrapped, path)
    loaded = load_pem_checkpoint(path, config=PemConfig.from_official(cfg))
    assert_same_state(loaded, sd)
    assert torch.equal(features(loaded, pem_small), feats)


def test_official_state_dict_unwrapping():
    t = torch.zeros(1)
    assert official_state_dict({"model": {"a": t}, "state_dict": {"b": t}}) == {"a": t}
    assert official_state_dict({"state_dict": {"module.b": t}}) == {"b": t}
    assert official_state_dict({"c": t}) == {"c": t}
    with pytest.raises(InputError):
        official_state_dict([t])


def test_missing_head_and_bn_counters_tolerated(small, pem_small):
    cfg, sd, _, _ = small
    trimmed = {k: v for k, v in sd.items() if k not in HEAD and not k.endswith("num_batches_tracked")}
    assert len(sd) - len(trimmed) == 2 + 6
    model = load_pem_checkpoint(trimmed, config=cfg)
    own = model.state_dict()
    assert all(torch.equal(own[k], v) for k, v in trimmed.items())
    assert not own[HEAD[0]].any() and not own[HEAD[1]].any()  # unused head: zeros, not meta/garbage
    assert all(own[k] == 0 for k in own if k.endswith("num_batches_tracked"))
    torch.testing.assert_close(features(model, pem_small), pem_small["dense_fm"], atol=1e-5, rtol=1e-5)
    report = check_state_dict(model, trimmed)
    assert report.ok and len(report.tolerated) == 8 and report.matched == len(trimmed)


def test_bad_keys_raise_input_error_naming_them(small, tmp_path):
    cfg, sd, _, _ = small
    model = build_pem(PemConfig.from_official(cfg))
    key = "geo_embedding.proj_d.weight"
    bad = dict(sd)
    del bad[key]
    path = tmp_path / "missing.pth"
    torch.save({"model": bad}, path)
    with pytest.raises(InputError, match="1 missing: geo_embedding.proj_d.weight") as err:
        load_pem_checkpoint(path, model=model)
    assert str(path) in str(err.value)

    extra = dict(sd, **{"coarse_point_matching.extra.weight": torch.zeros(3)})
    with pytest.raises(InputError, match="1 unexpected: coarse_point_matching.extra.weight"):
        load_pem_checkpoint(extra, model=model)

    shaped = dict(sd, **{key: torch.zeros(5, 5)})
    with pytest.raises(
        InputError, match=r"1 mis-shaped: geo_embedding.proj_d.weight \(model \(32, 32\), file \(5, 5\)\)"
    ):
        load_pem_checkpoint(shaped, model=model)

    many = {k: v for i, (k, v) in enumerate(sd.items()) if i % 9 or k in HEAD}
    n_missing = sum(1 for i, k in enumerate(sd) if i % 9 == 0 and k not in HEAD and not k.endswith("tracked"))
    with pytest.raises(InputError, match=rf"{n_missing} missing: .*\({n_missing - 10} more\)"):
        load_pem_checkpoint(many, model=model)


def test_missing_or_corrupt_file(tmp_path):
    missing = tmp_path / "sam-6d-pem-base.pth"
    with pytest.raises(InputError, match="1joW9IvwsaRJYxoUmGo68dBVg-HcFNyI7") as err:
        load_pem_checkpoint(missing)
    assert str(missing) in str(err.value) and "download_sam6d-pem.py" in str(err.value)
    corrupt = tmp_path / "corrupt.pth"
    corrupt.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(InputError, match="cannot read checkpoint"):
        load_pem_checkpoint(corrupt)


def test_pickled_gorilla_meta_falls_back_with_warning(small, tmp_path):
    cfg, sd, _, _ = small
    path = tmp_path / "gorilla.pth"
    torch.save({"meta": {"iter": np.int64(600000), "time": time.localtime(0)}, "model": sd}, path)
    with pytest.warns(UserWarning, match="weights_only=False"):
        model = load_pem_checkpoint(path, config=cfg)
    assert_same_state(model, sd)


def test_full_size_round_trip(tmp_path):
    """Released-size file (462 tensors, 108M values, ~430 MB) -> default model built without random init."""
    with torch.device("meta"):
        shapes = {k: (v.shape, v.dtype) for k, v in build_pem().state_dict().items()}
    assert len(shapes) == 462
    sd = {k: torch.full(shape, float(i % 97), dtype=dtype) for i, (k, (shape, dtype)) in enumerate(shapes.items())}
    path = tmp_path / "sam-6d-pem-base.pth"
    torch.save({"meta": {"iter": 600000, "epoch": 15}, "model": sd}, path)
    try:
        loaded = load_pem_checkpoint(path)
    finally:
        path.unlink()  # pytest keeps old tmp dirs: do not leave 430 MB behind
    assert_same_state(loaded, sd)
    assert {t.device.type for t in loaded.state_dict().values()} == {"cpu"}
    assert all(p.requires_grad for p in loaded.parameters())
    assert not loaded.training


def test_in_memory_state_is_copied(small):
    cfg, sd, _, _ = small
    model = load_pem_checkpoint(sd, config=cfg)
    key = "geo_embedding.proj_d.weight"
    before = sd[key].clone()
    with torch.no_grad():
        model.state_dict()[key].add_(1.0)
    assert torch.equal(sd[key], before)


# ----------------------------------------------------------------------------------------------- MAE


def _mae_state(grid: int, g: torch.Generator, embed: int = 48, depth: int = 4) -> dict[str, torch.Tensor]:
    """MAE-layout encoder keys for a ViT with `grid`² patches (plus a decoder key MAE may carry)."""
    src = ViTEncoder(vit_depth=depth, vit_heads=4, embed_dim=embed, out_dim=8, img_size=16 * grid).rgb_net.vit
    state = {k: torch.randn(v.shape, generator=g) for k, v in src.state_dict().items() if not k.startswith("head.")}
    state["decoder_embed.weight"] = torch.zeros(4, embed)
    return state


def test_mae_weights_same_grid():
    g = torch.Generator().manual_seed(0)
    state = _mae_state(14, g)
    enc = ViTEncoder(vit_depth=4, vit_heads=3, embed_dim=48, out_dim=8)
    head_before = enc.rgb_net.vit.head.weight.clone()
    report = load_mae_weights(enc, {"model": state})
    vit = enc.rgb_net.vit.state_dict()
    for k, v in state.items():
        if k in vit:
            assert torch.equal(vit[k], v), k
    assert report.missing == ["head.weight", "head.bias"]
    assert report.unexpected == ["decoder_embed.weight"]
    assert report.matched == len(state) - 1
    assert torch.equal(enc.rgb_net.vit.head.weight, head_before)


def test_mae_weights_bicubic_pos_embed_and_head(tmp_path):
    g = torch.Generator().manual_seed(1)
    state = _mae_state(7, g)  # 7x7 grid -> resized to 14x14
    state["pos_embed"][:, 1:] = 0.25  # constant grid stays constant under bicubic resize
    state["pos_embed"][:, 0] = torch.arange(48.0)
    state["head.weight"] = torch.zeros(10, 48)  # different head shape: dropped
    state["head.bias"] = torch.zeros(10)
    path = tmp_path / "mae_pretrain_vit_base.pth"
    torch.save({"model": state}, path)
    enc = ViTEncoder(vit_depth=4, vit_heads=3, embed_dim=48, out_dim=8)
    report = load_mae_weights(enc, path)
    pe = enc.rgb_net.vit.pos_embed
    assert pe.shape == (1, 197, 48)
    assert torch.equal(pe[0, 0], torch.arange(48.0))
    torch.testing.assert_close(pe[0, 1:], torch.full((196, 48), 0.25), atol=1e-6, rtol=0)
    assert enc.rgb_net.vit.head.weight.shape == (1000, 48)
    assert report.missing == ["head.weight", "head.bias"] and not report.mismatched
    assert torch.equal(enc.rgb_net.vit.blocks[2].mlp.fc1.weight, state["blocks.2.mlp.fc1.weight"])


def test_resize_pos_embed_known_values():
    # a horizontal ramp: bicubic keeps it monotone and symmetric, corners clamp to the input's range
    ramp = torch.arange(4.0).repeat(4, 1).reshape(1, 16, 1)
    pe = torch.cat([torch.full((1, 1, 1), 9.0), ramp], 1)
    out = resize_pos_embed(pe, (8, 8))
    grid = out[0, 1:, 0].reshape(8, 8)
    assert out[0, 0, 0] == 9.0 and out.shape == (1, 65, 1)
    assert torch.allclose(grid, grid[:1].expand(8, -1))  # constant along columns
    assert torch.all(grid[0, 1:] > grid[0, :-1])  # increasing
    torch.testing.assert_close(grid[0] + grid[0].flip(0), torch.full((8,), 3.0))  # symmetric around 1.5


def test_mae_errors(tmp_path):
    enc = ViTEncoder(vit_depth=4, vit_heads=3, embed_dim=48, out_dim=8)
    with pytest.raises(InputError, match="mae_pretrain_vit_base.pth"):
        load_mae_weights(enc, tmp_path / "nope.pth")
    wrong = _mae_state(14, torch.Generator().manual_seed(2), embed=32)
    with pytest.raises(InputError, match="mis-shaped"):
        load_mae_weights(enc, {"model": wrong})
    with pytest.raises(InputError, match="0 keys match"):
        load_mae_weights(enc, {"model": {"foo": torch.zeros(1)}})
