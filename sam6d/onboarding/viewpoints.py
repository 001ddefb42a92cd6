"""Template viewpoints on an icosphere, identical (values and order) to SAM-6D's predefined poses.

How the official ``cam_poses_level{L}.npy`` were made (reconstructed from the files, bit for bit):

1. Blender's ``primitive_ico_sphere_add`` (default ``subdivisions=2``): the 12 icosahedron vertices
   of Blender's table (``_BLENDER_ICO``, radius 200 with 5 significant digits, scaled by
   float32(1/200)), one midpoint subdivision, then every vertex normalised in float32 as C does
   (``v * (1 / sqrtf(dot(v, v)))``) -> 42 vertices.
2. ``L`` more times: ``bpy.ops.mesh.subdivide()`` (edge midpoints) and a Python loop dividing every
   vertex by its float64 norm, stored back as float32 -> 162 / 642 vertices. The full sphere is kept.
3. Sort by (elevation, azimuth) with ``el = atan2(z, hypot(x, y))`` and ``az = atan2(x, y)``.
4. ``look_at``: forward = -p/|p|, helper h = (0, 0, -1) (or (0, -1, 0) at the two poles),
   right = h x forward, up = forward x right (both normalised); columns (right, up, forward, p)
   give the OpenCV camera->object transform; translations are the float32 positions x 1000 (mm).

Everything above is reproduced exactly except one detail: Blender computes a midpoint as
``v1 + (v2 - v1) * 0.5`` with an edge direction decided by its mesh internals, so y-mirrored
vertices differ by an ulp and the sort breaks those (near-)ties by rounding noise. We compute
symmetric midpoints (positions still agree to < 1e-7) and record the official order of the few
affected ties in ``_TIE_ORDER`` (2 pairs at level 1, 14 pairs and one triple at level 2).
"""

from __future__ import annotations

from functools import cache

import numpy as np

from ..errors import InputError

__all__ = ["camera_poses", "object_poses", "level_indices_in_level2", "view_directions", "N_VIEWS"]

N_VIEWS = {0: 42, 1: 162, 2: 642}

_BLENDER_ICO = np.array(
    [
        [0.0, 0.0, -200.0],
        [144.72, -105.144, -89.443],
        [-55.277, -170.128, -89.443],
        [-178.885, 0.0, -89.443],
        [-55.277, 170.128, -89.443],
        [144.72, 105.144, -89.443],
        [55.277, -170.128, 89.443],
        [-144.72, -105.144, 89.443],
        [-144.72, 105.144, 89.443],
        [55.277, 170.128, 89.443],
        [178.885, 0.0, 89.443],
        [0.0, 0.0, 200.0],
    ],
    np.float32,
)

# Official order of near-tied views, as {level: {official index: index in our sorted order}}.
_TIE_ORDER: dict[int, dict[int, int]] = {
    0: {},
    1: {6: 7, 7: 6, 124: 125, 125: 124},
    2: {
        16: 17,
        17: 16,
        18: 19,
        19: 18,
        31: 32,
        32: 31,
        36: 37,
        37: 36,
        51: 52,
        52: 51,
        61: 62,
        62: 61,
        93: 94,
        94: 93,
        242: 243,
        243: 242,
        436: 438,
        437: 436,
        438: 437,
        439: 440,
        440: 439,
        449: 450,
        450: 449,
        484: 485,
        485: 484,
        494: 495,
        495: 494,
        514: 515,
        515: 514,
        524: 525,
        525: 524,
    },
}


def _check_level(level: int) -> int:
    if level not in N_VIEWS:
        raise InputError(f"icosphere level must be 0, 1 or 2 (42/162/642 views), got {level!r}")
    return int(level)


def _icosahedron_faces(v: np.ndarray) -> np.ndarray:
    """(20, 3) faces of the 12-vertex icosahedron ``v`` from its edge graph (shortest distances)."""
    d = np.linalg.norm(v[:, None].astype(np.float64) - v[None], axis=-1)
    adj = (d > 0) & (d < d[d > 0].min() * 1.1)
    return np.array(
        [
            (i, j, k)
            for i in range(12)
            for j in range(i + 1, 12)
            for k in range(j + 1, 12)
            if adj[i, j] and adj[j, k] and adj[i, k]
        ],
        np.int64,
    )


