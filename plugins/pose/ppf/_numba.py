"""The numba kernels behind :mod:`.kernels` (imported only when they run: importing numba takes a while)."""
from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["cluster_assign", "icp", "vote_peaks"]


@numba.njit(cache=True, nogil=True)
def _solve6(A, b):
    # Gaussian elimination with partial pivoting, in place: b <- A^-1 b (A is overwritten).
    n = 6
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(A[r, c]) > abs(A[p, c]):
                p = r
        if p != c:
            for j in range(n):
                A[c, j], A[p, j] = A[p, j], A[c, j]
            b[c], b[p] = b[p], b[c]
        piv = A[c, c]
        for r in range(c + 1, n):
            f = A[r, c] / piv
            if f != 0.0:
                for j in range(c, n):
                    A[r, j] -= f * A[c, j]
                b[r] -= f * b[c]
    for c in range(n - 1, -1, -1):
        acc = b[c]
        for j in range(c + 1, n):
            acc -= A[c, j] * b[j]
        b[c] = acc / A[c, c]


@numba.njit(cache=True, nogil=True)
def icp(R, t, q, qn, use, has_use, which, reach2, n_use, origin, inv_res, high, strides, cell_base, index,
        surface, cos_lim, iterations, tolerance, frac):
    """Point-to-plane ICP of every pose in place (R, t float64; frac out): see :func:`.refine.icp_batch`."""
    H = R.shape[0]
    S = q.shape[1]
    shared = q.shape[0] == 1
    M = np.empty((7, 7))
    A = np.empty((6, 6))
    b = np.empty(6)
    Rf = np.empty((3, 3), dtype=np.float32)
    W = np.empty((3, 3))
    dR = np.empty((3, 3))
    Ri = np.empty((3, 3))
    ti = np.empty(3)
    tf = np.empty(3, dtype=np.float32)
    for h in range(H):
        g = which[h]
        row = 0 if shared else h
        for _ in range(max(1, iterations)):
            for i in range(3):
                tf[i] = np.float32(t[h, i])
                for j in range(3):
                    Rf[i, j] = np.float32(R[h, i, j])
            M[:, :] = 0.0
            count = 0
            for s in range(S):
                if has_use and not use[h, s]:
                    continue
                d0 = q[row, s, 0] - tf[0]
                d1 = q[row, s, 1] - tf[1]
                d2 = q[row, s, 2] - tf[2]
                # x = R^T (q - t), xn = R^T qn: the model frame
                x0 = d0 * Rf[0, 0] + d1 * Rf[1, 0] + d2 * Rf[2, 0]
                x1 = d0 * Rf[0, 1] + d1 * Rf[1, 1] + d2 * Rf[2, 1]
                x2 = d0 * Rf[0, 2] + d1 * Rf[1, 2] + d2 * Rf[2, 2]
                a0, a1, a2 = qn[row, s, 0], qn[row, s, 1], qn[row, s, 2]
                n0 = a0 * Rf[0, 0] + a1 * Rf[1, 0] + a2 * Rf[2, 0]
                n1 = a0 * Rf[0, 1] + a1 * Rf[1, 1] + a2 * Rf[2, 1]
                n2 = a0 * Rf[0, 2] + a1 * Rf[1, 2] + a2 * Rf[2, 2]
                # the grid cell, clamped onto the grid (its border cells are empty)
                c0 = min(max(math.floor((x0 - origin[g, 0]) * inv_res[g]), 0.0), high[g, 0])
                c1 = min(max(math.floor((x1 - origin[g, 1]) * inv_res[g]), 0.0), high[g, 1])
                c2 = min(max(math.floor((x2 - origin[g, 2]) * inv_res[g]), 0.0), high[g, 2])
                key = (np.int64(c0) * strides[g, 0] + np.int64(c1) * strides[g, 1]
                       + np.int64(c2) * strides[g, 2] + cell_base[g])
                k = index[0, key]
                kf = max(k, 0)
                if surface[kf, 3] * n0 + surface[kf, 4] * n1 + surface[kf, 5] * n2 < 0:
                    k = index[1, key]  # the other face's sample
                k = max(k, 0)  # none stored: sample 0, rejected by distance
                e0 = x0 - surface[k, 0]
                e1 = x1 - surface[k, 1]
                e2 = x2 - surface[k, 2]
                if e0 * e0 + e1 * e1 + e2 * e2 >= reach2[h]:
                    continue
                m0, m1, m2 = surface[k, 3], surface[k, 4], surface[k, 5]
                if m0 * n0 + m1 * n1 + m2 * n2 <= cos_lim:
                    continue
                count += 1
                # row [x cross m, m, (x - sample) . m] of the point-to-plane system
                J0 = x1 * m2 - x2 * m1
                J1 = x2 * m0 - x0 * m2
                J2 = x0 * m1 - x1 * m0
                r = e0 * m0 + e1 * m1 + e2 * m2
                J = (J0, J1, J2, m0, m1, m2, r)
                for i in range(7):
                    Ji = np.float64(J[i])
                    for j in range(i, 7):
                        M[i, j] += Ji * J[j]
            frac[h] = count / n_use[h]
            if count < 6:
                break  # no update: the pose stays where it is
            for i in range(6):
                b[i] = -M[i, 6]
                for j in range(6):
                    A[i, j] = M[min(i, j), max(i, j)]
                A[i, i] += 1e-9
            _solve6(A, b)  # b <- the update (w, v)
            # Cayley rotation dR = (I - W)^-1 (I + W), W = [w]x / 2, acting on camera-to-model:
            # dR = I + 2 / (1 + |w/2|^2) (W + W^2)
            w0, w1, w2 = 0.5 * b[0], 0.5 * b[1], 0.5 * b[2]
            f = 2.0 / (1.0 + w0 * w0 + w1 * w1 + w2 * w2)
            W[0, 0], W[0, 1], W[0, 2] = 0.0, -w2, w1
            W[1, 0], W[1, 1], W[1, 2] = w2, 0.0, -w0
            W[2, 0], W[2, 1], W[2, 2] = -w1, w0, 0.0
            for i in range(3):
                for j in range(3):
                    acc = W[i, j]
                    for k in range(3):
                        acc += W[i, k] * W[k, j]
                    dR[i, j] = (1.0 if i == j else 0.0) + f * acc
            # camera-to-model (R^T, -R^T t) <- (dR R^T, dR (-R^T t) + v); back to object-to-camera
            for i in range(3):
                for j in range(3):
                    acc = 0.0
                    for k in range(3):
                        acc += dR[i, k] * R[h, j, k]
                    Ri[i, j] = acc  # (dR R^T)[i, j]
            for i in range(3):
                acc = b[3 + i]
                for k in range(3):
                    acc -= Ri[i, k] * t[h, k]
                ti[i] = acc
            for i in range(3):
                for j in range(3):
                    R[h, i, j] = Ri[j, i]
            for i in range(3):
                acc = 0.0
                for k in range(3):
                    acc -= Ri[k, i] * ti[k]
                t[h, i] = acc
            rot = max(abs(b[0]), abs(b[1]), abs(b[2]))
            tra = max(abs(b[3]), abs(b[4]), abs(b[5]))
            if max(rot, 1e-2 * tra) < tolerance:
                break


