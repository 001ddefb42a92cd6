"""Weight-free pose estimator: template-initialised rotations, robust ICP on depth, fitness selection.

For each detection: back-project its masked depth; start from every template rotation turned to
look along the ray to the observed points and spun in-plane; place each so its camera-facing
surface meets the observed centroid; then a coarse-to-fine pyramid of batched point-to-plane ICP
and fitness pruning (336 -> 32 -> 8 -> 1 hypotheses by default), batched over the detections of an object.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ..geometry.camera import backproject
from ..geometry.mesh_ops import sample_surface_colored
from ..stages import PoseEstimator, StageContext, register_pose_estimator
from ..types import Detections, ObjectTemplates, Observation, PoseEstimates
from .icp import FitnessWeights, IcpSchedule, fitness_to_score, icp_point_to_plane, pose_fitness, rotation_from_z
from .nn_grid import ModelPointGrid

GRID_KEY = "builtin_pose_grid"


@dataclass(frozen=True)
class PyramidStage:
    keep: int  # hypotheses kept after this stage
    points: int  # observed points used
    icp: IcpSchedule


@dataclass(frozen=True)
class BuiltinPoseConfig:
    in_plane_steps: int = 8
    model_points: int = 3000
    grid_resolution: int = 64
    min_points: int = 30
    mask_erosion_px: int = 1
    outlier_radius: float = 0.6  # fraction of the diameter around the median observed point
    stages: tuple[PyramidStage, ...] = field(
        default_factory=lambda: (
            PyramidStage(32, 64, IcpSchedule(iterations=3, start=0.2, end=0.08)),
            PyramidStage(8, 400, IcpSchedule(iterations=6, start=0.08, end=0.03)),
            PyramidStage(1, 1500, IcpSchedule(iterations=12, start=0.04, end=0.01)),
        )
    )
    fitness: FitnessWeights = FitnessWeights()
    min_fitness: float = 0.4  # give up on a detection whose best hypothesis fits this badly
    distinct_deg: float = 10.0  # kept hypotheses differ by this rotation ...
    distinct_trans: float = 0.05  # ... or this translation (x diameter)
    seed: int = 0


def diverse_top(
    R: torch.Tensor, t: torch.Tensor, score: torch.Tensor, k: int, min_deg: float, min_trans: float
) -> torch.Tensor:
    """Indices of up to k best hypotheses, skipping near-duplicates of better ones (pose NMS)."""
    order = torch.argsort(score, descending=True)
    cos_min = math.cos(math.radians(min_deg))
    Ro, to = R[order], t[order]
    cos = (torch.einsum("aij,bij->ab", Ro, Ro) - 1) / 2  # cos of relative angle
    near = ((cos > cos_min) & (torch.cdist(to, to) < min_trans)).cpu()  # the loop below runs on the CPU
    keep: list[int] = []
    suppressed = torch.zeros(len(order), dtype=torch.bool)
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(i)
        if len(keep) == k:
            break
        suppressed |= near[i]
    return order[torch.tensor(keep, dtype=torch.long, device=order.device)]


def prepare_pose_grid(templates: ObjectTemplates, config: BuiltinPoseConfig = BuiltinPoseConfig()) -> ModelPointGrid:
    """Build (once) and store in ``templates.extras`` the model point grid the estimator needs."""
    if GRID_KEY in templates.extras:
        return ModelPointGrid.from_arrays(templates.extras[GRID_KEY])
    obj = templates.object
    pts, nrm, col = sample_surface_colored(obj, config.model_points, seed=config.seed)
    grid = ModelPointGrid.build(pts, nrm, col, obj.diameter, resolution=config.grid_resolution)
    templates.extras[GRID_KEY] = grid.to_arrays()
    return grid


def observed_points(
    obs: Observation,
    mask: np.ndarray,
    diameter: float,
    config: BuiltinPoseConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Camera points (N, 3) m and colours (N, 3) in [0, 1] of a detection, outliers removed."""
    import cv2

    m = mask & (obs.depth > 0)
    if config.mask_erosion_px > 0:
        k = np.ones((2 * config.mask_erosion_px + 1,) * 2, np.uint8)
        eroded = cv2.erode(m.astype(np.uint8), k).astype(bool)
        if eroded.sum() >= config.min_points:
            m = eroded
    pts = backproject(obs.depth, obs.K, mask=m)
    rgb = obs.rgb[m].astype(np.float32) / 255.0
    if len(pts) == 0:
        return pts, rgb
    keep = np.linalg.norm(pts - np.median(pts, 0), axis=1) < config.outlier_radius * diameter
    return pts[keep], rgb[keep]


