"""The inner loop of PPF voting: accumulate the votes of scene references, find their peaks and
turn them into alpha angles; region bit sets for the within-region pairing.

Two implementations that give identical results: a compiled kernel (numba, parallel over the
references, one small accumulator per reference, no temporaries) and the numpy reference (one
``bincount`` over the accumulators of a chunk of references). The kernel is used when numba
imports; ``SAM6D_PPF_KERNEL=numpy`` forces the numpy one.
"""

from __future__ import annotations

import math
import os
from functools import lru_cache

import numpy as np


def vote_peaks(
    model, r_u: np.ndarray, key_u: np.ndarray, a_u: np.ndarray, n_refs: int, peaks: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Peaks of the accumulators (M model points x nA alpha bins) of ``n_refs`` scene references.

    Vote sets (U,): reference ``r_u`` (sorted), feature key ``key_u``, scene alpha bin ``a_u``; each
    votes once for every model pair entry of its key (a ``PpfModel``: ``start``, ``count``, and per
    entry ``entry_point`` / ``entry_alpha``, its model point and alpha bin). Returns, for the
    ``peaks`` best cells of each reference (each peak suppresses its alpha neighbours before the
    next): model point (P, R), alpha bin (P, R) and votes at alpha bin - 1, 0, + 1 (P, R, 3)
    (suppressed cells count 0).
    """
    M, nA = len(model.points), model.alpha_bins
    kernel = _kernel()
    if kernel is not None:
        ref_start = np.searchsorted(r_u, np.arange(n_refs + 1)).astype(np.int64)
        return kernel(
            ref_start, key_u, a_u, model.start, model.count, model.entry_point, model.entry_alpha, M, nA, peaks
        )
    return _numpy_vote_peaks(r_u, key_u, a_u, n_refs, model.start, model.count, model.shifted, M, nA, peaks)


def peak_poses(
    refs: np.ndarray, m_p: np.ndarray, a_p: np.ndarray, v_p: np.ndarray, min_votes: int, alpha_bins: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Accumulator peaks (``vote_peaks``: (P, R) model point and alpha bin, (P, R, 3) votes) with at
    least ``min_votes``; alpha refined by a parabola through the neighbouring bins. Returns
    (scene ref (K,), model ref (K,), alpha rad (K,), votes (K,))."""
    rows = np.tile(np.arange(len(refs)), m_p.shape[0])
    m_r, ab = m_p.reshape(-1), a_p.reshape(-1)
    vm, v0, vp = (v_p[..., j].reshape(-1).astype(np.float64) for j in range(3))
    good = v0 >= min_votes
    rows, m_r, ab, vm, v0, vp = rows[good], m_r[good], ab[good], vm[good], v0[good], vp[good]
    curv = vm - 2 * v0 + vp
    shift = np.where(curv < 0, 0.5 * (vm - vp) / np.where(curv < 0, curv, -1), 0.0)
    alpha = (ab + 0.5 + np.clip(shift, -0.5, 0.5)) * (2 * math.pi / alpha_bins)
    return refs[rows], m_r, alpha, v0


def group_bits(groups: np.ndarray) -> np.ndarray:
    """Region membership (G, N) bool -> (N, ceil(G / 64)) uint64 bit sets."""
    G, N = groups.shape
    W = max(1, -(-G // 64))
    padded = np.zeros((W * 64, N), bool)
    padded[:G] = groups
    weights = np.left_shift(np.uint64(1), np.arange(64, dtype=np.uint64))
    return np.stack([(padded[w * 64 : (w + 1) * 64].T * weights).sum(1, dtype=np.uint64) for w in range(W)], 1)


def _numpy_vote_peaks(r_u, key_u, a_u, n_refs, start, count, shifted, n_model, alpha_bins, peaks):
    """``shifted`` (E,): entry -> cell ``m * 2nA + nA - alpha_m`` on a doubled alpha axis."""
    M, nA = n_model, alpha_bins
    cnt = count[key_u]
    total = int(cnt.sum())
    if total:
        first = (start[key_u] - (np.cumsum(cnt) - cnt)).astype(np.int32)
        pos = np.repeat(first, cnt)
        pos += np.arange(total, dtype=np.int32)
        cell = shifted[pos]
        cell += np.repeat((r_u * (M * 2 * nA) + a_u).astype(np.int32), cnt)
    else:
        cell = np.zeros(0, np.int64)
    acc2 = np.bincount(cell, minlength=n_refs * M * 2 * nA).reshape(n_refs, M, 2 * nA)
    flat = np.add(acc2[:, :, :nA], acc2[:, :, nA:]).reshape(n_refs, M * nA)
    rows = np.arange(n_refs)
    m_out = np.zeros((peaks, n_refs), np.int64)
    a_out = np.zeros((peaks, n_refs), np.int64)
    v_out = np.zeros((peaks, n_refs, 3), np.int64)
    for k in range(peaks):
        c = flat.argmax(1)
        m, a = c // nA, c % nA
        m_out[k], a_out[k] = m, a
        for j, da in enumerate((-1, 0, 1)):
            v_out[k, :, j] = np.maximum(flat[rows, m * nA + (a + da) % nA], 0)
        if k + 1 < peaks:  # suppress the peak and its alpha neighbours
            for da in (-1, 0, 1):
                flat[rows, m * nA + (a + da) % nA] = -1
    return m_out, a_out, v_out


@lru_cache(maxsize=1)
def _kernel():
    """The compiled kernel, or None without numba (or with SAM6D_PPF_KERNEL=numpy)."""
    if os.environ.get("SAM6D_PPF_KERNEL", "").lower() == "numpy":
        return None
    try:
        import numba
    except ImportError:
        return None

    @numba.njit(parallel=True, cache=True, nogil=True)
    def kernel(ref_start, key_u, a_u, start, count, entry_point, entry_alpha, n_model, alpha_bins, peaks):
        R = len(ref_start) - 1
        nA = alpha_bins
        m_out = np.zeros((peaks, R), np.int64)
        a_out = np.zeros((peaks, R), np.int64)
        v_out = np.zeros((peaks, R, 3), np.int64)
        for r in numba.prange(R):
            acc = np.zeros(n_model * nA, np.int32)
            for u in range(ref_start[r], ref_start[r + 1]):
                k, a = key_u[u], a_u[u]
                for e in range(start[k], start[k] + count[k]):
                    b = a - entry_alpha[e]  # the rotation about the normal: scene alpha - model alpha
                    if b < 0:
                        b += nA
                    acc[entry_point[e] * nA + b] += 1
            for p in range(peaks):
                best, at = -2, 0
                for c in range(n_model * nA):  # first maximum, like numpy's argmax
                    if acc[c] > best:
                        best, at = acc[c], c
                m = at // nA
                a = at - m * nA
                m_out[p, r], a_out[p, r] = m, a
                for j in range(3):
                    v = acc[m * nA + (a + j - 1) % nA]
                    v_out[p, r, j] = v if v > 0 else 0
                if p + 1 < peaks:
                    for j in range(3):
                        acc[m * nA + (a + j - 1) % nA] = -1
        return m_out, a_out, v_out

    return kernel
