"""Settings of the scene-level pose stage (``scene.py``) and the verified hypotheses it passes
to the scene interpretation (``interpret.py``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .axis_sweep import AxisSweepConfig
from .builtin import BuiltinPoseConfig, PyramidStage
from .icp import IcpSchedule
from .ppf import PpfConfig
from .ppf_source import PPF_CONFIG
from .silhouette import SilhouetteConfig
from .verify import HypothesisRenders, VerifyConfig

# the template-ICP source only has to land near a pose (the stage refines and verifies it), so a
# lighter pyramid than the builtin estimator's: 6 in-plane turns, 252 -> 16 -> 4 -> 1 hypotheses
SEGMENT_POSE = BuiltinPoseConfig(
    in_plane_steps=6,
    stages=(
        PyramidStage(16, 64, IcpSchedule(iterations=3, start=0.2, end=0.08)),
        PyramidStage(4, 300, IcpSchedule(iterations=5, start=0.08, end=0.03)),
        PyramidStage(1, 600, IcpSchedule(iterations=6, start=0.04, end=0.015)),
    ),
)


@dataclass(frozen=True)
class ScenePoseConfig:
    """Settings of the scene-level pose stage (fractions of the object diameter unless stated)."""

    # hypothesis sources, see ScenePoseEstimator; "silhouette": RGB-only poses of own-label segments
    # without depth (silhouette.py), returned under the display threshold
    sources: tuple[str, ...] = ("ppf", "segments", "silhouette")
    silhouette: SilhouetteConfig = SilhouetteConfig()
    segments_per_object: int = 3  # best ISM detections of each object posed by template ICP
    min_segment_score: float = 0.3  # ... that reach this ISM score
    # ... plus the best detections of other labels that fit its size (1, not 3: PPF covers the others;
    # hard sets AR 0.584 -> 0.597 lmo-like, 0.249 -> 0.247 tless-like, 0.363 -> 0.375 ycbv-like, faster)
    other_segments_per_object: int = 1
    # PPF votes in this many own + fitting other-label segments (None: the ones template ICP poses).
    # Wider than template ICP's: on the hard sets AR 0.504 -> 0.543 (lmo-like), 0.178 -> 0.255 (tless-like),
    # 0.259 -> 0.264 (ycbv-like); 8 + 14 was worse on lmo-like (0.488): more segments, more distractors
    ppf_segments_per_object: int | None = 6
    ppf_other_segments_per_object: int | None = 8
    segments: BuiltinPoseConfig = field(default_factory=lambda: SEGMENT_POSE)
    ppf: PpfConfig = PPF_CONFIG  # the PPF model (built at onboarding) and voting
    # PPF pose clusters verified per object (24 -> 36 with keep_per_object 8 -> 12, once verification
    # drew its crops in one framebuffer: hard sets AR 0.692 -> 0.700 lmo-like, 0.447 -> 0.457 ycbv-like,
    # tless-like equal at 0.522, which verifies lookalike_ppf_hypotheses)
    ppf_hypotheses: int = 36
    # ... from each segment's own clustering, up to this many from each, every segment's best first
    # (None: one clustering of all): a small object's segment is no longer out-voted by large ones
    # (hard sets, with other_segments_per_object=1: AR 0.597 -> 0.609 lmo-like, 0.247 -> 0.273 tless-like
    # against 2 per segment taken round-robin; see README "Hard synthetic sets")
    ppf_per_segment: int | None = 4
    # a reference pairs only with points of its own segment(s), not of the touching ones: hard sets AR
    # 0.609 -> 0.620 lmo-like, 0.273 -> 0.290 tless-like, 0.359 -> 0.400 ycbv-like, and fewer votes to count
    ppf_pairs_within_segment: bool = True
    # None: PPF votes in the segments above. A number: in those own-label ones and in every other
    # segment that fits the object's size, of which only this many best-matching give clusters. For
    # look-alike objects whose ISM labels are near chance (8: hard sets AR 0.289 -> 0.359 tless-like)
    # but worse where the labels are informative (0.610 -> 0.573 lmo-like, 0.413 -> 0.334 ycbv-like)
    ppf_max_segments: int | None = None
    # an object whose ISM label is near chance among look-alikes (matching.ism.label_margins under
    # lookalike_margin: T-LESS-like parts with the hand-crafted descriptor, 0.004-0.014, while LM-O /
    # YCB-V-like objects are 0.09+) has PPF vote in this many other-label segments and verifies this
    # many clusters instead (tless-like AR 0.387 -> 0.483; lmo / ycbv-like objects are not affected)
    lookalike_margin: float = 0.05
    lookalike_ppf_other_segments: int = 24
    lookalike_ppf_hypotheses: int = 40
    # the best poses of an object with a near-symmetry axis (a mug's body) turned about it and verified
    # again (None: off), see axis_sweep.py
    axis_sweep: AxisSweepConfig | None = AxisSweepConfig()
    keep_per_object: int = 12  # distinct hypotheses per object refined after the first check
    distinct_deg: float = 15.0  # ... that differ by this rotation ...
    distinct_trans: float = 0.1  # ... or this translation
    icp_points: int = 400  # observed points per hypothesis for ICP
    icp: IcpSchedule = IcpSchedule(iterations=8, start=0.06, end=0.015)
    icp_band: float = 0.15  # observed points within this depth of the render are used
    verify: VerifyConfig = VerifyConfig()
    # poses whose plain (ranking) confidence is below this are not returned at all; BOP scoring counts
    # the low ones too (0.05 -> 0.02: hard sets AR tless-like 0.516 -> 0.522, the others equal; 0.01 the same)
    keep_threshold: float = 0.02
    # the interpretation takes hypotheses by logit(plain confidence) + this x their turn margin (where
    # known): of a turn and its rival that score alike, the one that explains the pixels where they
    # differ goes first. 2 (was 0): absent_object.py found 137 -> 144 of 262 half-visible instances
    # (after refitting the reported terms), torus 1 -> 0 of 42; hard sets AR 0.700 / 0.522 / 0.454
    # -> 0.692 / 0.534 / 0.449 (lmo / tless / ycbv-like)
    margin_rank_weight: float = 2.0
    max_overlap: float = 0.35  # a pose whose inliers are this much explained already is rejected
    max_instances_per_object: int = 8
    seed: int = 0


@dataclass
class Candidates:
    """Verified hypotheses of one object: R (H,3,3), t (H,3), features (dict of (H,)), confidence
    (H,), renders (the crops they were judged on), source (H,) str, detection (H,) int (-1: none),
    and for poses without depth evidence the crop pixels they explain."""

    object_id: int
    R: np.ndarray
    t: np.ndarray
    features: dict[str, np.ndarray]
    confidence: np.ndarray
    renders: HypothesisRenders
    source: np.ndarray
    detection: np.ndarray
    claims: np.ndarray | None = None  # (H, S, S) crop pixels each pose explains (None: its depth inliers)
