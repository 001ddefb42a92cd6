"""Symmetry transformations of an object from its models_info entry (BOP definition, metres).

A symmetry T = [R_s | t_s] maps the model onto itself: the set {R_s p + t_s} equals the model.
Discrete symmetries are used as given (identity added). A continuous symmetry (rotation about
``axis`` through ``offset``) is discretised into n rotations by 2 pi k / n with
n = ceil(pi / max_disc_step): between neighbouring samples a vertex at distance r <= diameter / 2
from the axis moves along an arc of r 2 pi / n <= max_disc_step x diameter. The result is every
product T_cont o T_disc (continuous sample after discrete symmetry), identity first.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import InputError
from ..geometry.transforms import rotation_about_axis

__all__ = ["symmetry_transforms", "continuous_steps", "split_rt"]


def continuous_steps(max_disc_step: float) -> int:
    """Number of rotations a continuous symmetry is discretised into (n >= pi / max_disc_step)."""
    if not 0 < max_disc_step < 1:
        raise InputError(f"max_disc_step={max_disc_step}; give a fraction of the diameter in (0, 1), e.g. 0.01")
    return int(np.ceil(np.pi / max_disc_step))


def _continuous(sym: dict, n: int) -> list[np.ndarray]:
    axis = np.asarray(sym["axis"], np.float64).reshape(3)
    norm = np.linalg.norm(axis)
    if not norm > 0:
        raise InputError(f"continuous symmetry axis {axis.tolist()} is zero; models_info needs a non-zero axis")
    axis = axis / norm
    offset = np.asarray(sym.get("offset", np.zeros(3)), np.float64).reshape(3)
    out = []
    for k in range(n):
        T = np.eye(4)
        T[:3, :3] = rotation_about_axis(axis, 2.0 * np.pi * k / n)
        T[:3, 3] = offset - T[:3, :3] @ offset  # rotation about the axis through ``offset``
        out.append(T)
    return out


def symmetry_transforms(info: Any, max_disc_step: float = 0.01) -> np.ndarray:
    """(S, 4, 4) float64 symmetry transforms of ``info`` (a BopModelInfo: ``symmetries_discrete``
    list of (4,4) with translation in metres, ``symmetries_continuous`` list of {"axis", "offset" m}),
    identity first."""
    disc = [np.eye(4)]
    for k, T in enumerate(getattr(info, "symmetries_discrete", []) or []):
        T = np.asarray(T, np.float64).reshape(4, 4)
        if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-3):
            raise InputError(
                f"object {getattr(info, 'obj_id', '?')}: symmetries_discrete[{k}] is not a "
                "rotation (R R^T != I); fix models_info.json"
            )
        if not np.allclose(T, np.eye(4), atol=1e-9):
            disc.append(T)
    conts = getattr(info, "symmetries_continuous", []) or []
    if not conts:
        return np.stack(disc)
    n = continuous_steps(max_disc_step)
    cont = [np.eye(4)]
    for sym in conts:  # several continuous symmetries: all compositions
        cont = [C @ Ck for C in _continuous(sym, n) for Ck in cont]
    out = [C @ D for C in cont for D in disc]
    return np.stack(out)


def split_rt(syms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S, 4, 4) -> R (S, 3, 3), t (S, 3) float64."""
    T = np.asarray(syms, np.float64).reshape(-1, 4, 4)
    return T[:, :3, :3], T[:, :3, 3]
