"""Physics of ``sam6d synth``: pybullet (DIRECT mode, fixed steps, convex hulls of the meshes) drops
models onto the plane z = 0, optionally into a ring-shaped bin first, and lets them settle.
Poses are world poses (m, z up); all randomness comes from the caller's generator."""

from __future__ import annotations

from typing import TYPE_CHECKING, cast

import numpy as np

from ..errors import InputError
from ..types import ObjectModel

if TYPE_CHECKING:
    from .synth import SynthConfig

__all__ = ["require_pybullet", "simulate_pile"]


def require_pybullet():
    """The pybullet module, or an InputError that says how to install it."""
    try:
        import pybullet
    except ImportError as e:
        raise InputError(
            "sam6d synth needs pybullet for the physics; install it with "
            "`pip install sam6d[synth]` (or `pip install pybullet`)"
        ) from e
    return pybullet


def _random_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)  # uniform on SO(3), xyzw


def _hull(m: ObjectModel) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Convex hull of a model: volume m^3, centroid of its vertices (3,), vertices about it (K,3), radius m."""
    from scipy.spatial import ConvexHull

    v = m.vertices.astype(np.float64)
    hull = ConvexHull(v)
    com = v[hull.vertices].mean(0)
    pts = v[hull.vertices] - com
    return float(hull.volume), com, pts, float(np.linalg.norm(pts, axis=1).max())


def _create_body(p, hull: tuple, pos, quat: np.ndarray, config: SynthConfig, kw: dict) -> int:
    volume, _, pts, _ = hull
    shape = p.createCollisionShape(p.GEOM_MESH, vertices=pts.tolist(), **kw)
    b = p.createMultiBody(
        config.density * volume, shape, basePosition=[float(c) for c in pos], baseOrientation=quat.tolist(), **kw
    )
    p.changeDynamics(
        b,
        -1,
        lateralFriction=0.7,
        rollingFriction=1e-3,
        spinningFriction=1e-3,
        restitution=0.05,
        linearDamping=0.04,
        angularDamping=0.1,
        collisionMargin=config.collision_margin_m,
        **kw,
    )
    return b


def _settle(p, bodies: list[int], config: SynthConfig, kw: dict, max_steps: int) -> int:
    """Step until every body is slower than ``config.settle_speed`` (after >= 120 steps); steps run."""
    steps = 0
    while steps < max_steps:
        for _ in range(20):
            p.stepSimulation(**kw)
        steps += 20
        if steps >= 120:
            vel = [p.getBaseVelocity(b, **kw) for b in bodies]
            fast = max(max(np.linalg.norm(lin), 0.1 * np.linalg.norm(ang)) for lin, ang in vel)
            if fast < config.settle_speed:
                break
    return steps


def _stack_height(xy: np.ndarray, radius: float, placed: list[tuple[np.ndarray, float]]) -> float:
    """Lowest drop height (m) of a sphere of ``radius`` at ``xy`` above the ``placed`` (centre, radius)
    spheres it overlaps in plan view."""
    z = radius + 0.005
    for c, r in placed:
        if np.linalg.norm(xy - c[:2]) < radius + r:
            z = max(z, c[2] + r + radius + 0.005)
    return z


def _corral(p, radius: float, kw: dict, n: int = 16, height: float = 3.0) -> list[int]:
    """n static boxes in a ring of ``radius`` (m) around the origin (a bin the pile is dropped in)."""
    half_len = radius * np.tan(np.pi / n) + 0.012
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.01, half_len, height / 2], **kw)
    walls = []
    for k in range(n):
        a = 2 * np.pi * k / n
        b = p.createMultiBody(
            0,
            shape,
            basePosition=[(radius + 0.01) * np.cos(a), (radius + 0.01) * np.sin(a), height / 2],
            baseOrientation=p.getQuaternionFromEuler([0, 0, a]),
            **kw,
        )
        p.changeDynamics(b, -1, lateralFriction=0.2, **kw)
        walls.append(b)
    return walls


def _corralled_drop(
    p, hulls: list, xy: np.ndarray, quats: np.ndarray, spread: np.ndarray, config: SynthConfig, kw: dict
) -> tuple[list[int], int]:
    """Drop the bodies with spread <= ``config.corral_radius_m`` into a ring-shaped bin, settle, widen
    the bin by half and settle (so the heap slumps gently), take it away and settle, then drop the
    others (wider clutter) on their spots."""
    R_c = config.corral_radius_m
    assert R_c is not None  # called only with a corral
    inner = spread <= R_c + 1e-12
    bodies: list[int | None] = [None] * len(hulls)
    placed: list[tuple[np.ndarray, float]] = []
    walls = _corral(p, R_c, kw)
    for k in np.flatnonzero(inner):
        r = hulls[k][3]
        lim = max(R_c - r - 0.005, 0.0)
        pxy = xy[k] * min(1.0, lim / max(np.linalg.norm(xy[k]), 1e-9))
        c = np.array([pxy[0], pxy[1], _stack_height(pxy, r, placed)])
        bodies[k] = _create_body(p, hulls[k], c, quats[k], config, kw)
        placed.append((c, r))
    live = [b for b in bodies if b is not None]
    steps = _settle(p, live, config, kw, config.max_steps) if live else 0
    for wider in (1.5, None):
        for w in walls:
            p.removeBody(w, **kw)
        walls = _corral(p, wider * R_c, kw) if wider else []
        if live:
            steps += _settle(p, live, config, kw, config.max_steps // 2)
    placed = [
        (np.asarray(p.getBasePositionAndOrientation(b, **kw)[0]), hulls[k][3])
        for k, b in enumerate(bodies)
        if b is not None
    ]
    for k in np.flatnonzero(~inner):
        c = np.array([xy[k][0], xy[k][1], _stack_height(xy[k], hulls[k][3], placed)])
        bodies[k] = _create_body(p, hulls[k], c, quats[k], config, kw)
        placed.append((c, hulls[k][3]))
    if (~inner).any():
        steps += _settle(p, [b for b in bodies if b is not None], config, kw, config.max_steps)
    return cast(list[int], bodies), steps  # every body created: the inner ones, then the others


def simulate_pile(
    models: list[ObjectModel], rng: np.random.Generator, config: SynthConfig, spread: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, int]:
    """Drop ``models`` onto the plane z = 0 (xy within +-``spread`` (N,) m each, default
    ``config.drop_radius_m``; into a bin first when ``config.corral_radius_m`` is set); returns world
    poses R (N,3,3), t (N,3) (m) and steps run."""
    p = require_pybullet()
    cid = p.connect(p.DIRECT)
    try:
        kw = {"physicsClientId": cid}
        p.resetSimulation(**kw)
        p.setPhysicsEngineParameter(fixedTimeStep=config.time_step, deterministicOverlappingPairs=1, **kw)
        p.setGravity(0, 0, -9.81, **kw)
        plane = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, **kw), **kw)
        p.changeDynamics(plane, -1, lateralFriction=0.8, **kw)
        xy = rng.uniform(-1, 1, (len(models), 2)) * (
            config.drop_radius_m if spread is None else np.asarray(spread, np.float64)[:, None]
        )
        quats = _random_quaternions(rng, len(models))
        hulls = [_hull(m) for m in models]
        if config.corral_radius_m is not None:
            spread_k = np.full(len(models), config.drop_radius_m) if spread is None else np.asarray(spread)
            bodies, steps = _corralled_drop(p, hulls, xy, quats, spread_k, config, kw)
        else:
            bodies, z = [], 0.01
            for h, pxy, q in zip(hulls, xy, quats):
                z += h[3]
                bodies.append(_create_body(p, h, [pxy[0], pxy[1], z], q, config, kw))
                z += h[3] + 0.005
            steps = _settle(p, bodies, config, kw, config.max_steps)
        R, t = np.zeros((len(models), 3, 3)), np.zeros((len(models), 3))
        for k, (b, h) in enumerate(zip(bodies, hulls)):
            pos, q = p.getBasePositionAndOrientation(b, **kw)
            R[k] = np.array(p.getMatrixFromQuaternion(q)).reshape(3, 3)
            t[k] = np.asarray(pos) - R[k] @ h[1]
        return R, t, steps
    finally:
        p.disconnect(cid)
