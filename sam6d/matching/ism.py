"""ISM scores (Official: ISM/model/detector.py:Instance_Segmentation_Model.compute_*_score): pure torch
functions shared by every descriptor backend, plus
``score_proposals`` which turns proposals and their descriptors into ``Detections``.

Every function follows its inputs' device. Values match the official SAM-6D code (see
tests/test_ism_scores.py) except two documented fixes: ``box_iou`` is per pair (official returned 0
for every proposal once one box pair did not overlap) and N = 1 works.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import InputError
from ..geometry.camera import backproject
from ..types import Descriptors, Detections, ObjectTemplates, Observation, Proposals

__all__ = [
    "IsmScoreConfig",
    "semantic_scores",
    "aggregate_top_k",
    "appearance_scores",
    "visible_ratios",
    "depth_translation",
    "project_points_uv",
    "project_boxes",
    "box_iou",
    "pairwise_box_iou",
    "pairwise_mask_iou",
    "final_scores",
    "nms_per_object",
    "score_proposals",
    "label_margins",
]


@dataclass(frozen=True)
class IsmScoreConfig:
    """Thresholds of the ISM scorer (official BOP-path values unless noted).

    min_box_fraction is squared (official): a proposal whose box area <= min_box_fraction² x image
    area is dropped before scoring, as is one whose mask area <= min_mask_fraction x image area.
    official_box_iou=True compares the raw official projected box (inclusive max) with the proposal
    box as given; False (default) adds 1 to its max so it is exclusive like sam6d boxes.
    nms_iou None disables NMS; max_per_object None keeps all; final_score_threshold keeps >=.
    """

    semantic_threshold: float = 0.2
    top_k: int = 5
    visible_threshold: float = 0.5
    min_box_fraction: float = 0.05
    min_mask_fraction: float = 3e-4
    nms_iou: float | None = 0.25
    nms_on_masks: bool = False
    max_per_object: int | None = None
    final_score_threshold: float = 0.0
    official_box_iou: bool = False
    chunk: int = 64


def semantic_scores(query_global: torch.Tensor, template_global: torch.Tensor) -> torch.Tensor:
    """(Q, D), (T, D) -> (Q, T) cosine similarity clamped to [0, 1] (inputs normalised here)."""
    q = F.normalize(query_global.float(), dim=-1)
    t = F.normalize(template_global.float(), dim=-1)
    return (q @ t.T).clamp(0.0, 1.0)


def aggregate_top_k(scores: torch.Tensor, k: int = 5) -> torch.Tensor:
    """(Q, T) -> (Q,) mean of the k largest scores per row (k capped at T)."""
    return torch.topk(scores, k=min(k, scores.shape[-1]), dim=-1).values.mean(-1)


def _max_sims(a: torch.Tensor, b: torch.Tensor, chunk: int) -> torch.Tensor:
    """(Q, Pa, C), (Q, Pb, C) -> (Q, Pa): max over b's patches of a·b, in chunks of Q."""
    out = [
        torch.matmul(a[i : i + chunk], b[i : i + chunk].transpose(1, 2)).max(-1).values
        for i in range(0, a.shape[0], chunk)
    ]
    return torch.cat(out) if out else a.new_zeros(a.shape[:2])


def appearance_scores(query_patches: torch.Tensor, template_patches: torch.Tensor, chunk: int = 64) -> torch.Tensor:
    """(Q, P, C) query and (Q, P, C) best-template patches (unit rows or zero) -> (Q,) in [0, 1].

    Per query patch the max similarity over template patches, summed and divided by the number of
    non-zero query patches + 1e-6 (official ``compute_straight``).
    """
    best = _max_sims(query_patches, template_patches, chunk)
    n = (query_patches != 0).any(-1).sum(-1).to(best.dtype) + 1e-6
    return (best.sum(-1) / n).clamp(0.0, 1.0)


