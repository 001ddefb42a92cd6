"""Which of two poses of one object explains the observed depth better, judged only on the
pixels where their renders differ.

The verification features are fractions over the whole silhouette, so two turns of a mug whose
handles sit 40 deg apart score alike: the handle is a few per cent of the pixels. Here only the
pixels where the two renders disagree count (one covers and the other does not, or both cover at
depths more than the inlier tolerance apart). On them each pose earns +1 where the observed depth
agrees with its render and -1 where the observed surface lies behind its render (free space it
fills); pixels hidden behind something in front, or without depth, earn nothing. The contest is
the difference of the two sums over the number of disagreeing pixels with depth plus a prior, so a
pose whose distinguishing part is hidden or has no depth gets about 0, not a confident verdict.
"""

from __future__ import annotations

import numpy as np

from .verify import FrameEvidence, HypothesisRenders, VerifyConfig, depth_tolerance


def paste_depth(r: HypothesisRenders, h: int, shape: tuple[int, int]) -> np.ndarray:
    """The rendered depth crop of hypothesis h painted into a full-image (H, W) float32 array
    (0 = not covered)."""
    return r.full_image(h, r.depth[h].astype(np.float32), shape)


def depth_contest(
    ra: HypothesisRenders,
    ha: int,
    rb: HypothesisRenders,
    hb: int,
    frame: FrameEvidence,
    diameter: float,
    config: VerifyConfig = VerifyConfig(),
    prior_px: float = 20.0,
) -> float:
    """In [-2, 2], about +1 for a clear win: how much better pose ``ha`` of ``ra`` explains the
    observed depth than pose ``hb`` of ``rb`` on the full-image pixels where the two renders differ
    (module docstring: a pixel one explains and the other leaves uncovered counts 1, one it
    explains where the other fills free space 2);
    ``prior_px`` disagreeing pixels with no evidence are added to the count."""
    shape = frame.shape
    za, zb = paste_depth(ra, ha, shape), paste_depth(rb, hb, shape)
    ys, xs = np.nonzero((za > 0) | (zb > 0))
    if not len(ys):
        return 0.0
    win = np.s_[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1]
    za, zb, zo = za[win], zb[win], frame.depth[win]
    ma, mb = za > 0, zb > 0
    tol = depth_tolerance(np.maximum(za, zb), diameter, config)
    differ = ((ma ^ mb) | (ma & mb & (np.abs(za - zb) > tol))) & (zo > 0)

    def earned(z: np.ndarray, m: np.ndarray) -> np.ndarray:
        return (m & (np.abs(zo - z) <= tol)).astype(np.float32) - (m & (zo > z + tol)).astype(np.float32)

    gain = (earned(za, ma) - earned(zb, mb))[differ].sum()
    return float(gain / (differ.sum() + prior_px))
