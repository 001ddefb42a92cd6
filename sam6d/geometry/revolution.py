"""Near-rotational symmetry of a mesh: the axis of the surface of revolution most of it lies on.

A mug's body is a surface of revolution that its handle breaks. Poses of such an object that
differ by a turn about that axis fit most of the depth equally well, so the pose stage tries
those turns explicitly (``pose/axis_sweep.py``). The axis is the line that the surface normals
meet: on a surface of revolution every normal line crosses the axis, i.e. for a point p with
normal n and an axis of direction a and moment m = c x a (c any point on it),
a . (p x n) + n . m = 0, which is linear in (a, m) (Pottmann & Randrup 1998). A trimmed
least-squares fit keeps the body and drops the handle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mesh_ops import sample_surface
from .transforms import rotation_about_axis


@dataclass(frozen=True)
class RevolutionAxis:
    """An object-frame axis (``point``, m, and unit ``direction``) and ``invariance``: for each turn
    in ``angles_deg``, the fraction of the surface that lands back on the surface after it."""

    point: np.ndarray  # (3,) m, the point of the axis nearest to the samples' centroid
    direction: np.ndarray  # (3,) unit
    angles_deg: tuple[float, ...]
    invariance: np.ndarray  # (len(angles_deg),) in [0, 1]

    def turn(self, angle_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """(R (3,3), t (3,) m) of the object-frame rigid motion turning by ``angle_rad`` about the axis."""
        R = rotation_about_axis(self.direction, angle_rad)
        return R, self.point - R @ self.point


def _fit_axis(p: np.ndarray, n: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted least-squares axis (direction a, moment m) of points ``p`` with normals ``n``, and
    the per-point residuals |a . (p x n) + n . m|."""
    pxn = np.cross(p, n)
    W = w[:, None]
    A = (pxn * W).T @ pxn
    B = (pxn * W).T @ n
    C = (n * W).T @ n + 1e-9 * np.eye(3)
    # min over m for fixed a: m = -C^-1 B^T a, leaving a^T (A - B C^-1 B^T) a over unit a
    S = A - B @ np.linalg.solve(C, B.T)
    a = np.linalg.eigh(S)[1][:, 0]
    m = -np.linalg.solve(C, B.T @ a)
    return a, m, np.abs(pxn @ a + n @ m)


def fit_revolution_axis(
    vertices: np.ndarray,
    faces: np.ndarray,
    diameter: float,
    samples: int = 2000,
    keep: float = 0.7,
    iterations: int = 6,
    tolerance: float = 0.02,
    angles_deg: tuple[float, ...] = (30.0, 60.0, 90.0, 120.0, 150.0, 180.0),
    seed: int = 0,
) -> RevolutionAxis:
    """The axis about which the largest part of the surface is a surface of revolution.

    Fits the axis on the ``keep`` fraction of surface samples that agree with it best (refitted
    ``iterations`` times), polishes it on the invariance, then measures ``invariance``: the
    fraction of samples within ``tolerance`` x diameter of the surface (point to plane) after each
    turn. A plane or a sphere has no single axis; the fit then returns one of many, and the
    invariance says how much it means. About 1 s per object on 2 cores (done at onboarding)."""
    from scipy.optimize import minimize
    from scipy.spatial import cKDTree

    pts, nrm = sample_surface(vertices, faces, samples, seed=seed)
    centre = pts.mean(0)
    p = (pts - centre) / diameter  # conditioning: unit scale about the centroid
    w = np.ones(len(p))
    for _ in range(iterations):
        a, m, res = _fit_axis(p, nrm, w)
        w = (res <= np.quantile(res, keep)).astype(np.float64)
    a = a / np.linalg.norm(a)
    c = np.cross(a, m)  # the axis point nearest the centroid (m = c x a, c . a = 0), unit scale
    # the turned samples are compared with a denser sampling of the surface, point to plane, so the
    # measure does not depend on how far apart the samples are
    ref, ref_n = sample_surface(vertices, faces, 4 * samples, seed=seed + 1)
    ref = (ref - centre) / diameter
    tree = cKDTree(ref)
    tol = tolerance
    e1 = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)

    def axis_of(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = a + x[2] * e1 + x[3] * e2
        return c + x[0] * e1 + x[1] * e2, d / np.linalg.norm(d)

    def invariance(point: np.ndarray, direction: np.ndarray, angles, soft: bool) -> np.ndarray:
        out = []
        for ang in angles:
            R = rotation_about_axis(direction, np.radians(ang))
            moved = (p - point) @ R.T + point
            gap, j = tree.query(moved)
            off = np.abs(np.einsum("ij,ij->i", moved - ref[j], ref_n[j]))
            dist = np.where(gap <= 3 * tol, off, np.inf)
            out.append(np.exp(-((dist / tol) ** 2)).mean() if soft else (dist <= tol).mean())
        return np.array(out)

    # the algebraic fit lands near the axis; polish it on what matters, how much of the surface a turn keeps
    best = minimize(
        lambda x: -invariance(*axis_of(x), (60.0, 120.0, 180.0), True).mean(),
        np.zeros(4),
        method="Nelder-Mead",
        options={"initial_simplex": np.vstack([np.zeros(4), 0.02 * np.eye(4)]), "xatol": 1e-4, "maxfev": 300},
    )
    point, direction = axis_of(best.x)
    inv = invariance(point, direction, angles_deg, False)
    return RevolutionAxis(centre + diameter * point, direction, tuple(angles_deg), inv)
