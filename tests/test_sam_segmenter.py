"""SAM segmenter: strict loading of the official checkpoint layout, the official AMG path, proposals.

Default tests load random weights written in the official vit_b layout (keys/sam_vit_b_keys.tsv)
and run the full segmenter with a tiny SAM built from segment-anything's own modules (the vit_b
image encoder alone takes 15-30 s per image on two CPU cores); the vit_b forward is ``slow``.
"""

from __future__ import annotations

import subprocess
import sys
from functools import partial
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("segment_anything")

from segment_anything import sam_model_registry  # noqa: E402
from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer  # noqa: E402

from sam6d.description.describe import mask_boxes  # noqa: E402
from sam6d.errors import InputError  # noqa: E402
from sam6d.segmentation.sam import (  # noqa: E402
    SamSegmenter,
    SamSegmenterConfig,
    check_sam_state_dict,
    load_sam,
    masks_to_size,
    resize_for_sam,
)
from sam6d.types import Observation, Proposals  # noqa: E402
from sam6d.weights import WeightsMissing  # noqa: E402

KEYS = Path(__file__).resolve().parent / "data" / "keys"
H, W = 120, 160


def _official_keys(model_type: str) -> list[tuple[str, tuple[int, ...]]]:
    path = KEYS / f"sam_{model_type}_keys.tsv"
    if not path.exists():
        pytest.fail(f"official key list not found at {path}; it is tracked in git under tests/data/keys")
    rows = []
    for line in path.read_text().splitlines():
        name, shape = line.split("\t")
        rows.append((name, tuple(int(s) for s in shape.strip("()").split(",") if s.strip())))
    return rows


def _observation(h: int = H, w: int = W) -> Observation:
    """Grey gradient background with three flat-coloured shapes."""
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:] = np.linspace(40, 90, w, dtype=np.uint8)[None, :, None]
    rgb[20:70, 15:60] = (220, 40, 30)
    rgb[60:110, 90:150] = (30, 200, 60)
    yy, xx = np.mgrid[:h, :w]
    rgb[(yy - 35) ** 2 + (xx - 115) ** 2 < 18**2] = (40, 60, 230)
    K = np.array([[150.0, 0, (w - 1) / 2], [0, 150.0, (h - 1) / 2], [0, 0, 1]])
    return Observation(rgb, np.full((h, w), 0.6, np.float32), K)


def _tiny_sam(seed: int = 0) -> Sam:
    """A small SAM from segment-anything's modules (256 px input), random weights."""
    torch.manual_seed(seed)
    dim = 32
    return Sam(
        image_encoder=ImageEncoderViT(
            img_size=256,
            patch_size=16,
            embed_dim=48,
            depth=2,
            num_heads=2,
            mlp_ratio=2,
            out_chans=dim,
            qkv_bias=True,
            norm_layer=partial(torch.nn.LayerNorm, eps=1e-6),
            use_rel_pos=True,
            window_size=4,
            global_attn_indexes=(1,),
        ),
        prompt_encoder=PromptEncoder(
            embed_dim=dim, image_embedding_size=(16, 16), input_image_size=(256, 256), mask_in_chans=8
        ),
        mask_decoder=MaskDecoder(
            num_multimask_outputs=3,
            transformer_dim=dim,
            transformer=TwoWayTransformer(depth=1, embedding_dim=dim, mlp_dim=64, num_heads=2),
            iou_head_depth=2,
            iou_head_hidden_dim=32,
        ),
        pixel_mean=[123.675, 116.28, 103.53],
        pixel_std=[58.395, 57.12, 57.375],
    ).eval()


@pytest.fixture(scope="module")
def vit_b_file(tmp_path_factory):
    """Random vit_b weights saved as the official file is: a raw state_dict in the official layout."""
    torch.manual_seed(0)
    model = sam_model_registry["vit_b"](checkpoint=None)
    sd = model.state_dict()
    assert [(k, tuple(v.shape)) for k, v in sd.items()] == _official_keys("vit_b")
    path = tmp_path_factory.mktemp("sam") / "sam_vit_b_01ec64.pth"
    torch.save(sd, path)
    return path, sd, model