@numba.njit(cache=True, nogil=True)
def vote_peaks(r_local, a_s, lo, count, entry_code, n_refs, n_model, n_alpha, peaks_per_ref):
    """Votes of each reference into its own (n_model, 2 n_alpha) accumulator, and its best local maxima.

    The accumulator, folding, 3-bin circular smoothing and peak rule of :func:`.voting._peaks`:
    the best ``4 * peaks_per_ref`` cells (equal counts: lower cell first), of which the first
    ``peaks_per_ref`` that are local maxima along alpha. Returns (reference, m_r, alpha bin, votes).
    """
    n2 = 2 * n_alpha
    # the pairs of each reference (a counting sort, stable)
    start = np.zeros(n_refs + 1, dtype=np.int64)
    for i in range(len(r_local)):
        start[r_local[i] + 1] += 1
    for r in range(n_refs):
        start[r + 1] += start[r]
    fill = start[:-1].copy()
    order = np.empty(len(r_local), dtype=np.int64)
    for i in range(len(r_local)):
        order[fill[r_local[i]]] = i
        fill[r_local[i]] += 1
    K = min(n_model * n_alpha, 4 * peaks_per_ref)
    acc = np.zeros(n_model * n2, dtype=np.int32)
    smooth = np.empty(n_model * n_alpha, dtype=np.int32)
    top_v = np.empty(K, dtype=np.int32)
    top_i = np.empty(K, dtype=np.int64)
    out_r = np.empty(n_refs * peaks_per_ref, dtype=np.int64)
    out_m = np.empty(n_refs * peaks_per_ref, dtype=np.int64)
    out_a = np.empty(n_refs * peaks_per_ref, dtype=np.int64)
    out_v = np.empty(n_refs * peaks_per_ref, dtype=np.float64)
    n_out = 0
    for r in range(n_refs):
        if start[r + 1] == start[r]:
            continue
        acc[:] = 0
        for p in range(start[r], start[r + 1]):
            i = order[p]
            base = a_s[i]
            for e in range(lo[i], lo[i] + count[i]):
                acc[entry_code[e] + base] += 1
        for m in range(n_model):
            row = m * n2
            for b in range(n_alpha):
                left = b - 1 if b > 0 else n_alpha - 1
                right = b + 1 if b < n_alpha - 1 else 0
                smooth[m * n_alpha + b] = (acc[row + left] + acc[row + left + n_alpha] + acc[row + b]
                                           + acc[row + b + n_alpha] + acc[row + right] + acc[row + right + n_alpha])
        n_top = 0
        for c in range(n_model * n_alpha):
            v = smooth[c]
            if v <= 0 or (n_top == K and v <= top_v[K - 1]):
                continue
            j = n_top if n_top < K else K - 1
            while j > 0 and top_v[j - 1] < v:  # after equal counts: the lower cell stays first
                if j < K:
                    top_v[j] = top_v[j - 1]
                    top_i[j] = top_i[j - 1]
                j -= 1
            top_v[j] = v
            top_i[j] = c
            if n_top < K:
                n_top += 1
        kept = 0
        for k in range(n_top):
            c = top_i[k]
            m = c // n_alpha
            b = c - m * n_alpha
            left = b - 1 if b > 0 else n_alpha - 1
            right = b + 1 if b < n_alpha - 1 else 0
            v = top_v[k]
            if v >= smooth[m * n_alpha + left] and v >= smooth[m * n_alpha + right]:
                out_r[n_out] = r
                out_m[n_out] = m
                out_a[n_out] = b
                out_v[n_out] = v
                n_out += 1
                kept += 1
                if kept == peaks_per_ref:
                    break
    return out_r[:n_out], out_m[:n_out], out_a[:n_out], out_v[:n_out]


