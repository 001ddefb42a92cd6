"""Turns of a pose about the object's near-symmetry axis, as more hypotheses for verification.

A mug seen with its handle half hidden fits the depth almost as well turned 20-40 deg about its
body axis, and ICP does not turn it back: the body gives no torque about the axis. So the best
poses of such an object are turned about that axis in steps and verified again. An object with a
discrete near-symmetry (a box that is almost the same flipped 180 deg about one axis) gets only
those turns. The axis is fitted once at onboarding (``geometry.revolution``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.revolution import RevolutionAxis, fit_revolution_axis
from ..types import ObjectTemplates

AXIS_KEY = "revolution_axis"


@dataclass(frozen=True)
class AxisSweepConfig:
    """Which objects are swept and how (invariance: the fraction of the surface a turn keeps)."""

    # every measured turn keeps this much: a body of revolution, swept all round (mugs 0.88-0.94, a
    # cylinder part with a flange 0.91; other objects of the hard sets keep at most 0.72 after 30 deg)
    full_turn_min: float = 0.8
    step_deg: float = 20.0  # the all-round sweep's step
    near_turn_min: float = 0.8  # otherwise each turn that keeps this much is tried (and its inverse) ...
    exact_turn: float = 0.99  # ... unless it keeps this much: a true symmetry, the same pose either way
    bases: int = 3  # the best distinct poses of the object that are turned
    keep: int = 2  # the best turned poses of each base that are refined and kept
    fine_deg: float = 7.0  # ... each after trying it this much either side
    # turns of one pose are ranked by this verification feature ("": by confidence). The depth
    # agreement alone peaks more sharply at the true turn of a mug in view, but ranking by it was
    # worse on the lmo-like set (AR 0.664 against 0.683)
    rank_by: str = ""
    fine_rank_by: str = "agree"  # ... and a turn against its fine turns by this one
    # a pose's turn margin: how much better it explains the depth than the best-scoring turn of its
    # base at least this far from it, on the pixels where the two differ (contest.py; about 0 when
    # the handle is hidden). Against the logit gap of the two confidences it was: AUC 0.79 -> 0.89
    # for telling correct accepted poses from wrong ones (129 poses of absent_object.py's scenes)
    margin_sep_deg: float = 40.0


def prepare_axis(templates: ObjectTemplates) -> RevolutionAxis:
    """The object's near-symmetry axis, fitted once and stored in ``templates.extras``."""
    if AXIS_KEY in templates.extras:
        e = templates.extras[AXIS_KEY]
        return RevolutionAxis(
            np.asarray(e["point"], np.float64),
            np.asarray(e["direction"], np.float64),
            tuple(float(a) for a in np.asarray(e["angles_deg"])),
            np.asarray(e["invariance"], np.float64),
        )
    obj = templates.object
    axis = fit_revolution_axis(obj.vertices, obj.faces, obj.diameter)
    templates.extras[AXIS_KEY] = {
        "point": axis.point,
        "direction": axis.direction,
        "angles_deg": np.asarray(axis.angles_deg),
        "invariance": axis.invariance,
    }
    return axis


def sweep_angles(axis: RevolutionAxis, config: AxisSweepConfig = AxisSweepConfig()) -> np.ndarray:
    """(A,) turns (rad) worth trying for this object, none when it has no near-symmetry."""
    inv = axis.invariance
    if inv.min() >= config.exact_turn:
        return np.zeros(0)
    if inv.min() >= config.full_turn_min:
        deg = np.arange(config.step_deg, 360.0 - 1e-6, config.step_deg)
        return np.radians(deg)
    near = [a for a, v in zip(axis.angles_deg, inv) if config.near_turn_min <= v < config.exact_turn]
    turns = sorted(set(near) | {360.0 - a for a in near if a < 180.0})
    return np.radians(np.asarray(turns, np.float64))


def turned_poses(
    R: np.ndarray, t: np.ndarray, axis: RevolutionAxis, angles: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Every pose (R (B,3,3), t (B,3) m, model -> camera) turned by every angle about the object's
    axis: (B*A, 3, 3), (B*A, 3), base-major."""
    turns = [axis.turn(a) for a in angles]
    Rt = np.stack([q for q, _ in turns])  # (A, 3, 3)
    tt = np.stack([s for _, s in turns])  # (A, 3)
    R_out = np.einsum("bij,ajk->baik", R, Rt).reshape(-1, 3, 3)
    t_out = (np.einsum("bij,aj->bai", R, tt) + t[:, None, :]).reshape(-1, 3)
    return R_out, t_out


def strongest_alternatives(
    angle: np.ndarray, alt_conf: np.ndarray, alt_angles: np.ndarray, sep_deg: float
) -> np.ndarray:
    """(P,) index into ``alt_angles`` of the best-scoring alternative at least ``sep_deg`` from
    each pose's turn (its rival in the turn margin, contest.py); -1 when none is that far.

    angle (P,) rad, the poses' turns of their base; alt_conf (P, A) the confidences of the same
    base at turns ``alt_angles`` (A,) rad (0: the base itself)."""
    gap = np.abs((angle[:, None] - alt_angles[None, :] + np.pi) % (2 * np.pi) - np.pi)
    far = gap >= np.radians(sep_deg) - 1e-9
    score = np.where(far, alt_conf, -np.inf)
    return np.where(far.any(1), np.argmax(score, 1), -1)
