"""PEM data preparation (sam6d.pose.pem.preprocess): official get_bbox / get_resize_rgb_choose,
observed instances and templates, on hand-made inputs with known answers and the golden vectors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sam6d.errors import InputError
from sam6d.pose.pem.preprocess import (
    PemInstance,
    crop_rgb,
    prepare_instance,
    prepare_templates,
    resize_choose,
    square_bbox,
    stack_instances,
)
from sam6d.types import ObjectModel, ObjectTemplates, Observation

MEAN = np.array([0.485, 0.456, 0.406])
STD = np.array([0.229, 0.224, 0.225])
BG = (-MEAN / STD).astype(np.float32)  # a masked-out pixel after normalisation


def _mask(shape, rows, cols):
    m = np.zeros(shape, bool)
    m[rows[0] : rows[1], cols[0] : cols[1]] = True
    return m


# ----------------------------------------------------------------------------------------- bbox


@pytest.mark.parametrize(
    "shape, rows, cols, expected",
    [
        ((10, 10), (2, 6), (3, 9), (1, 7, 3, 9)),  # 4x6 extent: side 6, centre (4, 6)
        ((10, 10), (2, 5), (2, 7), (1, 5, 2, 6)),  # odd 3x5 extent: side 4, loses column 6
        ((20, 30), (0, 10), (26, 30), (0, 10, 20, 30)),  # overflows right by 3 -> shifted left
        ((10, 10), (0, 2), (0, 8), (0, 8, 0, 8)),  # overflows top by 3 -> shifted down
        ((6, 20), (0, 6), (2, 16), (0, 6, 6, 12)),  # extent 14 > min(H, W) = 6 -> side 6
        ((7, 7), (0, 7), (0, 7), (0, 6, 0, 6)),  # full odd image: side 6, starts at 0
        ((10, 10), (4, 5), (4, 5), (3, 5, 3, 5)),  # single pixel: half-side 1 (official: empty)
    ],
)
def test_square_bbox_hand_cases(shape, rows, cols, expected):
    assert square_bbox(_mask(shape, rows, cols)) == expected


def test_square_bbox_properties_random_masks():
    rng = np.random.default_rng(0)
    for _ in range(200):
        H, W = rng.integers(8, 60, 2)
        m = np.zeros((H, W), bool)
        m[rng.integers(0, H, 5), rng.integers(0, W, 5)] = True
        y1, y2, x1, x2 = square_bbox(m)
        r, c = np.nonzero(m)
        b = min(max(r.max() + 1 - r.min(), c.max() + 1 - c.min()), min(H, W))
        side = max(2 * (b // 2), 2)
        assert y2 - y1 == side and x2 - x1 == side
        assert 0 <= y1 and y2 <= H and 0 <= x1 and x2 <= W


def test_square_bbox_empty_mask():
    with pytest.raises(InputError, match="empty"):
        square_bbox(np.zeros((5, 5), bool))


# ------------------------------------------------------------------------------- resize_choose


def test_resize_choose_hand_points():
    bbox = (10, 20, 5, 25)  # h = 10, w = 20 -> ratios 22.4, 11.2
    rc = np.array([[0, 0], [9, 19], [5, 10], [1, 1], [3, 7]])
    choose = rc[:, 0] * 20 + rc[:, 1]
    expected = [0, 201 * 224 + 212, 112 * 224 + 112, 22 * 224 + 11, 67 * 224 + 78]
    out = resize_choose(choose, bbox)
    assert out.dtype == np.int64 and out.tolist() == expected
    t = resize_choose(torch.from_numpy(choose), bbox)
    assert isinstance(t, torch.Tensor) and t.dtype == torch.int64 and t.tolist() == expected
    # identity when the crop already has the target size
    assert resize_choose(np.arange(64), (0, 8, 3, 11), size=8).tolist() == list(range(64))


def test_resize_choose_official_ratio_rounding():
    # The official code multiplies by the float64 ratio 224/h: 45 * (224/80) = 125.99999999999999,
    # so row 45 of an 80-px crop lands on grid row 125, not 126 as exact arithmetic would say.
    assert resize_choose(np.array([45 * 80]), (0, 80, 0, 80)).tolist() == [125 * 224]


def test_golden_bbox_and_choose_consistency(pem_small):
    """Observed points project onto integer pixels inside scene_bbox, whose choose is in_rgb_choose."""
    K = pem_small["scene_K"].numpy()
    for b in range(2):
        y1, y2, x1, x2 = pem_small["scene_bbox"][b].tolist()
        assert y2 - y1 == x2 - x1 and (y2 - y1) % 2 == 0
        assert 0 <= y1 and y2 <= 480 and 0 <= x1 and x2 <= 640
        p = pem_small["in_pts"][b].double().numpy()
        u = p[:, 0] * K[0, 0] / p[:, 2] + K[0, 2]
        v = p[:, 1] * K[1, 1] / p[:, 2] + K[1, 2]
        assert np.abs(u - u.round()).max() < 1e-4 and np.abs(v - v.round()).max() < 1e-4
        u, v = u.round().astype(np.int64), v.round().astype(np.int64)
        assert (v >= y1).all() and (v < y2).all() and (u >= x1).all() and (u < x2).all()
        choose = (v - y1) * (x2 - x1) + (u - x1)
        np.testing.assert_array_equal(resize_choose(choose, (y1, y2, x1, x2)), pem_small["in_rgb_choose"][b].numpy())


def test_golden_crops_are_uint8_resized(pem_small):
    """Official crops are resized in uint8, so un-normalised values sit on the 1/255 grid."""
    for x in (pem_small["in_rgb"], pem_small["tem_rgb"][:, 0]):
        q = (
            x * torch.tensor(STD, dtype=torch.float32).view(3, 1, 1)
            + torch.tensor(MEAN, dtype=torch.float32).view(3, 1, 1)
        ) * 255
        assert (q - q.round()).abs().max() < 1e-4


# --------------------------------------------------------------------------- observed instance

H, W = 48, 64
K = np.array([[100.0, 0, 30.25], [0, 110.0, 22.75], [0, 0, 1]])
COLOUR = (200, 100, 50)  # RGB inside the mask


def _plane_obs(holes=(), outliers=()):
    v, u = np.mgrid[0:H, 0:W]
    depth = (0.5 + 0.002 * (u - 32) + 0.001 * (v - 24)).astype(np.float32)
    for r, c in holes:
        depth[r, c] = 0.0
    for r, c in outliers:
        depth[r, c] = 3.0
    rgb = np.full((H, W, 3), 255, np.uint8)
    rgb[10:30, 20:44] = COLOUR
    return Observation(rgb=rgb, depth=depth, K=K), _mask((H, W), (10, 30), (20, 44)), depth


def _expected_points(depth, r, c):
    z = depth[r, c].astype(np.float64)
    return np.stack([(c - K[0, 2]) * z / K[0, 0], (r - K[1, 2]) * z / K[1, 1], z], -1)


def test_instance_points_bbox_and_choose_exact():
    holes, outliers = [(12, 25), (20, 30)], [(15, 22), (25, 40), (11, 41)]
    obs, mask, depth = _plane_obs(holes, outliers)
    inst = prepare_instance(obs, mask, 0.1, generator=torch.Generator().manual_seed(0), img_size=24)
    assert isinstance(inst, PemInstance)
    assert inst.bbox == (8, 32, 20, 44)  # 20x24 extent -> side 24 about (20, 32)
    assert inst.n_valid_pixels == 480 - len(holes)  # outliers have depth, so they count
    assert inst.pts.shape == (2048, 3) and inst.pts.dtype == torch.float32
    assert inst.rgb.shape == (3, 24, 24) and inst.rgb_choose.dtype == torch.int64
    # img_size = crop side -> rgb_choose is the flat crop index, so each point's pixel is known
    r = inst.rgb_choose.numpy() // 24 + 8
    c = inst.rgb_choose.numpy() % 24 + 20
    assert mask[r, c].all()
    np.testing.assert_allclose(inst.pts.numpy(), _expected_points(depth, r, c), rtol=0, atol=1e-7)
    sampled = set(zip(r.tolist(), c.tolist()))
    assert not sampled & set(holes) and not sampled & set(outliers)
    assert inst.pts[:, 2].max() < 0.6
    # the kept set is exactly the mask minus holes and outliers (20000 draws hit all 475 pixels)
    many = prepare_instance(obs, mask, 0.1, generator=torch.Generator().manual_seed(1), n_points=20000, img_size=24)
    assert len(torch.unique(many.rgb_choose)) == 480 - len(holes) - len(outliers)


def test_instance_rgb_is_bgr_normalised_and_masked():
    obs, mask, _ = _plane_obs(holes=[(20, 30)])
    inst = prepare_instance(obs, mask, 0.1, generator=torch.Generator().manual_seed(0))
    assert inst.rgb.shape == (3, 224, 224)
    bgr = np.array(COLOUR[::-1]) / 255
    np.testing.assert_allclose(inst.rgb[:, 60, 112].numpy(), (bgr - MEAN) / STD, atol=1e-6)
    np.testing.assert_allclose(inst.rgb[:, 0, 112].numpy(), BG, atol=1e-6)  # crop rows 8, 9: no mask
    # at crop size the resize is the identity: the depth hole is masked out, its neighbour is not
    crop = prepare_instance(obs, mask, 0.1, generator=torch.Generator().manual_seed(0), img_size=24).rgb
    np.testing.assert_allclose(crop[:, 20 - 8, 30 - 20].numpy(), BG, atol=1e-6)
    np.testing.assert_allclose(crop[:, 20 - 8, 31 - 20].numpy(), (bgr - MEAN) / STD, atol=1e-6)


def test_crop_rgb_channel_order_per_channel():
    rgb = np.zeros((4, 4, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 10, 20, 30
    out = crop_rgb(rgb, np.ones((4, 4), bool), (0, 4, 0, 4), size=4)
    expected = (np.array([30, 20, 10]) / 255 - MEAN) / STD
    np.testing.assert_allclose(out[:, 2, 2].numpy(), expected, atol=1e-6)


def test_instance_sampling_determinism_and_without_replacement():
    obs, mask, _ = _plane_obs()
    a = prepare_instance(obs, mask, 0.1, generator=torch.Generator().manual_seed(7), n_points=100)
    b = prepare_instance(obs, mask, 0.1, generator=torch.Generator().manual_seed(7), n_points=100)
    c = prepare_instance(obs, mask, 0.1, generator=torch.Generator().manual_seed(8), n_points=100)
    assert torch.equal(a.pts, b.pts) and torch.equal(a.rgb_choose, b.rgb_choose)
    assert not torch.equal(a.pts, c.pts)
    assert len(torch.unique(a.pts, dim=0)) == 100  # 480 > 100 pixels: no repeats


def test_instance_none_cases():
    obs, mask, _ = _plane_obs()
    g = torch.Generator().manual_seed(0)
    assert prepare_instance(obs, _mask((H, W), (12, 17), (22, 27)), 0.1, generator=g) is None  # 25 px
    assert prepare_instance(obs, _mask((H, W), (12, 15), (22, 33)), 0.1, generator=g) is not None  # 33 px
    zero = Observation(rgb=obs.rgb, depth=np.where(mask, 0, obs.depth).astype(np.float32), K=K)
    assert prepare_instance(zero, mask, 0.1, generator=g) is None
    assert prepare_instance(obs, mask, 1e-4, generator=g) is None  # every point is an outlier
    with pytest.raises(InputError, match="shape"):
        prepare_instance(obs, mask[:10], 0.1, generator=g)
    with pytest.raises(InputError, match="model_radius"):
        prepare_instance(obs, mask, 0.0, generator=g)


def test_stack_instances():
    obs, mask, _ = _plane_obs()
    insts = [prepare_instance(obs, mask, 0.1, generator=torch.Generator().manual_seed(s)) for s in (0, 1)]
    batch = stack_instances(insts)
    assert batch["pts"].shape == (2, 2048, 3) and batch["rgb"].shape == (2, 3, 224, 224)
    assert batch["rgb_choose"].shape == (2, 2048) and batch["rgb_choose"].dtype == torch.int64
    assert torch.equal(batch["pts"][1], insts[1].pts)
    with pytest.raises(InputError, match="no instances"):
        stack_instances([])


# ----------------------------------------------------------------------------------- templates


def _hand_templates(empty_view: int | None = None) -> ObjectTemplates:
    """2 views of 96x96: view 0 an 80x80 square (6400 px > 5000), view 1 a 30x21 block."""
    obj = ObjectModel(
        vertices=np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]], np.float32),
        faces=np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]),
        n_points=16,
    )
    V, S = 2, 96
    mask = np.stack([_mask((S, S), (8, 88), (10, 90)), _mask((S, S), (40, 70), (5, 26))])
    if empty_view is not None:
        mask[empty_view] = False
    r, c = np.mgrid[0:S, 0:S]
    xyz = np.stack([np.stack([r * 1e-3, c * 1e-3, np.full((S, S), 0.01 * v)], -1) for v in range(V)])
    xyz = (xyz * mask[..., None]).astype(np.float32)
    rgb = np.zeros((V, S, S, 3), np.uint8)
    rgb[0][mask[0]] = (250, 0, 0)
    rgb[1][mask[1]] = (0, 0, 250)
    return ObjectTemplates(
        object=obj,
        rotations=np.tile(np.eye(3), (V, 1, 1)),
        translations=np.zeros((V, 3)),
        K=K,
        rgb=rgb,
        mask=mask,
        xyz=xyz,
        depth=np.zeros((V, S, S), np.float32),
        boxes=np.zeros((V, 4), np.float32),
    )


def test_prepare_templates_hand_made():
    tpl = _hand_templates()
    tem_rgb, tem_pts, tem_choose = prepare_templates(tpl, generator=torch.Generator().manual_seed(3))
    assert tem_rgb.shape == (2, 3, 224, 224) and tem_rgb.dtype == torch.float32
    assert tem_pts.shape == (2, 5000, 3) and tem_pts.dtype == torch.float32
    assert tem_choose.shape == (2, 5000) and tem_choose.dtype == torch.int64
    for v, bbox in enumerate([(8, 88, 10, 90), (40, 70, 0, 30)]):  # view 1: 30x21 -> side 30, x from 0
        assert square_bbox(tpl.mask[v]) == bbox
        pts = tem_pts[v].double().numpy()
        r, c = np.round(pts[:, 0] * 1e3).astype(int), np.round(pts[:, 1] * 1e3).astype(int)
        assert tpl.mask[v][r, c].all()
        np.testing.assert_allclose(pts[:, 2], 0.01 * v, atol=1e-7)
        y1, y2, x1, x2 = bbox
        choose = (r - y1) * (x2 - x1) + (c - x1)
        np.testing.assert_array_equal(resize_choose(choose, bbox), tem_choose[v].numpy())
    assert len(torch.unique(tem_pts[0], dim=0)) == 5000  # 6400 px: without replacement
    assert len(torch.unique(tem_pts[1], dim=0)) == 630  # 630 px: with replacement, all hit
    # BGR: red RGB (250, 0, 0) arrives in channel 2, blue in channel 0
    np.testing.assert_allclose(tem_rgb[0, :, 112, 112].numpy(), (np.array([0, 0, 250]) / 255 - MEAN) / STD, atol=1e-6)
    np.testing.assert_allclose(tem_rgb[1, :, 112, 112].numpy(), (np.array([250, 0, 0]) / 255 - MEAN) / STD, atol=1e-6)
    np.testing.assert_allclose(tem_rgb[1, :, 112, 223].numpy(), BG, atol=1e-6)  # crop cols 26..29 are empty
    again = prepare_templates(tpl, generator=torch.Generator().manual_seed(3))
    other = prepare_templates(tpl, generator=torch.Generator().manual_seed(4))
    assert torch.equal(again[1], tem_pts) and torch.equal(again[2], tem_choose)
    assert not torch.equal(other[2], tem_choose)


def test_prepare_templates_empty_view():
    with pytest.raises(InputError, match="view 1"):
        prepare_templates(_hand_templates(empty_view=1), generator=torch.Generator().manual_seed(0))


def test_prepare_templates_rendered(renderer):
    """Real 42-view templates (rendered at 128 px to stay fast)."""
    from sam6d.data import procedural
    from sam6d.onboarding.templates import OnboardingConfig, render_templates

    tpl = render_templates(procedural.toolbox(1), renderer, OnboardingConfig(image_size=128, focal=711.1 / 4))
    tem_rgb, tem_pts, tem_choose = prepare_templates(tpl, generator=torch.Generator().manual_seed(0))
    V = tpl.n_views
    assert V == 42
    assert tem_rgb.shape == (V, 3, 224, 224) and tem_pts.shape == (V, 5000, 3) and tem_choose.shape == (V, 5000)
    assert torch.isfinite(tem_rgb).all() and 0 <= int(tem_choose.min()) and int(tem_choose.max()) < 224 * 224
    # every sampled point is on the object (inside its bounding box, 1 mm slack), never the 0 fill
    v = tpl.object.vertices
    assert (tem_pts.numpy() >= v.min(0) - 1e-3).all() and (tem_pts.numpy() <= v.max(0) + 1e-3).all()
    assert (tem_pts.norm(dim=2) > 0).all()
    # batched normalisation equals the single-crop helper
    bbox = square_bbox(tpl.mask[5])
    torch.testing.assert_close(tem_rgb[5], crop_rgb(tpl.rgb[5], tpl.mask[5], bbox), rtol=0, atol=0)
