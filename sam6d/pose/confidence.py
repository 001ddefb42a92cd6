"""Calibrated pose confidence: P(pose correct | verification features), a logistic model.

"Correct" means the BOP MSSD error is below 0.1 x the object diameter (symmetry-aware). The
coefficients below were fitted by ``benchmarks/calibrate_confidence.py`` on the verified pose
hypotheses of the hard synthetic presets (``sam6d synth --preset ...``; held-out scenes give the
reliability table printed by that script and by ``benchmarks/accuracy.py``). Refit them whenever
the verification features or the hypothesis sources change.

The confidence a pose is *reported* with (``reported``) adds two terms to that logit, after the
scene interpretation chose it by the plain one. A hypothesis source may carry an offset of its own
(``source_offsets``): a source that keeps the best of many tries (the turns about a near-symmetry
axis keep 2 of 18 or more per pose) scores higher than its share of correct poses (the winner's
curse). And a pose of an object with a near-symmetry axis whose turn margin is known (how much
better it explains the depth than the best-scoring turn of its base 40 deg or more away, on the
pixels where the two renders differ: ``contest.depth_contest``, about +1 for a clear win) gets
``margin_offset + margin_weight x margin`` (margin clipped to +-``MARGIN_CLIP``): a mug pose whose
handle is hidden is no surer than its turns. Ranking by them in the interpretation as well
lost more correct poses than wrong ones (measured, see the README).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FEATURES = (
    "agree",
    "inlier",
    "support",
    "violation",
    "occluded",
    "missing",
    "visible",
    "edge_depth",
    "edge_colour",
    "colour",
    "residual",
    "log_inlier_px",
    "occlusion_smooth",
)


MARGIN_CLIP = 3.0  # turn margins (logit) beyond this say no more


def logit(p: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """log(p / (1 - p)) of probabilities clipped to [eps, 1 - eps] (float64)."""
    c = np.clip(np.asarray(p, np.float64), eps, 1 - eps)
    return np.log(c / (1 - c))


@dataclass(frozen=True)
class ConfidenceModel:
    """logit = bias + sum_k weight_k x (feature_k - mean_k) / scale_k; ``reported`` adds the source
    and turn-margin terms."""

    weights: tuple[float, ...]
    bias: float
    mean: tuple[float, ...]
    scale: tuple[float, ...]
    features: tuple[str, ...] = FEATURES
    source: str = "hand-set"
    source_offsets: tuple[tuple[str, float], ...] = ()  # (hypothesis source, logit offset); others 0
    margin_offset: float = 0.0  # logit terms of a pose with a known turn margin
    margin_weight: float = 0.0

    def __call__(self, feats: dict[str, np.ndarray]) -> np.ndarray:
        """Probabilities (H,) from a dict of (H,) feature arrays (no source offset: the ranking)."""
        X = feature_matrix(feats, self.features)
        z = (X - np.asarray(self.mean)) / np.asarray(self.scale)
        return 1.0 / (1.0 + np.exp(-(z @ np.asarray(self.weights) + self.bias)))

    def report_shift(self, sources: np.ndarray | str, margins: np.ndarray | None, n: int) -> np.ndarray:
        """(n,) logit the reported confidence adds: the sources' offsets ((n,) names or one for all)
        and the turn-margin term where ``margins`` (n,) is not NaN (None: no margins)."""
        shift = np.zeros(n)
        if self.source_offsets:
            table = dict(self.source_offsets)
            names = np.broadcast_to(np.asarray(sources, dtype=str), (n,))
            shift += np.array([table.get(str(s), 0.0) for s in names], np.float64)
        if margins is not None and (self.margin_offset or self.margin_weight):
            m = np.asarray(margins, np.float64)
            known = ~np.isnan(m)
            shift[known] += self.margin_offset + self.margin_weight * np.clip(m[known], -MARGIN_CLIP, MARGIN_CLIP)
        return shift

    def reported(
        self, confidence: np.ndarray, sources: np.ndarray | str, margins: np.ndarray | None = None
    ) -> np.ndarray:
        """(H,) the confidence poses are reported with: ``confidence`` (H,) from ``__call__`` with
        ``report_shift`` added to its logit."""
        conf = np.asarray(confidence, np.float64).ravel()
        if conf.size == 0:
            return conf.copy()
        return 1.0 / (1.0 + np.exp(-(logit(conf, 1e-12) + self.report_shift(sources, margins, len(conf)))))

    def to_dict(self) -> dict:
        return {
            "weights": list(self.weights),
            "bias": self.bias,
            "mean": list(self.mean),
            "scale": list(self.scale),
            "features": list(self.features),
            "source": self.source,
            "source_offsets": dict(self.source_offsets),
            "margin_offset": self.margin_offset,
            "margin_weight": self.margin_weight,
        }


def feature_matrix(feats: dict[str, np.ndarray], names: tuple[str, ...] = FEATURES) -> np.ndarray:
    """(H, F) float64 matrix of the named features."""
    return np.stack([np.asarray(feats[n], np.float64) for n in names], 1)


def fit_confidence(
    X: np.ndarray,
    y: np.ndarray,
    names: tuple[str, ...] = FEATURES,
    l2: float = 1e-2,
    iterations: int = 50,
    source: str = "",
) -> ConfidenceModel:
    """Logistic regression by Newton's method (IRLS) with an L2 penalty on standardised features."""
    X = np.asarray(X, np.float64)
    y = np.asarray(y, np.float64)
    mean, scale = X.mean(0), X.std(0) + 1e-6
    Z = np.concatenate([(X - mean) / scale, np.ones((len(X), 1))], 1)
    w = np.zeros(Z.shape[1])
    reg = np.full(Z.shape[1], l2 * len(X))
    reg[-1] = 0.0
    for _ in range(iterations):
        p = 1 / (1 + np.exp(-(Z @ w)))
        g = Z.T @ (p - y) + reg * w
        Hm = (Z * (p * (1 - p))[:, None]).T @ Z + np.diag(reg) + 1e-9 * np.eye(len(w))
        step = np.linalg.solve(Hm, g)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return ConfidenceModel(
        tuple(float(v) for v in w[:-1]),
        float(w[-1]),
        tuple(float(v) for v in mean),
        tuple(float(v) for v in scale),
        tuple(names),
        source,
    )