def sampled_observation(
    obs: Observation, mask: np.ndarray, diameter: float, config: BuiltinPoseConfig, n: int, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Up to n observed points (n, 3) and colours (n, 3) of ``mask``, a seeded subset; None if too few."""
    pts, rgb = observed_points(obs, mask, diameter, config)
    if len(pts) < config.min_points:
        return None
    sel = torch.randperm(len(pts), generator=torch.Generator().manual_seed(config.seed))[:n]
    return torch.from_numpy(pts)[sel].to(device), torch.from_numpy(rgb)[sel].to(device)


def _subset(pts: torch.Tensor, rgb: torch.Tensor, gen: torch.Generator, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A seeded subset of exactly n points (cycling through a permutation when there are fewer)."""
    perm = torch.randperm(len(pts), generator=gen).to(pts.device)
    sel = perm[torch.arange(n, device=pts.device) % len(perm)] if len(perm) < n else perm[:n]
    return pts[sel], rgb[sel]


def frame_tensors(obs: Observation, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth (H, W) m and K (3, 3) float32 as tensors on ``device`` (for the fitness)."""
    return torch.from_numpy(obs.depth).to(device), torch.from_numpy(obs.K.astype(np.float32)).to(device)


class BuiltinPoseEstimator(PoseEstimator):
    """Pose stage of the ``builtin`` preset. Call with (observation, detections, {object_id: templates})."""

    name = "builtin"

    def __init__(self, config: BuiltinPoseConfig = BuiltinPoseConfig(), device: str | torch.device = "cpu"):
        self.config = config
        self.device = torch.device(device)

    def prepare(self, templates: ObjectTemplates) -> None:
        """The object's model point grid, built once into ``templates.extras``."""
        prepare_pose_grid(templates, self.config)

    def __call__(
        self, obs: Observation, detections: Detections, templates: dict[int, ObjectTemplates]
    ) -> PoseEstimates:
        depth, K = frame_tensors(obs, self.device)
        rows = []
        for oid in np.unique(detections.object_ids):  # one batched pyramid per object
            idx = np.nonzero(detections.object_ids == oid)[0]
            results = self.estimate_batch(obs, list(detections.masks[idx]), templates[int(oid)], depth, K)
            rows += [(int(i), *r) for i, r in zip(idx, results) if r is not None]
        return PoseEstimates.from_rows(rows, detections)

    def estimate_one(
        self, obs: Observation, mask: np.ndarray, tpl: ObjectTemplates, depth: torch.Tensor, K: torch.Tensor
    ) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Best pose (R (3,3), t (3,) m, score in [0, 1]) for one mask, or None if too few points."""
        return self.estimate_batch(obs, [mask], tpl, depth, K)[0]

    def estimate_batch(
        self, obs: Observation, masks: list[np.ndarray], tpl: ObjectTemplates, depth: torch.Tensor, K: torch.Tensor
    ) -> list[tuple[np.ndarray, np.ndarray, float] | None]:
        """:meth:`estimate_one` for several masks of one object, run as one batched pyramid.

        Every detection keeps its own seeded point subsets; a detection with fewer points than a
        level uses repeats of its points, and one that fits worse than ``min_fitness`` stops early.
        """
        cfg = self.config
        diameter = tpl.object.diameter
        grid = prepare_pose_grid(tpl, self.config).to(self.device)
        results: list = [None] * len(masks)
        samples, active = [], []
        for d, mask in enumerate(masks):
            pts, rgb = observed_points(obs, mask, diameter, cfg)
            if len(pts) >= cfg.min_points:
                samples.append(
                    (
                        torch.from_numpy(pts).to(self.device),
                        torch.from_numpy(rgb).to(self.device),
                        torch.Generator().manual_seed(cfg.seed),
                    )
                )
                active.append(d)
        if not active:
            return results
        hyps = [self.initial_hypotheses(p, tpl, grid) for p, _, _ in samples]
        R, t = torch.stack([h[0] for h in hyps]), torch.stack([h[1] for h in hyps])  # (A, Hs, ...)
        live = list(range(len(active)))  # rows of R/t still in the pyramid -> samples index
        for stage in cfg.stages:
            o_parts, c_parts = zip(*(_subset(*samples[k], stage.points) for k in live))
            o, c = torch.stack(o_parts), torch.stack(c_parts)  # (A, n, 3)
            A, Hs = R.shape[:2]
            sets = torch.arange(A, device=o.device).repeat_interleave(Hs)  # the point set of each hypothesis
            Rf, tf = icp_point_to_plane(R.reshape(-1, 3, 3), t.reshape(-1, 3), o, grid, diameter, stage.icp, sets)
            # an unconverged level is judged with an inlier distance no tighter than its trimming
            weights = replace(cfg.fitness, inlier_distance=max(cfg.fitness.inlier_distance, stage.icp.end))
            fit = pose_fitness(Rf, tf, o, c, grid, diameter, depth, K, weights, sets)
            Rf, tf = Rf.reshape(A, Hs, 3, 3), tf.reshape(A, Hs, 3)
            fit = {k: v.reshape(A, Hs) for k, v in fit.items()}
            keep_rows, new_R, new_t = [], [], []
            for a, k in enumerate(live):
                order = diverse_top(
                    Rf[a], tf[a], fit["fitness"][a], stage.keep, cfg.distinct_deg, cfg.distinct_trans * diameter
                )
                order = torch.cat([order, order[:1].repeat(stage.keep - len(order))])  # fixed width
                best = {n: v[a, order[0]] for n, v in fit.items()}
                done = stage is cfg.stages[-1] or best["fitness"] < cfg.min_fitness  # clutter: stop early
                if done:
                    results[active[k]] = (
                        Rf[a, order[0]].cpu().numpy(),
                        tf[a, order[0]].cpu().numpy(),
                        float(fitness_to_score(best)),
                    )
                else:
                    keep_rows.append(k)
                    new_R.append(Rf[a, order])
                    new_t.append(tf[a, order])
            if not keep_rows:
                break
            live, R, t = keep_rows, torch.stack(new_R), torch.stack(new_t)
        return results

    def select_best(self, obs: Observation, poses: PoseEstimates, mask: np.ndarray, tpl: ObjectTemplates) -> int:
        """Index of the pose (of one object) that best explains the depth inside ``mask``."""
        sample = sampled_observation(
            obs, mask, tpl.object.diameter, self.config, self.config.stages[-1].points, self.device
        )
        if sample is None:
            return int(np.argmax(poses.scores))
        grid = prepare_pose_grid(tpl, self.config).to(self.device)
        fit = pose_fitness(
            torch.from_numpy(poses.R).to(self.device),
            torch.from_numpy(poses.t).to(self.device),
            *sample,
            grid,
            tpl.object.diameter,
            *frame_tensors(obs, self.device),
            self.config.fitness,
        )
        return int(torch.argmax(fit["fitness"]))

    def initial_hypotheses(
        self, obs: torch.Tensor, tpl: ObjectTemplates, grid: ModelPointGrid
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Template rotations x in-plane turns, aimed along the observed ray: R (H, 3, 3), t (H, 3)."""
        centroid = obs.mean(0)
        ray = centroid / centroid.norm()
        align = rotation_from_z(ray)
        angles = torch.arange(self.config.in_plane_steps, dtype=obs.dtype) * (2 * math.pi / self.config.in_plane_steps)
        c, s = torch.cos(angles), torch.sin(angles)
        Rz = torch.zeros(len(angles), 3, 3, dtype=obs.dtype)
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1
        Rv = torch.from_numpy(np.asarray(tpl.rotations, np.float32))
        R = (align.cpu()[None, None] @ Rz[None] @ Rv[:, None]).reshape(-1, 3, 3).to(obs)
        # place each hypothesis so that the mean of its camera-facing surface meets the centroid
        step = max(1, grid.points.shape[0] // self.config.fitness.free_space_points)
        pts, nrm = grid.points[::step].to(obs), grid.normals[::step].to(obs)
        facing = ((torch.einsum("hij,pj->hpi", R, nrm) @ ray) < 0).float()
        m_vis = (facing @ pts) / facing.sum(1, keepdim=True).clamp_min(1)
        t = centroid[None] - torch.einsum("hij,hj->hi", R, m_vis)
        return R, t


@register_pose_estimator(
    "builtin", config=BuiltinPoseConfig, summary="template-ICP pyramid on each ISM-selected segment (no weights)"
)
def _build(context: StageContext, variant: str | None, config: BuiltinPoseConfig) -> BuiltinPoseEstimator:
    return BuiltinPoseEstimator(config, device=context.device)
