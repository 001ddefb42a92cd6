"""A structured-light / time-of-flight RGB-D sensor model applied to rendered (ideal) images.

Depth (metres, 0 = missing), in the order a real sensor produces its artefacts:

1. projector shadow: a projector offset by ``baseline_m`` along x cannot light the background just
   beside an occluding edge; those pixels have no depth. In each row a pixel is shadowed when its
   projector column x + f b / z lies left of one already reached by a pixel on its left, which makes
   a band of f b (1/z_front - 1/z_back) px on one side of every occluding edge;
2. flying pixels: at depth jumps the correlation window (or a ToF pixel) mixes the two surfaces;
   pixels within ``flying_px`` of a jump take a random blend of the nearest and farthest depth
   around them, or are dropped;
3. holes on dark surfaces (luminance of the rendered RGB below a threshold: too little returned
   light) and on steep surfaces (incidence angle of the viewing ray above ``max_incidence_deg``,
   normals from the depth itself); both are drawn from a spatially smooth random field so holes
   come in blobs, as on a real sensor; callers may add their own hole mask (e.g. specular spots);
4. axial noise in disparity (sigma_z = z^2 / (f b) sigma_d: grows with z^2), spatially correlated
   over the correlation window, then disparity quantisation to ``disparity_step_px`` (a depth step of
   z^2 s / (f b): 2.9 mm at 1 m for Kinect v1);
5. range limits, isolated random dropouts, and a misregistration of depth against RGB by
   ``misregister_px`` (depth content moves by (dx, dy) px).

RGB (uint8): lens blur, vignetting, colour cast, shot + read noise. Deterministic for a generator.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import numpy as np

__all__ = [
    "SensorNoiseConfig",
    "KINECT_V1",
    "PRIMESENSE",
    "REALSENSE_D4",
    "depth_normals",
    "incidence_cos",
    "projector_shadow",
    "flying_pixels",
    "quantise_disparity",
    "misregister",
    "apply_depth_noise",
    "apply_rgb_noise",
]


@dataclass(frozen=True)
class SensorNoiseConfig:
    """RGB-D sensor artefacts. The defaults keep only the geometric ones (projector shadow, flying
    pixels at edges); every other effect is off at its neutral value (0 or None). ``KINECT_V1``,
    ``PRIMESENSE`` and ``REALSENSE_D4`` below set them all."""

    baseline_m: float = 0.075  # projector-camera baseline (Kinect v1: 7.5 cm); sets disparity
    shadow: bool = True  # projector shadow band beside occluding edges
    shadow_right: bool = True  # the band lies right of the occluder (projector on the left)
    flying_px: int = 1  # pixels either side of a depth jump that may mix the surfaces
    edge_jump_m: float = 0.015  # depth difference between neighbours that counts as a jump
    flying_prob: float = 0.35  # chance an edge pixel takes a mixed (flying) depth
    edge_dropout: float = 0.35  # chance an edge pixel (not flying) loses its depth
    dark_lo: float = 0.0  # luminance (0-255) at and below which every pixel loses depth
    dark_hi: float = 0.0  # luminance above which none does (linear ramp between)
    max_incidence_deg: float | None = None  # viewing-ray incidence above which depth is lost
    incidence_soft_deg: float = 6.0  # width of the ramp below max_incidence_deg (partial loss)
    hole_blob_px: float = 2.0  # smoothing (px) of the random field the holes are drawn from
    disparity_sigma_px: float = 0.0  # axial noise as disparity sigma (px); depth sigma grows with z^2
    noise_corr_px: float = 0.0  # spatial correlation (Gaussian sigma, px) of that noise
    disparity_step_px: float = 0.0  # disparity quantisation step (px), 0 = none (Kinect v1: 1/8)
    depth_unit_m: float = 0.0  # final rounding of depth (m), 0 = none (e.g. 0.001 = 1 mm)
    min_depth_m: float = 0.0  # nearer than this: no depth
    max_depth_m: float = float("inf")  # farther than this: no depth
    dropout: float = 0.0  # fraction of isolated random missing pixels
    misregister_px: tuple[int, int] = (0, 0)  # (dx, dy): depth content shifted right/down against RGB
    blur_sigma_px: float = 0.0  # RGB lens blur (Gaussian sigma, px)
    shot_noise: float = 0.0  # RGB shot noise: variance = shot_noise x intensity (DN)
    read_noise: float = 0.0  # RGB read noise sigma (DN)
    vignetting: float = 0.0  # brightness loss at the image corners (0.2 = 20 % darker)
    colour_cast: float = 0.0  # per-channel gain drawn from 1 +- colour_cast


# Kinect v1 / Primesense Carmine (LM, LM-O, T-LESS, YCB-V were captured with these): structured
# light, 7.5 cm baseline, 1/8 px disparity steps, noise ~1.5 mm at 1 m, holes on black and steep
# surfaces and beside occluding edges, colour camera registered to ~1-2 px.
KINECT_V1 = SensorNoiseConfig(
    baseline_m=0.075,
    flying_px=1,
    edge_jump_m=0.015,
    flying_prob=0.35,
    edge_dropout=0.35,
    dark_lo=12.0,
    dark_hi=32.0,
    max_incidence_deg=74.0,
    disparity_sigma_px=0.07,
    noise_corr_px=1.5,
    disparity_step_px=0.125,
    depth_unit_m=0.001,
    min_depth_m=0.4,
    max_depth_m=4.0,
    dropout=0.003,
    misregister_px=(1, 1),
    blur_sigma_px=0.7,
    shot_noise=0.5,
    read_noise=2.0,
    vignetting=0.2,
    colour_cast=0.05,
)
PRIMESENSE = SensorNoiseConfig(
    **{**KINECT_V1.__dict__, "misregister_px": (2, 0), "dark_lo": 8.0, "dark_hi": 25.0, "vignetting": 0.15}
)
# Intel RealSense D4xx-like active stereo: 5 cm baseline, finer steps, noisier at range.
REALSENSE_D4 = SensorNoiseConfig(
    **{
        **KINECT_V1.__dict__,
        "baseline_m": 0.05,
        "disparity_step_px": 0.08,
        "disparity_sigma_px": 0.08,
        "min_depth_m": 0.2,
        "misregister_px": (1, 0),
    }
)


def _focal(K: np.ndarray) -> float:
    return float(K[0, 0])


def depth_normals(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals of the back-projected depth (camera frame, facing the camera), from
    central differences; zero where a neighbour is missing."""
    from ..geometry.camera import ray_grid

    H, W = depth.shape
    z = depth.astype(np.float64)
    pts = ray_grid(K, H, W) * z[..., None]
    du = np.zeros_like(pts)
    dv = np.zeros_like(pts)
    du[:, 1:-1] = pts[:, 2:] - pts[:, :-2]
    dv[1:-1] = pts[2:] - pts[:-2]
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(norm > 0, n / np.maximum(norm, 1e-12), 0.0)
    n = np.where((n * pts).sum(-1, keepdims=True) > 0, -n, n)  # towards the camera
    ok = z > 0
    ok[:, 1:-1] &= (z[:, 2:] > 0) & (z[:, :-2] > 0)
    ok[1:-1] &= (z[2:] > 0) & (z[:-2] > 0)
    ok[[0, -1]] = False
    ok[:, [0, -1]] = False
    return np.where(ok[..., None], n, 0.0)


