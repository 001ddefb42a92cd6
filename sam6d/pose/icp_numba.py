"""Compiled (numba) inner loops of ``icp_kernel``: imported only when the kernels are used.

Module-level functions, so numba caches their machine code on disk (functions defined in a
closure that call one another are compiled again in every process).
"""

import numba
import numpy as np


@numba.njit(cache=True)
def nearest(q0, q1, q2, points, index, origin, cell, n_cand):
    D = index.shape[0]
    c0 = min(max(int(np.floor((q0 - origin[0]) / cell)), 0), D - 1)
    c1 = min(max(int(np.floor((q1 - origin[1]) / cell)), 0), D - 1)
    c2 = min(max(int(np.floor((q2 - origin[2]) / cell)), 0), D - 1)
    best, best_d = 0, np.inf
    for c in range(n_cand):
        p = index[c0, c1, c2, c]
        e0, e1, e2 = q0 - points[p, 0], q1 - points[p, 1], q2 - points[p, 2]
        d2 = e0 * e0 + e1 * e1 + e2 * e2
        if d2 < best_d:
            best, best_d = p, d2
    return best, best_d


@numba.njit(parallel=True, cache=True, nogil=True)
def normal_equations(R, t, obs, obs_index, centre, points, normals, index, origin, cell, n_cand, trim, huber):
    H, N = R.shape[0], obs.shape[1]
    A = np.zeros((H, 6, 6))
    b = np.zeros((H, 6))
    wsum = np.zeros(H)
    for h in numba.prange(H):
        g = obs_index[h]
        dist = np.empty(N)
        ids = np.empty(N, np.int64)
        for i in range(N):
            dx, dy, dz = obs[g, i, 0] - t[h, 0], obs[g, i, 1] - t[h, 1], obs[g, i, 2] - t[h, 2]
            q0 = R[h, 0, 0] * dx + R[h, 1, 0] * dy + R[h, 2, 0] * dz  # R^T (o - t)
            q1 = R[h, 0, 1] * dx + R[h, 1, 1] * dy + R[h, 2, 1] * dz
            q2 = R[h, 0, 2] * dx + R[h, 1, 2] * dy + R[h, 2, 2] * dz
            best, best_d = nearest(q0, q1, q2, points, index, origin, cell, n_cand)
            ids[i] = best
            dist[i] = np.sqrt(best_d)
        thr = max(1.5 * np.sort(dist)[(N - 1) // 2], trim)  # torch's median: the lower middle
        cx, cy, cz = centre[g, 0], centre[g, 1], centre[g, 2]
        for i in range(N):
            if dist[i] >= thr:
                continue
            p = ids[i]
            m0, m1, m2 = points[p, 0], points[p, 1], points[p, 2]
            n0, n1, n2 = normals[p, 0], normals[p, 1], normals[p, 2]
            nc0 = R[h, 0, 0] * n0 + R[h, 0, 1] * n1 + R[h, 0, 2] * n2
            nc1 = R[h, 1, 0] * n0 + R[h, 1, 1] * n1 + R[h, 1, 2] * n2
            nc2 = R[h, 2, 0] * n0 + R[h, 2, 1] * n1 + R[h, 2, 2] * n2
            o0, o1, o2 = obs[g, i, 0], obs[g, i, 1], obs[g, i, 2]
            if nc0 * o0 + nc1 * o1 + nc2 * o2 >= 0:  # back-facing model point
                continue
            p0 = R[h, 0, 0] * m0 + R[h, 0, 1] * m1 + R[h, 0, 2] * m2 + t[h, 0]
            p1 = R[h, 1, 0] * m0 + R[h, 1, 1] * m1 + R[h, 1, 2] * m2 + t[h, 1]
            p2 = R[h, 2, 0] * m0 + R[h, 2, 1] * m1 + R[h, 2, 2] * m2 + t[h, 2]
            r = (p0 - o0) * nc0 + (p1 - o1) * nc1 + (p2 - o2) * nc2
            ar = abs(r)
            w = 1.0 if ar <= huber else huber / max(ar, 1e-12)
            a0, a1, a2 = p0 - cx, p1 - cy, p2 - cz
            J = (a1 * nc2 - a2 * nc1, a2 * nc0 - a0 * nc2, a0 * nc1 - a1 * nc0, nc0, nc1, nc2)
            for j in range(6):
                wj = w * J[j]
                b[h, j] -= wj * r
                for k in range(j, 6):
                    A[h, j, k] += wj * J[k]
            wsum[h] += w
        for j in range(6):
            for k in range(j):
                A[h, j, k] = A[h, k, j]
    return A, b, wsum


@numba.njit(parallel=True, cache=True, nogil=True)
def fitness(
    R, t, obs, obs_rgb, obs_index, points, normals, colors, index, origin, cell, n_cand, inlier_m, step,
    depth, K, margin,
):  # fmt: skip
    H, N = R.shape[0], obs.shape[1]
    Hh, Ww = depth.shape
    inlier = np.zeros(H)
    violation = np.zeros(H)
    colour = np.zeros(H)
    eps = 1e-3
    for h in numba.prange(H):
        g = obs_index[h]
        ids = np.empty(N, np.int64)
        inl = np.zeros(N, np.bool_)
        n_in, sum_io, sum_im = 0.0, 0.0, 0.0
        for i in range(N):
            dx, dy, dz = obs[g, i, 0] - t[h, 0], obs[g, i, 1] - t[h, 1], obs[g, i, 2] - t[h, 2]
            q0 = R[h, 0, 0] * dx + R[h, 1, 0] * dy + R[h, 2, 0] * dz
            q1 = R[h, 0, 1] * dx + R[h, 1, 1] * dy + R[h, 2, 1] * dz
            q2 = R[h, 0, 2] * dx + R[h, 1, 2] * dy + R[h, 2, 2] * dz
            p, d2 = nearest(q0, q1, q2, points, index, origin, cell, n_cand)
            ids[i] = p
            if np.sqrt(d2) < inlier_m:
                inl[i] = True
                n_in += 1.0
                sum_io += obs_rgb[g, i, 0] + obs_rgb[g, i, 1] + obs_rgb[g, i, 2] + eps
                sum_im += colors[p, 0] + colors[p, 1] + colors[p, 2] + eps
        inlier[h] = n_in / N
        gain = sum_io / max(sum_im, eps)
        agree = 0.0
        for i in range(N):
            if not inl[i]:
                continue
            p = ids[i]
            io = obs_rgb[g, i, 0] + obs_rgb[g, i, 1] + obs_rgb[g, i, 2] + eps
            im = colors[p, 0] + colors[p, 1] + colors[p, 2] + eps
            chroma = 0.0
            for c in range(3):
                chroma += abs(obs_rgb[g, i, c] / io - colors[p, c] / im)
            inten = min(abs(io - gain * im) / (io + gain * im), 1.0)
            agree += 0.5 * np.exp(-chroma / 0.15) + 0.5 * (1.0 - inten)
        colour[h] = agree / max(n_in, 1.0)
        n_valid, n_viol = 0.0, 0.0
        for j in range(0, points.shape[0], step):
            m0, m1, m2 = points[j, 0], points[j, 1], points[j, 2]
            n0, n1, n2 = normals[j, 0], normals[j, 1], normals[j, 2]
            x = R[h, 0, 0] * m0 + R[h, 0, 1] * m1 + R[h, 0, 2] * m2 + t[h, 0]
            y = R[h, 1, 0] * m0 + R[h, 1, 1] * m1 + R[h, 1, 2] * m2 + t[h, 1]
            z = R[h, 2, 0] * m0 + R[h, 2, 1] * m1 + R[h, 2, 2] * m2 + t[h, 2]
            nx = R[h, 0, 0] * n0 + R[h, 0, 1] * n1 + R[h, 0, 2] * n2
            ny = R[h, 1, 0] * n0 + R[h, 1, 1] * n1 + R[h, 1, 2] * n2
            nz = R[h, 2, 0] * n0 + R[h, 2, 1] * n1 + R[h, 2, 2] * n2
            if nx * x + ny * y + nz * z >= 0:  # faces away from the camera
                continue
            zc = max(z, 1e-6)
            u = int(np.rint(K[0, 0] * x / zc + K[0, 2]))  # round half to even, like torch
            v = int(np.rint(K[1, 1] * y / zc + K[1, 2]))
            if u < 0 or u >= Ww or v < 0 or v >= Hh:
                continue
            d_obs = depth[v, u]
            if d_obs <= 0:
                continue
            n_valid += 1.0
            if z < d_obs - margin:
                n_viol += 1.0
        violation[h] = n_viol / max(n_valid, 1.0)
    return inlier, violation, colour
