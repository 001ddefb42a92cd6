"""Point-pair-feature (PPF) pose hypotheses: Drost et al. 2010 voting with the neighbour-bin lookup
of Vidal et al. 2018 and the vote de-duplication of Hinterstoisser et al. 2016.

A pair of oriented points (p1, n1), (p2, n2) with d = p2 - p1 has the feature
F = (|d|, angle(n1, d), angle(n2, d), angle(n1, n2)), quantised to a small integer key. Each point
has a frame ``G`` (rows: n, u, v) with ``G @ n = x``; the pair's alpha is the angle of ``G @ d``
about the x axis, measured from +y. A scene pair (s1, s2) matching a model pair (m1, m2) gives
the pose ``R = G_s1^T Rx(alpha_s - alpha_m) G_m1``, ``t = s1 - R m1`` (object -> camera, metres).
Each scene reference point votes in an accumulator over (model reference point, alpha bin);
its peaks become poses, which are clustered.

Speed: the cost is (scene pairs) x (model pairs per key). With a detection mask as both
``ref_mask`` and ``pair_mask`` a 0.1-0.2 m object takes ~0.05-0.4 s on 2 CPU cores; the whole
unmasked scene of a table top takes seconds (the table's coplanar pairs hit the largest keys;
``skip_flat`` drops those keys and makes it ~4x cheaper).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
from scipy.spatial.transform import Rotation

from .ppf_accumulate import group_bits, peak_poses, vote_peaks
from .scene_cloud import voxel_downsample

__all__ = ["PpfConfig", "PpfModel", "pair_features", "point_frames", "pair_alpha", "ppf_hypotheses"]


@dataclass(frozen=True)
class PpfConfig:
    """Settings of the PPF model (the first four) and of the voting."""

    sampling: float = 0.05  # model and scene sampling step, also the distance bin (fraction of diameter)
    angle_step_deg: float = 12.0  # quantisation step of the three feature angles (deg)
    alpha_bins: int = 30  # bins of the rotation about the aligned normal (over 360 deg)
    split_deg: float = 30.0  # voxel subsampling keeps another point when normals differ more (deg)
    neighbour_band: float = 0.25  # model pairs within this fraction of a bin edge also go in the neighbour bin
    ref_stride: int = 5  # one scene reference point in ref_stride (when no ref_mask is given)
    mask_ref_stride: int = 2  # one in mask_ref_stride of the ref_mask points is a reference
    min_votes: int = 3  # a peak needs at least this many votes
    peaks_per_ref: int = 2  # accumulator peaks kept per scene reference point
    cluster_rot_deg: float = 15.0  # poses closer than this in rotation (deg) ...
    cluster_trans: float = 0.1  # ... and this in translation (fraction of diameter) share a cluster
    max_hypotheses: int = 64  # clusters returned, best first
    max_model_points: int = 2000  # model points kept after subsampling (random subset beyond)
    skip_flat: bool = False  # drop the coplanar-pair keys (the table's; fast whole-scene voting)
    max_key_fraction: float = 0.2  # drop feature keys voting for more than this fraction of the
    # accumulator (the flat-on-flat pairs of planar faces: costly, uninformative)
    max_cells: int = 2_000_000  # accumulator cells processed at once (memory bound)
    seed: int = 0  # reference-point and model-subset sampling


def point_frames(normals: np.ndarray) -> np.ndarray:
    """Unit normals (N, 3) -> rotations (N, 3, 3) with rows (n, u, v): ``G @ n = (1, 0, 0)``."""
    n = np.asarray(normals, np.float32)
    helper = np.where(np.abs(n[:, 2:3]) < 0.9, np.array([0, 0, 1], np.float32), np.array([0, 1, 0], np.float32))
    u = np.cross(n, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return np.stack([n, u, np.cross(n, u)], 1).astype(np.float32)


def pair_features(p1: np.ndarray, n1: np.ndarray, p2: np.ndarray, n2: np.ndarray) -> np.ndarray:
    """Oriented point pairs (N, 3) each -> features (N, 4): distance m and three angles in [0, pi]."""
    d = p2 - p1
    dist = np.sqrt((d * d).sum(1))
    dn = d / np.maximum(dist, 1e-12)[:, None]

    def ang(a, b):
        return np.arccos(np.clip((a * b).sum(1), -1.0, 1.0))

    return np.stack([dist, ang(n1, dn), ang(n2, dn), ang(n1, n2)], 1).astype(np.float32)


def pair_alpha(G1: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """Alpha (N,) rad in [-pi, pi]: angle of ``G1 @ (p2 - p1)`` about x from +y; G1 (N, 3, 3)."""
    d = p2 - p1
    return np.arctan2((G1[:, 2] * d).sum(1), (G1[:, 1] * d).sum(1))


def _unique(x: np.ndarray) -> np.ndarray:
    """Sorted distinct values of a 1-D integer array (a sort; faster than hashing for large arrays)."""
    x = np.sort(x)
    return x[np.concatenate([[True], x[1:] != x[:-1]])] if len(x) else x


def _rot_x(theta: np.ndarray) -> np.ndarray:
    """Angles (N,) rad -> rotations (N, 3, 3) about x."""
    c, s = np.cos(theta), np.sin(theta)
    R = np.zeros((len(theta), 3, 3), np.float64)
    R[:, 0, 0] = 1
    R[:, 1, 1], R[:, 1, 2], R[:, 2, 1], R[:, 2, 2] = c, -s, s, c
    return R


@dataclass
class PpfModel:
    """Subsampled model points (M, 3) m / normals (M, 3) and the pair table.

    ``keys`` (K,) int32 sorted distinct feature keys; pairs with ``keys[k]`` are
    ``entries[offsets[k]:offsets[k + 1]]``, each ``model_ref * alpha_bins + alpha_bin`` (int32, one per
    distinct value in a key). ``step`` m is the distance bin, ``angle_step`` rad the angle bin.
    """

    points: np.ndarray
    normals: np.ndarray
    diameter: float
    step: float
    angle_step: float
    alpha_bins: int
    keys: np.ndarray
    offsets: np.ndarray
    entries: np.ndarray

    def __post_init__(self) -> None:
        self.frames = point_frames(self.normals) if len(self.normals) else np.zeros((0, 3, 3), np.float32)
        self.n_angle = int(math.ceil(math.pi / self.angle_step - 1e-6))
        self.n_dist = int(math.floor(self.diameter / self.step)) + 1
        # dense start/count per key: a lookup is one gather (the key space is small)
        n_keys = self.n_dist * self.n_angle**3
        self.start = np.zeros(n_keys, np.int64)
        self.count = np.zeros(n_keys, np.int64)
        self.start[self.keys] = self.offsets[:-1]
        self.count[self.keys] = np.diff(self.offsets)
        # entry -> model point and alpha bin, for the vote kernel (ppf_accumulate)
        nA = self.alpha_bins
        self.entry_point = (self.entries // nA).astype(np.int16 if len(self.points) < 2**15 else np.int32)
        self.entry_alpha = (self.entries % nA).astype(np.int8 if nA < 2**7 else np.int32)

    @cached_property
    def shifted(self) -> np.ndarray:
        """Entry -> accumulator offset on a doubled alpha axis, ``cell = ref_base + alpha_s + shifted[e]``
        (the numpy voting of ppf_accumulate)."""
        nA = self.alpha_bins
        e = self.entries.astype(np.int64)
        return ((e // nA) * 2 * nA + nA - e % nA).astype(np.int32)

    @classmethod
    def build(
        cls, points: np.ndarray, normals: np.ndarray, diameter: float, config: PpfConfig = PpfConfig()
    ) -> PpfModel:
        """Model points (P, 3) m with unit normals (P, 3) -> PPF model (all pairs within ``diameter``)."""
        step = config.sampling * diameter
        pts, nrm = voxel_downsample(points, normals, step, config.split_deg)
        if len(pts) > config.max_model_points:
            keep = np.random.default_rng(config.seed).choice(len(pts), config.max_model_points, replace=False)
            pts, nrm = pts[np.sort(keep)], nrm[np.sort(keep)]
        # a model without pairs: it carries the quantisation settings
        shell = cls(
            pts,
            nrm,
            float(diameter),
            float(step),
            math.radians(config.angle_step_deg),
            config.alpha_bins,
            np.zeros(0, np.int32),
            np.zeros(1, np.int64),
            np.zeros(0, np.int32),
        )
        M = len(pts)
        if M < 2:
            return shell
        i, j = np.nonzero(~np.eye(M, dtype=bool))
        feats = pair_features(pts[i], nrm[i], pts[j], nrm[j])
        near = feats[:, 0] <= diameter
        i, j, feats = i[near], j[near], feats[near]
        pair, key = _spread_keys(feats, shell, config.neighbour_band)
        i, j = i[pair], j[pair]
        a = pair_alpha(shell.frames[i], pts[i], pts[j])
        a_bin = np.round(a / (2 * math.pi / config.alpha_bins)).astype(np.int64) % config.alpha_bins
        entry = i.astype(np.int64) * config.alpha_bins + a_bin
        combined = _unique(key.astype(np.int64) * (M * config.alpha_bins) + entry)
        key_s, entry_s = combined // (M * config.alpha_bins), combined % (M * config.alpha_bins)
        first = np.flatnonzero(np.concatenate([[True], key_s[1:] != key_s[:-1]]))
        count = np.diff(np.append(first, len(key_s)))
        common = count > config.max_key_fraction * M * config.alpha_bins
        if config.skip_flat:
            common |= _is_flat(key_s[first], shell)
        common = np.repeat(common, count)
        key_s, entry_s = key_s[~common], entry_s[~common]
        first = np.flatnonzero(np.concatenate([[True], key_s[1:] != key_s[:-1]]))
        keys = key_s[first]
        offsets = np.append(first, len(key_s)).astype(np.int64)
        return cls(
            pts,
            nrm,
            float(diameter),
            float(step),
            math.radians(config.angle_step_deg),
            config.alpha_bins,
            keys.astype(np.int32),
            offsets,
            entry_s.astype(np.int32),
        )

    def to_arrays(self) -> dict[str, np.ndarray | np.generic]:
        """Everything as numpy arrays (for an ``np.savez`` cache)."""
        return {
            "points": self.points,
            "normals": self.normals,
            "diameter": np.float64(self.diameter),
            "step": np.float64(self.step),
            "angle_step": np.float64(self.angle_step),
            "alpha_bins": np.int64(self.alpha_bins),
            "keys": self.keys,
            "offsets": self.offsets,
            "entries": self.entries,
        }

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> PpfModel:
        """Inverse of ``to_arrays``."""
        return cls(
            np.asarray(a["points"], np.float32),
            np.asarray(a["normals"], np.float32),
            float(a["diameter"]),
            float(a["step"]),
            float(a["angle_step"]),
            int(a["alpha_bins"]),
            np.asarray(a["keys"], np.int32),
            np.asarray(a["offsets"], np.int64),
            np.asarray(a["entries"], np.int32),
        )


def _quantise(feats: np.ndarray, model: PpfModel) -> tuple[np.ndarray, np.ndarray]:
    """Features (N, 4) -> keys (N,) int64 and fractional positions in their bins (N, 4) in [0, 1)."""
    scale = np.array([1 / model.step] + [1 / model.angle_step] * 3, np.float32)
    x = feats * scale
    b = np.floor(x)
    frac = x - b
    b = b.astype(np.int64)
    b[:, 0] = np.minimum(b[:, 0], model.n_dist - 1)
    b[:, 1:] = np.minimum(b[:, 1:], model.n_angle - 1)
    na = model.n_angle
    return ((b[:, 0] * na + b[:, 1]) * na + b[:, 2]) * na + b[:, 3], frac


def _is_flat(keys: np.ndarray, model: PpfModel) -> np.ndarray:
    """(K,) bool: keys of coplanar pairs (parallel normals, both at 90 deg to the pair's direction),
    the feature every pair on one plane has, whatever the plane (a table top, a box face)."""
    na = model.n_angle
    a1, a2, a3 = keys // na**2 % na, keys // na % na, keys % na
    right = int(math.floor(math.pi / 2 / model.angle_step))
    near_right = lambda a: np.abs(a - right) <= (1 if (math.pi / 2) % model.angle_step < 1e-9 else 0)  # noqa: E731
    return (a3 == 0) & near_right(a1) & near_right(a2)


def _spread_keys(feats: np.ndarray, model: PpfModel, band: float) -> tuple[np.ndarray, np.ndarray]:
    """Model features (N, 4) -> (pair index (E,), key (E,)): the own key plus, per dimension whose value
    is within ``band`` of a bin edge, the neighbour bin across it (all combinations, up to 16), so a
    scene feature finds model features in the neighbouring bins with one lookup (Vidal et al.)."""
    key, frac = _quantise(feats, model)
    idx = [np.arange(len(key))]
    out = [key]
    if band > 0:
        na = model.n_angle
        mult = np.array([na**3, na**2, na, 1], np.int64)
        limit = np.array([model.n_dist, na, na, na])
        b = np.stack([key // mult[0], key // mult[1] % na, key // mult[2] % na, key % na], 1)
        delta = np.where(frac < band, -1, np.where(frac > 1 - band, 1, 0))
        delta[(b + delta < 0) | (b + delta >= limit)] = 0
        step = (delta * mult).astype(np.int64)
        nz = ((delta != 0) * np.array([1, 2, 4, 8])).sum(1)
        for combo in range(1, 16):
            dims = [k for k in range(4) if combo >> k & 1]
            sel = np.flatnonzero((nz & combo) == combo)
            if len(sel):
                idx.append(sel)
                out.append(key[sel] + step[sel][:, dims].sum(1))
    return np.concatenate(idx), np.concatenate(out)


def _vote_chunk(
    model: PpfModel,
    refs: np.ndarray,
    pts: np.ndarray,
    nrm: np.ndarray,
    Gs: np.ndarray,
    config: PpfConfig,
    partners: np.ndarray,
    group_bits: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vote for scene references ``refs`` (R,) paired with the scene points ``partners`` (S,);
    with ``group_bits`` (N, W) uint64, only pairs of points that share a region. Returns per kept
    peak (scene ref, model ref, alpha rad, votes), and the scene pairs of each reference (R,)."""
    nA = model.alpha_bins
    P, Q = pts[refs], pts[partners]
    d2 = (P * P).sum(1)[:, None] + (Q * Q).sum(1)[None] - 2 * P @ Q.T
    r_loc, j = np.nonzero(d2 <= np.float32(model.diameter**2))
    i, j = refs[r_loc], partners[j]
    other = i != j
    if group_bits is not None:
        other &= (group_bits[i] & group_bits[j]).any(1)
    r_loc, i, j = r_loc[other], i[other], j[other]
    n_pairs = np.bincount(r_loc, minlength=len(refs))
    key, _ = _quantise(pair_features(pts[i], nrm[i], pts[j], nrm[j]), model)
    hit = np.flatnonzero(model.count[key] > 0)
    r_loc, i, j, key = r_loc[hit], i[hit], j[hit], key[hit]
    a_bin = np.floor(pair_alpha(Gs[i], pts[i], pts[j]) / (2 * math.pi / nA)).astype(np.int64) % nA
    # Hinterstoisser: one vote set per (reference, feature key, scene alpha bin)
    n_keys = len(model.count)
    code = _unique((r_loc * n_keys + key) * nA + a_bin)
    a_u, rest = code % nA, code // nA
    key_u, r_u = rest % n_keys, rest // n_keys
    m_p, a_p, v_p = vote_peaks(model, r_u, key_u, a_u, len(refs), config.peaks_per_ref)
    return (*peak_poses(refs, m_p, a_p, v_p, config.min_votes, nA), n_pairs)


def _cluster(
    R: np.ndarray,
    t: np.ndarray,
    votes: np.ndarray,
    config: PpfConfig,
    diameter: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Greedy pose clustering around the best-voted unassigned pose; cluster score = sum of votes,
    pose = vote-weighted mean quaternion and mean translation. Returns (R (C,3,3), t (C,3), score (C,))."""
    order = np.argsort(-votes, kind="stable")
    R, t, votes = R[order], t[order], votes[order]
    q = Rotation.from_matrix(R).as_quat()  # (P, 4), x y z w
    cos_half = math.cos(math.radians(config.cluster_rot_deg) / 2)
    thr2 = (config.cluster_trans * diameter) ** 2
    free = np.ones(len(R), bool)
    out_R: list[np.ndarray] = []
    out_t: list[np.ndarray] = []
    out_s: list[float] = []
    while free.any() and len(out_s) < 4 * config.max_hypotheses:
        s = int(np.argmax(free))
        cand = np.flatnonzero(free)
        close = (np.abs(q[cand] @ q[s]) >= cos_half) & (((t[cand] - t[s]) ** 2).sum(1) <= thr2)
        mem = cand[close]
        free[mem] = False
        w = votes[mem]
        qm = q[mem] * np.sign(q[mem] @ q[s])[:, None]
        qa = (w[:, None] * qm).sum(0)
        out_R.append(Rotation.from_quat(qa / np.linalg.norm(qa)).as_matrix())
        out_t.append((t[mem]).mean(0))
        out_s.append(w.sum())
    order = np.argsort(-np.asarray(out_s), kind="stable")[: config.max_hypotheses]
    return np.stack(out_R)[order], np.stack(out_t)[order], np.asarray(out_s)[order]


def ppf_hypotheses(
    model: PpfModel,
    scene_pts: np.ndarray,
    scene_nrm: np.ndarray,
    config: PpfConfig = PpfConfig(),
    ref_mask: np.ndarray | None = None,
    pair_mask: np.ndarray | None = None,
    generator: np.random.Generator | None = None,
    ref_groups: np.ndarray | None = None,
    per_group: int | None = None,
    pairs_within_group: bool = False,
    max_groups: int | None = None,
    keep_groups: int = 0,
    details: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose hypotheses of ``model`` in a scene cloud (N, 3) m with unit normals (N, 3).

    References are a random ``1/mask_ref_stride`` of the points where ``ref_mask`` (N,) bool is
    true, else a random ``1/ref_stride`` of all points (``generator``, default seeded by
    ``config.seed``). Each reference pairs with every scene point within the model diameter (of those
    where ``pair_mask`` (N,) bool is true, when given: e.g. a dilated detection mask). Returns R (H, 3, 3) float64
    object -> camera, t (H, 3) m and cluster votes (H,), best first, H <= ``config.max_hypotheses``;
    empty arrays when the scene or the model has too few points.

    ``ref_groups`` (G, N) bool marks regions of the scene (e.g. segments, which may overlap) whose
    references are clustered apart: each region returns its ``per_group`` best clusters, so one large
    or busy region cannot take every hypothesis. The best cluster of every region comes first (by
    votes), then all the other clusters by votes. ``pairs_within_group``: a reference pairs only
    with points of a region it is in. ``max_groups``: besides the first ``keep_groups`` regions,
    only the ``max_groups`` whose best cluster has the largest share of the region's pairs (its
    *match quality*, scale-free) give clusters; the best clusters come first by quality.
    ``details``, when given, receives ``group_quality`` (G,) and ``cluster_group`` (H,).
    """
    empty = np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0)
    pts = np.asarray(scene_pts, np.float32)
    nrm = np.asarray(scene_nrm, np.float32)
    M = len(model.points)
    if len(pts) < 2 or M < 2 or len(model.keys) == 0:
        return empty
    rng = generator if generator is not None else np.random.default_rng(config.seed)
    cand = np.arange(len(pts)) if ref_mask is None else np.flatnonzero(ref_mask)
    stride = config.ref_stride if ref_mask is None else config.mask_ref_stride
    refs = np.sort(rng.choice(cand, -(-len(cand) // max(1, stride)), replace=False)) if len(cand) else cand
    if len(refs) == 0:
        return empty
    Gs = point_frames(nrm)
    chunk = max(1, config.max_cells // (M * 2 * model.alpha_bins))
    partners = np.arange(len(pts)) if pair_mask is None else np.flatnonzero(pair_mask)
    bits = group_bits(np.asarray(ref_groups, bool)) if ref_groups is not None and pairs_within_group else None
    parts = [
        _vote_chunk(model, refs[c : c + chunk], pts, nrm, Gs, config, partners, bits)
        for c in range(0, len(refs), chunk)
    ]
    ref_i, m_r, alpha, votes, ref_pairs = (np.concatenate(x) for x in zip(*parts))
    if len(votes) == 0:
        return empty
    R = np.transpose(Gs[ref_i], (0, 2, 1)).astype(np.float64) @ _rot_x(alpha) @ model.frames[m_r].astype(np.float64)
    t = pts[ref_i].astype(np.float64) - np.einsum("nij,nj->ni", R, model.points[m_r].astype(np.float64))
    if ref_groups is None:
        return _cluster(R, t, votes, config, model.diameter)
    quota = replace(config, max_hypotheses=per_group or config.max_hypotheses)
    groups = np.asarray(ref_groups, bool)
    quality = np.zeros(len(groups))
    clusters, owner = [], []
    for g, member in enumerate(groups[:, ref_i]):
        if member.any():
            clusters.append(_cluster(R[member], t[member], votes[member], quota, model.diameter))
            owner.append(g)
            quality[g] = clusters[-1][2][0] / max(1, int(ref_pairs[groups[g, refs]].sum()))
    if max_groups is not None:  # the first keep_groups regions stay, the others compete on quality
        kept = [k for k, g in enumerate(owner) if g < keep_groups]
        rest = [k for k, g in enumerate(owner) if g >= keep_groups]
        rest = [rest[k] for k in np.argsort(-quality[[owner[k] for k in rest]], kind="stable")[:max_groups]]
        clusters, owner = [clusters[k] for k in kept + rest], [owner[k] for k in kept + rest]
    if not clusters:
        return empty
    rank = np.concatenate([np.arange(len(p[2])) for p in clusters])
    score = np.concatenate([p[2] for p in clusters])
    group = np.concatenate([np.full(len(p[2]), g) for p, g in zip(clusters, owner)])
    if max_groups is None:
        order = np.lexsort((-score, rank > 0))  # every region's best first, then the rest by votes
    else:  # the best regions' best clusters first, by quality, then the rest by votes
        order = np.lexsort((-score, np.where(rank > 0, 0.0, -quality[group]), rank > 0))
    if details is not None:
        details["group_quality"], details["cluster_group"] = quality, group[order]
    return (
        np.concatenate([p[0] for p in clusters])[order],
        np.concatenate([p[1] for p in clusters])[order],
        score[order],
    )
