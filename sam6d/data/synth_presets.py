"""Named ``sam6d synth`` presets that look like real BOP test sets, each with its own object set.

    cfg, objects = synth_preset("lmo-like"), preset_objects("lmo-like")
    synthesize(objects, "out/lmo-like", dataclasses.replace(cfg, n_scenes=4))

``lmo-like``    LM-O: 7 household objects on a cluttered table, heavy mutual occlusion, real-mesh
                clutter, a wall behind, Kinect v1 depth at 0.65-1.15 m.
``tless-like``  T-LESS: uniformly grey/white industrial-like parts, two instances of each in a dense
                pile, untextured clutter, Primesense depth at 0.55-0.9 m.
``ycbv-like``   YCB-V: household objects, dark and glossy surfaces with missing depth, small in the
                image (0.75-1.35 m), piles cut by the image border, textured clutter at the border.
``dense-pile``  the LM-O objects twice each in a tight heap: many instances 10-60 % visible.

Targets are asymmetric in shape (the BOP files written here carry no symmetry annotations);
symmetric shapes (lego brick, ball, cube, jenga block) appear only as distractors.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import cast

from ..errors import InputError
from ..types import ObjectModel
from . import assets, procedural
from .sensor_noise import KINECT_V1, PRIMESENSE
from .synth import SynthConfig

__all__ = ["SynthPreset", "SYNTH_PRESETS", "synth_preset", "preset_objects"]


@dataclass(frozen=True)
class SynthPreset:
    """A scene generator setting and the target objects it is made for."""

    name: str
    stresses: str  # one line: what makes it hard
    config: SynthConfig  # n_scenes / images_per_scene are meant to be replaced
    objects: Callable[[], list[ObjectModel]]  # the target set (ids 1..N), deterministic


def _target(
    name: str,
    object_id: int,
    seed: int,
    colour: tuple[int, int, int] | None = None,
    label: str | None = None,
    variation: float = 0.18,
) -> ObjectModel:
    """A pybullet_data mesh as a vertex-coloured target: its texture, or ``colour`` with a tone
    pattern of +-``variation`` (0: uniform)."""
    return assets.as_target(
        assets.load_asset(name, object_id, label=label), seed=seed, colour=colour, variation=variation
    )


def _part_plate(object_id: int, colour: tuple[int, int, int]) -> ObjectModel:
    """An industrial-like plate 9 x 6 x 1.5 cm with an off-centre boss and an end block."""
    import trimesh

    plate = trimesh.creation.box(extents=[0.09, 0.06, 0.015])
    boss = trimesh.creation.cylinder(radius=0.012, height=0.025, sections=32)
    boss.apply_translation([-0.02, 0.012, 0.02])
    block = trimesh.creation.box(extents=[0.018, 0.06, 0.03])
    block.apply_translation([0.036, 0.0, 0.0225])
    mesh = cast("trimesh.Trimesh", trimesh.util.concatenate([plate, boss, block]))  # stub: Geometry
    return assets.as_target(
        ObjectModel(mesh.vertices, mesh.faces, object_id=object_id, label="part_plate", n_points=16),
        colour=colour,
        variation=0.0,
    )


def _part_cylinder(object_id: int, colour: tuple[int, int, int]) -> ObjectModel:
    """An industrial-like 8 cm cylinder (r 2.2 cm) with a side tab and a collar near one end."""
    import trimesh

    body = trimesh.creation.cylinder(radius=0.022, height=0.08, sections=40)
    collar = trimesh.creation.cylinder(radius=0.03, height=0.012, sections=40)
    collar.apply_translation([0, 0, 0.025])
    tab = trimesh.creation.box(extents=[0.03, 0.01, 0.03])
    tab.apply_translation([0.035, 0.0, -0.02])
    mesh = cast("trimesh.Trimesh", trimesh.util.concatenate([body, collar, tab]))  # stub: Geometry
    return assets.as_target(
        ObjectModel(mesh.vertices, mesh.faces, object_id=object_id, label="part_cylinder", n_points=16),
        colour=colour,
        variation=0.0,
    )


def lmo_objects() -> list[ObjectModel]:
    """7 targets: the three procedural objects, duck (textured), mug, teddy, and a grey bunny."""
    return [
        procedural.toolbox(1),
        procedural.mug(2),
        procedural.bracket(3),
        _target("duck", 4, seed=4),
        _target("mug", 5, seed=5, colour=(60, 110, 200), label="pb_mug"),
        _target("teddy", 6, seed=6, colour=(150, 100, 60)),
        _target("bunny", 7, seed=7, colour=(200, 200, 200), variation=0.0),
    ]


def tless_objects() -> list[ObjectModel]:
    """5 uniformly coloured targets (grey/white plastic): toolbox and bracket shapes, a plate, a
    cylinder part, the mug."""
    return [
        assets.low_texture(procedural.toolbox(1), 175),
        assets.low_texture(procedural.bracket(2), 210, (1, 1, 0.97)),
        _part_plate(3, (160, 160, 163)),
        _part_cylinder(4, (195, 191, 185)),
        _target("mug", 5, seed=5, colour=(181, 185, 185), label="pb_mug", variation=0.0),
    ]


def ycbv_objects() -> list[ObjectModel]:
    """6 household targets: toolbox, glossy mug, duck, a near-black bracket, a glossy blue mug and
    a dark brown teddy."""
    return [
        procedural.toolbox(1),
        procedural.mug(2),
        _target("duck", 3, seed=3),
        assets.darkened(procedural.bracket(4), 0.14),
        _target("mug", 5, seed=5, colour=(40, 60, 150), label="pb_mug"),
        _target("teddy", 6, seed=6, colour=(70, 45, 30)),
    ]


_LMO = SynthConfig(
    n_scenes=4,
    images_per_scene=2,
    n_distractors=2,
    mesh_distractors=5,
    instances_per_object=1,
    elevation_deg=(15.0, 50.0),
    azimuth_deg=(215.0, 325.0),
    distance_m=(0.65, 1.15),
    aim_jitter=0.25,
    drop_radius_m=0.1,
    corral_radius_m=0.1,
    distractor_spread_m=0.22,
    table=("wood", "fabric", "paper"),
    wall_distance_m=0.5,
    ambient=(0.25, 0.55),
    sensor=KINECT_V1,
)

SYNTH_PRESETS: dict[str, SynthPreset] = {
    "lmo-like": SynthPreset(
        "lmo-like",
        "cluttered table, heavy occlusion, real-mesh clutter, Kinect v1 depth at 0.65-1.15 m",
        _LMO,
        lmo_objects,
    ),
    "tless-like": SynthPreset(
        "tless-like",
        "textureless grey parts, 2 instances each in a dense pile, untextured clutter",
        replace(
            _LMO,
            instances_per_object=2,
            n_distractors=0,
            mesh_distractors=4,
            untextured_distractors=True,
            distractor_assets=("lego", "cube", "jenga", "domino", "blob"),
            elevation_deg=(15.0, 55.0),
            distance_m=(0.55, 0.9),
            drop_radius_m=0.07,
            corral_radius_m=0.08,
            distractor_spread_m=0.15,
            table=("paper", "fabric"),
            sensor=PRIMESENSE,
        ),
        tless_objects,
    ),
    "ycbv-like": SynthPreset(
        "ycbv-like",
        "dark and glossy objects with missing depth, small (0.75-1.35 m), cut by the border",
        replace(
            _LMO,
            mesh_distractors=4,
            n_distractors=1,
            elevation_deg=(20.0, 55.0),
            distance_m=(0.75, 1.35),
            aim_jitter=0.8,
            distractor_spread_m=0.3,
            specular_ids=(2, 5),
            ambient=(0.2, 0.5),
            sensor=replace(PRIMESENSE, dark_lo=14.0, dark_hi=36.0),
        ),
        ycbv_objects,
    ),
    "dense-pile": SynthPreset(
        "dense-pile",
        "the LM-O objects twice each in a tight heap, many instances 10-60 % visible",
        replace(
            _LMO,
            instances_per_object=2,
            n_distractors=0,
            mesh_distractors=2,
            drop_radius_m=0.1,
            corral_radius_m=0.11,
            distractor_spread_m=0.12,
            distance_m=(0.55, 0.9),
            elevation_deg=(35.0, 75.0),
        ),
        lmo_objects,
    ),
}


def synth_preset(name: str, **overrides) -> SynthConfig:
    """The named preset's SynthConfig, with any field overridden (``synth_preset("lmo-like", seed=3)``)."""
    if name not in SYNTH_PRESETS:
        raise InputError(f"unknown synth preset {name!r}; available: {', '.join(SYNTH_PRESETS)}")
    return replace(SYNTH_PRESETS[name].config, **overrides)


def preset_objects(name: str) -> list[ObjectModel]:
    """The named preset's target objects (ids 1..N, deterministic)."""
    if name not in SYNTH_PRESETS:
        raise InputError(f"unknown synth preset {name!r}; available: {', '.join(SYNTH_PRESETS)}")
    return SYNTH_PRESETS[name].objects()
