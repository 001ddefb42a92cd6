"""The small shared pieces every backend uses: precision names, weights resolution, mask boxes, state hashes."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
import torch

from sam6d.errors import InputError
from sam6d.geometry.boxes import mask_bbox_xywh, mask_boxes
from sam6d.precision import autocast, check_precision, torch_dtype
from sam6d.state_dict import compare_state_dict, state_hash
from sam6d.weights import WeightsMissing, file_key, resolve_weights


def test_precision_names_and_autocast():
    assert torch_dtype("bfloat16") is torch.bfloat16 and torch_dtype("float16") is torch.float16
    assert isinstance(autocast("cpu", "float32"), contextlib.nullcontext)
    with autocast("cpu", "bfloat16"):
        assert torch.nn.functional.linear(torch.ones(2, 3), torch.ones(4, 3)).dtype is torch.bfloat16
    with pytest.raises(InputError, match="unknown SamSegmenterConfig.precision 'int8'; use one of float32, bfloat16"):
        check_precision("int8", "SamSegmenterConfig.precision")


def test_mask_boxes_match_a_per_mask_loop():
    rng = np.random.default_rng(0)
    masks = rng.random((20, 17, 23)) < 0.02
    masks[3] = False  # empty mask -> zeros / -1
    masks[4, 0, 0] = masks[4, 16, 22] = True  # touches both borders
    ref = np.zeros((20, 4), np.float32)
    for i, m in enumerate(masks):
        ys, xs = np.nonzero(m)
        if len(xs):
            ref[i] = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    assert np.array_equal(mask_boxes(masks), ref)
    assert mask_boxes(masks[4:5]).tolist() == [[0, 0, 23, 17]]
    assert mask_bbox_xywh(masks[3]) == [-1, -1, -1, -1]
    x0, y0, x1, y1 = ref[7].astype(int)
    assert mask_bbox_xywh(masks[7]) == [x0, y0, x1 - x0, y1 - y0]
    assert mask_boxes(np.zeros((0, 5, 5), bool)).shape == (0, 4)


def test_resolve_weights_and_file_key(tmp_path, monkeypatch):
    monkeypatch.setenv("SAM6D_WEIGHTS", str(tmp_path))
    with pytest.raises(WeightsMissing, match="sam_vit_b_01ec64.pth"):
        resolve_weights("sam-vit-b")
    with pytest.raises(WeightsMissing, match=r"'.*other.pth' not found.*sam6d weights download sam-vit-b"):
        resolve_weights("sam-vit-b", tmp_path / "other.pth")
    f = tmp_path / "other.pth"
    f.write_bytes(b"12")
    assert resolve_weights("sam-vit-b", f) == f
    key = file_key(f)
    f.write_bytes(b"123")
    assert file_key(f) != key and str(f.resolve()) in key


def test_state_hash_and_comparison():
    a, b = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    assert state_hash(a) == state_hash(a.state_dict()) != state_hash(b)
    report = compare_state_dict(
        {"w": (2, 3), "b": torch.zeros(2), "h": (1,)},
        {"w": torch.zeros(3, 2), "b": "text", "x": torch.zeros(1)},
        tolerated=lambda k: k == "h",
    )
    assert not report.ok and report.matched == 0
    assert report.missing == [] and report.unexpected == ["x"] and report.tolerated == ["h"]
    assert report.mismatched == [("w", (2, 3), (3, 2)), ("b", (2,), "str")]
    assert "1 unexpected: x" in report.summary() and "w (model (2, 3), file (3, 2))" in report.summary()
