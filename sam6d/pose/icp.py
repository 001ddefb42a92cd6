"""Batched robust point-to-plane ICP and a render-free pose fitness, in torch.

Everything is batched over H pose hypotheses that share one observed point set, so a whole
hypothesis pyramid runs as a few tensor ops. Poses map model to camera: p = R m + t (metres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .icp_kernel import fitness_terms, kernel_available, normal_equations
from .nn_grid import ModelPointGrid


def nearest_model_points(q: torch.Tensor, grid: ModelPointGrid) -> torch.Tensor:
    """Model-frame queries (H, N, 3) -> index (H, N) of a nearest model point (voxel-grid lookup).

    Large hypothesis batches (the coarse pyramid levels) use the cheap one-candidate lookup.
    """
    return grid.lookup(q, candidates=1 if q.shape[0] * q.shape[1] > 20_000 else None)


def skew_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (H, 3) -> rotations (H, 3, 3) (Rodrigues)."""
    theta = w.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    k = w / theta
    K = torch.zeros(w.shape[0], 3, 3, dtype=w.dtype, device=w.device)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K = K - K.transpose(1, 2)
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    return torch.eye(3, dtype=w.dtype, device=w.device) + s * K + (1 - c) * (K @ K)


@dataclass(frozen=True)
class IcpSchedule:
    """Trimming distances shrink geometrically from ``start`` to ``end`` (fractions of the diameter)."""

    iterations: int = 10
    start: float = 0.15
    end: float = 0.02
    huber: float = 0.01  # fraction of the diameter
    damping: float = 1e-4  # relative Levenberg-Marquardt damping