# ---------------------------------------------------------------- loading
def test_official_vit_b_layout_loads_strictly(vit_b_file):
    path, sd, built = vit_b_file
    model = load_sam("vit_b", path)
    got = model.state_dict()
    assert list(got) == list(sd)
    assert all(torch.equal(got[k], sd[k]) for k in sd)
    assert all(t.dtype == torch.float32 and t.device.type == "cpu" for t in got.values())
    assert not model.training
    # the non-persistent normalisation buffers equal the library's own
    assert torch.equal(model.pixel_mean, built.pixel_mean) and torch.equal(model.pixel_std, built.pixel_std)


def test_official_key_lists_match_all_variants():
    for mt in ("vit_l", "vit_h"):
        with torch.device("meta"):
            model = sam_model_registry[mt](checkpoint=None)
        assert [(k, tuple(v.shape)) for k, v in model.state_dict().items()] == _official_keys(mt)


def test_corrupted_checkpoint_names_the_keys(vit_b_file, tmp_path):
    _, sd, _ = vit_b_file
    bad = dict(sd)
    del bad["mask_decoder.iou_token.weight"]
    bad["mask_decoder.iou_tokn.weight"] = sd["mask_decoder.iou_token.weight"]
    bad["image_encoder.neck.0.weight"] = sd["image_encoder.neck.0.weight"][:128]
    path = tmp_path / "bad.pth"
    torch.save(bad, path)
    with pytest.raises(InputError) as e:
        SamSegmenter(SamSegmenterConfig(model_type="vit_b", weights=path))
    msg = str(e.value)
    assert "1 missing: mask_decoder.iou_token.weight" in msg
    assert "1 unexpected: mask_decoder.iou_tokn.weight" in msg
    assert "1 mis-shaped: image_encoder.neck.0.weight (model (256, 768, 1, 1), file (128, 768, 1, 1))" in msg
    assert str(path) in msg


def test_wrong_variant_and_wrapped_checkpoints_say_what_they_are(vit_b_file):
    path, sd, _ = vit_b_file
    with pytest.raises(InputError, match="looks like a SAM vit_b checkpoint: use model_type='vit_b'"):
        load_sam("vit_l", path)
    expected = {k: v.shape for k, v in sd.items()}
    with pytest.raises(InputError, match="wraps its weights"):
        check_sam_state_dict(expected, {"model": sd}, "vit_b")
    with pytest.raises(InputError, match="not a state_dict"):
        check_sam_state_dict(expected, [1, 2], "vit_b")


def test_missing_and_unreadable_weights(tmp_path):
    cfg = SamSegmenterConfig(model_type="vit_b", weights_dir=tmp_path)
    assert cfg.registry_name == "sam-vit-b" and SamSegmenterConfig().registry_name == "sam-vit-h"
    with pytest.raises(WeightsMissing, match="sam_vit_b_01ec64.pth"):
        SamSegmenter(cfg)
    with pytest.raises(WeightsMissing, match="sam_vit_h_4b8939.pth"):
        SamSegmenter(SamSegmenterConfig(weights_dir=tmp_path))
    with pytest.raises(WeightsMissing, match="nope.pth"):
        SamSegmenter(SamSegmenterConfig(model_type="vit_b", weights=tmp_path / "nope.pth"))
    junk = tmp_path / "sam_vit_b_01ec64.pth"
    junk.write_bytes(b"not a checkpoint" * 10)
    with pytest.raises(InputError, match="cannot read SAM checkpoint"):
        SamSegmenter(cfg)


def test_config_validation():
    for kw in (
        {"model_type": "vit_x"},
        {"precision": "int8"},
        {"pred_iou_thresh": 1.5},
        {"points_per_side": 0},
        {"score": "area"},
        {"min_mask_area": 0},
    ):
        with pytest.raises(InputError):
            SamSegmenterConfig(**kw)


