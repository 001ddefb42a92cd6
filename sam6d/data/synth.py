"""Physics-based synthetic BOP scenes: objects and distractors dropped on a textured plane.

Per scene: pybullet (DIRECT mode, fixed 1/240 s steps, convex hulls of the meshes) lets the objects
fall from random heights with random orientations onto a plane at z = 0 until they settle; cameras
look at the pile from random viewpoints on a spherical cap; sam6d's renderer makes RGB (random light
direction, ambient and gain, random plane texture and background), metric depth (optionally with
sensor-like noise and dropouts), visible masks from the instance map and full masks from rendering
each object alone. Output is BOP (see ``bop_writer``). Each scene draws from its own generator
seeded by (seed, scene_id), so scenes made by separate processes equal those of one process.

Harder, real-looking scenes (see ``synth_presets``) add: real meshes from pybullet_data as clutter,
possibly dropped wider than the pile so they sit at the image border; wood/fabric/paper table
tops and a painted wall behind the pile; absolute camera distances and azimuth ranges; glossy
targets (highlights in RGB, holes in depth); and a structured-light sensor model (``sensor_noise``)
in place of the simple ``noise`` flag. Every new field defaults to today's behaviour.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.transforms import look_at_rotation
from ..types import GroundTruth, ObjectModel
from . import procedural
from .assets import DISTRACTOR_ASSETS
from .bop_writer import SynthImage, write_models, write_scene, write_targets
from .physics import require_pybullet, simulate_pile
from .sensor_noise import SensorNoiseConfig

__all__ = ["SynthConfig", "SceneLayout", "synthesize", "simulate_pile", "build_scene", "render_scene"]


@dataclass(frozen=True)
class SynthConfig:
    """Scene generator settings (metres, seconds, pixels)."""

    n_scenes: int = 1
    images_per_scene: int = 4
    n_distractors: int = 3
    instances_per_object: int = 1
    width: int = 640
    height: int = 480
    fx: float | None = None  # default 572.4 * width / 640 (LM-like)
    fy: float | None = None  # default 573.6 * width / 640
    seed: int = 0
    noise: bool = False  # depth noise + dropouts, RGB noise
    depth_noise_m: float = 0.001  # sigma at 0.7 m, grows with z^2
    dropout: float = 0.01
    depth_scale: float = 0.1  # mm per depth PNG unit
    elevation_deg: tuple[float, float] = (25.0, 80.0)
    distance_factor: tuple[float, float] = (1.0, 1.5)  # x distance at which the pile fills 80 % of the image
    drop_radius_m: float = 0.08  # xy spread of the drop positions
    corral_radius_m: float | None = None  # drop into a ring-shaped bin of this radius first (dense
    #                                         heaps), removed before the rest settles; None: free drop
    time_step: float = 1.0 / 240.0
    max_steps: int = 2400
    settle_speed: float = 0.005  # m/s and rad/s x 0.1 m: all bodies below -> settled
    density: float = 400.0  # kg/m^3
    collision_margin_m: float = 0.0002  # bullet's default (1 mm) leaves resting objects floating
    scene_ids: tuple[int, ...] | None = None  # subset of range(n_scenes) to make (process pools)
    split: str = "test"
    # --- harder scenes (defaults keep the behaviour above) ---
    sensor: SensorNoiseConfig | None = None  # RGB-D sensor model (sensor_noise.py); replaces `noise` when set
    mesh_distractors: int = 0  # real meshes (pybullet_data) as clutter, on top of n_distractors
    distractor_assets: tuple[str, ...] = DISTRACTOR_ASSETS  # names they are drawn from (assets.py)
    distractor_size_m: tuple[float, float] = (0.04, 0.15)  # largest side of a mesh distractor
    untextured_distractors: bool = False  # mesh distractors get one uniform grey (low-texture scenes)
    distractor_spread_m: float | None = None  # xy spread of distractor drops (None: drop_radius_m)
    table: tuple[str, ...] | None = None  # table textures to draw from ("wood", "fabric", "paper");
    #                                         None: random wood / checker / colour noise
    wall_distance_m: float | None = None  # a painted wall this far behind the pile, facing the cameras
    azimuth_deg: tuple[float, float] = (0.0, 360.0)  # camera azimuth range (the wall is opposite its middle)
    distance_m: tuple[float, float] | None = None  # camera distance (m) to the pile centre; None: distance_factor
    aim_jitter: float = 0.15  # sigma of the aim point around the pile centre (x pile radius)
    ambient: tuple[float, float] = (0.25, 0.6)  # ambient light range
    specular_ids: tuple[int, ...] = ()  # target object ids with a glossy surface
    specular_strength: float = 0.7  # highlight peak (fraction of 255) on glossy targets
    shininess: float = 40.0  # Blinn-Phong exponent of the highlight
    specular_hole_deg: float = 18.0  # glossy surfaces facing the camera within this lose depth

    def K(self) -> np.ndarray:
        """(3, 3) intrinsics."""
        fx = self.fx if self.fx is not None else 572.4 * self.width / 640
        fy = self.fy if self.fy is not None else 573.6 * self.width / 640
        return np.array([[fx, 0, (self.width - 1) / 2], [0, fy, (self.height - 1) / 2], [0, 0, 1]])


@dataclass
class SceneLayout:
    """A settled pile: models[0] is the plane, then n_targets target instances, then distractors.
    R (M,3,3), t (M,3) object -> world (m, z up, plane at z = 0)."""

    scene_id: int
    models: list[ObjectModel]
    n_targets: int
    R: np.ndarray
    t: np.ndarray
    steps: int
    physics_s: float
    rng: np.random.Generator = field(repr=False)


def _plane(rng: np.random.Generator, size: float = 2.0, texture_px: int = 256) -> ObjectModel:
    """A size x size plane at z = 0 with a random texture: wood, checker or smooth colour noise."""
    import cv2

    kind = int(rng.integers(3))
    tile = float(rng.uniform(0.2, 0.6))  # metres per texture repeat
    if kind == 0:
        tex = procedural.table(size, seed=int(rng.integers(1 << 30)), texture_px=texture_px).texture
        assert tex is not None  # the table is textured
        tex = np.clip(tex * rng.uniform(0.6, 1.3, 3), 0, 255).astype(np.uint8)
    elif kind == 1:
        cell = int(rng.choice([16, 32, 64, 128]))
        y, x = np.mgrid[0:texture_px, 0:texture_px] // cell
        c = rng.integers(0, 256, (2, 3))
        tex = np.where(((x + y) % 2 == 0)[..., None], c[0], c[1]).astype(np.uint8)
    else:
        n = int(rng.integers(3, 9))
        grid = rng.uniform(0, 255, (n, n, 3)).astype(np.float32)
        grid = np.concatenate([grid, grid[:1]], 0)
        grid = np.concatenate([grid, grid[:, :1]], 1)  # periodic so the repeat has no seam
        big = cv2.resize(
            grid, (texture_px + texture_px // n, texture_px + texture_px // n), interpolation=cv2.INTER_CUBIC
        )[:texture_px, :texture_px]
        tex = np.clip(big + rng.normal(0, 8, big.shape), 0, 255).astype(np.uint8)
    h = size / 2
    verts = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32)
    uv = (verts[:, :2] + h) / tile
    return ObjectModel(
        verts, np.array([[0, 1, 2], [0, 2, 3]]), object_id=0, label="plane", uv=uv, texture=tex, n_points=64
    )


def _table(rng: np.random.Generator, kinds: tuple[str, ...], size: float = 2.0) -> ObjectModel:
    """A size x size table top at z = 0 with a texture of one of ``kinds`` (textures.TABLE_KINDS)."""
    from .textures import table_texture

    kind = str(kinds[int(rng.integers(len(kinds)))])
    tile = float(rng.uniform(0.3, 0.8))  # metres per texture repeat
    tex = table_texture(kind, rng)
    h = size / 2
    verts = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32)
    return ObjectModel(
        verts,
        np.array([[0, 1, 2], [0, 2, 3]]),
        object_id=0,
        label=f"table_{kind}",
        uv=(verts[:, :2] + h) / tile,
        texture=tex,
        n_points=64,
    )


def _wall(
    rng: np.random.Generator, config: SynthConfig, width: float = 3.0, height: float = 1.5
) -> tuple[ObjectModel, np.ndarray, np.ndarray]:
    """A painted wall ``config.wall_distance_m`` from the drop centre, opposite the middle camera
    azimuth, facing the cameras; returns the model and its world pose R (3,3), t (3,)."""
    from ..geometry.transforms import rotation_about_axis
    from .textures import wall

    w, tile = width / 2, float(rng.uniform(0.5, 1.0))
    verts = np.array([[-w, 0, 0], [w, 0, 0], [w, 0, height], [-w, 0, height]], np.float32)
    uv = np.stack([verts[:, 0] + w, verts[:, 2]], 1) / tile
    model = ObjectModel(
        verts, np.array([[0, 1, 2], [0, 2, 3]]), object_id=0, label="wall", uv=uv, texture=wall(rng), n_points=64
    )
    az = np.radians(np.mean(config.azimuth_deg))
    R = rotation_about_axis([0, 0, 1], az + np.pi / 2)  # wall plane x -> perpendicular to the view
    assert config.wall_distance_m is not None  # called only when a wall is asked for
    t = -config.wall_distance_m * np.array([np.cos(az), np.sin(az), 0.0])
    return model, R, t


def _distractors(rng: np.random.Generator, config: SynthConfig) -> list[ObjectModel]:
    """Procedural blobs (``n_distractors``) then real meshes (``mesh_distractors``), ids 1000+."""
    from .assets import mesh_distractor

    out = [procedural.distractor(rng, 1000 + k) for k in range(config.n_distractors)]
    for k in range(config.mesh_distractors):
        out.append(
            mesh_distractor(
                rng,
                1000 + config.n_distractors + k,
                config.distractor_assets,
                config.distractor_size_m,
                config.untextured_distractors,
            )
        )
    return out


def build_scene(objects: list[ObjectModel], scene_id: int, config: SynthConfig) -> SceneLayout:
    """Plane, targets (each object ``instances_per_object`` times) and distractors, settled by physics
    (then an optional wall, not simulated, last in ``models``)."""
    rng = np.random.default_rng([config.seed, scene_id])
    targets = [o for o in objects for _ in range(config.instances_per_object)]
    distractors = _distractors(rng, config)
    plane = _plane(rng) if config.table is None else _table(rng, config.table)
    order = rng.permutation(len(targets) + len(distractors))  # drop order mixes targets and clutter
    dropped = targets + distractors
    spread = None
    if config.distractor_spread_m is not None:
        spread = np.array([config.drop_radius_m] * len(targets) + [config.distractor_spread_m] * len(distractors))
        spread = spread[order]
    t0 = time.perf_counter()
    R_o, t_o, steps = simulate_pile([dropped[i] for i in order], rng, config, spread)
    R, t = np.zeros((len(dropped), 3, 3)), np.zeros((len(dropped), 3))
    R[order], t[order] = R_o, t_o
    physics_s = time.perf_counter() - t0
    models = [plane] + dropped
    R, t = np.concatenate([np.eye(3)[None], R]), np.concatenate([np.zeros((1, 3)), t])
    if config.wall_distance_m is not None:
        wall, R_w, t_w = _wall(rng, config)
        models.append(wall)
        R, t = np.concatenate([R, R_w[None]]), np.concatenate([t, t_w[None]])
    return SceneLayout(scene_id, models, len(targets), R, t, steps, physics_s, rng)


def _cameras(layout: SceneLayout, config: SynthConfig, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n cameras on a spherical cap around the pile: R_wc (n,3,3) camera -> world, eyes (n,3) m."""
    rng, K = layout.rng, config.K()
    pts = np.concatenate(
        [layout.models[k].vertices @ layout.R[k].T + layout.t[k] for k in range(1, layout.n_targets + 1)]
    )
    center = (pts.min(0) + pts.max(0)) / 2
    radius = float(np.linalg.norm(pts - center, axis=1).max())
    d_fit = radius * max(K[0, 0], K[1, 1]) / (0.4 * min(config.width, config.height))
    lo, hi = np.radians(config.elevation_deg)
    az_lo, az_hi = np.radians(config.azimuth_deg)
    R_wc, eyes = np.zeros((n, 3, 3)), np.zeros((n, 3))
    for i in range(n):
        elev = np.arcsin(rng.uniform(np.sin(lo), np.sin(hi)))  # uniform in area on the cap
        azim = rng.uniform(az_lo, az_hi)
        dist = (
            rng.uniform(*config.distance_m)
            if config.distance_m is not None
            else d_fit * rng.uniform(*config.distance_factor)
        )
        eyes[i] = center + dist * np.array([np.cos(azim) * np.cos(elev), np.sin(azim) * np.cos(elev), np.sin(elev)])
        target = center + rng.normal(0, config.aim_jitter * radius, 3)
        R_wc[i] = look_at_rotation(target - eyes[i], up=[0, 0, 1])
    return R_wc, eyes


