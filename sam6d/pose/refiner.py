"""Depth ICP refiner: a stage usable after any pose estimator (built-in or PEM)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..stages import Refiner, StageContext, register_refiner
from ..types import ObjectTemplates, Observation, PoseEstimates
from .builtin import BuiltinPoseConfig, frame_tensors, prepare_pose_grid, sampled_observation
from .icp import FitnessWeights, IcpSchedule, fitness_to_score, icp_point_to_plane, pose_fitness


@dataclass(frozen=True)
class IcpRefinerConfig:
    points: int = 1500
    icp: IcpSchedule = IcpSchedule(iterations=10, start=0.05, end=0.01)
    fitness: FitnessWeights = FitnessWeights()
    keep_if_worse: bool = False  # keep the input pose when ICP lowers the fitness
    seed: int = 0


class DepthIcpRefiner(Refiner):
    """Refine each pose on the back-projected depth inside its detection mask."""

    name = "icp"

    def __init__(self, config: IcpRefinerConfig = IcpRefinerConfig(), device: str | torch.device = "cpu"):
        self.config = config
        self.device = torch.device(device)
        self._points_config = BuiltinPoseConfig(seed=config.seed)

    def __call__(self, obs: Observation, poses: PoseEstimates, templates: dict[int, ObjectTemplates]) -> PoseEstimates:
        if len(poses) == 0:
            return poses
        cfg = self.config
        depth, K = frame_tensors(obs, self.device)
        R_out, t_out, s_out = poses.R.copy(), poses.t.copy(), poses.pose_scores.copy()
        for i in range(len(poses)):
            tpl = templates[int(poses.object_ids[i])]
            grid = prepare_pose_grid(tpl).to(self.device)
            diameter = tpl.object.diameter
            sample = sampled_observation(obs, poses.masks[i], diameter, self._points_config, cfg.points, self.device)
            if sample is None:
                continue
            o, c = sample
            R0 = torch.from_numpy(poses.R[i : i + 1]).to(o)
            t0 = torch.from_numpy(poses.t[i : i + 1]).to(o)
            R1, t1 = icp_point_to_plane(R0, t0, o, grid, diameter, cfg.icp)
            both_R, both_t = torch.cat([R0, R1]), torch.cat([t0, t1])
            fit = pose_fitness(both_R, both_t, o, c, grid, diameter, depth, K, cfg.fitness)
            j = 1 if (not cfg.keep_if_worse or fit["fitness"][1] >= fit["fitness"][0]) else 0
            R_out[i], t_out[i] = both_R[j].cpu().numpy(), both_t[j].cpu().numpy()
            s_out[i] = float(fitness_to_score(fit)[j])
        det_scores = poses.scores / np.maximum(poses.pose_scores, 1e-12)
        return PoseEstimates(
            poses.object_ids,
            R_out,
            t_out,
            (s_out * det_scores).astype(np.float32),
            s_out.astype(np.float32),
            poses.detection_index,
            poses.masks,
        )


@register_refiner("icp", config=IcpRefinerConfig, summary="point-to-plane depth ICP of every pose (no weights)")
def _build(context: StageContext, variant: str | None, config: IcpRefinerConfig) -> DepthIcpRefiner:
    return DepthIcpRefiner(config, device=context.device)
