"""Checks of a pipeline run's inputs taken together (depth scale against the meshes, the templates
list, object ids), with messages that say how to fix the input. The invariants of single images,
intrinsics and meshes are in ``sam6d.checks``.
"""

from __future__ import annotations

import numpy as np

from ..checks import SENSOR_RANGE_M, check_mesh_units
from ..errors import InputError

__all__ = ["check_depth_scale", "check_run_inputs", "check_pipeline_inputs"]


def check_depth_scale(observation, objects) -> None:
    """Warn when the depth scale looks wrong by a power of ten: the scene's median depth is outside
    `SENSOR_RANGE_M` and an object would span an implausible number of pixels there (more than 1.5x
    the image, or under 2 % of it). Says by what to multiply depth_scale."""
    import warnings

    depth, K = observation.depth, observation.K
    valid = depth[depth > 0]
    if valid.size == 0:
        return
    z = float(np.median(valid))
    lo, hi = SENSOR_RANGE_M
    if lo <= z <= hi:
        return
    size = max(depth.shape)
    for obj in objects:
        span = float(K[0, 0]) * float(obj.diameter) / z  # pixels the object covers at depth z
        if span > 1.5 * size or span < 0.02 * size:
            factor = 10.0 ** round(np.log10(span / (0.2 * size)))
            how = "too large" if factor < 1 else "too small"
            warnings.warn(
                f"depth looks {max(factor, 1 / factor):g}x {how}: the median depth is {z:.3g} m (typical sensors "
                f"{lo:g}-{hi:g} m) and '{getattr(obj, 'label', 'object')}' ({obj.diameter * 1000:.0f} mm) would "
                f"span {span:.0f} px of the {size} px image; check the depth scale (multiply depth_scale by "
                f"{factor:g})",
                UserWarning,
                stacklevel=3,
            )
            return


def check_run_inputs(observation, templates) -> None:
    """Entry checks of ``SAM6D.run``: an Observation and a non-empty list of onboarded ObjectTemplates
    (InputError saying what to pass otherwise), then the depth-scale sanity warning."""
    from ..types import ObjectModel, ObjectTemplates, Observation

    if observation is None:
        raise InputError(
            "observation is None; pass an Observation, e.g. Observation.from_files(rgb, depth, "
            "camera) or Observation(rgb, depth, K)"
        )
    if not isinstance(observation, Observation):
        raise InputError(
            f"observation is a {type(observation).__name__}, not an Observation; build one with "
            "Observation(rgb, depth, K) or Observation.from_files(rgb, depth, camera)"
        )
    if isinstance(templates, ObjectTemplates):
        raise InputError("templates is one ObjectTemplates, not a list; pass [templates]")
    if isinstance(templates, ObjectModel):
        raise InputError("templates is an ObjectModel; onboard it first: model.run(obs, [model.onboard(obj)])")
    if templates is None or not isinstance(templates, (list, tuple)):
        raise InputError(
            f"templates is a {type(templates).__name__}; pass a list of ObjectTemplates, one "
            "per object, from model.onboard(obj)"
        )
    if not templates:
        raise InputError("no object templates given; onboard at least one object with model.onboard(mesh)")
    for i, t in enumerate(templates):
        if isinstance(t, ObjectModel):
            raise InputError(
                f"templates[{i}] is an ObjectModel, not onboarded templates; pass "
                "[model.onboard(obj) for obj in objects]"
            )
        if not isinstance(t, ObjectTemplates):
            raise InputError(f"templates[{i}] is a {type(t).__name__}; pass ObjectTemplates from model.onboard(obj)")
    check_depth_scale(observation, [t.object for t in templates])


def check_pipeline_inputs(observation, templates) -> dict:
    """All entry checks of ``SAM6D.run`` (``check_run_inputs``, one object id per object, mesh units
    against the observed depth) -> {object_id: ObjectTemplates}."""
    check_run_inputs(observation, templates)
    by_id = {t.object_id: t for t in templates}
    if len(by_id) != len(templates):
        raise InputError("two onboarded objects share an object_id; give each object its own object_id")
    median = float(np.median(observation.depth[observation.depth > 0]))
    for t in templates:
        check_mesh_units(t.object, median)
    return by_id