@numba.njit(cache=True, nogil=True)
def cluster_assign(q_var, t_var, cos_half, dist_thresh, max_clusters):
    """The greedy assignment of :func:`.clustering.cluster_poses`, one pass per cluster over the free poses.

    q_var: (P, K, 4) quaternions of each pose's symmetric variants, t_var: (P, K, 3) their translations,
    poses in seeding order (most votes first). The first free pose seeds a cluster of every free pose whose
    best-aligned variant (largest |q . q_seed|) is within the angle (``cos_half``) and ``dist_thresh``.
    Returns (P,) cluster index (-1: none), (P,) the member's best variant, (P,) its quaternion sign.
    """
    P, K = q_var.shape[0], q_var.shape[1]
    ids = np.full(P, -1, dtype=np.int64)
    best = np.zeros(P, dtype=np.int64)
    sign = np.ones(P, dtype=q_var.dtype)
    n_clusters = 0
    seed = 0
    while n_clusters < max_clusters:
        while seed < P and ids[seed] >= 0:
            seed += 1
        if seed == P:
            break
        q0 = q_var[seed, 0]
        t0 = t_var[seed, 0]
        for j in range(seed, P):
            if ids[j] >= 0:
                continue
            kb = 0
            db = q_var[j, 0, 0] * q0[0] + q_var[j, 0, 1] * q0[1] + q_var[j, 0, 2] * q0[2] + q_var[j, 0, 3] * q0[3]
            for k in range(1, K):
                d = q_var[j, k, 0] * q0[0] + q_var[j, k, 1] * q0[1] + q_var[j, k, 2] * q0[2] + q_var[j, k, 3] * q0[3]
                if abs(d) > abs(db):
                    db = d
                    kb = k
            if abs(db) <= cos_half:
                continue
            dx = t_var[j, kb, 0] - t0[0]
            dy = t_var[j, kb, 1] - t0[1]
            dz = t_var[j, kb, 2] - t0[2]
            if math.sqrt(dx * dx + dy * dy + dz * dz) < dist_thresh:
                ids[j] = n_clusters
                best[j] = kb
                sign[j] = -1.0 if db < 0 else 1.0
        n_clusters += 1
    return ids, best, sign
