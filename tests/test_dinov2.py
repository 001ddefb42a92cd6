"""DINOv2 descriptor: official checkpoint layout, strict loading, pos-embed resampling, forward semantics."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from sam6d.errors import InputError
from sam6d.weights import WeightsMissing

pytest.importorskip("timm")

from sam6d.description.dinov2 import (  # noqa: E402
    ARCHS,
    Dinov2Config,
    Dinov2Descriptor,
    build_dinov2,
    convert_official_state_dict,
    interpolate_pos_embed,
    official_layout,
)

KEYS = Path(__file__).resolve().parent / "data" / "keys" / "dinov2_vitl14_keys.tsv"
MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def _tsv(path: Path = KEYS) -> dict[str, tuple[int, ...]]:
    if not path.is_file():
        pytest.fail(f"official key list not found at {path}; it is tracked in git under tests/data/keys")
    out = {}
    for line in path.read_text().splitlines():
        k, s = line.split("\t")
        out[k] = tuple(int(v) for v in s.strip("()").split(",") if v.strip())
    return out


def _vits_layout_from_tsv() -> dict[str, tuple[int, ...]]:
    """ViT-S/14 official layout derived from the ViT-L/14 key list: embed 1024 -> 384, 12 blocks."""
    scale = {1024: 384, 3072: 3 * 384, 4096: 4 * 384}
    out = {}
    for k, s in _tsv().items():
        if k.startswith("blocks.") and int(k.split(".")[1]) >= 12:
            continue
        out[k] = tuple(scale.get(v, v) for v in s)
    return out


def _random_official(layout: dict, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random but well-conditioned tensors in the official layout (norm weights around 1)."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, s in layout.items():
        t = torch.randn(s, generator=g)
        if k.endswith("norm1.weight") or k.endswith("norm2.weight") or k == "norm.weight":
            t = 1 + 0.1 * t
        elif k.endswith(".gamma"):
            t = 0.3 + 0.1 * t
        elif k == "patch_embed.proj.weight":
            t = t * (1 / (3 * 14 * 14) ** 0.5)
        elif t.ndim == 2 and k.endswith("weight"):
            t = t * (1 / s[1] ** 0.5)
        else:
            t = 0.1 * t
        out[k] = t
    return out


def _reference_forward(sd: dict, x: torch.Tensor, heads: int):
    """Independent functional DINOv2 (MLP FFN) straight from the official keys; x normalised."""
    n = x.shape[0]
    pe = interpolate_pos_embed(sd["pos_embed"], x.shape[-1] // 14)
    t = F.conv2d(x, sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"], stride=14).flatten(2).transpose(1, 2)
    t = torch.cat([sd["cls_token"].expand(n, -1, -1), t], 1) + pe
    L, D = t.shape[1], t.shape[2]
    depth = len({k.split(".")[1] for k in sd if k.startswith("blocks.")})
    for i in range(depth):
        b = f"blocks.{i}."
        h = F.layer_norm(t, (D,), sd[b + "norm1.weight"], sd[b + "norm1.bias"], 1e-6)
        q, k, v = (
            F.linear(h, sd[b + "attn.qkv.weight"], sd[b + "attn.qkv.bias"])
            .reshape(n, L, 3, heads, D // heads)
            .permute(2, 0, 3, 1, 4)
        )
        a = ((q @ k.transpose(-2, -1)) * (D // heads) ** -0.5).softmax(-1) @ v
        a = F.linear(a.transpose(1, 2).reshape(n, L, D), sd[b + "attn.proj.weight"], sd[b + "attn.proj.bias"])
        t = t + sd[b + "ls1.gamma"] * a
        h = F.layer_norm(t, (D,), sd[b + "norm2.weight"], sd[b + "norm2.bias"], 1e-6)
        h = F.linear(
            F.gelu(F.linear(h, sd[b + "mlp.fc1.weight"], sd[b + "mlp.fc1.bias"])),
            sd[b + "mlp.fc2.weight"],
            sd[b + "mlp.fc2.bias"],
        )
        t = t + sd[b + "ls2.gamma"] * h
    t = F.layer_norm(t, (D,), sd["norm.weight"], sd["norm.bias"], 1e-6)
    return t[:, 0], t[:, 1:]


def _crops(n: int = 2, seed: int = 1):
    """n RGB crops with smooth random content, background 0, masks: a disc and the left half."""
    g = torch.Generator().manual_seed(seed)
    img = F.interpolate(torch.rand(n, 3, 14, 14, generator=g), size=(224, 224), mode="bilinear", align_corners=False)
    yy, xx = torch.meshgrid(torch.arange(224.0), torch.arange(224.0), indexing="ij")
    shapes = [((yy - 100) ** 2 + (xx - 120) ** 2 < 80**2).float(), (xx < 112).float()]
    masks = torch.stack([shapes[i % 2] for i in range(n)])
    return img * masks[:, None], masks


@pytest.fixture(scope="module")
def vits(tmp_path_factory):
    """(official ViT-S state_dict, its file, descriptor loaded from the file)."""
    torch.set_num_threads(2)
    sd = _random_official(_vits_layout_from_tsv())
    path = tmp_path_factory.mktemp("dinov2") / "dinov2_vits14_pretrain.pth"
    torch.save(sd, path)
    return sd, path, Dinov2Descriptor(Dinov2Config(arch="vits14", weights=str(path)))


@pytest.fixture(scope="module")
def out2(vits):
    """The fp32 descriptors of ``_crops(2)`` (computed once, shared by the tests)."""
    return vits[2](*_crops(2))


def test_official_layout_matches_key_lists():
    assert official_layout("vitl14") == _tsv()  # order and shapes, 343 tensors
    assert list(official_layout("vitl14")) == list(_tsv())
    assert official_layout("vits14") == _vits_layout_from_tsv()
    g = official_layout("vitg14")
    assert g["blocks.0.mlp.w12.weight"] == (8192, 1536) and g["blocks.39.mlp.w3.weight"] == (1536, 4096)
    # every arch converts to exactly timm's parameters (checked without allocating: meta tensors)
    for arch in ARCHS:
        sd = {k: torch.empty(s, device="meta") for k, s in official_layout(arch).items()}
        model = build_dinov2(arch, sd)
        assert tuple(model.pos_embed.shape) == (1, 257, ARCHS[arch].embed_dim)


def test_forward_shapes_and_semantics(vits, out2):
    _, _, desc = vits
    crops, masks = _crops(2)
    out = out2
    assert desc.name == "dinov2-vits14" and desc.device == torch.device("cpu")
    assert out.global_.shape == (2, 384) and out.patches.shape == (2, 256, 384)
    assert out.patch_valid.shape == (2, 256) and out.patch_valid.dtype == torch.bool
    assert torch.allclose(out.global_.norm(dim=1), torch.ones(2), atol=1e-5)
    # valid patches = mean of each 14x14 cell of the mask > 0.5
    cell = masks.reshape(2, 16, 14, 16, 14).mean((2, 4)).reshape(2, 256)
    assert torch.equal(out.patch_valid, cell > 0.5)
    assert torch.equal(out.patch_valid[1].reshape(16, 16), (torch.arange(16) < 8).expand(16, 16))
    norms = out.patches.norm(dim=-1)
    assert torch.allclose(norms[out.patch_valid], torch.ones(()), atol=1e-5)
    assert torch.all(norms[~out.patch_valid] == 0)


def test_matches_independent_reference(vits, out2):
    sd, _, desc = vits
    crops, masks = _crops(2)
    out = out2
    x = (crops - MEAN) / STD * masks[:, None]  # official: normalise, multiply by the mask
    cls, patch = _reference_forward(sd, x, heads=6)
    assert torch.allclose(out.global_, F.normalize(cls, dim=-1), atol=1e-4)
    ref_p = F.normalize(patch * out.patch_valid[..., None], dim=-1)
    assert torch.allclose(out.patches, ref_p, atol=1e-4)
    cls_t, patch_t = desc.tokens(desc.normalize(crops[:1], masks[:1]))  # raw x_norm_* tokens
    assert torch.allclose(cls_t, cls[:1], atol=1e-4) and torch.allclose(patch_t, patch[:1], atol=1e-4)


def _cubic_resample_1d(n_in: int, n_out: int, scale: float) -> np.ndarray:
    """(n_out, n_in) weights of PyTorch-style bicubic (A=-0.75, half-pixel, clamped borders)."""
    A = -0.75

    def w(d):
        d = abs(d)
        if d <= 1:
            return ((A + 2) * d - (A + 3)) * d * d + 1
        if d < 2:
            return ((A * d - 5 * A) * d + 8 * A) * d - 4 * A
        return 0.0

    W = np.zeros((n_out, n_in))
    for o in range(n_out):
        src = (o + 0.5) / scale - 0.5
        f = int(np.floor(src))
        for j in range(f - 1, f + 3):
            W[o, min(max(j, 0), n_in - 1)] += w(src - j)
    return W


def test_pos_embed_interpolation_37_to_16(vits):
    sd, _, desc = vits
    pe = sd["pos_embed"]
    assert pe.shape == (1, 1370, 384)
    out = interpolate_pos_embed(pe, 16)
    assert out.shape == (1, 257, 384)
    assert torch.equal(out[:, 0], pe[:, 0])  # cls position untouched
    W = _cubic_resample_1d(37, 16, (16 + 0.1) / 37)  # the official scale factor
    grid = pe[0, 1:].double().numpy().reshape(37, 37, 384)
    ref = np.einsum("ai,bj,ijc->abc", W, W, grid).reshape(256, 384)
    assert np.allclose(out[0, 1:].double().numpy(), ref, atol=1e-5)
    # what the model holds after loading the 518-px checkpoint
    assert torch.allclose(desc.model.pos_embed.detach(), out, atol=0)
    assert torch.equal(interpolate_pos_embed(out, 16), out)  # already 16x16: unchanged
    assert torch.equal(convert_official_state_dict({"pos_embed": out})["pos_embed"], out)


def test_bad_checkpoints_name_the_keys(vits, tmp_path):
    sd, path, _ = vits
    cfg = Dinov2Config(arch="vits14")
    bad = dict(sd)
    del bad["blocks.3.ls1.gamma"]
    bad["blocks.0.attn.extra_scale"] = torch.zeros(1)
    p = tmp_path / "bad.pth"
    torch.save(bad, p)
    with pytest.raises(InputError, match="blocks.3.ls1.gamma") as e:
        Dinov2Descriptor(Dinov2Config(arch="vits14", weights=str(p)))
    assert "blocks.0.attn.extra_scale" in str(e.value) and "bad.pth" in str(e.value)
    with pytest.raises(InputError, match=r"arch='vits14'"):  # ViT-S file, ViT-B model
        Dinov2Descriptor(Dinov2Config(arch="vitb14", weights=str(path)))
    resized = dict(sd, **{"blocks.2.mlp.fc1.weight": torch.zeros(10, 384)})
    with pytest.raises(InputError, match=r"blocks.2.mlp.fc1.weight \(model \(1536, 384\), file \(10, 384\)\)"):
        Dinov2Descriptor(cfg, state_dict=resized)
    torch.save([1, 2, 3], tmp_path / "list.pth")
    with pytest.raises(InputError, match="not a DINOv2 state_dict"):
        Dinov2Descriptor(Dinov2Config(arch="vits14", weights=str(tmp_path / "list.pth")))
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="cannot read"):
        Dinov2Descriptor(Dinov2Config(arch="vits14", weights=str(tmp_path / "junk.pth")))
    with pytest.raises(InputError, match="not found"):
        Dinov2Descriptor(Dinov2Config(arch="vits14", weights=str(tmp_path / "nope.pth")))


def test_weights_directory_lookup(vits, tmp_path):
    _, path, desc = vits
    with pytest.raises(WeightsMissing, match="dinov2_vits14_pretrain.pth") as e:
        Dinov2Descriptor(Dinov2Config(arch="vits14", weights_dir=str(tmp_path)))
    assert "dl.fbaipublicfiles.com/dinov2" in str(e.value) and "sam6d weights download dinov2-vits14" in str(e.value)
    other = Dinov2Descriptor(Dinov2Config(arch="vits14", weights_dir=str(path.parent)))
    theirs = other.model.state_dict()
    assert all(torch.equal(v, theirs[k]) for k, v in desc.model.state_dict().items())


def test_deterministic_and_chunk_invariant(vits, out2):
    sd, _, desc = vits
    crops, masks = _crops(2)
    again = desc(crops, masks)
    assert torch.equal(again.global_, out2.global_) and torch.equal(again.patches, out2.patches)
    # one crop per forward pass: a crop's descriptor does not depend on the others in its chunk
    one = Dinov2Descriptor(Dinov2Config(arch="vits14", chunk=1), state_dict=sd)(crops, masks)
    assert torch.allclose(one.global_, out2.global_, atol=1e-5) and torch.allclose(one.patches, out2.patches, atol=1e-5)
    empty = desc(crops[:0], masks[:0])
    assert empty.global_.shape == (0, 384) and empty.patches.shape == (0, 256, 384)


def test_background_is_zero_in_normalised_space(vits):
    sd, _, desc = vits
    crops, masks = _crops(2)
    x = desc.normalize(crops, masks)
    assert torch.all(x[:, :, masks[0] == 0][0] == 0)
    assert torch.allclose(x, (crops - MEAN) / STD * masks[:, None], atol=1e-6)
    soft = masks * 0.8
    sdesc = Dinov2Descriptor(Dinov2Config(arch="vits14", soft_masks=True), state_dict=sd)
    image = crops / masks.clamp(min=1e-6)[:, None]  # the uncropped image inside the mask
    xs = sdesc.normalize(image * soft[:, None], soft)  # official: normalised image x soft mask
    assert torch.allclose(xs, (image - MEAN) / STD * soft[:, None], atol=1e-5)


def test_bfloat16_autocast(vits, out2):
    sd, _, _ = vits
    crops, masks = _crops(2)
    ref = out2
    bf = Dinov2Descriptor(Dinov2Config(arch="vits14", precision="bfloat16"), state_dict=sd)(crops, masks)
    assert bf.global_.dtype == torch.float32 and bf.patches.dtype == torch.float32
    assert torch.equal(bf.patch_valid, ref.patch_valid)
    assert (bf.global_ * ref.global_).sum(-1).min() > 0.98
    v = ref.patch_valid
    assert (bf.patches[v] * ref.patches[v]).sum(-1).mean() > 0.97


def test_describe_round_trip(vits):
    from sam6d.description.describe import describe_crops, describe_templates
    from sam6d.matching.ism import appearance_scores, semantic_scores

    _, _, desc = vits
    rng = np.random.default_rng(0)
    rgb = np.zeros((120, 160, 3), np.uint8)
    rgb[20:90, 10:70] = (200, 40, 40)
    rgb[30:100, 90:150] = rng.integers(0, 255, (70, 60, 3))
    masks = np.zeros((2, 120, 160), bool)
    masks[0, 20:90, 10:70] = True
    masks[1, 30:100, 90:150] = True
    q = describe_crops(desc, rgb, masks)
    assert q.global_.shape == (2, 384) and q.patches.shape == (2, 256, 384) and q.patch_valid.any(1).all()
    # a template view of exactly the same pixels gets the same descriptor (same normalisation)
    t = describe_templates(desc, rgb[None, :, :], masks[1:])
    assert torch.allclose(q.global_[1:], t.global_, atol=1e-5) and torch.allclose(q.patches[1:], t.patches, atol=1e-5)
    sem = semantic_scores(q.global_, t.global_)
    assert sem.shape == (2, 1) and abs(float(sem[1, 0]) - 1) < 1e-4 and float(sem[0, 0]) < 1 - 1e-3
    app = appearance_scores(q.patches, t.patches.expand(2, -1, -1))  # each query vs the template
    assert app.shape == (2,) and abs(float(app[1]) - 1) < 1e-3 and float(app[0]) < float(app[1])
    none = describe_crops(desc, rgb, masks[:0])
    assert none.global_.shape == (0, 384)


def test_input_errors(vits):
    sd, _, desc = vits
    crops, masks = _crops(1)
    with pytest.raises(InputError, match="224"):
        desc(crops[:, :, :112, :112], masks[:, :112, :112])
    with pytest.raises(InputError, match="masks"):
        desc(crops, masks[:, :, :100])
    with pytest.raises(InputError, match="unknown DINOv2 arch"):
        Dinov2Descriptor(Dinov2Config(arch="vith14"), state_dict=sd)
    with pytest.raises(InputError, match="precision"):
        Dinov2Descriptor(Dinov2Config(arch="vits14", precision="int8"), state_dict=sd)
    with pytest.raises(InputError, match="chunk"):
        Dinov2Descriptor(Dinov2Config(arch="vits14", chunk=0), state_dict=sd)
    with pytest.raises(InputError, match="multiple of 14"):
        Dinov2Descriptor(Dinov2Config(arch="vits14", img_size=200), state_dict=sd)


def test_timm_is_imported_lazily(monkeypatch):
    code = (
        "import sys, sam6d, sam6d.description.dinov2, sam6d.config; assert 'timm' not in sys.modules, 'timm imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    monkeypatch.setitem(sys.modules, "timm", None)
    with pytest.raises(InputError, match=r"pip install 'sam6d\[dinov2\]'"):
        build_dinov2("vits14", {})


@pytest.mark.slow
def test_vitl14_official_layout_end_to_end(tmp_path):
    """The real SAM-6D descriptor size: the exact ViT-L/14 key list, saved, loaded strictly, run."""
    torch.set_num_threads(2)
    sd = _random_official(_tsv(), seed=5)
    path = tmp_path / "dinov2_vitl14_pretrain.pth"
    torch.save(sd, path)
    desc = Dinov2Descriptor(Dinov2Config(arch="vitl14", weights_dir=str(tmp_path)))
    crops, masks = _crops(2)
    out = desc(crops, masks)
    assert out.global_.shape == (2, 1024) and out.patches.shape == (2, 256, 1024)
    cls, patch = _reference_forward(sd, (crops - MEAN) / STD * masks[:, None], heads=16)
    assert torch.allclose(out.global_, F.normalize(cls, dim=-1), atol=1e-4)
    assert torch.allclose(out.patches, F.normalize(patch * out.patch_valid[..., None], dim=-1), atol=1e-4)


def test_cache_key_follows_the_weights_and_output_settings(vits):
    sd, path, desc = vits
    other = dict(sd, **{"norm.bias": sd["norm.bias"] + 1})
    a = Dinov2Descriptor(Dinov2Config(arch="vits14"), state_dict=sd)
    b = Dinov2Descriptor(Dinov2Config(arch="vits14"), state_dict=other)
    assert a.cache_key != b.cache_key  # two in-memory weight sets
    same = Dinov2Descriptor(Dinov2Config(arch="vits14", chunk=3), state_dict=sd)
    assert same.cache_key == a.cache_key  # chunk does not change outputs
    assert Dinov2Descriptor(Dinov2Config(arch="vits14", precision="bfloat16"), state_dict=sd).cache_key != a.cache_key
    filed = Dinov2Descriptor(Dinov2Config(arch="vits14", weights=str(path), chunk=4, device="cpu"))
    assert filed.cache_key == desc.cache_key and str(path.resolve()) in desc.cache_key
    by_dir = Dinov2Descriptor(Dinov2Config(arch="vits14", weights_dir=str(path.parent)))
    assert by_dir.cache_key == desc.cache_key  # where the file was found does not matter
    assert Dinov2Descriptor(Dinov2Config(arch="vits14", weights=str(path), soft_masks=True)).cache_key != desc.cache_key


def test_missing_explicit_checkpoint_is_weights_missing(tmp_path):
    with pytest.raises(WeightsMissing, match="not found") as e:
        Dinov2Descriptor(Dinov2Config(arch="vits14", weights=str(tmp_path / "nope.pth")))
    assert "nope.pth" in str(e.value) and "dinov2_vits14_pretrain.pth" in str(e.value)