def icp_point_to_plane(
    R: torch.Tensor,
    t: torch.Tensor,
    obs: torch.Tensor,
    grid: ModelPointGrid,
    diameter: float,
    schedule: IcpSchedule = IcpSchedule(),
    obs_index: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Refine poses R (H, 3, 3), t (H, 3) so the model fits observed camera points obs (N, 3), or
    (H, N, 3) one point set per hypothesis, or (G, N, 3) with ``obs_index`` (H,) naming the set of
    each hypothesis (several detections batched together without copying their points H times).

    Correspondences: observed point -> nearest model point; residual along the model normal;
    back-facing model points and points beyond the trimming distance get weight 0; Huber weights.
    The trimming distance shrinks with the schedule but adapts to each hypothesis' median match.
    On the CPU the correspondences and sums run in a compiled kernel (``icp_kernel``) when numba
    is there; the torch code below is the same computation for every device.
    """
    H = R.shape[0]
    if obs.dim() == 2:
        obs, obs_index = obs[None], torch.zeros(H, dtype=torch.long, device=obs.device)
    elif obs_index is None:
        obs_index = torch.arange(H, device=obs.device)
    centre_g = obs.mean(1)  # rotate about the observed centroid: decouples rotation and translation
    centre = centre_g[obs_index]
    use_kernel = obs.device.type == "cpu" and kernel_available()
    if not use_kernel:
        table = torch.cat([grid.points, grid.normals], 1).to(obs)  # (P, 6): one gather per iteration
        o = obs[obs_index]
    n_iter = max(schedule.iterations, 1)
    eye = torch.eye(6, dtype=obs.dtype, device=obs.device)
    hub = diameter * schedule.huber
    for k in range(n_iter):
        frac = k / max(n_iter - 1, 1)
        thr = diameter * schedule.start * (schedule.end / schedule.start) ** frac
        if use_kernel:
            cand = 1 if H * obs.shape[1] > 20_000 else grid.index.shape[-1]  # as nearest_model_points
            A_np, b_np, w_np = normal_equations(
                R.numpy(), t.numpy(), obs.numpy(), obs_index.numpy(), centre_g.numpy(), grid, cand, thr, hub
            )
            A, b, wsum = (torch.from_numpy(x).to(obs.dtype) for x in (A_np, b_np, w_np))
        else:
            A, b, wsum = _normal_equations_torch(R, t, o, centre, table, grid, thr, hub)
        A = A + (schedule.damping * A.diagonal(dim1=1, dim2=2).mean(-1) + 1e-12)[:, None, None] * eye
        sol, info = torch.linalg.solve_ex(A, b[..., None])
        ok = (wsum >= 6) & (info == 0) & torch.isfinite(sol[..., 0]).all(-1)
        delta = torch.where(ok[:, None], sol[..., 0], torch.zeros_like(b))
        dR = skew_exp(delta[:, :3])
        R = dR @ R
        t = ((t - centre)[:, None] @ dR.transpose(1, 2))[:, 0] + centre + delta[:, 3:]
    return R, t


def _normal_equations_torch(
    R: torch.Tensor,
    t: torch.Tensor,
    o: torch.Tensor,
    centre: torch.Tensor,
    table: torch.Tensor,
    grid: ModelPointGrid,
    thr: float,
    hub: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One iteration's normal matrix A (H, 6, 6), right-hand side b (H, 6) and weight sums (H,)
    for camera points o (H, N, 3); ``table`` (P, 6) the model points and normals."""
    H = R.shape[0]
    q = (o - t[:, None]) @ R  # R^T (o - t), model frame
    mn = table[nearest_model_points(q, grid)]  # (H, N, 6)
    m = mn[..., :3]
    pn = (mn.reshape(H, -1, 3) @ R.transpose(1, 2)).reshape(mn.shape)
    p, nc = pn[..., :3] + t[:, None], pn[..., 3:]  # model point, normal: camera frame
    r = ((p - o) * nc).sum(-1)
    dist = (q - m).norm(dim=-1)
    facing = (nc * o).sum(-1) < 0
    # the trimming distance never drops below 1.5 x the median match distance, so a
    # hypothesis that starts centimetres off keeps enough matches to move
    thr_h = torch.clamp(1.5 * dist.median(dim=-1).values, min=thr)
    w = ((dist < thr_h[:, None]) & facing).to(o.dtype)
    w = w * torch.where(r.abs() <= hub, torch.ones_like(r), hub / r.abs().clamp_min(1e-12))
    J = torch.cat([torch.cross(p - centre[:, None], nc, dim=-1), nc], -1)  # (H, N, 6)
    Jw = (J * w[..., None]).transpose(1, 2)  # (H, 6, N)
    return Jw @ J, -(Jw @ r[..., None])[..., 0], w.sum(-1)


@dataclass(frozen=True)
class FitnessWeights:
    inlier_distance: float = 0.02  # fraction of the diameter (and at least min_inlier_m)
    min_inlier_m: float = 0.003
    free_space_margin: float = 0.05  # fraction of the diameter (and at least min_margin_m)
    min_margin_m: float = 0.01
    violation: float = 1.0
    color: float = 0.5
    free_space_points: int = 500


def pose_fitness(
    R: torch.Tensor,
    t: torch.Tensor,
    obs: torch.Tensor,
    obs_rgb: torch.Tensor,
    grid: ModelPointGrid,
    diameter: float,
    depth: torch.Tensor,
    K: torch.Tensor,
    weights: FitnessWeights = FitnessWeights(),
    obs_index: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Score poses (H,) by agreement with the observation; higher is better.

    obs / obs_rgb: (N, 3), (H, N, 3), or (G, N, 3) with ``obs_index`` (H,), as in
    :func:`icp_point_to_plane`.
    inlier: fraction of observed points within the inlier distance of the posed model;
    violation: fraction of camera-facing model points lying clearly in front of the observed depth
    (free-space violation); color: lighting-robust colour agreement on inliers in [0, 1].
    ``fitness = inlier - violation_w * violation + color_w * color * inlier``.
    """
    H = R.shape[0]
    if obs.dim() == 2:
        obs, obs_rgb, obs_index = obs[None], obs_rgb[None], torch.zeros(H, dtype=torch.long, device=obs.device)
    elif obs_index is None:
        obs_index = torch.arange(H, device=obs.device)
    inlier_m = max(weights.inlier_distance * diameter, weights.min_inlier_m)
    margin = max(weights.free_space_margin * diameter, weights.min_margin_m)
    step = max(1, grid.points.shape[0] // weights.free_space_points)
    if obs.device.type == "cpu" and kernel_available():
        cand = 1 if H * obs.shape[1] > 20_000 else grid.index.shape[-1]  # as nearest_model_points
        terms = fitness_terms(
            R.numpy(), t.numpy(), obs.numpy(), obs_rgb.numpy(), obs_index.numpy(), grid, cand, inlier_m, step,
            depth.numpy(), K.numpy(), margin,
        )  # fmt: skip
        inlier, viol, color = (torch.from_numpy(x).to(obs.dtype) for x in terms)
    else:
        inlier, viol, color = _fitness_terms_torch(
            R, t, obs[obs_index], obs_rgb[obs_index], grid, inlier_m, step, depth, K, margin
        )
    fitness = inlier - weights.violation * viol + weights.color * color * inlier
    return {"fitness": fitness, "inlier": inlier, "violation": viol, "color": color}


def _fitness_terms_torch(
    R: torch.Tensor,
    t: torch.Tensor,
    o: torch.Tensor,
    o_rgb: torch.Tensor,
    grid: ModelPointGrid,
    inlier_m: float,
    step: int,
    depth: torch.Tensor,
    K: torch.Tensor,
    margin: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`pose_fitness`'s inlier, violation and colour terms (H,) for points o (H, N, 3)."""
    q = (o - t[:, None]) @ R
    idx = nearest_model_points(q, grid)
    dist = (q - grid.points.to(o)[idx]).norm(dim=-1)
    inl = dist < inlier_m
    inlier = inl.float().mean(-1)

    # free-space violation of the camera-facing model surface (a fixed subset of model points)
    RT = R.transpose(1, 2)
    pm = grid.points[::step].to(o) @ RT + t[:, None]
    nc = grid.normals[::step].to(o) @ RT
    facing = (nc * pm).sum(-1) < 0
    z = pm[..., 2].clamp_min(1e-6)
    u = (K[0, 0] * pm[..., 0] / z + K[0, 2]).round().long()
    v = (K[1, 1] * pm[..., 1] / z + K[1, 2]).round().long()
    Hh, Ww = depth.shape
    inside = (u >= 0) & (u < Ww) & (v >= 0) & (v < Hh) & facing
    d_obs = depth[v.clamp(0, Hh - 1), u.clamp(0, Ww - 1)]
    valid = inside & (d_obs > 0)
    viol = (valid & (pm[..., 2] < d_obs - margin)).float().sum(-1) / valid.float().sum(-1).clamp_min(1.0)
    return inlier, viol, color_agreement(o_rgb, grid.colors.to(o)[idx], inl)


def fitness_to_score(fit: dict[str, torch.Tensor]) -> torch.Tensor:
    """Pose score in [0, 1] from :func:`pose_fitness` parts: inliers x (1 - violation) x colour."""
    return (fit["inlier"] * (1 - fit["violation"]) * (0.5 + 0.5 * fit["color"])).clamp(0, 1)


def color_agreement(obs_rgb: torch.Tensor, model_rgb: torch.Tensor, inl: torch.Tensor) -> torch.Tensor:
    """Chromaticity + gain-normalised intensity agreement on inliers: obs and model (H, N, 3)."""
    eps = 1e-3
    o = obs_rgb
    io, im = o.sum(-1) + eps, model_rgb.sum(-1) + eps
    chroma = (o / io[..., None] - model_rgb / im[..., None]).abs().sum(-1)
    w = inl.float()
    n = w.sum(-1).clamp_min(1.0)
    gain = (w * io).sum(-1) / (w * im).sum(-1).clamp_min(eps)  # global brightness ratio
    inten = ((io - gain[:, None] * im).abs() / (io + gain[:, None] * im)).clamp(max=1.0)
    agree = 0.5 * torch.exp(-chroma / 0.15) + 0.5 * (1 - inten)
    return (w * agree).sum(-1) / n


def rotation_from_z(d: torch.Tensor) -> torch.Tensor:
    """Rotation (3, 3) taking the unit z axis onto unit direction d (3,)."""
    z = torch.tensor([0.0, 0.0, 1.0], dtype=d.dtype, device=d.device)
    axis = torch.cross(z, d, dim=0)
    s, c = axis.norm(), torch.dot(z, d)
    if s < 1e-9:
        return (
            torch.eye(3, dtype=d.dtype, device=d.device)
            if c > 0
            else torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=d.dtype, device=d.device))
        )
    return skew_exp((axis / s * math.atan2(float(s), float(c)))[None])[0]
