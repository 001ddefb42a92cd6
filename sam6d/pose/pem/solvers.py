"""Pose solvers of the official PEM: weighted Procrustes, coarse hypotheses, fine soft-correspondence pose.

All points are in radius-normalised units (Official: PEM/model/feature_extraction.py:ViTEncoder.forward);
poses map object to camera, ``p_obs = R p_obj + t``. The math follows the official ``compute_coarse_Rt`` /
``compute_fine_Rt`` / ``weighted_procrustes`` (Official: PEM/utils/model_utils.py) so the released weights give
the same poses;
what differs is memory (distance tensors are chunked) and degenerate inputs (no NaN, no crash:
a ``valid`` flag and a finite fallback pose instead).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from sam6d.errors import InputError

__all__ = ["weighted_procrustes", "soft_assignment", "coarse_pose", "fine_pose", "CoarsePose", "FinePose"]

# Elements of one chunk of hypothesis-to-model distances (hypotheses x points x model points).
_SCORE_CHUNK_ELEMENTS = 1 << 17
# A triplet is degenerate when its triangle area is below this fraction of its squared size.
_DEGENERATE_REL_AREA = 1e-6


@dataclass
class CoarsePose:
    """Coarse hypothesis per instance: R (B,3,3), t (B,3) normalised units, score (B,), valid (B,) bool."""

    R: torch.Tensor
    t: torch.Tensor
    score: torch.Tensor
    valid: torch.Tensor
    details: dict[str, torch.Tensor] | None = None


@dataclass
class FinePose:
    """Fine pose per instance: R (B,3,3), t (B,3) normalised units, score (B,) in [0,1], valid (B,) bool."""

    R: torch.Tensor
    t: torch.Tensor
    score: torch.Tensor
    valid: torch.Tensor
    details: dict[str, torch.Tensor] | None = None


def weighted_procrustes(
    src: torch.Tensor,
    ref: torch.Tensor,
    weights: torch.Tensor | None = None,
    weight_thresh: float = 0.0,
    eps: float = 1e-5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rigid fit ``ref ≈ R src + t``: src, ref (..., N, 3), weights (..., N) -> R (..., 3, 3), t (..., 3).

    Official steps: weights below ``weight_thresh`` are zeroed and the rest divided by
    (sum + eps); weighted centroids; ``H = src_c^T (w ref_c)``; SVD; reflection fix.
    Unbatched (N, 3) input gives (3, 3) and (3,).
    """
    if src.shape != ref.shape or src.dim() < 2 or src.shape[-1] != 3:
        raise InputError(
            f"weighted_procrustes: src and ref must both be (..., N, 3), got {tuple(src.shape)} and {tuple(ref.shape)}"
        )
    lead, n = src.shape[:-2], src.shape[-2]
    if weights is not None and tuple(weights.shape) != tuple(src.shape[:-1]):
        raise InputError(
            f"weighted_procrustes: weights must be (..., N) = {tuple(src.shape[:-1])}, got {tuple(weights.shape)}"
        )
    src = src.reshape(-1, n, 3)
    ref = ref.reshape(-1, n, 3)
    w = torch.ones_like(src[..., 0]) if weights is None else weights.reshape(-1, n).to(src.dtype)
    w = torch.where(w < weight_thresh, torch.zeros_like(w), w)
    w = (w / (w.sum(dim=1, keepdim=True) + eps)).unsqueeze(2)  # (B, N, 1)
    src_centroid = (src * w).sum(dim=1, keepdim=True)  # (B, 1, 3)
    ref_centroid = (ref * w).sum(dim=1, keepdim=True)
    H = (src - src_centroid).transpose(1, 2) @ (w * (ref - ref_centroid))
    U, _, Vh = torch.linalg.svd(H)
    V, Ut = Vh.transpose(1, 2), U.transpose(1, 2)
    D = torch.eye(3, dtype=src.dtype, device=src.device).repeat(src.shape[0], 1, 1)
    D[:, -1, -1] = torch.sign(torch.det(V @ Ut))
    R = V @ D @ Ut
    t = (ref_centroid.transpose(1, 2) - R @ src_centroid.transpose(1, 2)).squeeze(2)
    return R.reshape(*lead, 3, 3), t.reshape(*lead, 3)


def soft_assignment(logits: torch.Tensor) -> torch.Tensor:
    """Dual softmax ``softmax(A, 2) * softmax(A, 1)`` of logits (B, N1+1, N2+1) (row/col 0 = background)."""
    if logits.dim() != 3:
        raise InputError(f"soft_assignment: logits must be (B, N1+1, N2+1), got {tuple(logits.shape)}")
    return torch.softmax(logits, dim=2) * torch.softmax(logits, dim=1)