def test_missing_package_and_lazy_import(monkeypatch):
    code = "import sys, sam6d, sam6d.segmentation.sam; print('segment_anything' in sys.modules, 'torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]
    monkeypatch.setitem(sys.modules, "segment_anything", None)
    with pytest.raises(InputError, match=r"pip install sam6d\[sam\]"):
        SamSegmenter(SamSegmenterConfig(model_type="vit_b"), model=_tiny_sam())


# ---------------------------------------------------------------- resizing
def test_resize_is_the_official_one():
    rgb = np.random.default_rng(0).integers(0, 255, (333, 1000, 3), np.uint8)
    assert resize_for_sam(rgb, 640).shape == (213, 640, 3)  # int(640 * 333 / 1000)
    assert resize_for_sam(rgb[:, :640], 640) is not None
    assert resize_for_sam(rgb[:, :640], 640).shape == (333, 640, 3)
    assert resize_for_sam(rgb, None) is rgb


def test_masks_come_back_binary_at_full_size():
    m = np.zeros((2, 480, 640), bool)
    m[0, 100:300, 200:420] = True
    m[1, 0:2, 0:2] = True  # a quarter of one small pixel: gone
    small = masks_to_size(m, 120, 160)
    assert small.dtype == bool and small.shape == (2, 120, 160)
    assert small[0].sum() == 50 * 55 and not small[1].any()
    big = masks_to_size(small, 480, 640)
    assert big.dtype == bool and abs(int(big[0].sum()) - int(m[0].sum())) <= 0.02 * m[0].sum()
    np.testing.assert_array_equal(mask_boxes(big[:1]), [[200, 100, 420, 300]])
    assert masks_to_size(m, 480, 640) is not None and masks_to_size(m, 480, 640).shape == m.shape


# ---------------------------------------------------------------- segmenter (tiny SAM, official AMG path)
def _check_proposals(p: Proposals, h: int = H, w: int = W) -> None:
    assert isinstance(p, Proposals) and len(p) > 0
    assert p.masks.dtype == bool and p.masks.shape == (len(p), h, w)
    assert p.boxes.dtype == np.float32 and p.boxes.shape == (len(p), 4)
    assert p.scores.dtype == np.float32 and p.scores.shape == (len(p),)
    assert (p.masks.reshape(len(p), -1).sum(1) >= 4).all()
    np.testing.assert_array_equal(p.boxes, mask_boxes(p.masks))  # tight, exclusive max
    assert (p.boxes[:, :2] >= 0).all() and (p.boxes[:, 2] <= w).all() and (p.boxes[:, 3] <= h).all()
    assert (p.boxes[:, 2:] > p.boxes[:, :2]).all()
    assert ((p.scores >= 0) & (p.scores <= 1)).all() and (np.diff(p.scores) <= 0).all()


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_segmenter_end_to_end(precision):
    cfg = SamSegmenterConfig(
        model_type="vit_b", points_per_side=3, pred_iou_thresh=0.0, stability_score_thresh=0.0, precision=precision
    )
    seg = SamSegmenter(cfg, model=_tiny_sam())
    seen = []
    generate = seg.generator.generate
    seg.generator.generate = lambda im: seen.append(im.shape) or generate(im)
    p = seg(_observation())
    assert seen == [(480, 640, 3)]  # SAM saw the 640-wide image
    _check_proposals(p)
    if precision == "bfloat16":
        x = torch.zeros(1, 3, 256, 256)
        assert seg.model.image_encoder(x).dtype == torch.float32


def test_stability_scores_and_full_size_observation():
    cfg = SamSegmenterConfig(
        model_type="vit_b", points_per_side=3, pred_iou_thresh=0.0, stability_score_thresh=0.0, score="stability_score"
    )
    p = SamSegmenter(cfg, model=_tiny_sam())(_observation(240, 320))
    _check_proposals(p, 240, 320)