def visible_ratios(
    query_patches: torch.Tensor, template_patches: torch.Tensor, thresh: float = 0.5, chunk: int = 64
) -> torch.Tensor:
    """(Q, P, C), (Q, P, C) -> (Q,): share of template patches whose best query match > thresh,
    over template patches whose best match is non-zero (+1e-6) (official ``compute_visible_ratio``)."""
    best = _max_sims(template_patches, query_patches, chunk)
    valid = (best != 0).sum(-1).to(best.dtype) + 1e-6
    return (best > thresh).sum(-1).to(best.dtype) / valid


def depth_translation(
    masks: torch.Tensor, depth: torch.Tensor, K, weight_by_mask: bool = True, chunk: int = 32
) -> torch.Tensor:
    """Mean back-projected point of each mask (official query translation), (Q,3) float32 metres.

    masks (Q, H, W) bool or float in [0, 1]; depth (H, W) metres (0 = missing); K (3, 3).
    weight_by_mask=True multiplies the depth by the (soft) mask as the official code does;
    False uses the binary mask > 0.5. Computed in float64. A mask without valid depth gives 0.
    """
    Q, H, W = masks.shape
    dev = masks.device
    depth64 = torch.as_tensor(depth, device=dev).double()
    points = backproject(depth64, K).reshape(H * W, 3)
    d = depth64.reshape(H * W)
    basis = torch.cat([points, (d > 0).double()[:, None]], 1)
    if Q == 0:
        return masks.new_zeros((0, 3), dtype=torch.float32)
    if masks.dtype == torch.bool or not weight_by_mask:
        # binary: sum the basis over each mask's pixels (cost ~ total mask area)
        flat = masks.reshape(Q, H * W)
        q_idx, p_idx = torch.nonzero(flat if flat.dtype == torch.bool else flat > 0.5, as_tuple=True)
        sums = torch.zeros((Q, 4), dtype=torch.float64, device=dev).index_add_(0, q_idx, basis[p_idx])
        return (sums[:, :3] / (sums[:, 3:] + 1e-8)).float()
    out = []
    for i in range(0, Q, chunk):  # soft: the mask scales the depth (official)
        m = masks[i : i + chunk].reshape(-1, H * W).double()
        count = (m > 0).double() @ basis[:, 3]
        out.append((m @ basis[:, :3]) / (count[:, None] + 1e-8))
    return torch.cat(out).float()


def project_points_uv(
    points: torch.Tensor, R: torch.Tensor, t: torch.Tensor, K, width: int, height: int
) -> torch.Tensor:
    """Official ``project_template_to_image``: pixels (Q, P, 2) int32 of K (R p + t), truncated
    toward zero then clamped to the image; [..., 0] = u (column), [..., 1] = v (row).

    points (P, 3) m object frame; R (Q, 3, 3); t (Q, 3) m; float32 math.
    """
    Q, P = R.shape[0], points.shape[0]
    pc = points.float().T[None].expand(Q, 3, P)
    posed = torch.matmul(R.float(), pc).permute(0, 2, 1) + t.float()[:, None, :]
    Kt = torch.as_tensor(np.asarray(K), device=R.device).float()[None].expand(Q, 3, 3)
    homo = torch.bmm(Kt, posed.permute(0, 2, 1)).permute(0, 2, 1)
    uv = (homo / homo[:, :, -1:])[:, :, 0:2].to(torch.int)
    uv[:, :, 0].clamp_(0, width - 1)
    uv[:, :, 1].clamp_(0, height - 1)
    return uv


def project_boxes(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor, K, width: int, height: int) -> torch.Tensor:
    """(Q, 4) int32 (min u, min v, max u, max v) of ``project_points_uv`` (official; max inclusive)."""
    uv = project_points_uv(points, R, t, K, width, height)
    return torch.cat([uv.min(1).values, uv.max(1).values], -1)