def _foreground(S: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Row labels over all columns and column labels over all rows, as (B,N1), (B,N2) int64 (0 = bg)."""
    return S[:, 1:, :].argmax(dim=2), S[:, :, 1:].argmax(dim=1)


def _per_batch(name: str, x: torch.Tensor, B: int, n: int | None = None) -> torch.Tensor:
    """(B or 1, n, 3) -> (B, n, 3)."""
    if x.dim() != 3 or x.shape[-1] != 3 or x.shape[0] not in (1, B) or (n is not None and x.shape[1] != n):
        want = f"({B} or 1, {n if n is not None else 'M'}, 3)"
        raise InputError(
            f"{name} must be {want}, got {tuple(x.shape)}; check the logits and point sets belong together"
        )
    return x.expand(B, -1, -1)


def _nearest_model_distance(q: torch.Tensor, model: torch.Tensor) -> torch.Tensor:
    """min_m ||q - m|| of q (H, N, 3) to model (M, 3) -> (H, N), chunked over H.

    Same expansion as ``pairwise_sq_distance`` (bit-identical), evaluated in place on one chunk;
    min before clamp and sqrt, which commute with it (both monotonic).
    """
    H, N, _ = q.shape
    step = max(1, _SCORE_CHUNK_ELEMENTS // max(1, N * model.shape[0]))
    y2 = torch.sum(model**2, dim=-1)
    mt = model.transpose(0, 1)
    out = []
    for s in range(0, H, step):
        x = q[s : s + step]
        d = torch.matmul(x, mt).mul_(2)  # 2 x.y
        torch.sub(torch.sum(x**2, dim=-1, keepdim=True), d, out=d).add_(y2)
        out.append(d.amin(dim=2))
    return torch.cat(out).clamp(min=0.0).sqrt()


def _triangle_degenerate(p: torch.Tensor) -> torch.Tensor:
    """Triplets (..., 3, 3) -> bool (...): duplicate or collinear points (rotation not determined)."""
    e1, e2 = p[..., 1, :] - p[..., 0, :], p[..., 2, :] - p[..., 0, :]
    area = torch.linalg.cross(e1, e2).norm(dim=-1)
    size = torch.maximum(e1.pow(2).sum(-1), e2.pow(2).sum(-1))
    return ~(area > _DEGENERATE_REL_AREA * size)


def _or_fallback(
    valid: torch.Tensor, R: torch.Tensor, t: torch.Tensor, obs: torch.Tensor, model: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """R, t where ``valid``; elsewhere the identity rotation with the model centroid on the observed one."""
    eye = torch.eye(3, dtype=R.dtype, device=R.device).expand_as(R)
    return (
        torch.where(valid[:, None, None], R, eye),
        torch.where(valid[:, None], t, obs.mean(dim=1) - model.mean(dim=1)),
    )


def _normalised_cdf(P: torch.Tensor) -> torch.Tensor:
    """Official CDF (B, K) of unnormalised weights P (B, K): cumsum / (last + 1e-8)."""
    cdf = torch.cumsum(P, dim=1)
    return cdf / (cdf[:, -1:] + 1e-8)


def _inverse_cdf_sample(
    P: torch.Tensor,
    n: int | None = None,
    *,
    generator: torch.Generator | None = None,
    uniforms: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Official inverse-CDF draw: P (B, K) -> (cdf (B, K), flat indices (B, n) int64, not clamped).

    ``uniforms`` (B, n) replaces ``torch.rand(B, n, generator=generator)`` (same shape and order
    as the official call, so a generator seeded like the official run gives the official draw).
    An all-zero row gives index K everywhere (the caller clamps), as the official code does.
    """
    B = P.shape[0]
    cdf = _normalised_cdf(P)
    if uniforms is None:
        if n is None:
            raise InputError("_inverse_cdf_sample: pass the number of draws n or the uniforms")
        gen_device = generator.device if generator is not None else P.device
        uniforms = torch.rand(B, n, generator=generator, device=gen_device, dtype=P.dtype)
    elif uniforms.dim() != 2 or uniforms.shape[0] != B or (n is not None and uniforms.shape[1] != n):
        raise InputError(f"uniforms must be (B, 3*n_proposal1) = {(B, n)}, got {tuple(uniforms.shape)}")
    idx = torch.searchsorted(cdf, uniforms.to(device=P.device, dtype=cdf.dtype).contiguous(), side="left")
    return cdf, idx


def coarse_pose(
    logits: torch.Tensor,
    sparse_pm: torch.Tensor,
    sparse_po: torch.Tensor,
    model_pts: torch.Tensor,
    n_proposal1: int = 6000,
    n_proposal2: int = 300,
    *,
    generator: torch.Generator | None = None,
    uniforms: torch.Tensor | None = None,
    sample_idx: torch.Tensor | None = None,
    return_details: bool = False,
) -> CoarsePose:
    """Official coarse hypothesis generation and selection (Official: PEM/utils/model_utils.py:compute_coarse_Rt).

    logits (B, N1+1, N2+1) coarse similarity; sparse_pm (B, N1, 3) observed points, sparse_po
    (B or 1, N2, 3) template points, model_pts (B or 1, M, 3) CAD samples, all normalised units.
    ``3 * n_proposal1`` (observed, template) pairs are drawn from the sharpened soft assignment
    (row b uses uniforms[b]; draws 3t..3t+2 form triplet t); the ``n_proposal2`` triplets with the
    smallest fit residual are scored by the inverse mean nearest-model distance of the foreground
    observed points. ``uniforms`` (B, 3*n_proposal1) replaces ``torch.rand(generator=...)``;
    ``sample_idx`` (B, 3*n_proposal1) replaces the sampling (parity injection).

    Differences from the official code, both only on degenerate input: a hypothesis from a
    duplicate/collinear triplet wins only if no kept hypothesis is well-posed; with no
    foreground or no well-posed hypothesis ``valid`` is False, ``score`` 0 and the pose is the
    identity with the model centroid moved onto the observed centroid.
    """
    if logits.dim() != 3:
        raise InputError(f"coarse_pose: logits must be (B, N1+1, N2+1), got {tuple(logits.shape)}")
    B, N1, N2 = logits.shape[0], logits.shape[1] - 1, logits.shape[2] - 1
    pm = _per_batch("sparse_pm", sparse_pm, B, N1)
    po = _per_batch("sparse_po", sparse_po, B, N2)
    model = _per_batch("model_pts", model_pts, B)
    n1, n2 = int(n_proposal1), int(n_proposal2)
    if not 1 <= n2 <= n1:
        raise InputError(f"coarse_pose: need 1 <= n_proposal2 <= n_proposal1, got {n2} and {n1}")
    device, dtype = logits.device, logits.dtype

    S = soft_assignment(logits)
    label1, label2 = _foreground(S)
    w1, w2 = label1 > 0, label2 > 0
    P = (S[:, 1:, 1:] * w1.to(dtype).unsqueeze(2) * w2.to(dtype).unsqueeze(1)).reshape(B, N1 * N2) ** 1.5
    if sample_idx is None:
        cdf, sample_idx = _inverse_cdf_sample(P, 3 * n1, generator=generator, uniforms=uniforms)
    else:
        if tuple(sample_idx.shape) != (B, 3 * n1):
            raise InputError(
                f"coarse_pose: sample_idx must be (B, 3*n_proposal1) = {(B, 3 * n1)}, got {tuple(sample_idx.shape)}"
            )
        cdf = _normalised_cdf(P)
    sample_idx = sample_idx.to(device=device, dtype=torch.int64)
    rows = torch.div(sample_idx, N2, rounding_mode="floor").clamp(max=N1 - 1)
    cols = (sample_idx % N2).clamp(max=N2 - 1)

    p1 = torch.gather(pm, 1, rows.unsqueeze(2).expand(-1, -1, 3)).reshape(B, n1, 3, 3)  # observed
    p2 = torch.gather(po, 1, cols.unsqueeze(2).expand(-1, -1, 3)).reshape(B, n1, 3, 3)  # template
    Rh, th = weighted_procrustes(p2, p1)  # (B,n1,3,3), (B,n1,3)
    th = th.unsqueeze(2)  # (B,n1,1,3)
    residual = torch.norm((p1 - th) @ Rh - p2, dim=3).mean(2)  # (B,n1)
    top_idx = torch.topk(residual, n2, dim=1, largest=False)[1]  # (B,n2)
    Rk = torch.gather(Rh, 1, top_idx[:, :, None, None].expand(-1, -1, 3, 3))
    tk = torch.gather(th, 1, top_idx[:, :, None, None].expand(-1, -1, 1, 3))
    degenerate = torch.gather(_triangle_degenerate(p1) | _triangle_degenerate(p2), 1, top_idx)

    w1f = w1.to(dtype)
    scores = torch.empty(B, n2, dtype=dtype, device=device)
    for b in range(B):  # per instance: the (n2, N1, M) distances never exist at once
        q = (pm[b].unsqueeze(0) - tk[b]) @ Rk[b]  # (n2, N1, 3) model frame
        dist = _nearest_model_distance(q, model[b])
        scores[b] = w1f[b].sum() / ((dist * w1f[b]).sum(1) + 1e-8)
    # Official pick: first argmax. Degenerate hypotheses only win when nothing else is left.
    well_posed = ~degenerate
    ranked = torch.where(well_posed | ~well_posed.any(1, keepdim=True), scores, torch.full_like(scores, -float("inf")))
    best = ranked.argmax(dim=1)  # (B,)
    ar = torch.arange(B, device=device)
    R, t, score = Rk[ar, best], tk[ar, best, 0], scores[ar, best]
    valid = w1.any(1) & w2.any(1) & (P.sum(1) > 0) & well_posed[ar, best]
    valid &= torch.isfinite(R).flatten(1).all(1) & torch.isfinite(t).all(1) & torch.isfinite(score)
    R, t = _or_fallback(valid, R, t, pm, model)
    score = torch.where(valid, score, torch.zeros_like(score))
    details = None
    if return_details:
        details = {
            "w1": w1,
            "w2": w2,
            "P": P,
            "cdf": cdf,
            "sample_idx": sample_idx,
            "triplet_residual": residual,
            "top_idx": top_idx,
            "scores": scores,
        }
    return CoarsePose(R=R, t=t, score=score, valid=valid, details=details)


def fine_pose(
    logits: torch.Tensor,
    p1: torch.Tensor,
    p2: torch.Tensor,
    model_pts: torch.Tensor,
    dist_thresh: float = 0.15,
    *,
    return_details: bool = False,
) -> FinePose:
    """Official fine pose and score from soft correspondences (Official: PEM/utils/model_utils.py:compute_fine_Rt).

    logits (B, N1+1, N2+1); p1 (B, N1, 3) observed points (normalised, camera frame, not moved by
    the coarse pose), p2 (B or 1, N2, 3) template points, model_pts (B or 1, M, 3) CAD samples.
    Each foreground observed point i gets ``q_i = sum_j M_ij p2_j / (sum_j M_ij + 1e-6)`` and
    weight ``sum_j M_ij``; weighted Procrustes q -> p1 gives R, t. Score = inlier ratio
    (nearest-model distance < dist_thresh) of the foreground points x the foreground fraction.
    Without foreground: score 0, valid False, pose = identity + centroid translation.
    Processed one instance at a time to bound memory ((N1+1, N2+1) matrices).
    """
    if logits.dim() != 3:
        raise InputError(f"fine_pose: logits must be (B, N1+1, N2+1), got {tuple(logits.shape)}")
    B, N1, N2 = logits.shape[0], logits.shape[1] - 1, logits.shape[2] - 1
    p1 = _per_batch("p1", p1, B, N1)
    p2 = _per_batch("p2", p2, B, N2)
    model = _per_batch("model_pts", model_pts, B)
    dtype = logits.dtype
    label1s: list[torch.Tensor] = []
    label2s: list[torch.Tensor] = []
    corrs: list[torch.Tensor] = []
    weight_list: list[torch.Tensor] = []
    for b in range(B):
        S = soft_assignment(logits[b : b + 1])
        l1, l2 = _foreground(S)
        M = S[:, 1:, 1:] * (l1 > 0).to(dtype).unsqueeze(2) * (l2 > 0).to(dtype).unsqueeze(1)
        w = M.sum(2)  # (1, N1)
        corrs.append((M @ p2[b : b + 1]) / (w.unsqueeze(2) + 1e-6))
        weight_list.append(w)
        label1s.append(l1)
        label2s.append(l2)
    label1, label2 = torch.cat(label1s), torch.cat(label2s)
    corr, weights = torch.cat(corrs), torch.cat(weight_list)
    R, t = weighted_procrustes(corr, p1, weights, weight_thresh=0.0, eps=1e-5)

    fg = (label1 > 0).to(dtype)
    valid = (fg.sum(1) > 0) & (weights.sum(1) > 0) & torch.isfinite(R).flatten(1).all(1) & torch.isfinite(t).all(1)
    R, t = _or_fallback(valid, R, t, p1, model)
    dist = torch.cat([_nearest_model_distance((p1[b : b + 1] - t[b, None, None]) @ R[b], model[b]) for b in range(B)])
    inlier = (dist < dist_thresh).to(dtype)
    score = (inlier * fg).sum(1) / (fg.sum(1) + 1e-8) * fg.mean(1)
    score = torch.where(valid, score, torch.zeros_like(score))
    details = None
    if return_details:
        details = {"label1": label1, "label2": label2, "corr_pts": corr, "corr_weights": weights}
    return FinePose(R=R, t=t, score=score, details=details, valid=valid)
