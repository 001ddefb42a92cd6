"""Pipeline configuration, named presets, and settings from the command line or a file.

A preset names one backend per stage (a :class:`~sam6d.stages.StageSpec`: name + options) plus
the settings that glue the stages together. Stage configs live next to their stages; this module
only assembles them. Every setting is reachable by a dotted key (``apply_settings``)::

    detection_threshold=0.5          a PipelineConfig field
    pose=builtin                     a stage's backend
    pose.iterations=20               an option of the stage's config (nested: pose.ppf.voxel=0.01)
    ism.nms_iou=0.25                 a field of the ISM scorer's config (also onboarding.*)
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from .errors import InputError
from .matching.ism import IsmScoreConfig
from .matching.selection import SelectionConfig
from .onboarding.templates import OnboardingConfig
from .stages import REGISTRIES, StageContext, StageSpec, apply_options

STAGES = ("segmenter", "descriptor", "pose", "refiner")


@dataclass(frozen=True)
class PipelineConfig:
    segmenter: StageSpec = StageSpec("builtin")
    descriptor: StageSpec = StageSpec("handcrafted")
    pose: StageSpec = StageSpec("builtin")
    refiner: StageSpec | None = None  # e.g. StageSpec("icp")
    renderer: str = "auto"  # "auto" | "moderngl" | "torch"
    onboarding: OnboardingConfig = field(default_factory=OnboardingConfig)
    # box NMS would drop a whole object in favour of a higher-scoring part of it; the mask-
    # disjointness of sam6d.matching.selection replaces it and keeps such segments as alternatives
    ism: IsmScoreConfig = field(default_factory=lambda: IsmScoreConfig(nms_iou=None))
    detection_threshold: float = 0.2  # ISM score a detection needs to reach the pose stage
    max_instances_per_object: int = 8  # best detections per object sent to the pose stage
    max_overlap: float = 0.3  # a detection mostly inside a better one is not a new instance
    max_alternatives: int = 1  # ... but may be posed as an alternative segment of it
    alternative_ratio: float = 0.8  # if it scores at least this x the better one
    pose_threshold: float = 0.15  # final score (pose x detection) a pose needs to be kept
    duplicate_distance: float = 0.3  # poses of one object closer than this x diameter are merged
    device: str = "cpu"
    weights_dir: str | None = None  # checkpoints of weight-based backends (see sam6d.weights)
    precision: str = "float32"  # autocast dtype of those networks: float32 | bfloat16 | float16

    def __post_init__(self):
        for stage in STAGES:  # a plain name or {"name": ..., option: value} is accepted for a stage
            value = getattr(self, stage)
            if value is not None and not isinstance(value, StageSpec):
                object.__setattr__(self, stage, StageSpec.of(value))

    @property
    def selection(self) -> SelectionConfig:
        """The instance-selection settings (sam6d.matching.selection)."""
        return SelectionConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(SelectionConfig)})

    @property
    def context(self) -> StageContext:
        return StageContext(device=self.device, precision=self.precision, weights_dir=self.weights_dir)


# The hand-crafted descriptor gives even background blobs semantic scores near 0.7 (DINOv2 does
# not), so the official 0.2 detection threshold would send every proposal to the pose stage.
_BUILTIN = PipelineConfig(detection_threshold=0.6)

# The default: scene-level pose stage (PPF + template-ICP hypotheses on the segments each object is
# tried on, render-based verification, calibrated confidence, scene interpretation). Its
# pose_threshold is a probability (sam6d/pose/confidence.py): 0.5 = more likely right than wrong.
_SCENE = replace(_BUILTIN, pose=StageSpec("scene"), pose_threshold=0.5)

PRESETS: dict[str, PipelineConfig] = {
    "builtin": _SCENE,
    "builtin-scene": _SCENE,
    # the previous default: one template-ICP pose per ISM-selected segment, fitness score
    "builtin-segments": _BUILTIN,
    "builtin-refined": replace(_BUILTIN, refiner=StageSpec("icp")),
    # built-in segmentation and matching, then the official SAM-6D pose model (needs its checkpoint)
    "builtin-pem": replace(_BUILTIN, pose=StageSpec("sam6d")),
    # the paper's pipeline: SAM ViT-H or FastSAM-x proposals, DINOv2 ViT-L/14 matching, the PEM
    # (official detection threshold 0.2)
    "sam6d-sam": PipelineConfig(segmenter=StageSpec("sam"), descriptor=StageSpec("dinov2"), pose=StageSpec("sam6d")),
    "sam6d-fastsam": PipelineConfig(
        segmenter=StageSpec("fastsam"), descriptor=StageSpec("dinov2"), pose=StageSpec("sam6d")
    ),
}


def preset(name: str, **overrides) -> PipelineConfig:
    """The named preset, with any field overridden (``preset("builtin", device="cuda")``)."""
    if name not in PRESETS:
        raise InputError(f"unknown preset '{name}'; available presets: {', '.join(sorted(PRESETS))}")
    return replace(PRESETS[name], **overrides)


def _parse(value: Any) -> Any:
    if not isinstance(value, str):
        return value
    try:
        return json.loads(value)
    except ValueError:
        return value


def apply_settings(config: PipelineConfig, settings: dict[str, Any] | list[str]) -> PipelineConfig:
    """``config`` with dotted settings applied (``["pose.iterations=20"]`` or a mapping); stage
    options are checked against the backend's config here, so a typo fails before any work."""
    if isinstance(settings, list):
        pairs = []
        for item in settings:
            key, eq, value = item.partition("=")
            if not eq or not key:
                raise InputError(f"--set expects KEY=VALUE (e.g. pose.iterations=20), got '{item}'")
            pairs.append((key.strip(), value.strip()))
    else:
        pairs = list(settings.items())
    names = [f.name for f in dataclasses.fields(PipelineConfig)]
    for key, value in pairs:
        head, _, rest = key.partition(".")
        if head not in names:
            raise InputError(
                f"unknown setting '{key}'; settings are {', '.join(names)} and STAGE.OPTION (e.g. pose.iterations=20)"
            )
        current = getattr(config, head)
        if head in STAGES:
            if not rest:
                value = _parse(value)
                spec = None if value in (None, "none") else StageSpec.of(value)
            elif current is None:
                raise InputError(f"setting '{key}': no {head} is configured; set {head}=NAME first")
            else:
                spec = current.with_options(**{rest: value})
            stage: Any = check_stage_options(head, spec) if spec is not None else None  # any stage field
            config = replace(config, **{head: stage})
        elif rest:
            config = replace(config, **{head: apply_options(current, {rest: value}, f"setting '{head}'")})
        else:
            config = apply_options(config, {head: value}, "setting")
    return config