def box_iou(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """Per-pair IoU (Q,) float32 of xyxy boxes (Q, 4), w = x2 - x1; 0 where a pair does not overlap.

    Fixed version of the official ``compute_iou`` (which returned 0 for all pairs if any pair had
    no overlap); identical to it when all pairs overlap.
    """
    a, b = boxes_a.double(), boxes_b.to(boxes_a.device).double()
    wh = (torch.minimum(a[:, 2:], b[:, 2:]) - torch.maximum(a[:, :2], b[:, :2])).clamp(min=0)
    inter = wh[:, 0] * wh[:, 1]
    area_a = (a[:, 2] - a[:, 0]).clamp(min=0) * (a[:, 3] - a[:, 1]).clamp(min=0)
    area_b = (b[:, 2] - b[:, 0]).clamp(min=0) * (b[:, 3] - b[:, 1]).clamp(min=0)
    union = area_a + area_b - inter
    iou = inter.float() / union.float().clamp(min=1e-12)
    return torch.where(union > 0, iou, torch.zeros_like(iou))


def pairwise_box_iou(boxes: torch.Tensor) -> torch.Tensor:
    """(N, 4) xyxy -> (N, N) IoU matrix (w = x2 - x1, as torchvision)."""
    b = boxes.float()
    area = (b[:, 2] - b[:, 0]).clamp(min=0) * (b[:, 3] - b[:, 1]).clamp(min=0)
    wh = (torch.minimum(b[:, None, 2:], b[None, :, 2:]) - torch.maximum(b[:, None, :2], b[None, :, :2])).clamp(min=0)
    inter = wh[..., 0] * wh[..., 1]
    return inter / (area[:, None] + area[None] - inter).clamp(min=1e-12)


def pairwise_mask_iou(masks: torch.Tensor) -> torch.Tensor:
    """(N, H, W) bool -> (N, N) mask IoU matrix."""
    m = masks.reshape(masks.shape[0], -1).float()
    inter = m @ m.T
    area = m.sum(1)
    return inter / (area[:, None] + area[None] - inter).clamp(min=1e-12)


def final_scores(
    semantic: torch.Tensor, appearance: torch.Tensor, geometric: torch.Tensor, visible: torch.Tensor
) -> torch.Tensor:
    """(Q,) x4 -> (Q,) ISM score (s_sem + s_appe + r_vis s_geo) / (1 + 1 + r_vis)."""
    return (semantic + appearance + geometric * visible) / (1 + 1 + visible)


def _greedy_nms(iou: torch.Tensor, scores: torch.Tensor, thresh: float) -> torch.Tensor:
    """Indices kept by greedy NMS (descending score; suppress IoU > thresh), as torchvision."""
    order = torch.sort(scores, descending=True, stable=True).indices
    iou = iou[order][:, order]
    suppressed = torch.zeros(len(order), dtype=torch.bool, device=scores.device)
    keep = []
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= iou[i] > thresh
    return order[torch.as_tensor(keep, dtype=torch.long, device=scores.device)]


def nms_per_object(
    boxes: torch.Tensor,
    scores: torch.Tensor,
    object_ids: torch.Tensor,
    iou: float = 0.25,
    masks: torch.Tensor | None = None,
) -> torch.Tensor:
    """Greedy NMS within each object id. boxes (N, 4) xyxy, scores (N,), object_ids (N,);
    masks (N, H, W) bool switches to mask IoU. Returns kept indices (K,) int64, descending score."""
    kept: list[torch.Tensor] = []
    for oid in torch.unique(object_ids):
        idx = torch.nonzero(object_ids == oid).flatten()
        ious = pairwise_mask_iou(masks[idx]) if masks is not None else pairwise_box_iou(boxes[idx])
        kept.append(idx[_greedy_nms(ious, scores[idx], iou)])
    if not kept:
        return torch.zeros(0, dtype=torch.long, device=scores.device)
    keep = torch.cat(kept)
    return keep[torch.sort(scores[keep], descending=True, stable=True).indices]


def _object_tensors(templates: list[ObjectTemplates], query: Descriptors) -> list[Descriptors]:
    """Each object's template descriptors on the query's device, checked against the query dims.

    Descriptors on another device are moved once and written back to their ObjectTemplates, so
    later frames reuse the moved copy."""
    dev = query.global_.device
    out = []
    for o in templates:
        d = o.descriptors
        if d is None:
            raise InputError(
                f"object {o.object_id} ('{o.object.label}') has no template descriptors; "
                "onboard it with a descriptor before scoring"
            )
        if d.global_.shape[1:] != query.global_.shape[1:] or d.patches.shape[1:] != query.patches.shape[1:]:
            raise InputError(
                f"object {o.object_id} templates were described with another descriptor "
                f"('{o.descriptor_name}', dims {tuple(d.global_.shape[1:])}/{tuple(d.patches.shape[1:])}) "
                f"than the proposals ({tuple(query.global_.shape[1:])}/{tuple(query.patches.shape[1:])}); "
                "re-onboard the object with the pipeline's descriptor"
            )
        if len(d) != o.n_views:
            raise InputError(
                f"object {o.object_id} has {len(d)} template descriptors for {o.n_views} views; re-onboard it"
            )
        if d.global_.device != dev or d.patches.device != dev or d.patch_valid.device != dev:
            d = o.descriptors = d.to(dev)
        out.append(d)
    return out


def size_ok(proposals: Proposals, config: IsmScoreConfig = IsmScoreConfig()) -> np.ndarray:
    """(N,) bool: proposals large enough to be scored (box area > min_box_fraction² x image area and
    mask area > min_mask_fraction x image area); callers may drop the others before describing them."""
    n, H, W = proposals.masks.shape
    b = np.asarray(proposals.boxes, np.float64)
    box_area = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    mask_area = np.count_nonzero(np.asarray(proposals.masks, bool).reshape(n, H * W), axis=1)
    return (box_area > config.min_box_fraction**2 * H * W) & (mask_area > config.min_mask_fraction * H * W)


def score_proposals(
    observation: Observation,
    proposals: Proposals,
    query: Descriptors,
    templates: list[ObjectTemplates],
    config: IsmScoreConfig = IsmScoreConfig(),
) -> Detections:
    """Score every proposal against every object's templates and keep the matches
    (Official: ISM/model/detector.py:Instance_Segmentation_Model.test_step).

    query: descriptors of the N proposals (same order). Each proposal is assigned to the object with
    the best top-k semantic score; its best template (argmax of the raw cosines) gives the
    appearance score, the visible ratio and the rotation for the geometric score. Returns
    Detections sorted by descending final score.
    """
    H, W = observation.depth.shape
    n = len(proposals)
    if n == 0 or not templates:
        return Detections.empty(H, W)
    if len(query) != n:
        raise InputError(f"{len(query)} query descriptors for {n} proposals; describe every proposal once")
    dev = query.global_.device
    tdesc = _object_tensors(templates, query)
    ok = torch.as_tensor(size_ok(proposals, config), device=dev)
    # semantic: (Q, O) top-k mean, assign the best object (first max, as torch.max)
    raw = [semantic_scores(query.global_, t.global_) for t in tdesc]
    per_obj = torch.stack([aggregate_top_k(r, config.top_k) for r in raw], 1)
    semantic, obj = per_obj.max(1)
    ok &= semantic > config.semantic_threshold
    idx = torch.nonzero(ok).flatten()
    if len(idx) == 0:
        return Detections.empty(H, W)
    semantic, obj = semantic[idx], obj[idx]
    kept = idx.cpu().numpy()
    q_masks = torch.as_tensor(np.asarray(proposals.masks, bool)[kept], device=dev)
    q_boxes = torch.as_tensor(np.asarray(proposals.boxes, np.float64)[kept], device=dev)
    depth = torch.as_tensor(observation.depth, device=dev)
    trans = depth_translation(q_masks, depth, observation.K)
    has_depth = trans[:, 2] > 0  # mean z > 0 iff some mask pixel has depth
    # per object: best template (argmax of the raw cosines), its patches, and the CAD points
    # projected at (R_best, t_depth) for the geometric score
    best = torch.zeros(len(idx), dtype=torch.long, device=dev)
    t_parts, t_sel = [], []
    proj = torch.zeros((len(idx), 4), dtype=torch.float64, device=dev)
    for o in torch.unique(obj).tolist():
        sel = torch.nonzero(obj == o).flatten()
        b = raw[o][idx[sel]].argmax(1)
        best[sel] = b
        t_parts.append(tdesc[o].patches[b])
        t_sel.append(sel)
        rot = torch.as_tensor(np.asarray(templates[o].rotations, np.float32), device=dev)[b]
        pts = torch.as_tensor(np.asarray(templates[o].object.points, np.float32), device=dev)
        proj[sel] = project_boxes(pts, rot, trans[sel], observation.K, W, H).double()
    t_patches = torch.cat(t_parts)[torch.argsort(torch.cat(t_sel))]
    q_patches = query.patches[idx]
    appearance = appearance_scores(q_patches, t_patches, config.chunk)
    visible = visible_ratios(q_patches, t_patches, config.visible_threshold, config.chunk)
    if not config.official_box_iou:
        proj[:, 2:] += 1
    geometric = torch.where(has_depth, box_iou(proj, q_boxes), torch.zeros_like(semantic))
    scores = final_scores(semantic, appearance, geometric, visible)
    obj_ids = torch.as_tensor([templates[o].object_id for o in range(len(templates))], device=dev)[obj]
    keep = torch.nonzero(scores >= config.final_score_threshold).flatten()
    if config.nms_iou is not None and len(keep):
        k2 = nms_per_object(
            q_boxes[keep], scores[keep], obj_ids[keep], config.nms_iou, q_masks[keep] if config.nms_on_masks else None
        )
        keep = keep[k2]
    else:
        keep = keep[torch.sort(scores[keep], descending=True, stable=True).indices]
    if config.max_per_object is not None:
        counts: dict[int, int] = {}
        chosen: list[int] = []
        for k in keep.tolist():
            c = counts.get(int(obj_ids[k]), 0)
            if c < config.max_per_object:
                chosen.append(k)
            counts[int(obj_ids[k])] = c + 1
        keep = torch.as_tensor(chosen, dtype=torch.long, device=dev)
    if len(keep) == 0:
        return Detections.empty(H, W)
    f32 = lambda x: x[keep].float().cpu().numpy()  # noqa: E731
    pidx = idx[keep].cpu().numpy()
    return Detections(
        object_ids=obj_ids[keep].cpu().numpy().astype(np.int64),
        masks=np.asarray(proposals.masks, bool)[pidx],
        boxes=np.asarray(proposals.boxes, np.float32)[pidx],
        scores=f32(scores),
        semantic=f32(semantic),
        appearance=f32(appearance),
        geometric=f32(geometric),
        visible_ratio=f32(visible),
        best_template=best[keep].cpu().numpy().astype(np.int64),
        proposal_index=pidx.astype(np.int64),
    )


def label_margins(templates: list[ObjectTemplates], top_k: int = 5) -> dict[int, float]:
    """How well the semantic score tells each object from the others: object id -> the smallest,
    over the other objects B, of the mean over the object's template views of (its top-k cosine to
    its own other views - its top-k cosine to B's views). Near 0: the ISM label of a proposal of
    this object is close to chance among its look-alikes (T-LESS-like parts with the hand-crafted
    descriptor: 0.004-0.014; LM-O / YCB-V-like objects: 0.087-0.445). inf for a lone object or without
    descriptors."""
    glob = {
        t.object_id: F.normalize(t.descriptors.global_.float(), dim=-1)
        for t in templates
        if t.descriptors is not None and len(t.descriptors) > top_k
    }
    out = {t.object_id: float("inf") for t in templates}
    for a, ga in glob.items():
        own = ga @ ga.T
        own.fill_diagonal_(-1.0)  # a view is not its own neighbour
        self_score = aggregate_top_k(own, top_k)
        for b, gb in glob.items():
            if b != a and gb.shape[1:] == ga.shape[1:]:
                cross = aggregate_top_k(ga @ gb.to(ga.device).T, top_k)
                out[a] = min(out[a], float((self_score - cross).mean()))
    return out