def _subdivide(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One midpoint subdivision in float32: (V, 3), (F, 3) -> (V + E, 3), (4F, 3)."""
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    edges, inv = np.unique(e, axis=0, return_inverse=True)
    half = np.float32(0.5)
    mid = (v[edges[:, 0]] * half + v[edges[:, 1]] * half).astype(np.float32)
    ab, bc, ca = inv.reshape(3, -1) + len(v)
    a, b, c = f.T
    faces = np.concatenate([np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    return np.concatenate([v, mid]), faces


def _normalise_c(v: np.ndarray) -> np.ndarray:
    """Blender's float32 ``normalize_v3``: v * (1 / sqrtf(x*x + y*y + z*z))."""
    d = (v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2]).astype(np.float32)
    return (v * (np.float32(1.0) / np.sqrt(d))[:, None]).astype(np.float32)


def _normalise_py(v: np.ndarray) -> np.ndarray:
    """The Python loop of the official script: float64 norm, result stored as float32."""
    v64 = v.astype(np.float64)
    return (v64 / np.sqrt((v64**2).sum(1, keepdims=True))).astype(np.float32)


@cache
def _positions(level: int) -> np.ndarray:
    """Unit camera positions (V, 3) float32 in the official order (read-only)."""
    v = (_BLENDER_ICO * (np.float32(1.0) / np.float32(200.0))).astype(np.float32)
    v, f = _subdivide(v, _icosahedron_faces(v))
    v = _normalise_c(v)
    for _ in range(level):
        v, f = _subdivide(v, f)
        v = _normalise_py(v)
    x, y, z = v.astype(np.float64).T
    order = np.lexsort((np.arctan2(x, y), np.arctan2(z, np.hypot(x, y))))
    fixed = order.copy()
    for official, ours in _TIE_ORDER[level].items():
        fixed[official] = order[ours]
    out = v[fixed]
    out.flags.writeable = False
    return out


def _look_at(position: np.ndarray) -> np.ndarray:
    """Camera->object (4, 4) of a camera at ``position`` (3,) looking at the origin (official rule)."""
    forward = -position / np.linalg.norm(position)
    helper = np.array([0.0, 0.0, -1.0])
    if min(np.linalg.norm(position - helper), np.linalg.norm(position + helper)) < 1e-3:
        helper = np.array([0.0, -1.0, 0.0])
    right = np.cross(helper, forward)
    right /= np.linalg.norm(right)
    up = np.cross(forward, right)
    up /= np.linalg.norm(up)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, up, forward], axis=1)
    T[:3, 3] = position
    return T


def view_directions(level: int = 0) -> np.ndarray:
    """Unit vectors (V, 3) float64 from the object origin to each template camera."""
    p = _positions(_check_level(level)).astype(np.float64)
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def camera_poses(level: int = 0, distance: float = 1.0) -> np.ndarray:
    """Camera->object transforms (V, 4, 4) float64, OpenCV axes, camera ``distance`` m from the origin.

    Equal to the official ``cam_poses_level{level}.npy`` with translations / 1000 (for distance 1).
    """
    if not distance > 0:
        raise InputError(f"camera distance must be > 0 metres, got {distance}")
    T = np.stack([_look_at(p) for p in _positions(_check_level(level)).astype(np.float64)])
    T[:, :3, 3] *= float(distance)
    return T


def object_poses(level: int = 0, distance: float = 1.0) -> np.ndarray:
    """Object->camera template poses (V, 4, 4) float64: p_cam = R p_obj + t (t in metres).

    The inverses of :func:`camera_poses`; equal to ``obj_poses_level{level}.npy`` (t / 1000).
    """
    T = camera_poses(level, distance)
    R = np.transpose(T[:, :3, :3], (0, 2, 1))
    out = np.zeros_like(T)
    out[:, :3, :3] = R
    out[:, :3, 3] = -np.einsum("vij,vj->vi", R, T[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def level_indices_in_level2(level: int = 0) -> np.ndarray:
    """(V_level,) int64 index of the nearest level-2 view (by camera direction) for each view.

    Matches the official ``idx_all_level{level}_in_level2.npy``.
    """
    q = view_directions(level)
    ref = view_directions(2)
    return np.argmin(((q[:, None] - ref[None]) ** 2).sum(-1), axis=1).astype(np.int64)