def check_stage_options(stage: str, spec: StageSpec) -> StageSpec:
    """``spec`` with its option values converted to the config's types; InputError if it names an
    unknown backend or options its config does not have."""
    backend, _ = REGISTRIES[stage].resolve(spec.name)
    if not spec.options:
        return spec
    if backend.config is None:
        raise InputError(f"{stage} '{spec.name}' takes no options, got {dict(spec.options)}")
    applied = apply_options(backend.config(), spec.options, f"{REGISTRIES[stage].kind} option")

    def read(key: str):
        value = applied
        for part in key.split("."):
            value = getattr(value, part)
        return value

    return StageSpec(spec.name, tuple((k, read(k)) for k, _ in spec.options))


def read_settings(path: str | Path) -> dict[str, Any]:
    """Settings from a JSON or TOML file: {"preset": ..., "detection_threshold": 0.5,
    "pose": {"name": "scene", "keep_per_object": 4}, "ism": {"nms_iou": 0.25}} -> dotted keys."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"config file not found: '{p}'")
    try:
        if p.suffix == ".toml":
            try:
                import tomllib
            except ImportError:  # Python 3.10
                raise InputError(
                    f"reading TOML ('{p}') needs Python 3.11 or later; write the settings as JSON"
                ) from None
            data = tomllib.loads(p.read_text())
        else:
            data = json.loads(p.read_text())
    except Exception as exc:  # noqa: BLE001 - any parse error is the user's file
        raise InputError(f"cannot parse config file '{p}' ({exc}); use JSON or TOML") from exc
    if not isinstance(data, dict):
        raise InputError(f"config file '{p}' must hold a mapping of settings")
    flat: dict[str, Any] = {}

    def walk(prefix: str, d: dict) -> None:
        for k, v in d.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict) and k != "options":
                if "name" in v:
                    flat[key] = v["name"]
                walk(key + ".", {kk: vv for kk, vv in v.items() if kk != "name"})
            else:
                flat[key] = v

    walk("", data)
    return flat
