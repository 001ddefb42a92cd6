"""Scene interpretation: hypotheses of all objects compete for the same pixels.

Greedily by confidence (its logit, plus ``margin_rank_weight`` x the turn margin where one is
known: of two turns that score alike, the one that explains the pixels where they differ first),
a hypothesis is accepted unless more than ``max_overlap`` of the pixels
it explains (its depth inliers; for an RGB-only pose, its silhouette within its segment) are
explained by an instance accepted before it. Occlusion between accepted instances is reasoned
about: pixels of a candidate where the observed surface is in front of it *and* belongs to an
accepted instance are hidden, not evidence against it, so the candidate is re-scored without them
before the decision. The accepted poses are then reported with the source-calibrated confidence
(``ConfidenceModel.reported``) and sorted by it.
"""

from __future__ import annotations

import numpy as np

from ..types import ObjectTemplates, PoseEstimates
from .confidence import ConfidenceModel, logit
from .verify import FrameEvidence, depth_tolerance, hypothesis_features, inlier_masks


def interpret_scene(
    cands: list, templates: dict[int, ObjectTemplates], frame: FrameEvidence, config, model: ConfidenceModel
) -> PoseEstimates:
    """Accepted poses (all objects), sorted by confidence; masks are their visible full-image masks."""
    H, W = frame.shape
    items = [(ci, h) for ci, c in enumerate(cands) for h in range(len(c.R))]
    rank = [logit(c.confidence) for c in cands]
    if config.margin_rank_weight:
        for c, z in zip(cands, rank):
            margin = c.features.get("turn_margin")
            if margin is not None:
                z += config.margin_rank_weight * np.nan_to_num(margin)
    items.sort(key=lambda ih: -float(rank[ih[0]][ih[1]]))
    claimed = np.zeros((H, W), bool)
    per_object: dict[int, int] = {}
    rows = []
    for ci, h in items:
        c = cands[ci]
        conf = float(c.confidence[h])
        if conf < config.keep_threshold or per_object.get(c.object_id, 0) >= config.max_instances_per_object:
            continue
        r = c.renders.select([h])
        d = templates[c.object_id].object.diameter
        zo, zr, m = r.obs_depth[0], r.depth[0], r.mask[0]
        in_front = m & (zo > 0) & (zo < zr - depth_tolerance(zr, d, config.verify))
        hidden = in_front & r.sample(0, claimed)
        if hidden.any() and c.claims is None:  # parts behind accepted instances are neither for nor against it
            conf = float(model(hypothesis_features(r, d, config.verify, occluders=hidden[None]))[0])
            if conf < config.keep_threshold:
                continue
        explains = inlier_masks(r, d, config.verify)[0] if c.claims is None else c.claims[h]
        inl = r.full_image_pixels(0, explains & ~hidden, (H, W))
        n = int(inl.sum())
        if n == 0 or (inl & claimed).sum() > config.max_overlap * n:
            continue
        claimed |= inl
        per_object[c.object_id] = per_object.get(c.object_id, 0) + 1
        visible = r.full_image_pixels(0, m & ~in_front, (H, W))
        margin = c.features.get("turn_margin")
        conf = float(model.reported(np.array([conf]), c.source[h], None if margin is None else margin[h : h + 1])[0])
        rows.append((c.object_id, c.R[h], c.t[h], conf, int(c.detection[h]), visible))
    if not rows:
        return PoseEstimates.empty(H, W)
    rows.sort(key=lambda row: -row[3])
    confidences = np.array([row[3] for row in rows], np.float32)
    return PoseEstimates(
        object_ids=np.array([row[0] for row in rows], np.int64),
        R=np.stack([row[1] for row in rows]).astype(np.float32),
        t=np.stack([row[2] for row in rows]).astype(np.float32),
        scores=confidences,
        pose_scores=confidences.copy(),
        detection_index=np.array([row[4] for row in rows], np.int64),
        masks=np.stack([row[5] for row in rows]),
    )
