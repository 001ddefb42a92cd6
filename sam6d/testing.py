"""Helpers for tests and benchmarks, not used by the pipeline.

* ``mssd_reference`` / ``mspd_reference``: the BOP pose errors as plain float64 loops, the yardstick
  of the vectorised ``sam6d.eval.pose_errors`` the scorer uses;
* ``write_random_checkpoint``: an ultralytics checkpoint in FastSAM's layout with random weights
  (no real FastSAM weights can be downloaded where the suite runs).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .geometry.camera import project

__all__ = ["mssd_reference", "mspd_reference", "write_random_checkpoint"]


def mssd_reference(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    points: np.ndarray,
    symmetries: list[tuple[np.ndarray, np.ndarray]] | None = None,
) -> float:
    """MSSD (m) by the BOP definition, a float64 loop over symmetries S: min_S max_p ||T_est p - T_gt S p||."""
    est = points @ R_est.T + t_est
    best = np.inf
    for R_s, t_s in symmetries or [(np.eye(3), np.zeros(3))]:
        gt = (points @ R_s.T + t_s) @ R_gt.T + t_gt
        best = min(best, float(np.linalg.norm(est - gt, axis=1).max()))
    return best


def mspd_reference(R_est, t_est, R_gt, t_gt, points, K, symmetries=None) -> float:
    """MSPD (px) by the BOP definition, a float64 loop over symmetries (R_s, t_s)."""
    est = project(points @ R_est.T + t_est, K)
    best = np.inf
    for R_s, t_s in symmetries or [(np.eye(3), np.zeros(3))]:
        gt = project((points @ R_s.T + t_s) @ R_gt.T + t_gt, K)
        best = min(best, float(np.linalg.norm(est - gt, axis=1).max()))
    return best


def write_random_checkpoint(path: str | Path, model: str = "FastSAM-s", seed: int = 0) -> dict:
    """Write an ultralytics checkpoint with FastSAM's layout and random weights (tests, benchmarks).

    The network is ultralytics' bundled ``yolov8{s,x}-seg.yaml`` with one class (FastSAM-x.pt's
    657 tensors for "FastSAM-x"), saved with ``YOLO.save`` (fp16 module under ``"model"``). The
    weights are seeded, BatchNorm statistics are set from one synthetic image and the head is
    biased so that a frame gives a hundred or more proposals (the untrained head's prior would give
    none); FastSAM-s scores straddle 0.25. Returns the state_dict written (fp16).
    """
    import tempfile

    import torch
    import yaml

    from .segmentation.fastsam import FastSamConfig, _import_ultralytics

    size = {"fastsam-x": "x", "fastsam-s": "s"}[FastSamConfig(model=model).model.lower()]
    ultralytics = _import_ultralytics()
    from ultralytics.nn.tasks import yaml_model_load

    d = yaml_model_load(f"yolov8{size}-seg.yaml")
    cfg = {k: d[k] for k in ("scales", "backbone", "head")}
    cfg["nc"] = 1
    with tempfile.TemporaryDirectory() as tmp:
        yml = Path(tmp) / f"yolov8{size}-seg.yaml"  # ultralytics reads the scale from the name
        yml.write_text(yaml.safe_dump(cfg))
        yolo = ultralytics.YOLO(str(yml))
    g = torch.Generator().manual_seed(seed)
    rn = lambda t, s: torch.randn(t.shape, generator=g) * s  # noqa: E731
    net = yolo.model
    with torch.no_grad():
        for mod in net.modules():
            if isinstance(mod, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):  # the proto upsampler is the latter
                mod.weight.copy_(rn(mod.weight, (1.0 / mod.weight[0].numel()) ** 0.5))
                if mod.bias is not None:
                    mod.bias.copy_(rn(mod.bias, 0.1))
            elif isinstance(mod, torch.nn.BatchNorm2d):
                mod.weight.copy_(1 + rn(mod.weight, 0.1))
                mod.bias.copy_(rn(mod.bias, 0.1))
            elif list(mod.parameters(recurse=False)):
                raise RuntimeError(f"write_random_checkpoint: {type(mod).__name__} parameters not randomised")
        # BatchNorm statistics of a structured image (running averages over one pass): unit-variance
        # activations at every depth, so the heads see varied features instead of saturated ones
        bns = [m for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d)]
        for bn in bns:
            bn.reset_running_stats()
            bn.momentum = None
        yy, xx = torch.meshgrid(torch.linspace(0, 1, 256), torch.linspace(0, 1, 320), indexing="ij")
        img = torch.stack([(xx * 7).sin(), ((xx + yy) * 5).cos(), ((xx - yy) * 9).sin() * (yy > 0.5)]) * 0.5 + 0.5
        net.train()
        net(img[None])
        net.eval()
        for bn in bns:
            bn.momentum = 0.1
        head = net.model[-1]
        for seq in head.cv3:  # class logits around -2.5 (FastSAM-s: scores ~0.08-0.3)
            seq[-1].bias.fill_(-2.5)
            seq[-1].weight.mul_(0.05)
        for seq in head.cv2:  # DFL bins favour short distances: boxes of a few strides
            seq[-1].bias.copy_((-0.6 * torch.arange(16.0)).repeat(4))
            seq[-1].weight.mul_(0.2)
        for seq in head.cv4:  # mask coefficients ~1: masks = mostly the sum of the prototypes (smooth)
            seq[-1].bias.fill_(1.0)
            seq[-1].weight.mul_(0.05)
        head.dfl.conv.weight.copy_(torch.arange(16.0).view(1, 16, 1, 1))  # fixed in every YOLOv8
    yolo.save(str(path))
    return {k: v.half() if v.is_floating_point() else v for k, v in net.state_dict().items()}