def _background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """(H,W,3) float32 smooth random colour field."""
    import cv2

    grid = rng.uniform(0, 255, (int(rng.integers(2, 6)), int(rng.integers(2, 6)), 3)).astype(np.float32)
    return cv2.resize(grid, (width, height), interpolation=cv2.INTER_LINEAR)


def _specular(
    depth: np.ndarray, K: np.ndarray, light: np.ndarray, glossy: np.ndarray, config: SynthConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Blinn-Phong highlight (H, W) float32 (0-255) on the ``glossy`` pixels, lit by a light travelling
    along ``light`` (camera frame), and the glossy pixels that lose depth: those facing the camera
    within ``config.specular_hole_deg`` (the projector's mirror reflection saturates the sensor) or
    under a strong highlight."""
    from .sensor_noise import depth_normals

    H, W = depth.shape
    from ..geometry.camera import ray_grid

    n = depth_normals(depth, K)
    ray = ray_grid(K, H, W)
    to_cam = -ray / np.linalg.norm(ray, axis=-1, keepdims=True)
    to_light = -np.asarray(light, np.float64) / np.linalg.norm(light)
    half = to_cam + to_light
    half /= np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-9)
    spec = np.clip((n * half).sum(-1), 0, 1) ** config.shininess * 255 * config.specular_strength
    spec = np.where(glossy, spec, 0.0)
    facing = (n * to_cam).sum(-1) > np.cos(np.radians(config.specular_hole_deg))
    holes = glossy & (facing | (spec > 0.5 * 255 * config.specular_strength))
    return spec.astype(np.float32), holes


def render_scene(layout: SceneLayout, config: SynthConfig, renderer, on_image=None) -> list[SynthImage]:
    """``config.images_per_scene`` images of a settled pile with ground truth for its targets
    (``on_image()`` is called after each image, e.g. to advance a progress bar)."""
    from ..render import render_views
    from .demo_scene import noisy_depth

    rng, K, W, H = layout.rng, config.K(), config.width, config.height
    V = config.images_per_scene
    R_wc, eyes = _cameras(layout, config, V)
    R_cam = np.einsum("vji,mjk->vmik", R_wc, layout.R)  # R_wc^T R_obj
    t_cam = np.einsum("vji,vmj->vmi", R_wc, layout.t[None] - eyes[:, None])  # R_wc^T (t - eye)
    full = [
        render_views(renderer, layout.models[k], R_cam[:, k], t_cam[:, k], K, W, H).mask
        for k in range(1, layout.n_targets + 1)
    ]
    images = []
    for v in range(V):
        az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(30, 90))
        from_dir = np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        light = R_wc[v].T @ -from_dir  # travel direction, camera frame
        scene = renderer.render(
            layout.models,
            R_cam[v : v + 1],
            t_cam[v : v + 1],
            K,
            W,
            H,
            ambient=float(rng.uniform(*config.ambient)),
            light_dir=light,
        )
        inst = scene.instance[0]
        rgb = scene.rgb[0].astype(np.float32)
        bg = inst < 0
        rgb[bg] = _background(rng, W, H)[bg]
        holes = None
        if config.specular_ids:
            glossy = np.isin(
                inst, [k for k in range(1, layout.n_targets + 1) if layout.models[k].object_id in config.specular_ids]
            )
            highlight, holes = _specular(scene.depth[0], K, light, glossy, config)
            rgb += highlight[..., None]
        rgb *= rng.uniform(0.75, 1.15) * rng.uniform(0.95, 1.05, 3)
        if config.sensor is not None:
            from .sensor_noise import apply_depth_noise, apply_rgb_noise

            depth = apply_depth_noise(scene.depth[0], K, rng, config.sensor, rgb=np.clip(rgb, 0, 255), holes=holes)
            rgb = apply_rgb_noise(np.clip(rgb, 0, 255), rng, config.sensor)
        elif config.noise:
            rgb += rng.normal(0, 2.0, rgb.shape)
            depth = noisy_depth(scene.depth[0], rng, config.depth_noise_m, config.dropout)
        else:
            depth = scene.depth[0].astype(np.float32)
        instances = [
            GroundTruth.from_masks(
                layout.models[k].object_id, R_cam[v, k], t_cam[v, k], full[k - 1][v], inst == k, gt_index=k - 1
            )
            for k in range(1, layout.n_targets + 1)
        ]
        images.append(SynthImage(np.clip(rgb, 0, 255).astype(np.uint8), depth, K, instances))
        if on_image is not None:
            on_image()
    return images


def _check(objects: list[ObjectModel], config: SynthConfig) -> None:
    if not objects:
        raise InputError("synthesize() needs at least one ObjectModel; pass the meshes to place in the scenes")
    ids = [o.object_id for o in objects]
    if len(set(ids)) != len(ids) or min(ids) < 1 or max(ids) >= 1000:
        raise InputError(f"object ids must be unique and in 1..999 (distractors use 1000+), got {ids}")
    if config.n_scenes < 1 or config.images_per_scene < 1 or config.instances_per_object < 1:
        raise InputError("n_scenes, images_per_scene and instances_per_object must be >= 1")
    if config.width < 8 or config.height < 8:
        raise InputError(f"image size {config.width}x{config.height} is too small; use at least 8x8")
    bad = [s for s in (config.scene_ids or ()) if not 0 <= s < config.n_scenes]
    if bad:
        raise InputError(f"scene_ids {bad} are outside range(n_scenes={config.n_scenes})")


def synthesize(
    objects: list[ObjectModel],
    out_dir: str | Path,
    config: SynthConfig = SynthConfig(),
    renderer=None,
    progress: bool = True,
    targets: bool = True,
) -> Path:
    """Make ``config.n_scenes`` BOP scenes of ``objects`` under ``out_dir``; returns ``out_dir``.

    Writes models/ (mm) with models_info.json, <split>/<scene>/ and test_targets_bop19.json (rebuilt
    from all scenes on disk, so runs over disjoint ``scene_ids`` add up to one full dataset).
    ``targets=False`` leaves the targets out: processes writing disjoint scenes into one folder at
    once must not read each other's half-written scenes; call ``bop_writer.write_targets`` after.
    """
    from tqdm import tqdm

    from ..render import make_renderer

    _check(objects, config)
    require_pybullet()
    renderer = renderer or make_renderer("auto")
    out = Path(out_dir)
    write_models(out, objects)
    scene_ids = list(config.scene_ids) if config.scene_ids is not None else list(range(config.n_scenes))
    bar = tqdm(total=len(scene_ids) * config.images_per_scene, desc="synth images", unit="img", disable=not progress)
    for sid in scene_ids:
        layout = build_scene(objects, sid, config)
        images = render_scene(layout, config, renderer, on_image=lambda: bar.update(1))
        write_scene(out, sid, images, depth_scale=config.depth_scale, split=config.split)
    bar.close()
    if targets:
        write_targets(out, config.split)
    return out
