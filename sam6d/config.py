"""Pipeline configuration and named presets.

A preset names one backend per stage plus the settings that glue them together. Stage configs
live next to their stages; this module only assembles them.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

from .errors import InputError
from .onboarding.templates import OnboardingConfig


@dataclass(frozen=True)
class PipelineConfig:
    segmenter: str = "builtin"
    descriptor: str = "handcrafted"
    pose: str = "builtin"
    refiner: str | None = None            # "icp" or None
    renderer: str = "auto"                 # "auto" | "moderngl" | "torch"
    onboarding: OnboardingConfig = field(default_factory=OnboardingConfig)
    detection_threshold: float = 0.2       # ISM score a detection needs to reach the pose stage
    max_instances_per_object: int = 8      # best detections per object sent to the pose stage
    max_overlap: float = 0.3               # a detection mostly inside a better one is not a new instance
    max_alternatives: int = 1              # ... but may be posed as an alternative segment of it
    alternative_ratio: float = 0.8         # if it scores at least this x the better one
    pose_threshold: float = 0.15           # final score (pose x detection) a pose needs to be kept
    duplicate_distance: float = 0.3        # poses of one object closer than this x diameter are merged
    device: str = "cpu"
    weights_dir: str | None = None         # checkpoints of weight-based backends (see sam6d.weights)
    precision: str = "float32"             # autocast dtype of those networks: float32 | bfloat16 | float16


# The hand-crafted descriptor gives even background blobs semantic scores near 0.7 (DINOv2 does
# not), so the official 0.2 detection threshold would send every proposal to the pose stage.
_BUILTIN = PipelineConfig(detection_threshold=0.6)

# The default: scene-level pose stage (PPF + template-ICP hypotheses on the segments each object is
# tried on, render-based verification, calibrated confidence, scene interpretation). Its
# pose_threshold is a probability (sam6d/pose/confidence.py): 0.5 = more likely right than wrong.
_SCENE = replace(_BUILTIN, pose="scene", pose_threshold=0.5)

PRESETS: dict[str, PipelineConfig] = {
    "builtin": _SCENE,
    "builtin-scene": _SCENE,
    # the previous default: one template-ICP pose per ISM-selected segment, fitness score
    "builtin-segments": _BUILTIN,
    "builtin-refined": replace(_BUILTIN, refiner="icp"),
    # built-in segmentation and matching, then the official SAM-6D pose model (needs its checkpoint)
    "builtin-pem": replace(_BUILTIN, pose="sam6d"),
    # the paper's pipeline: SAM ViT-H or FastSAM-x proposals, DINOv2 ViT-L/14 matching, the PEM
    # (official detection threshold 0.2)
    "sam6d-sam": PipelineConfig(segmenter="sam", descriptor="dinov2", pose="sam6d"),
    "sam6d-fastsam": PipelineConfig(segmenter="fastsam", descriptor="dinov2", pose="sam6d"),
}


def preset(name: str, **overrides) -> PipelineConfig:
    """The named preset, with any field overridden (``preset("builtin", device="cuda")``)."""
    if name not in PRESETS:
        raise InputError(f"unknown preset '{name}'; available presets: {', '.join(sorted(PRESETS))}")
    return replace(PRESETS[name], **overrides)
