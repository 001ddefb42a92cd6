"""ISM scores against the official golden vectors (ism_scores.pt) plus hand-made edge cases."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from sam6d.description.crops import crop_resize_pad
from sam6d.description.patches import normalize_patches, patch_validity
from sam6d.matching.ism import (
    IsmScoreConfig,
    aggregate_top_k,
    appearance_scores,
    box_iou,
    depth_translation,
    final_scores,
    nms_per_object,
    project_boxes,
    project_points_uv,
    score_proposals,
    semantic_scores,
    visible_ratios,
)
from sam6d.types import Descriptors, ObjectModel, ObjectTemplates, Observation, Proposals

VEC = Path(__file__).resolve().parent / "data" / "vectors" / "ism_scores.pt"
ATOL = 1e-6


@pytest.fixture(scope="module")
def g():
    from conftest import _vector_file

    return _vector_file(VEC.name)


def close(a, b, atol=ATOL):
    a, b = torch.as_tensor(a), torch.as_tensor(b)
    assert a.shape == b.shape, (a.shape, b.shape)
    assert (a.double() - b.double()).abs().max().item() <= atol


def test_query_crop_masks_reproduced_exactly(g):
    crops = crop_resize_pad(g["proposal_masks"][:, None], g["proposal_boxes"], 224, "nearest")[:, 0]
    assert torch.equal(crops, g["query_crop_masks"])


def test_patch_validity_and_normalised_patches(g):
    qv = patch_validity(g["query_crop_masks"])
    tv = patch_validity(g["template_crop_masks"].float())
    assert torch.equal(qv, g["query_patch_valid"]) and torch.equal(tv, g["template_patch_valid"])
    close(normalize_patches(g["query_patch_raw"], qv), g["query_patch"])
    close(normalize_patches(g["template_patch_raw"], tv), g["template_patch"])


def test_semantic_top5_and_best_template(g):
    s = semantic_scores(g["query_cls"], g["template_cls"])
    close(s, g["semantic_all"][:, 0])
    close(aggregate_top_k(s, 5), g["semantic_avg5"][:, 0])
    close(aggregate_top_k(s, 5), g["semantic_score"])
    assert torch.equal(g["semantic_all"][:, 0].argmax(1), g["best_template"])
    top2 = g["semantic_all"][:, 0].topk(2, dim=1).values
    clear = top2[:, 0] - top2[:, 1] > ATOL  # a recomputed argmax is exact where the stored top-2 gap is clear
    assert clear.any() and torch.equal(s.argmax(1)[clear], g["best_template"][clear])


def test_appearance_and_visible_ratio(g):
    tp = g["template_patch"][g["best_template"]]
    close(tp, g["best_template_patch"])
    close(appearance_scores(g["query_patch"], tp), g["appearance_score"])
    close(visible_ratios(g["query_patch"], tp, 0.5), g["visible_ratio"])


def test_translation_projection_iou_final(g):
    depth_m = g["depth"].double() * g["depth_scale"] / 1000
    K = g["cam_K"].numpy()
    t = depth_translation(g["proposal_masks"], depth_m, K)
    close(t, g["translate"])
    R = g["template_poses"][g["best_template"], :3, :3]
    t = g["translate"]  # pixel indices are compared exactly only from the stored inputs
    uv = project_points_uv(g["cad_points"], R, t, K, 160, 120)
    assert uv.dtype == torch.int32 and torch.equal(uv, g["image_uv"])
    box = project_boxes(g["cad_points"], R, t, K, 160, 120)
    assert torch.equal(box, g["projected_box"])
    assert g["iou_all_overlap"]  # so the fixed per-pair IoU must equal the official one
    iou = box_iou(box, g["proposal_boxes"])
    close(iou, g["geometric_score"])
    close(final_scores(g["semantic_score"], g["appearance_score"], iou, g["visible_ratio"]), g["final_score"])
    # binary weighting is identical on the binary proposals (0, 2, 3, 5) and differs on soft ones
    tb = depth_translation(g["proposal_masks"], depth_m, K, weight_by_mask=False)
    close(tb[[0, 2, 3, 5]], g["translate"][[0, 2, 3, 5]])
    assert (tb[1, 2] - g["translate"][1, 2]).item() > 0.1  # soft mask pulled z toward the camera


def _object(points: np.ndarray, object_id: int) -> ObjectModel:
    v = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]], np.float32)
    obj = ObjectModel(v, np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]), object_id=object_id)
    obj.points = points.astype(np.float32)
    return obj


def _templates(g, obj: ObjectModel, glob, patches, valid) -> ObjectTemplates:
    return _described_views(obj, g["template_poses"][:, :3, :3].numpy()[: glob.shape[0]], glob, patches, valid)


def _described_views(obj: ObjectModel, R, glob, patches, valid) -> ObjectTemplates:
    """Templates of ``obj`` with rotations R (V, 3, 3) and the given descriptors, empty images."""
    V = glob.shape[0]
    z = np.zeros((V, 4, 4), np.float32)
    return ObjectTemplates(
        obj,
        R,
        np.zeros((V, 3), np.float32),
        np.eye(3),
        z[..., None].repeat(3, -1).astype(np.uint8),
        z > 0,
        z[..., None].repeat(3, -1),
        z,
        np.zeros((V, 4), np.float32),
        descriptors=Descriptors(glob, patches, valid),
    )


def _scene(g, idx):
    obs = Observation(
        np.zeros((120, 160, 3), np.uint8), g["depth"].numpy().astype(np.float32) / 1000, g["cam_K"].numpy()
    )
    props = Proposals(
        g["proposal_masks"][idx].numpy() > 0,
        g["proposal_boxes"][idx].numpy().astype(np.float32),
        np.ones(len(idx), np.float32),
    )
    query = Descriptors(g["query_cls"][idx], g["query_patch"][idx], g["query_patch_valid"][idx])
    tmpl = _templates(
        g, _object(g["cad_points"].numpy(), 5), g["template_cls"], g["template_patch"], g["template_patch_valid"]
    )
    return obs, props, query, tmpl


def test_score_proposals_matches_official_on_binary_proposals(g):
    idx = [0, 2, 3, 5]
    obs, props, query, tmpl = _scene(g, idx)
    det = score_proposals(obs, props, query, [tmpl], IsmScoreConfig(official_box_iou=True, nms_iou=None))
    assert len(det) == 4 and set(det.proposal_index.tolist()) == {0, 1, 2, 3}
    order = np.argsort(det.proposal_index)
    sel = torch.as_tensor(idx)
    for field, key in [
        ("semantic", "semantic_score"),
        ("appearance", "appearance_score"),
        ("visible_ratio", "visible_ratio"),
        ("geometric", "geometric_score"),
        ("scores", "final_score"),
    ]:
        close(getattr(det, field)[order], g[key][sel])
    assert np.array_equal(det.best_template[order], g["best_template"][sel].numpy())
    assert (det.object_ids == 5).all() and np.all(np.diff(det.scores) <= 0)
    assert det.masks.shape == (4, 120, 160) and det.masks.dtype == bool
    # default: sam6d boxes are exclusive; the projected box's max gets +1 to match
    excl = Proposals(props.masks, props.boxes + np.array([0, 0, 1, 1], np.float32), props.scores)
    d2 = score_proposals(obs, excl, query, [tmpl], IsmScoreConfig(nms_iou=None))
    o2 = np.argsort(d2.proposal_index)
    shift = torch.tensor([0, 0, 1, 1])
    close(d2.geometric[o2], box_iou(g["projected_box"][sel] + shift, g["proposal_boxes"][sel] + shift))
    close(d2.semantic[o2], det.semantic[order])


def test_single_proposal_and_empty(g):
    obs, props, query, tmpl = _scene(g, [2])
    det = score_proposals(obs, props, query, [tmpl], IsmScoreConfig(official_box_iou=True))
    assert len(det) == 1 and det.proposal_index.tolist() == [0]
    close(det.scores, g["final_score"][[2]])
    empty = score_proposals(
        obs, Proposals.empty(120, 160), Descriptors(query.global_[:0], query.patches[:0], query.patch_valid[:0]), [tmpl]
    )
    assert len(empty) == 0 and empty.masks.shape == (0, 120, 160)
    # a proposal below the semantic threshold yields an empty result, not an error
    low = Descriptors(-query.global_, query.patches, query.patch_valid)
    assert len(score_proposals(obs, props, low, [tmpl])) == 0


def test_multi_object_assignment(g):
    """Object 7's views are noisy copies of proposal 4's descriptor (view 30 exact): proposal 4
    must go to object 7 with template 30, the others stay with object 5 and its best views."""
    idx = [0, 2, 4]
    obs, props, query, t5 = _scene(g, idx)
    gen = torch.Generator().manual_seed(3)
    glob7 = g["query_cls"][4] + 0.3 * torch.randn(42, 64, generator=gen)
    glob7[30] = g["query_cls"][4]
    t7 = _templates(g, _object(g["cad_points"].numpy() * 1.1, 7), glob7, g["template_patch"], g["template_patch_valid"])
    s7 = aggregate_top_k(semantic_scores(g["query_cls"][idx], glob7), 5)
    assert s7[2] > 0.95 and (s7[:2] < g["semantic_score"][[0, 2]]).all()
    det = score_proposals(obs, props, query, [t5, t7], IsmScoreConfig(nms_iou=None))
    got = dict(zip(det.proposal_index.tolist(), zip(det.object_ids.tolist(), det.best_template.tolist())))
    assert got == {0: (5, 1), 1: (5, 2), 2: (7, 30)}
    close(det.semantic[det.proposal_index == 2], s7[2:])
    # the appearance score of proposal 4 uses object 7's view 30 patches (= object 5's view 30)
    a = appearance_scores(g["query_patch"][[4]], g["template_patch"][[30]])
    close(det.appearance[det.proposal_index == 2], a)


def test_box_iou_is_per_pair():
    a = torch.tensor([[0, 0, 10, 10], [0, 0, 10, 10], [5, 5, 15, 15]])
    b = torch.tensor([[0, 0, 10, 10], [20, 20, 30, 30], [0, 0, 10, 10]])
    iou = box_iou(a, b)
    assert iou.dtype == torch.float32
    close(iou, torch.tensor([1.0, 0.0, 25 / 175]))  # official returned [0, 0, 0] here
    close(box_iou(a[:1], torch.tensor([[10, 0, 20, 10]])), torch.tensor([0.0]))  # touching edge


def test_nms_per_object():
    boxes = torch.tensor([[0, 0, 10, 10], [1, 1, 11, 11], [0, 0, 10, 10], [50, 50, 60, 60], [2, 0, 12, 10.0]])
    scores = torch.tensor([0.9, 0.8, 0.7, 0.6, 0.95])
    ids = torch.tensor([1, 1, 2, 1, 1])
    keep = nms_per_object(boxes, scores, ids, iou=0.25)
    # object 1: 4 (0.95) suppresses 0 (IoU 0.667) and 1 (IoU 0.68); 3 is far; object 2 keeps 2
    assert keep.tolist() == [4, 2, 3]
    keep_loose = nms_per_object(boxes, scores, ids, iou=0.9)
    assert keep_loose.tolist() == [4, 0, 1, 2, 3]
    masks = torch.zeros(5, 20, 20, dtype=torch.bool)
    masks[0, :5] = masks[1, 5:10] = masks[2, :5] = masks[4, :6] = True
    masks[3, 15:] = True
    # mask IoU: 4 vs 0 = 5/6 suppressed, 4 vs 1 = 1/10 kept
    assert nms_per_object(boxes, scores, ids, 0.25, masks=masks).tolist() == [4, 1, 2, 3]
    assert nms_per_object(boxes[:0], scores[:0], ids[:0]).tolist() == []


def test_appearance_and_visibility_hand_made():
    q = torch.zeros(1, 4, 2)
    q[0, 0] = torch.tensor([1.0, 0])
    q[0, 1] = torch.tensor([0, 1.0])  # patches 2, 3 invalid (zero)
    t = torch.zeros(1, 4, 2)
    t[0, 0] = torch.tensor([1.0, 0])
    t[0, 1] = torch.tensor([0.6, 0.8])
    t[0, 2] = torch.tensor([-1.0, 0])
    # per query patch max: 1.0 and 0.8 -> (1.8) / 2
    close(appearance_scores(q, t), torch.tensor([0.9]), 1e-5)
    # per template patch max over query: 1.0, 0.8, 0 (zero query rows) -> 2 valid, 2 visible
    close(visible_ratios(q, t, 0.5), torch.tensor([1.0]), 1e-5)
    close(visible_ratios(q, t, 0.9), torch.tensor([0.5]), 1e-5)


def test_template_descriptors_move_to_the_query_device_once(g):
    from sam6d.matching.ism import _object_tensors

    _, _, query, tmpl = _scene(g, [0, 2])
    cpu = tmpl.descriptors
    assert _object_tensors([tmpl], query)[0] is cpu  # same device: used as is
    meta = Descriptors(query.global_.to("meta"), query.patches.to("meta"), query.patch_valid.to("meta"))
    moved = _object_tensors([tmpl], meta)[0]
    assert moved.global_.is_meta and moved.patches.is_meta and moved.patch_valid.is_meta
    assert tmpl.descriptors is moved and _object_tensors([tmpl], meta)[0] is moved  # kept for later frames


def _described(object_id: int, glob: torch.Tensor) -> ObjectTemplates:
    V = glob.shape[0]
    faces = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
    obj = ObjectModel(np.eye(4)[:, :3] * 0.05, faces, object_id=object_id)
    R = np.repeat(np.eye(3, dtype=np.float32)[None], V, 0)
    return _described_views(obj, R, glob, torch.zeros(V, 4, 2), torch.zeros(V, 4, dtype=torch.bool))


def test_label_margins_tell_look_alikes_from_distinct_objects():
    from sam6d.matching.ism import label_margins

    a = torch.linspace(0, 1.5, 12)
    circle = torch.stack([torch.cos(a), torch.sin(a), torch.zeros(12), torch.zeros(12)], 1)  # views 0.136 rad apart
    twin = torch.stack([torch.cos(a + 0.02), torch.sin(a + 0.02), torch.zeros(12), torch.zeros(12)], 1)
    other = circle[:, [2, 3, 0, 1]]  # orthogonal to both: cosine 0
    m = label_margins([_described(1, circle), _described(2, twin), _described(3, other)])
    # a twin view is nearer than an object's own other views: margin <= 0 for both look-alikes
    assert m[1] < 0.0 and m[2] < 0.0
    # the distinct object: its own top-5 mean (neighbours at 1-3 steps) minus 0
    own = torch.topk(other @ other.T - 2 * torch.eye(12), 5, 1).values.mean(1).mean()
    assert m[3] == pytest.approx(float(own), abs=1e-5) and m[3] > 0.9
    assert label_margins([_described(1, circle)]) == {1: float("inf")}
