"""Make the bundled demo: cluttered table-top RGB-D images with ground truth, in BOP format.

Objects rest upright on a textured table with a random yaw; distractors are scattered between
them; each image has its own layout, camera and light. Depth gets RealSense-like noise, 1 mm
quantisation and dropouts. Everything is deterministic for a seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry.transforms import look_at_rotation, rotation_about_axis
from ..types import GroundTruth, ObjectModel
from . import procedural


@dataclass(frozen=True)
class DemoSceneConfig:
    n_images: int = 3
    width: int = 640
    height: int = 480
    fx: float = 572.4
    fy: float = 573.6
    instances: tuple[int, ...] = (1, 1, 2, 3)  # object ids placed in every image
    n_distractors: int = 3
    depth_noise_m: float = 0.001  # sigma at 0.7 m, grows with z^2
    dropout: float = 0.01
    seed: int = 0


@dataclass
class DemoImage:
    rgb: np.ndarray
    depth: np.ndarray  # metres, noisy, 1 mm quantised
    K: np.ndarray
    gt: list[GroundTruth]


def _place(rng, footprints: list[float], radius: float = 0.2, tries: int = 500) -> np.ndarray:
    """Non-overlapping xy positions for discs of the given radii inside a disc of ``radius``."""
    out: list[np.ndarray] = []
    for r in footprints:
        for _ in range(tries):
            p = rng.uniform(-radius, radius, 2)
            if np.linalg.norm(p) <= radius and all(
                np.linalg.norm(p - q) > r + rq + 0.005 for q, rq in zip(out, footprints)
            ):
                break
        out.append(p)
    return np.array(out)


def _upright_pose(model: ObjectModel, xy: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """World pose (object z up) putting the model's lowest point on the table at ``xy``."""
    R = rotation_about_axis([0, 0, 1], yaw)
    t = np.array([xy[0], xy[1], -model.vertices[:, 2].min()])
    return R, t


def make_demo_images(
    config: DemoSceneConfig = DemoSceneConfig(), renderer=None, objects: list[ObjectModel] | None = None
) -> tuple[list[ObjectModel], list[DemoImage]]:
    """Render ``config.n_images`` cluttered images; returns the target objects and the images."""
    from ..render import make_renderer, render_views

    renderer = renderer or make_renderer("auto")
    objects = objects or procedural.demo_objects()
    by_id = {o.object_id: o for o in objects}
    rng = np.random.default_rng(config.seed)
    K = np.array(
        [[config.fx, 0, config.width / 2 - 0.5 + 5.3], [0, config.fy, config.height / 2 - 0.5 - 3.1], [0, 0, 1]]
    )
    images = []
    for im in range(config.n_images):
        table = procedural.table(seed=config.seed + im)
        targets = [by_id[i] for i in config.instances]
        clutter = [procedural.distractor(rng, 100 + k) for k in range(config.n_distractors)]
        placed = targets + clutter
        foot = [float(np.linalg.norm(m.vertices[:, :2], axis=1).max()) for m in placed]
        xy = _place(rng, foot)
        world = [_upright_pose(m, p, rng.uniform(0, 2 * np.pi)) for m, p in zip(placed, xy)]
        azim, elev, dist = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(40, 60)), rng.uniform(0.6, 0.75)
        eye = dist * np.array([np.cos(azim) * np.cos(elev), np.sin(azim) * np.cos(elev), np.sin(elev)])
        R_wc = look_at_rotation(rng.normal(0, 0.02, 3) * [1, 1, 0] - eye, up=[0, 0, 1])
        models = [table] + placed
        poses = [(np.eye(3), np.zeros(3))] + world
        R_cam = np.stack([R_wc.T @ R for R, _ in poses])[None]
        t_cam = np.stack([R_wc.T @ (t - eye) for _, t in poses])[None]
        light = np.array([rng.uniform(-0.5, 0.5), rng.uniform(0.3, 1.0), 1.0])  # travelling down: lit from above
        scene = renderer.render(
            models,
            R_cam,
            t_cam,
            K,
            config.width,
            config.height,
            ambient=rng.uniform(0.35, 0.5),
            light_dir=light,
            background=(90, 90, 100),
        )
        gt = []
        for k, m in enumerate(targets):
            alone = render_views(renderer, m, R_cam[:, k + 1], t_cam[:, k + 1], K, config.width, config.height)
            gt.append(
                GroundTruth.from_masks(
                    m.object_id,
                    R_cam[0, k + 1].astype(np.float32),
                    t_cam[0, k + 1].astype(np.float32),
                    alone.mask[0].astype(bool),
                    scene.instance[0] == k + 1,
                    gt_index=k,
                )
            )
        rgb = np.clip(scene.rgb[0].astype(np.float32) + rng.normal(0, 2.0, scene.rgb[0].shape), 0, 255).astype(np.uint8)
        depth = noisy_depth(scene.depth[0], rng, config.depth_noise_m, config.dropout)
        images.append(DemoImage(rgb, depth, K, gt))
    return objects, images


def noisy_depth(depth: np.ndarray, rng: np.random.Generator, sigma: float, dropout: float) -> np.ndarray:
    """RealSense-like (H, W) depth m: noise of ``sigma`` m at 0.7 m growing with z^2, 1 mm quantisation,
    random dropouts (fraction ``dropout``) and edge dropouts; float32, 0 = missing."""
    d = depth.astype(np.float64)
    valid = d > 0
    d = d + rng.normal(0, 1, d.shape) * sigma * (d / 0.7) ** 2
    d = np.round(d * 1000) / 1000
    gy, gx = np.gradient(depth.astype(np.float64))
    edge = np.hypot(gx, gy) > 0.01
    drop = (rng.random(d.shape) < dropout) | (edge & (rng.random(d.shape) < 0.5))
    d[~valid | drop] = 0
    return d.astype(np.float32)


def write_bop_scene(
    out_dir: str | Path, objects: list[ObjectModel], images: list[DemoImage], scene_id: int = 0
) -> Path:
    """Write the images as BOP scene ``scene_id`` (the ``sam6d synth`` writer: masks, gt_info, models, and
    targets of every scene on disk)."""
    from .bop_writer import SynthImage, write_models, write_scene, write_targets

    write_models(out_dir, objects)
    frames = [SynthImage(img.rgb, img.depth, img.K, img.gt) for img in images]
    scene = write_scene(out_dir, scene_id, frames, depth_scale=1.0)  # the demo depth is already 1 mm quantised
    write_targets(out_dir)
    return scene