def test_amg_records_become_full_size_proposals():
    """The AMG's 640x480 records -> 160x120 proposals: re-binarised, empty/tiny dropped, clipped, sorted."""

    def record(y0, y1, x0, x1, iou):
        m = np.zeros((480, 640), bool)
        m[y0:y1, x0:x1] = True
        return {"segmentation": m, "predicted_iou": iou, "stability_score": 0.9}

    records = [
        record(40, 200, 80, 240, 0.90),
        record(0, 0, 0, 0, 0.99),
        record(0, 4, 0, 4, 0.98),
        record(240, 480, 320, 640, 1.04),
    ]
    seg = SamSegmenter(SamSegmenterConfig(model_type="vit_b", points_per_side=2), model=_tiny_sam())
    seg.generator.generate = lambda im: records if im.shape == (480, 640, 3) else []
    p = seg(_observation())
    assert len(p) == 2  # empty and 1-pixel (< 4) masks dropped
    np.testing.assert_allclose(p.scores, [1.0, 0.9])  # IoU head > 1 clipped, best first
    np.testing.assert_array_equal(p.boxes, [[80, 60, 160, 120], [20, 10, 60, 50]])
    assert p.masks.dtype == bool and p.masks.sum((1, 2)).tolist() == [80 * 60, 40 * 40]
    seg.config = SamSegmenterConfig(model_type="vit_b", min_mask_area=1)
    p = seg(_observation())
    np.testing.assert_allclose(p.scores, [1.0, 0.98, 0.9])
    np.testing.assert_array_equal(p.boxes[1], [0, 0, 1, 1])
    seg.generator.generate = lambda im: [record(0, 0, 0, 0, 0.99)]
    p = seg(_observation())
    assert len(p) == 0 and p.masks.shape == (0, H, W)


def test_no_proposal_gives_empty():
    model = _tiny_sam()
    head = model.mask_decoder.iou_prediction_head.layers[-1]
    with torch.no_grad():  # every predicted IoU = -10 < 0.88
        head.weight.zero_()
        head.bias.fill_(-10.0)
    p = SamSegmenter(SamSegmenterConfig(model_type="vit_b", points_per_side=2), model=model)(_observation())
    assert len(p) == 0 and p.masks.shape == (0, H, W) and p.boxes.shape == (0, 4) and p.scores.shape == (0,)


# ---------------------------------------------------------------- the official vit_b network
@pytest.mark.slow
@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_vit_b_from_file_end_to_end(vit_b_file, precision):
    path, _, _ = vit_b_file
    cfg = SamSegmenterConfig(
        model_type="vit_b",
        weights_dir=path.parent,
        points_per_side=4,
        pred_iou_thresh=0.0,
        stability_score_thresh=0.0,
        precision=precision,
    )
    p = SamSegmenter(cfg)(_observation())
    _check_proposals(p)


def test_precision_wraps_and_unwraps_a_shared_model():
    model = _tiny_sam()
    encoder = model.image_encoder
    SamSegmenter(SamSegmenterConfig(model_type="vit_b", precision="bfloat16"), model=model)
    assert model.image_encoder.encoder is encoder
    SamSegmenter(SamSegmenterConfig(model_type="vit_b", precision="float16"), model=model)
    assert model.image_encoder.encoder is encoder  # re-wrapped, not nested
    SamSegmenter(SamSegmenterConfig(model_type="vit_b"), model=model)
    assert model.image_encoder is encoder


@pytest.mark.slow
def test_vit_h_from_file_end_to_end(tmp_path):
    torch.manual_seed(0)
    sd = sam_model_registry["vit_h"](checkpoint=None).state_dict()
    assert [(k, tuple(v.shape)) for k, v in sd.items()] == _official_keys("vit_h")
    torch.save(sd, tmp_path / "sam_vit_h_4b8939.pth")
    del sd
    cfg = SamSegmenterConfig(
        weights_dir=tmp_path, points_per_side=2, pred_iou_thresh=0.0, stability_score_thresh=0.0, precision="bfloat16"
    )
    _check_proposals(SamSegmenter(cfg)(_observation()))


def test_pixel_stats_are_sams_constants():
    from sam6d.segmentation.sam import _pixel_stats

    mean, std = _pixel_stats()  # derived from the ImageNet statistics; SAM's build_sam.py values
    assert torch.equal(torch.tensor(mean), torch.tensor((123.675, 116.28, 103.53)))
    assert torch.equal(torch.tensor(std), torch.tensor((58.395, 57.12, 57.375)))
