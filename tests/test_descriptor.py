"""Hand-crafted descriptor, crop helper and describe_* preprocessing."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from sam6d.description.crops import IMAGENET_MEAN, IMAGENET_STD, crop_resize_pad, imagenet_normalize
from sam6d.description.describe import describe_crops, describe_templates, mask_boxes
from sam6d.description.handcrafted import HandcraftedDescriptor
from sam6d.description.patches import patch_validity
from sam6d.errors import InputError
from sam6d.matching.ism import appearance_scores, semantic_scores


@pytest.fixture(scope="module")
def desc():
    torch.set_num_threads(1)
    return HandcraftedDescriptor()


def _objects(S: int = 160):
    """Three flat textured objects (rgb (S,S,3) uint8, mask (S,S) bool)."""
    c = S // 2
    out = []
    m = np.zeros((S, S), np.uint8)
    cv2.circle(m, (c, c), 64, 1, -1)
    im = np.full((S, S, 3), (200, 30, 30), np.uint8)
    cv2.rectangle(im, (0, c - 10), (S, c + 10), (240, 240, 240), -1)
    out.append((im, m.astype(bool)))
    m = np.zeros((S, S), np.uint8)
    cv2.rectangle(m, (24, 24), (136, 136), 1, -1)
    im = np.full((S, S, 3), (30, 60, 200), np.uint8)
    for x in range(36, 136, 24):
        for y in range(36, 136, 24):
            cv2.circle(im, (x, y), 6, (230, 220, 40), -1)
    out.append((im, m.astype(bool)))
    m = np.zeros((S, S), np.uint8)
    cv2.rectangle(m, (16, 40), (144, 120), 1, -1)
    im = np.full((S, S, 3), (235, 140, 30), np.uint8)
    for y in range(52, 116, 13):
        cv2.line(im, (28, y), (132, y), (20, 20, 20), 3)
    out.append((im, m.astype(bool)))
    return out


def _scene(obj, angle: float, scale: float, gain: float, seed: int):
    """Place obj rotated/scaled in a cluttered 240x320 image; proposal mask dilated by 2 px."""
    rng = np.random.default_rng(seed)
    im, m = obj
    S = im.shape[0]
    A = cv2.getRotationMatrix2D((S / 2, S / 2), angle, scale)
    A[:, 2] += (160 - S / 2, 120 - S / 2)
    wim = cv2.warpAffine(im, A, (320, 240), flags=cv2.INTER_LINEAR).astype(np.float32)
    wm = cv2.warpAffine(m.astype(np.uint8), A, (320, 240), flags=cv2.INTER_NEAREST).astype(bool)
    bg = rng.uniform(60, 180, 3) + cv2.GaussianBlur(rng.normal(0, 40, (240, 320, 3)).astype(np.float32), (0, 0), 5)
    rgb = np.where(wm[..., None], wim * gain, bg).clip(0, 255).astype(np.uint8)
    prop = cv2.dilate(wm.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    return rgb, prop


def test_shapes_normalisation_and_invalid_patches(desc):
    gen = torch.Generator().manual_seed(0)
    crops = torch.rand(3, 3, 224, 224, generator=gen)
    masks = torch.zeros(3, 224, 224)
    masks[0, 20:200, 30:150] = 1
    masks[1] = 1
    masks[2, :7] = 1  # only half a patch row: no valid patch at all
    d = desc(crops, masks)
    assert d.global_.shape == (3, desc.global_dim) and d.patches.shape == (3, 256, desc.patch_dim)
    assert d.patch_valid.dtype == torch.bool and torch.equal(d.patch_valid, patch_validity(masks))
    assert torch.allclose(d.global_[:2].norm(dim=1), torch.ones(2), atol=1e-5)
    n = d.patches.norm(dim=-1)
    assert torch.allclose(n[d.patch_valid], torch.ones(int(d.patch_valid.sum())), atol=1e-5)
    assert (n[~d.patch_valid] == 0).all()
    # 13 x 9 patches are over half covered, minus 2 corners (8/14 x 12/14 and 8/14 x 10/14 < 0.5)
    assert int(d.patch_valid[0].sum()) == 13 * 9 - 2 and d.patch_valid[1].all() and not d.patch_valid[2].any()


def test_determinism_and_empty(desc):
    gen = torch.Generator().manual_seed(1)
    crops, masks = torch.rand(2, 3, 224, 224, generator=gen), (torch.rand(2, 224, 224, generator=gen) > 0.3).float()
    a, b = desc(crops, masks), desc(crops, masks)
    assert torch.equal(a.global_, b.global_) and torch.equal(a.patches, b.patches)
    e = desc(crops[:0], masks[:0])
    assert e.global_.shape == (0, desc.global_dim) and e.patches.shape == (0, 256, desc.patch_dim)
    with pytest.raises(InputError):
        desc(crops[:, :, :200, :200], masks[:, :200, :200])  # 200 is not a multiple of 14
    with pytest.raises(InputError):
        desc(crops, masks[:1])


def test_rotated_scaled_object_matches_itself(desc):
    objs = _objects()
    T = describe_templates(desc, np.stack([o[0] for o in objs]), np.stack([o[1] for o in objs]))
    cases = [
        (0, 90, 1.0, 1.0),
        (0, 37, 0.6, 0.8),
        (1, 45, 0.8, 1.15),
        (1, 200, 1.2, 0.9),
        (2, 120, 0.7, 0.85),
        (2, 15, 1.1, 1.1),
    ]
    q = []
    for k, (o, ang, sc, gain) in enumerate(cases):
        rgb, prop = _scene(objs[o], ang, sc, gain, seed=k)
        q.append(describe_crops(desc, rgb, prop[None]))
    G = torch.cat([d.global_ for d in q])
    P = torch.cat([d.patches for d in q])
    labels = torch.tensor([c[0] for c in cases])
    S = semantic_scores(G, T.global_)
    same = S[torch.arange(len(cases)), labels]
    other = S.masked_fill(torch.nn.functional.one_hot(labels, 3).bool(), -1).max(1).values
    assert (S.argmax(1) == labels).all()
    assert same.min() > 0.8 and (same - other).min() > 0.3, (same, other)
    app_same = appearance_scores(P, T.patches[labels])
    app_other = appearance_scores(P, T.patches[(labels + 1) % 3])
    assert (app_same > app_other + 0.1).all(), (app_same, app_other)


def test_describe_templates_equals_describe_crops(desc):
    im, m = _objects()[1]
    box = mask_boxes(m[None])
    assert box.tolist() == [[24, 24, 137, 137]]
    a = describe_crops(desc, im, m[None], box)
    b = describe_templates(desc, im[None], m[None])
    assert torch.equal(a.global_, b.global_) and torch.equal(a.patches, b.patches)
    e = describe_crops(desc, im, np.zeros((0, 160, 160), bool))
    assert len(e) == 0
    with pytest.raises(InputError):
        describe_crops(desc, im, m[None], np.zeros((2, 4)))


def test_crop_resize_pad_bilinear_and_normalisation():
    img = torch.zeros(1, 1, 50, 100)
    img[0, 0, 10:20, 10:50] = 1.0  # a 40 x 10 box -> 224 x 56, centred vertically
    out = crop_resize_pad(img, torch.tensor([[10, 10, 50, 20]]), 224, "bilinear")
    assert out.shape == (1, 1, 224, 224)
    rows = torch.nonzero(out[0, 0].sum(1) > 0).flatten()
    assert (
        rows.min().item() == 84 and rows.max().item() == 139 and torch.allclose(out[0, 0, 84:140], torch.ones(56, 224))
    )
    near = crop_resize_pad(img.repeat(2, 1, 1, 1), torch.tensor([[10, 10, 50, 20], [0, 0, 100, 50]]), 224, "nearest")
    # official nearest quirk (Official: ISM/utils/bbox_utils.py:CropResizePad): float32 reciprocal
    # scale gives a 223 x 55 resize, padded
    assert near.shape == (2, 1, 224, 224) and near[0, 0, 84:139, :223].min() == 1 and near[0, 0].sum() == 223 * 55
    with pytest.raises(InputError):
        crop_resize_pad(img, torch.tensor([[0, 0, 10, 10]]), mode="bicubic")
    x = torch.ones(3, 2, 2) * torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    assert imagenet_normalize(x).abs().max() < 1e-6
    y = imagenet_normalize(torch.ones(1, 3, 1, 1))[0, :, 0, 0]
    assert torch.allclose(y, (1 - torch.tensor(IMAGENET_MEAN)) / torch.tensor(IMAGENET_STD))


def _two_pass_prepare_crops(images, masks, boxes, size=224, mode="bilinear"):
    """prepare_crops before it cropped images and masks in one pass (reference)."""
    m = crop_resize_pad(masks.to(images.dtype)[:, None], boxes, size, mode)[:, 0]
    c = crop_resize_pad(images, boxes, size, mode)
    keep = m if mode == "nearest" else (m >= 0.5).to(c.dtype)
    return c * keep[:, None], m


@pytest.mark.parametrize("mode", ["nearest", "bilinear"])
def test_prepare_crops_one_pass_equals_two_passes(mode):
    from sam6d.description.describe import prepare_crops

    g = torch.Generator().manual_seed(0)
    n, H, W = 6, 97, 131
    for shared, dtype, size in ((True, torch.float32, 224), (False, torch.float32, 56), (True, torch.float64, 56)):
        im = torch.rand((1 if shared else n, 3, H, W), generator=g, dtype=dtype)
        m = torch.rand((n, H, W), generator=g) > 0.4
        b = torch.rand((n, 4), generator=g) * torch.tensor([W, H, W, H])
        b = torch.cat([torch.minimum(b[:, :2], b[:, 2:]), torch.maximum(b[:, :2], b[:, 2:]) + 1.5], 1)
        b[0] = torch.tensor([3.0, 5.0, 12.0, 90.0])
        c, cm = prepare_crops(im, m, b.numpy(), size, mode)
        rc, rm = _two_pass_prepare_crops(im, m, b.numpy(), size, mode)
        assert c.dtype == rc.dtype and torch.equal(c, rc) and torch.equal(cm, rm)
    e, em = prepare_crops(im, m[:0], np.zeros((0, 4)), 32, mode)
    assert e.shape == (0, 3, 32, 32) and em.shape == (0, 32, 32)


def test_describe_chunks_by_the_descriptors_config(desc):
    """No chunk given: crops reach the descriptor config.chunk at a time (else 16)."""
    from types import SimpleNamespace

    calls = []

    def spy(crops, masks):
        calls.append(len(crops))
        return desc(crops, masks)

    im, m = _objects()[1]
    masks = np.repeat(m[None], 7, 0)
    spy.config = SimpleNamespace(chunk=3)
    ref = describe_crops(desc, im, masks)
    out = describe_crops(spy, im, masks)
    assert calls == [3, 3, 1] and torch.equal(out.global_, ref.global_)
    calls.clear()
    describe_templates(spy, np.repeat(im[None], 7, 0), masks, chunk=5)
    assert calls == [5, 2]
    calls.clear()
    del spy.config
    describe_crops(spy, im, np.repeat(m[None], 17, 0))
    assert calls == [16, 1]
    with pytest.raises(InputError, match="chunk"):
        describe_crops(desc, im, masks, chunk=0)