def incidence_cos(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) cosine between the viewing ray and the surface normal (1 = head-on, NaN = unknown)."""
    H, W = depth.shape
    from ..geometry.camera import ray_grid

    n = depth_normals(depth, K)
    ray = ray_grid(K, H, W)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    c = -(n * ray).sum(-1)
    return np.where(np.abs(n).sum(-1) > 0, c, np.nan)


def projector_shadow(depth: np.ndarray, K: np.ndarray, baseline_m: float, right: bool = True) -> np.ndarray:
    """(H, W) bool: pixels the projector (``baseline_m`` to the side) cannot light."""
    z = depth.astype(np.float64)
    valid = z > 0
    disp = np.where(valid, _focal(K) * baseline_m / np.where(valid, z, 1.0), 0.0)
    x = np.arange(z.shape[1], dtype=np.float64)[None]
    if not right:
        disp, x, valid = disp[:, ::-1], x, valid[:, ::-1]
    col = np.where(valid, x + disp, -np.inf)
    reached = np.maximum.accumulate(col, axis=1)
    prev = np.concatenate([np.full((z.shape[0], 1), -np.inf), reached[:, :-1]], 1)
    shadow = valid & (col < prev)
    return shadow if right else shadow[:, ::-1]


def _local_range(depth: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel, the nearest and farthest valid depth within a (2 radius + 1)^2 window (0 where none)."""
    import cv2

    z = depth.astype(np.float32)
    kernel = np.ones((2 * radius + 1,) * 2, np.uint8)
    far = cv2.dilate(z, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    near = cv2.erode(np.where(z > 0, z, np.float32(np.inf)), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
    return np.where(np.isfinite(near), near, 0).astype(np.float64), far.astype(np.float64)


def flying_pixels(depth: np.ndarray, rng: np.random.Generator, cfg: SensorNoiseConfig) -> np.ndarray:
    """Depth where pixels within ``cfg.flying_px`` of a jump larger than ``cfg.edge_jump_m`` take a
    random blend of the nearest and farthest depth around them (probability ``flying_prob``) or
    are lost (``edge_dropout``); elsewhere unchanged."""
    z = depth.astype(np.float64).copy()
    if cfg.flying_px <= 0:
        return z
    near, far = _local_range(z, cfg.flying_px)
    edge = (z > 0) & (far - near > cfg.edge_jump_m)
    r = rng.random(z.shape)
    fly = edge & (r < cfg.flying_prob)
    drop = edge & ~fly & (r < cfg.flying_prob + cfg.edge_dropout)
    a = rng.random(z.shape)
    z = np.where(fly, a * near + (1 - a) * far, z)
    z[drop] = 0
    return z


def _smooth_uniform(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> np.ndarray:
    """(H, W) field uniform in [0, 1) at each pixel, spatially correlated over ``sigma_px``."""
    import cv2
    from scipy.special import ndtr

    g = rng.normal(size=shape).astype(np.float32)
    if sigma_px > 0:
        g = cast(np.ndarray, cv2.GaussianBlur(g, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT))
        g /= max(float(g.std()), 1e-6)
    return ndtr(g.astype(np.float64))


def _correlated_normal(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> np.ndarray:
    import cv2

    g = rng.normal(size=shape).astype(np.float32)
    if sigma_px > 0:
        g = cast(np.ndarray, cv2.GaussianBlur(g, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT))
        g /= max(float(g.std()), 1e-6)
    return g.astype(np.float64)


def quantise_disparity(depth: np.ndarray, K: np.ndarray, baseline_m: float, step_px: float) -> np.ndarray:
    """Depth rounded to the nearest disparity level k ``step_px`` (depth f b / (k step)); 0 stays 0."""
    z = depth.astype(np.float64)
    valid = z > 0
    fb = _focal(K) * baseline_m
    d = np.round(fb / np.where(valid, z, 1.0) / step_px) * step_px
    return np.where(valid & (d > 0), fb / np.maximum(d, 1e-12), 0.0)


def misregister(depth: np.ndarray, shift_px: tuple[int, int]) -> np.ndarray:
    """Depth content moved by (dx, dy) px (right/down); uncovered pixels are missing (0)."""
    dx, dy = int(shift_px[0]), int(shift_px[1])
    H, W = depth.shape
    out = np.zeros_like(depth)
    ys, yd = (slice(0, H - dy), slice(dy, H)) if dy >= 0 else (slice(-dy, H), slice(0, H + dy))
    xs, xd = (slice(0, W - dx), slice(dx, W)) if dx >= 0 else (slice(-dx, W), slice(0, W + dx))
    out[yd, xd] = depth[ys, xs]
    return out


def _luminance(rgb: np.ndarray) -> np.ndarray:
    return rgb[..., :3].astype(np.float64) @ np.array([0.299, 0.587, 0.114])


def apply_depth_noise(
    depth: np.ndarray,
    K: np.ndarray,
    rng: np.random.Generator,
    cfg: SensorNoiseConfig,
    rgb: np.ndarray | None = None,
    holes: np.ndarray | None = None,
) -> np.ndarray:
    """Sensor depth (H, W) float32 m from an ideal one; ``rgb`` (H, W, 3) gives the albedo for the
    dark-surface holes, ``holes`` (H, W) bool marks extra missing pixels (e.g. specular spots)."""
    z = depth.astype(np.float64)
    valid0 = z > 0
    drop = np.zeros(z.shape, bool)
    if cfg.shadow and cfg.baseline_m > 0:
        drop |= projector_shadow(z, K, cfg.baseline_m, cfg.shadow_right)
    field = _smooth_uniform(rng, z.shape, cfg.hole_blob_px)
    if rgb is not None and cfg.dark_hi > 0:
        lum = _luminance(rgb)
        p_dark = np.clip((cfg.dark_hi - lum) / max(cfg.dark_hi - cfg.dark_lo, 1e-6), 0, 1)
        drop |= field < p_dark
    if cfg.max_incidence_deg is not None:
        c = incidence_cos(z, K)
        ang = np.degrees(np.arccos(np.clip(np.nan_to_num(c, nan=1.0), -1, 1)))
        p_steep = np.clip(
            (ang - (cfg.max_incidence_deg - cfg.incidence_soft_deg)) / max(cfg.incidence_soft_deg, 1e-6), 0, 1
        )
        drop |= (1 - field) < p_steep  # the other tail of the field: independent of dark holes
    if holes is not None:
        drop |= holes
    z = flying_pixels(z, rng, cfg)
    if cfg.disparity_sigma_px > 0:
        fb = _focal(K) * cfg.baseline_m
        z = z + _correlated_normal(rng, z.shape, cfg.noise_corr_px) * cfg.disparity_sigma_px * z**2 / fb
    if cfg.disparity_step_px > 0:
        z = quantise_disparity(z, K, cfg.baseline_m, cfg.disparity_step_px)
    if cfg.depth_unit_m > 0:
        z = np.round(z / cfg.depth_unit_m) * cfg.depth_unit_m
    if cfg.dropout > 0:
        drop |= rng.random(z.shape) < cfg.dropout
    z[drop | ~valid0 | (z < cfg.min_depth_m) | (z > cfg.max_depth_m)] = 0
    z = misregister(z, cfg.misregister_px)
    return z.astype(np.float32)


def apply_rgb_noise(rgb: np.ndarray, rng: np.random.Generator, cfg: SensorNoiseConfig) -> np.ndarray:
    """Sensor RGB (H, W, 3) float32 (0-255, not clipped) from a rendered one: blur, vignetting,
    colour cast, shot + read noise."""
    import cv2

    img: np.ndarray = rgb.astype(np.float32)
    H, W = img.shape[:2]
    if cfg.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), cfg.blur_sigma_px, borderType=cv2.BORDER_REFLECT)
    if cfg.vignetting > 0:
        y, x = np.mgrid[0:H, 0:W].astype(np.float32)
        r2 = ((x - (W - 1) / 2) ** 2 + (y - (H - 1) / 2) ** 2) / (((W - 1) / 2) ** 2 + ((H - 1) / 2) ** 2)
        img *= (1 - cfg.vignetting * r2)[..., None]
    if cfg.colour_cast > 0:
        img *= rng.uniform(1 - cfg.colour_cast, 1 + cfg.colour_cast, 3).astype(np.float32)
    if cfg.shot_noise > 0 or cfg.read_noise > 0:
        var = cfg.shot_noise * np.clip(img, 0, None) + cfg.read_noise**2
        img = img + rng.normal(size=img.shape).astype(np.float32) * np.sqrt(var)
    return img