def reliability_table(conf: np.ndarray, correct: np.ndarray, bins: int = 10) -> list[dict]:
    """Per confidence bin: count, mean confidence, observed accuracy, |gap|."""
    conf, correct = np.asarray(conf, np.float64), np.asarray(correct, bool)
    edges = np.linspace(0, 1, bins + 1)
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (conf >= lo) & ((conf < hi) | (hi == 1.0) & (conf <= hi))
        n = int(sel.sum())
        if n == 0:
            continue
        mc, acc = float(conf[sel].mean()), float(correct[sel].mean())
        rows.append({"bin": f"{lo:.1f}-{hi:.1f}", "n": n, "confidence": mc, "accuracy": acc, "gap": abs(mc - acc)})
    return rows


def load_confidence(path: str | Path) -> ConfidenceModel:
    """A model written by ``ConfidenceModel.to_dict`` (JSON)."""
    d = json.loads(Path(path).read_text())
    return ConfidenceModel(
        tuple(d["weights"]),
        float(d["bias"]),
        tuple(d["mean"]),
        tuple(d["scale"]),
        tuple(d["features"]),
        str(d.get("source", "")),
        tuple((str(k), float(v)) for k, v in d.get("source_offsets", {}).items()),
        float(d.get("margin_offset", 0.0)),
        float(d.get("margin_weight", 0.0)),
    )


_DEFAULT_PATH = Path(__file__).with_name("confidence_default.json")
# the package default: fitted by benchmarks/calibrate_confidence.py --write (see the module docstring)
DEFAULT_CONFIDENCE = load_confidence(_DEFAULT_PATH)
