"""The numba kernels behind :mod:`.kernels` (imported only when they run: importing numba takes a while)."""
from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["cluster_assign", "icp", "raster_windows", "vote_peaks"]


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
    zero = np.float32(0.0)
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
            # the pose's grid, read once: the per-point cell arithmetic stays in float32 (math.floor
            # would take each coordinate through float64 and an integer, a third of the kernel's time)
            og0, og1, og2 = origin[g, 0], origin[g, 1], origin[g, 2]
            ir = inv_res[g]
            hi0, hi1, hi2 = high[g, 0], high[g, 1], high[g, 2]
            st0, st1, st2 = strides[g, 0], strides[g, 1], strides[g, 2]
            cb = cell_base[g]
            r2 = reach2[h]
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
                c0 = np.int64(min(max(np.floor((x0 - og0) * ir), zero), hi0))
                c1 = np.int64(min(max(np.floor((x1 - og1) * ir), zero), hi1))
                c2 = np.int64(min(max(np.floor((x2 - og2) * ir), zero), hi2))
                key = c0 * st0 + c1 * st1 + c2 * st2 + cb
                k = index[0, key]
                kf = max(k, 0)
                if surface[kf, 3] * n0 + surface[kf, 4] * n1 + surface[kf, 5] * n2 < 0:
                    k = index[1, key]  # the other face's sample
                if k < 0:  # no sample stored near this cell: no correspondence
                    continue
                e0 = x0 - surface[k, 0]
                e1 = x1 - surface[k, 1]
                e2 = x2 - surface[k, 2]
                if e0 * e0 + e1 * e1 + e2 * e2 >= r2:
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


@numba.njit(cache=True, nogil=True, inline="always")
def _smoothed(acc, row, b, n_alpha):
    """The folded, 3-bin circular sum at alpha bin ``b`` of the accumulator row starting at ``row``."""
    left = b - 1 if b > 0 else n_alpha - 1
    right = b + 1 if b < n_alpha - 1 else 0
    return (acc[row + left] + acc[row + left + n_alpha] + acc[row + b] + acc[row + b + n_alpha]
            + acc[row + right] + acc[row + right + n_alpha])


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
    fold = np.empty(n_alpha + 2, dtype=np.int32)  # one row folded, padded circularly by one bin each side
    sums = np.empty(n_alpha, dtype=np.int32)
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
        # Cells in order (row-major), each smoothed as it is reached: the candidates' order is
        # the same as a scan of the whole smoothed accumulator.
        n_top = 0
        for m in range(n_model):
            row = m * n2
            fold_max = 0
            for b in range(n_alpha):
                f = acc[row + b] + acc[row + b + n_alpha]
                fold[b + 1] = f
                fold_max = max(fold_max, f)
            # A 3-bin sum is at most 3 x the row's largest bin: a row that cannot reach the best K is skipped
            # before its sums (the same cells as scanning them all).
            if fold_max <= 0 or (n_top == K and 3 * fold_max <= top_v[K - 1]):
                continue
            fold[0] = fold[n_alpha]
            fold[n_alpha + 1] = fold[1]
            row_max = 0
            for b in range(n_alpha):  # the row's sums first (vectorised); most rows cannot enter the best K
                v = fold[b] + fold[b + 1] + fold[b + 2]
                sums[b] = v
                row_max = max(row_max, v)
            if row_max <= 0 or (n_top == K and row_max <= top_v[K - 1]):
                continue
            for b in range(n_alpha):
                v = sums[b]
                if v <= 0 or (n_top == K and v <= top_v[K - 1]):
                    continue
                c = m * n_alpha + b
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
            if v >= _smoothed(acc, m * n2, left, n_alpha) and v >= _smoothed(acc, m * n2, right, n_alpha):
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
def align_rows(n):
    """:func:`.geometry.align_to_x` of (N, 3) float32 unit vectors: (N, 3, 3) float32, the same arithmetic
    (Rodrigues' formula from ``v = n x e_x``, the 3 x 3 products summed in order)."""
    N = n.shape[0]
    R = np.empty((N, 3, 3), dtype=np.float32)
    vx = np.zeros((3, 3), dtype=np.float32)
    zero, one = np.float32(0.0), np.float32(1.0)
    for i in range(N):
        v0 = n[i, 1] * zero - n[i, 2] * zero
        v1 = n[i, 2] * one - n[i, 0] * zero
        v2 = n[i, 0] * zero - n[i, 1] * one
        c = n[i, 0]
        vx[0, 1], vx[0, 2] = -v2, v1
        vx[1, 0], vx[1, 2] = v2, -v0
        vx[2, 0], vx[2, 1] = -v1, v0
        safe = max(one + c, np.float32(1e-9))
        for a in range(3):
            for b in range(3):
                s = vx[a, 0] * vx[0, b]
                s = s + vx[a, 1] * vx[1, b]
                s = s + vx[a, 2] * vx[2, b]
                e = one if a == b else zero
                R[i, a, b] = e + vx[a, b] + s / safe
        if c < np.float32(-1.0 + 1e-6):  # antiparallel: the rotation by pi about z
            for a in range(3):
                for b in range(3):
                    R[i, a, b] = zero
            R[i, 0, 0], R[i, 1, 1], R[i, 2, 2] = -one, -one, one
    return R


@numba.njit(cache=True, nogil=True)
def peak_poses(ref_pts, ref_R, model_ref_R, model_points, r_i, m_r, a, cos_a, sin_a, votes):
    """:func:`.voting._poses` of P peaks: R = R_s^T R_x(alpha) R_m, t = s_r - R m_r (float32, products summed in
    order, as torch's small batched matrix products), with cos and sin of each alpha bin from ``cos_a``,
    ``sin_a``. Returns (P, 3, 3) R, (P, 3) t and (P,) float32 votes."""
    P = r_i.shape[0]
    R = np.empty((P, 3, 3), dtype=np.float32)
    t = np.empty((P, 3), dtype=np.float32)
    v = np.empty(P, dtype=np.float32)
    rx = np.zeros((3, 3), dtype=np.float32)
    A = np.empty((3, 3), dtype=np.float32)
    rx[0, 0] = np.float32(1.0)
    for p in range(P):
        r, m = r_i[p], m_r[p]
        c, s = cos_a[a[p]], sin_a[a[p]]
        rx[1, 1], rx[1, 2], rx[2, 1], rx[2, 2] = c, -s, s, c
        for i in range(3):  # A = R_s^T R_x
            for j in range(3):
                acc = ref_R[r, 0, i] * rx[0, j]
                acc = acc + ref_R[r, 1, i] * rx[1, j]
                acc = acc + ref_R[r, 2, i] * rx[2, j]
                A[i, j] = acc
        for i in range(3):  # R = A R_m
            for j in range(3):
                acc = A[i, 0] * model_ref_R[m, 0, j]
                acc = acc + A[i, 1] * model_ref_R[m, 1, j]
                acc = acc + A[i, 2] * model_ref_R[m, 2, j]
                R[p, i, j] = acc
        for i in range(3):
            acc = R[p, i, 0] * model_points[m, 0]
            acc = acc + R[p, i, 1] * model_points[m, 1]
            acc = acc + R[p, i, 2] * model_points[m, 2]
            t[p, i] = ref_pts[r, i] - acc
        v[p] = np.float32(votes[p])
    return R, t, v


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


@numba.njit(cache=True, nogil=True)
def voxel_pick(points, normals, step):
    """:func:`.model.voxel_downsample_index` in one pass: the kept indices, in (cell key, side) order.

    Per occupied cell, its points split by the sign of their normal against the cell's first
    point's; of each side, the point nearest the side's mean (float32 sums in point order, as
    torch's ``index_add_``), the lowest index on ties.
    """
    n = points.shape[0]
    cell = np.empty((n, 3), dtype=np.int64)
    for i in range(n):
        for k in range(3):
            cell[i, k] = np.int64(np.floor(points[i, k] / step))  # float32 throughout (math.floor: via float64)
    lo = np.empty(3, dtype=np.int64)
    dims = np.empty(3, dtype=np.int64)
    for k in range(3):
        lo[k] = cell[:, k].min()
        dims[k] = cell[:, k].max() - lo[k] + 1
    key = np.empty(n, dtype=np.int64)
    for i in range(n):
        key[i] = ((cell[i, 0] - lo[0]) * dims[1] + (cell[i, 1] - lo[1])) * dims[2] + (cell[i, 2] - lo[2])
    order = np.argsort(key, kind="mergesort")  # stable: a cell's points in index order
    out = np.empty(n, dtype=np.int64)
    n_out = 0
    sums = np.zeros((2, 3), dtype=np.float32)
    counts = np.zeros(2, dtype=np.float32)
    a = 0
    while a < n:
        b = a
        while b < n and key[order[b]] == key[order[a]]:
            b += 1
        first = order[a]
        sums[:, :] = 0
        counts[:] = 0
        for p in range(a, b):
            i = order[p]
            side = 1 if (normals[i, 0] * normals[first, 0] + normals[i, 1] * normals[first, 1]
                         + normals[i, 2] * normals[first, 2]) < 0 else 0
            counts[side] += np.float32(1.0)
            for k in range(3):
                sums[side, k] += points[i, k]
        for side in range(2):
            if counts[side] == 0:
                continue
            m0 = sums[side, 0] / counts[side]
            m1 = sums[side, 1] / counts[side]
            m2 = sums[side, 2] / counts[side]
            best = np.float32(np.inf)
            pick = -1
            for p in range(a, b):
                i = order[p]
                s = 1 if (normals[i, 0] * normals[first, 0] + normals[i, 1] * normals[first, 1]
                          + normals[i, 2] * normals[first, 2]) < 0 else 0
                if s != side:
                    continue
                d0, d1, d2 = points[i, 0] - m0, points[i, 1] - m1, points[i, 2] - m2
                d = d0 * d0 + d1 * d1 + d2 * d2  # squared, float32, in the torch code's order
                if d < best:  # the lowest index of the nearest (order is by index within a cell)
                    best = d
                    pick = i
            out[n_out] = pick
            n_out += 1
        a = b
    return out[:n_out]


@numba.njit(cache=True, nogil=True)
def region_points(points, normals, ok, region, core):
    """The cloud's valid points inside ``region``, row by row (as boolean indexing orders them): (N, 3) points,
    (N, 3) normals and (N,) bool, whether each is in ``core`` as well. points, normals: (h, w, 3) float32;
    ok, region, core: (h, w) bool."""
    h, w = ok.shape
    n = 0
    for y in range(h):
        for x in range(w):
            if ok[y, x] and region[y, x]:
                n += 1
    pts = np.empty((n, 3), dtype=np.float32)
    nrm = np.empty((n, 3), dtype=np.float32)
    inner = np.empty(n, dtype=np.bool_)
    k = 0
    for y in range(h):
        for x in range(w):
            if ok[y, x] and region[y, x]:
                for c in range(3):
                    pts[k, c] = points[y, x, c]
                    nrm[k, c] = normals[y, x, c]
                inner[k] = core[y, x]
                k += 1
    return pts, nrm, inner


@numba.njit(cache=True, nogil=True)
def consistency(R, t, mp, mn, depth, normals, normal_valid, region, has_region, fx, fy, cx, cy, tol, cos_lim,
                x0, y0, out):
    """:func:`.refine.consistency_scores` per pose (float32 arithmetic), into ``out`` (H,)."""
    H_img, W_img = depth.shape
    h_win, w_win = normal_valid.shape
    for h in range(R.shape[0]):
        facing_in = 0
        supported = 0
        violating = 0
        for m in range(mp.shape[0]):
            px = mp[m, 0] * R[h, 0, 0] + mp[m, 1] * R[h, 0, 1] + mp[m, 2] * R[h, 0, 2] + t[h, 0]
            py = mp[m, 0] * R[h, 1, 0] + mp[m, 1] * R[h, 1, 1] + mp[m, 2] * R[h, 1, 2] + t[h, 1]
            pz = mp[m, 0] * R[h, 2, 0] + mp[m, 1] * R[h, 2, 1] + mp[m, 2] * R[h, 2, 2] + t[h, 2]
            nx = mn[m, 0] * R[h, 0, 0] + mn[m, 1] * R[h, 0, 1] + mn[m, 2] * R[h, 0, 2]
            ny = mn[m, 0] * R[h, 1, 0] + mn[m, 1] * R[h, 1, 1] + mn[m, 2] * R[h, 1, 2]
            nz = mn[m, 0] * R[h, 2, 0] + mn[m, 1] * R[h, 2, 1] + mn[m, 2] * R[h, 2, 2]
            if not (nx * px + ny * py + nz * pz < 0) or not (pz > 0):
                continue
            z = max(pz, np.float32(1e-6))
            u = np.int64(np.rint(px / z * fx + cx))
            v = np.int64(np.rint(py / z * fy + cy))
            if u < 0 or u >= W_img or v < 0 or v >= H_img:
                continue
            facing_in += 1
            z_obs = depth[v, u]
            if not (z_obs > 0):
                continue
            diff = pz - z_obs
            if diff < -tol:
                violating += 1
                continue
            if not (abs(diff) < tol):
                continue
            un, vn = u - x0, v - y0
            if un < 0 or un >= w_win or vn < 0 or vn >= h_win:
                continue
            if not normal_valid[vn, un]:
                continue
            if has_region and not region[vn, un]:
                continue
            if normals[vn, un, 0] * nx + normals[vn, un, 1] * ny + normals[vn, un, 2] * nz > cos_lim:
                supported += 1
        score = np.float32(supported - violating) / np.float32(max(facing_in, 1))
        out[h] = min(max(score, np.float32(0.0)), np.float32(1.0))


@numba.njit(cache=True, nogil=True)
def scene_pairs(points, normals, refs, ref_R, radius2, sin_tol, cos_tol, skip_planar):
    """The voting pairs of :func:`.voting._chunk_pairs` (dense search) and their geometry, in one pass.

    Pairs (reference position r, point j != refs[r]) closer than the radius, in row-major order, as
    torch's ``nonzero`` lists them; ``pos`` numbers them among all such pairs (``total``), which is
    what the seeded partner sample draws over. Kept: non-zero distance and (with ``skip_planar``) not
    near-coplanar. The float32 arithmetic of :func:`.features.pair_geometry`, term by term.
    Returns (r, pos, dist, c1, c2, c3, y, z, total).
    """
    R = refs.shape[0]
    S = points.shape[0]
    cap = 1024
    r_out = np.empty(cap, dtype=np.int64)
    pos_out = np.empty(cap, dtype=np.int64)
    geo = np.empty((cap, 6), dtype=np.float32)
    n = 0
    total = 0
    one = np.float32(1.0)
    tiny = np.float32(1e-9)
    for r in range(R):
        i = refs[r]
        p0, p1, p2 = points[i, 0], points[i, 1], points[i, 2]
        n0, n1, n2 = normals[i, 0], normals[i, 1], normals[i, 2]
        for j in range(S):
            d0 = points[j, 0] - p0
            d1 = points[j, 1] - p1
            d2 = points[j, 2] - p2
            dd = d0 * d0 + d1 * d1 + d2 * d2
            if not (dd < radius2) or j == i:
                continue
            pos = total
            total += 1
            dist = np.sqrt(dd)  # float32 (correctly rounded, as float64's sqrt rounded to float32)
            if not (dist > 0):
                continue
            inv = one / max(dist, tiny)
            c1 = (n0 * d0 + n1 * d1 + n2 * d2) * inv
            c2 = (normals[j, 0] * d0 + normals[j, 1] * d1 + normals[j, 2] * d2) * inv
            c3 = n0 * normals[j, 0] + n1 * normals[j, 1] + n2 * normals[j, 2]
            if skip_planar and abs(c1) < sin_tol and abs(c2) < sin_tol and c3 > cos_tol:
                continue
            if n == cap:
                cap *= 2
                r_out = _grow_i(r_out, cap)
                pos_out = _grow_i(pos_out, cap)
                geo = _grow_f(geo, cap)
            r_out[n] = r
            pos_out[n] = pos
            geo[n, 0] = dist
            geo[n, 1] = c1
            geo[n, 2] = c2
            geo[n, 3] = c3
            geo[n, 4] = ref_R[r, 1, 0] * d0 + ref_R[r, 1, 1] * d1 + ref_R[r, 1, 2] * d2
            geo[n, 5] = ref_R[r, 2, 0] * d0 + ref_R[r, 2, 1] * d1 + ref_R[r, 2, 2] * d2
            n += 1
    return r_out[:n], pos_out[:n], geo[:n], total


@numba.njit(cache=True, nogil=True)
def partner_pick(u, pos, r_local, geo, n_refs, max_partners):
    """The seeded partner sample of :func:`.voting._compiled_pairs`: pair i stays if ``u[pos[i]]`` is below its
    reference's share, ``max_partners`` over the reference's informative pairs (at most 1; float32, as torch's
    ``max_partners / n``, a reciprocal times ``max_partners``). Returns the kept pairs' r_local and geo rows."""
    count = np.zeros(n_refs, dtype=np.int64)
    for i in range(r_local.shape[0]):
        count[r_local[i]] += 1
    one = np.float32(1.0)
    share = np.empty(n_refs, dtype=np.float32)
    for r in range(n_refs):
        share[r] = min(one / np.float32(max(count[r], 1)) * np.float32(max_partners), one)
    n = 0
    for i in range(r_local.shape[0]):
        if u[pos[i]] < share[r_local[i]]:
            n += 1
    r_out = np.empty(n, dtype=np.int64)
    geo_out = np.empty((n, geo.shape[1]), dtype=np.float32)
    k = 0
    for i in range(r_local.shape[0]):
        if u[pos[i]] < share[r_local[i]]:
            r_out[k] = r_local[i]
            for c in range(geo.shape[1]):
                geo_out[k, c] = geo[i, c]
            k += 1
    return r_out, geo_out


@numba.njit(cache=True, nogil=True)
def _grow_i(a, cap):
    b = np.empty(cap, dtype=a.dtype)
    b[:len(a)] = a
    return b


@numba.njit(cache=True, nogil=True)
def _grow_f(a, cap):
    b = np.empty((cap, a.shape[1]), dtype=a.dtype)
    b[:len(a)] = a
    return b


@numba.njit(cache=True, nogil=True)
def organised(z_raw, x0, y0, fx, fy, cx, cy, smooth_radius, normal_radius, max_jump):
    """:func:`.scene.organised_cloud` of a float32 depth window in one pass: (h, w, 3) points, normals, (h, w) ok.

    The torch code's float32 arithmetic in its order: box sums along rows then columns (zero padded),
    the valid-weighted mean and variance, the smoothing rule, back-projection, then normals from
    central differences, term by term.
    """
    h, w = z_raw.shape
    f32 = np.float32
    zero = f32(0.0)
    z = z_raw.copy()
    if smooth_radius > 0:
        r = smooth_radius
        rows = np.zeros((3, h + 2 * r, w), dtype=np.float32)
        for i in range(-r, h + r):
            for j in range(w):
                a0 = zero
                a1 = zero
                a2 = zero
                for k in range(-r, r + 1):
                    jj = j + k
                    if i < 0 or i >= h or jj < 0 or jj >= w:
                        v0 = zero
                        v1 = zero
                        v2 = zero
                    else:
                        zz = z_raw[i, jj]
                        ok = zz > 0
                        v0 = zz if ok else zero
                        v1 = f32(1.0) if ok else zero
                        v2 = zz * zz if ok else zero
                    if k == -r:
                        a0, a1, a2 = v0, v1, v2
                    else:
                        a0 += v0
                        a1 += v1
                        a2 += v2
                rows[0, i + r, j] = a0
                rows[1, i + r, j] = a1
                rows[2, i + r, j] = a2
        for i in range(h):
            for j in range(w):
                s0 = rows[0, i, j]
                s1 = rows[1, i, j]
                s2 = rows[2, i, j]
                for k in range(1, 2 * r + 1):
                    s0 += rows[0, i + k, j]
                    s1 += rows[1, i + k, j]
                    s2 += rows[2, i + k, j]
                n = max(s1, f32(1.0))
                mean = s0 / n
                var = max(s2 / n - mean * mean, zero)
                zz = z_raw[i, j]
                if zz > 0 and f32(math.sqrt(var)) < max_jump * zz * f32(0.5):
                    z[i, j] = mean
    pts = np.empty((h, w, 3), dtype=np.float32)
    for i in range(h):
        fv = (f32(y0 + i) - cy) / fy
        for j in range(w):
            pts[i, j, 0] = (f32(x0 + j) - cx) / fx * z[i, j]
            pts[i, j, 1] = fv * z[i, j]
            pts[i, j, 2] = z[i, j]
    normals = np.zeros((h, w, 3), dtype=np.float32)
    good = np.zeros((h, w), dtype=np.bool_)
    r = normal_radius
    if h > 2 * r and w > 2 * r:
        for i in range(r, h - r):
            for j in range(r, w - r):
                zc = z[i, j]
                if not (z_raw[i, j] > 0):
                    continue
                lim = max_jump * zc
                bad = False
                for zn in (z[i, j + r], z[i, j - r], z[i + r, j], z[i - r, j]):
                    if not (zn > 0) or not (abs(zn - zc) < lim):
                        bad = True
                if bad:
                    continue
                du0 = pts[i, j + r, 0] - pts[i, j - r, 0]
                du1 = pts[i, j + r, 1] - pts[i, j - r, 1]
                du2 = pts[i, j + r, 2] - pts[i, j - r, 2]
                dv0 = pts[i + r, j, 0] - pts[i - r, j, 0]
                dv1 = pts[i + r, j, 1] - pts[i - r, j, 1]
                dv2 = pts[i + r, j, 2] - pts[i - r, j, 2]
                n0 = dv1 * du2 - dv2 * du1
                n1 = dv2 * du0 - dv0 * du2
                n2 = dv0 * du1 - dv1 * du0
                length = f32(math.sqrt(n0 * n0 + n1 * n1 + n2 * n2))
                if not (length > 0):
                    continue
                inv = max(length, f32(1e-12))
                n0 = n0 / inv
                n1 = n1 / inv
                n2 = n2 / inv
                if n0 * pts[i, j, 0] + n1 * pts[i, j, 1] + n2 * pts[i, j, 2] > 0:
                    n0, n1, n2 = -n0, -n1, -n2
                normals[i, j, 0] = n0
                normals[i, j, 1] = n1
                normals[i, j, 2] = n2
                good[i, j] = True
    return pts, normals, good


@numba.njit(cache=True, nogil=True, inline="always")
def _angle32(c):
    """:func:`.features._angle` of one float32 cosine."""
    c = min(max(c, np.float32(-1.0)), np.float32(1.0))
    s2 = max(np.float32(1.0) - c * c, np.float32(0.0))
    return np.float32(math.atan2(math.sqrt(np.float64(s2)), np.float64(c)))


@numba.njit(cache=True, nogil=True)
def pair_keys(r_local, geo, dist_step, angle_step, n_angle, n_alpha, n_keys, offsets, max_bucket, dedupe):
    """The rest of :func:`.voting._chunk_pairs` for pairs' geometry (dist, c1, c2, c3, y, z float32 rows):
    features, their keys (:func:`.features.feature_key`) and alpha bins (:func:`.features.alpha_bin`) in
    the torch code's float32 arithmetic, keys past the table dropped, one vote per (reference, key, alpha
    bin) with ``dedupe`` (in sorted order, as ``torch.unique``), then each key's bucket: the pairs with a
    non-empty one (of at most ``max_bucket`` entries when > 0). Returns (r_local, a_s, lo, count) int64.
    """
    n = len(r_local)
    f32 = np.float32
    top = f32(n_angle - 1)
    na = f32(n_angle)
    pi = f32(math.pi)
    two_pi = f32(2.0 * math.pi)
    nal = f32(n_alpha)
    zero = f32(0.0)
    rs = np.empty(n, dtype=np.int64)
    ks = np.empty(n, dtype=np.int64)
    als = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(n):
        q1 = min(max(np.floor(_angle32(geo[i, 1]) / angle_step), zero), top)
        q2 = min(max(np.floor(_angle32(geo[i, 2]) / angle_step), zero), top)
        q3 = min(max(np.floor(_angle32(geo[i, 3]) / angle_step), zero), top)
        key = np.floor(geo[i, 0] / dist_step) * na + q1
        key = (key * na + q2) * na + q3
        k = np.int64(key)
        if k >= n_keys:
            continue
        theta = f32(math.atan2(np.float64(geo[i, 5]), np.float64(geo[i, 4])))
        a = np.int64(np.floor((theta + pi) / two_pi * nal))
        a = min(max(a, 0), n_alpha - 1)
        rs[m] = r_local[i]
        ks[m] = k
        als[m] = a
        m += 1
    if dedupe:
        combo = np.empty(m, dtype=np.int64)
        for i in range(m):
            combo[i] = (rs[i] * n_keys + ks[i]) * n_alpha + als[i]
        uniq = np.unique(combo)
        m = len(uniq)
        for i in range(m):
            u = uniq[i]
            als[i] = u % n_alpha
            ks[i] = (u // n_alpha) % n_keys
            rs[i] = u // (n_alpha * n_keys)
    out_r = np.empty(m, dtype=np.int64)
    out_a = np.empty(m, dtype=np.int64)
    out_lo = np.empty(m, dtype=np.int64)
    out_c = np.empty(m, dtype=np.int64)
    o = 0
    for i in range(m):
        lo = offsets[ks[i]]
        c = offsets[ks[i] + 1] - lo
        if c <= 0 or (max_bucket > 0 and c > max_bucket):
            continue
        out_r[o] = rs[i]
        out_a[o] = als[i]
        out_lo[o] = lo
        out_c[o] = c
        o += 1
    return out_r[:o], out_a[:o], out_lo[:o], out_c[:o]


@numba.njit(cache=True, nogil=True, inline="always")
def _mat_quat(m, q):
    """``geometry.matrix_to_quaternion`` of one 3x3 rotation (float64) into q (w, x, y, z), w >= 0."""
    t = m[0, 0] + m[1, 1] + m[2, 2]
    best = 0
    top = t
    for k in range(3):
        if m[k, k] > top:
            top = m[k, k]
            best = k + 1
    if best == 0:
        q[0], q[1], q[2], q[3] = 1 + t, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]
    elif best == 1:
        q[0], q[1], q[2], q[3] = m[2, 1] - m[1, 2], 1 + 2 * m[0, 0] - t, m[0, 1] + m[1, 0], m[0, 2] + m[2, 0]
    elif best == 2:
        q[0], q[1], q[2], q[3] = m[0, 2] - m[2, 0], m[0, 1] + m[1, 0], 1 + 2 * m[1, 1] - t, m[1, 2] + m[2, 1]
    else:
        q[0], q[1], q[2], q[3] = m[1, 0] - m[0, 1], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], 1 + 2 * m[2, 2] - t
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    s = 1.0 / n if q[0] >= 0 else -1.0 / n
    for k in range(4):
        q[k] *= s


@numba.njit(cache=True, nogil=True)
def cluster_full(R, t, votes, syms, cos_half, dist_thresh, max_clusters):
    """:func:`.clustering.cluster_poses` of poses already in seeding order (most votes first), in float64.

    Each pose's symmetric variants (quaternion ``q(R) q(S_k)``, translation ``t + R s_k``), the greedy
    assignment of :func:`cluster_assign`, then each cluster's vote-weighted mean of its members'
    sign-aligned best variants, as a rotation. Returns (C, 3, 3) R, (C, 3) t, (C,) votes, (C,) sizes.
    """
    P = R.shape[0]
    K = syms.shape[0]
    q_var = np.empty((P, K, 4))
    t_var = np.empty((P, K, 3))
    qs = np.empty((K, 4))
    m = np.empty((3, 3))
    q = np.empty(4)
    for k in range(K):
        for i in range(3):
            for j in range(3):
                m[i, j] = syms[k, i, j]
        _mat_quat(m, q)
        qs[k] = q
    for p in range(P):
        for i in range(3):
            for j in range(3):
                m[i, j] = R[p, i, j]
        _mat_quat(m, q)
        aw, ax, ay, az = q[0], q[1], q[2], q[3]
        for k in range(K):
            bw, bx, by, bz = qs[k, 0], qs[k, 1], qs[k, 2], qs[k, 3]
            q_var[p, k, 0] = aw * bw - ax * bx - ay * by - az * bz
            q_var[p, k, 1] = aw * bx + ax * bw + ay * bz - az * by
            q_var[p, k, 2] = aw * by - ax * bz + ay * bw + az * bx
            q_var[p, k, 3] = aw * bz + ax * by - ay * bx + az * bw
            for i in range(3):
                t_var[p, k, i] = (t[p, i] + m[i, 0] * syms[k, 0, 3] + m[i, 1] * syms[k, 1, 3]
                                  + m[i, 2] * syms[k, 2, 3])
    ids, best, sign = cluster_assign(q_var, t_var, cos_half, dist_thresh, max_clusters)
    C = 0
    for p in range(P):
        C = max(C, ids[p] + 1)
    q_sum = np.zeros((C, 4))
    t_sum = np.zeros((C, 3))
    w_sum = np.zeros(C)
    sizes = np.zeros(C, dtype=np.int64)
    for p in range(P):
        c = ids[p]
        if c < 0:
            continue
        w = np.float64(votes[p])
        b = best[p]
        for i in range(4):
            q_sum[c, i] += q_var[p, b, i] * sign[p] * w
        for i in range(3):
            t_sum[c, i] += t_var[p, b, i] * w
        w_sum[c] += w
        sizes[c] += 1
    R_out = np.empty((C, 3, 3))
    t_out = np.empty((C, 3))
    for c in range(C):
        n = math.sqrt(q_sum[c, 0] ** 2 + q_sum[c, 1] ** 2 + q_sum[c, 2] ** 2 + q_sum[c, 3] ** 2)
        w, x, y, z = q_sum[c, 0] / n, q_sum[c, 1] / n, q_sum[c, 2] / n, q_sum[c, 3] / n
        R_out[c, 0, 0], R_out[c, 0, 1], R_out[c, 0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
        R_out[c, 1, 0], R_out[c, 1, 1], R_out[c, 1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
        R_out[c, 2, 0], R_out[c, 2, 1], R_out[c, 2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
        for i in range(3):
            t_out[c, i] = t_sum[c, i] / w_sum[c]
    return R_out, t_out, w_sum, sizes


@numba.njit(cache=True, nogil=True)
def near_any(points, centres, reach2):
    """(N,) bool: which float32 points lie closer than sqrt(reach2) to any of the centres (term-by-term squares)."""
    n = points.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        for c in range(centres.shape[0]):
            d0 = points[i, 0] - centres[c, 0]
            d1 = points[i, 1] - centres[c, 1]
            d2 = points[i, 2] - centres[c, 2]
            if d0 * d0 + d1 * d1 + d2 * d2 < reach2:
                out[i] = True
                break
    return out


@numba.njit(cache=True, nogil=True)
def near_pick(points, normals, centres, reach2, step):
    """:func:`near_any`'s points (and normals), then their :func:`voxel_pick` at ``step``: the fine ICP samples of
    ``PPFVoting._fine_points`` in one call."""
    near = near_any(points, centres, reach2)
    idx = np.flatnonzero(near)
    if len(idx) == 0:
        return np.zeros((0, 3), dtype=np.float32), np.zeros((0, 3), dtype=np.float32)
    p, n = points[idx], normals[idx]
    keep = voxel_pick(p, n, step)
    return p[keep], n[keep]


@numba.njit(cache=True, nogil=True)
def near_sample(points, normals, centres, reach2, prio, max_points):
    """Each pose's scene points near its model centre, a seeded sample of at most ``max_points``.

    Pose h takes the points closer than sqrt(reach2) to ``centres[h]``, ordered by ``prio[h]`` (uniform
    draws; a stable sort), the first ``max_points`` of them. Returns (H, S, 3) points, normals and (H, S)
    use, S the most any pose takes; a pose's unused columns are zero.
    """
    H = centres.shape[0]
    n = points.shape[0]
    near = np.zeros((H, n), dtype=np.bool_)
    counts = np.zeros(H, dtype=np.int64)
    for h in range(H):
        for i in range(n):
            d0 = points[i, 0] - centres[h, 0]
            d1 = points[i, 1] - centres[h, 1]
            d2 = points[i, 2] - centres[h, 2]
            if d0 * d0 + d1 * d1 + d2 * d2 < reach2:
                near[h, i] = True
                counts[h] += 1
    S = 0
    for h in range(H):
        S = max(S, min(counts[h], max_points))
    q = np.zeros((H, S, 3), dtype=np.float32)
    qn = np.zeros((H, S, 3), dtype=np.float32)
    use = np.zeros((H, S), dtype=np.bool_)
    for h in range(H):
        idx = np.empty(counts[h], dtype=np.int64)
        k = 0
        for i in range(n):
            if near[h, i]:
                idx[k] = i
                k += 1
        order = np.argsort(prio[h, idx], kind="mergesort")
        for s in range(min(counts[h], S)):
            i = idx[order[s]]
            for c in range(3):
                q[h, s, c] = points[i, c]
                qn[h, s, c] = normals[i, c]
            use[h, s] = True
    return q, qn, use


@numba.njit(cache=True, nogil=True)
def window_rays(windows, steps, R, origins, fx, fy, cx, cy):
    """Rays of every pose's window (``render.pixel_rays`` at its step), moved into the object's frame.

    windows: (P, 4) x0, y0, x1, y1; steps: (P,); R: (P, 3, 3) float32 object-to-camera rotations; origins:
    (P, 3) float32 ray origins ``-R^T t``. Returns (N, 6) float32 rays, pose after pose, row-major in each.
    """
    P = windows.shape[0]
    n = 0
    for p in range(P):
        s = steps[p]
        n += ((windows[p, 2] - windows[p, 0] + s - 1) // s) * ((windows[p, 3] - windows[p, 1] + s - 1) // s)
    rays = np.empty((n, 6), dtype=np.float32)
    k = 0
    for p in range(P):
        s = steps[p]
        for y in range(windows[p, 1], windows[p, 3], s):
            dy = (np.float32(y) - cy) / fy
            for x in range(windows[p, 0], windows[p, 2], s):
                dx = (np.float32(x) - cx) / fx
                rays[k, 0] = origins[p, 0]
                rays[k, 1] = origins[p, 1]
                rays[k, 2] = origins[p, 2]
                for j in range(3):  # R^T d
                    rays[k, 3 + j] = dx * R[p, 0, j] + dy * R[p, 1, j] + R[p, 2, j]
                k += 1
    return rays


@numba.njit(cache=True, nogil=True)
def hull_windows(hull, R, t, fx, fy, cx, cy, width, height):
    """:func:`posekit.render.projected_window` of each of P poses: (P, 4) int64 x0, y0, x1, y1 and (P,) bool, False
    where the window is None.

    hull: (V, 3) float64 vertices; R: (P, 3, 3), t: (P, 3) float64. The same arithmetic, point by point.
    """
    P = R.shape[0]
    out = np.zeros((P, 4), dtype=np.int64)
    ok = np.zeros(P, dtype=np.bool_)
    for p in range(P):
        front = 0
        behind = 0
        u0, v0, u1, v1 = np.inf, np.inf, -np.inf, -np.inf
        for i in range(hull.shape[0]):
            x = hull[i, 0] * R[p, 0, 0] + hull[i, 1] * R[p, 0, 1] + hull[i, 2] * R[p, 0, 2] + t[p, 0]
            y = hull[i, 0] * R[p, 1, 0] + hull[i, 1] * R[p, 1, 1] + hull[i, 2] * R[p, 1, 2] + t[p, 1]
            z = hull[i, 0] * R[p, 2, 0] + hull[i, 1] * R[p, 2, 1] + hull[i, 2] * R[p, 2, 2] + t[p, 2]
            if z <= 1e-6:
                behind += 1
                continue
            front += 1
            u = fx * x / z + cx
            v = fy * y / z + cy
            u0, v0, u1, v1 = min(u0, u), min(v0, v), max(u1, u), max(v1, v)
        if behind > 0:
            if front > 0:
                out[p, 2], out[p, 3] = width, height
                ok[p] = True
            continue
        x0, y0 = max(0, int(np.floor(u0))), max(0, int(np.floor(v0)))
        x1, y1 = min(width, int(np.ceil(u1)) + 1), min(height, int(np.ceil(v1)) + 1)
        if x1 > x0 and y1 > y0:
            out[p, 0], out[p, 1], out[p, 2], out[p, 3] = x0, y0, x1, y1
            ok[p] = True
    return out, ok


@numba.njit(cache=True, nogil=True)
def mask_scores(t_hit, windows, steps, depth, mask, tol):
    """:func:`.refine._mask_score` of every pose from its rendered window (``t_hit`` as :func:`window_rays` lays it)."""
    P = windows.shape[0]
    out = np.zeros(P)
    k = 0
    for p in range(P):
        s = steps[p]
        n_r = 0
        with_depth = 0
        agree = 0
        violate = 0
        for y in range(windows[p, 1], windows[p, 3], s):
            for x in range(windows[p, 0], windows[p, 2], s):
                r = t_hit[k]
                k += 1
                if not np.isfinite(r):
                    r = np.float32(0.0)
                o = depth[y, x]
                m = mask[y, x]
                if m and o > 0:
                    with_depth += 1
                if r > 0:
                    n_r += 1
                    if o > 0:
                        diff = r - o
                        if m and abs(diff) < tol:
                            agree += 1
                        if diff < -tol:
                            violate += 1
        if n_r > 0 and with_depth > 0:
            out[p] = min(max(agree / with_depth * (1.0 - violate / n_r), 0.0), 1.0)
    return out


@numba.njit(cache=True, nogil=True)
def raster_windows(V, F, cull, R, t, windows, steps, fx, fy, cx, cy):
    """Depth of a mesh at several poses, each in its window at its step, by z-buffered rasterisation.

    The same samples as :func:`window_rays` cast into the mesh: pixel (x0 + s i, y0 + s j) of
    pose p's window is the ray through that pixel's centre, and its depth is the nearest
    triangle's there, interpolated in 1/z (exact for the triangle's plane). A sample on a shared
    edge counts for both triangles (no gaps). ``cull``: skip the triangles turned away from the
    camera, valid for closed, outward-wound meshes (``render.closed_outward``), about half the work.

    V: (N, 3) vertices (float32 as a Mesh holds them, read as float64); F: (M, 3) int32 faces;
    R: (P, 3, 3) float64 and t: (P, 3) float64
    object-to-camera poses; windows: (P, 4) x0, y0, x1, y1; steps: (P,).
    Returns (n,) float32 depths (inf: no triangle), pose after pose and row-major in each as
    :func:`window_rays` lays out its rays, and (P,) bool: False for a pose with a vertex at or behind
    the camera plane, whose samples are left at inf (cast rays for it instead).
    """
    P = R.shape[0]
    N = V.shape[0]
    M = F.shape[0]
    n = 0
    for p in range(P):
        s = steps[p]
        n += ((windows[p, 2] - windows[p, 0] + s - 1) // s) * ((windows[p, 3] - windows[p, 1] + s - 1) // s)
    out = np.full(n, np.inf, dtype=np.float32)
    ok = np.ones(P, dtype=np.bool_)
    gu = np.empty(N)
    gv = np.empty(N)
    iz = np.empty(N)
    k = 0
    for p in range(P):
        x0 = windows[p, 0]
        y0 = windows[p, 1]
        s = steps[p]
        w = (windows[p, 2] - x0 + s - 1) // s
        h = (windows[p, 3] - y0 + s - 1) // s
        base = k
        k += w * h
        ax, bx, ay, by = fx / s, (cx - x0) / s, fy / s, (cy - y0) / s  # camera coordinates -> sample grid
        behind = False
        for i in range(N):
            v0, v1, v2 = np.float64(V[i, 0]), np.float64(V[i, 1]), np.float64(V[i, 2])
            z = R[p, 2, 0] * v0 + R[p, 2, 1] * v1 + R[p, 2, 2] * v2 + t[p, 2]
            if z <= 1e-6:
                behind = True
                break
            q = 1.0 / z
            iz[i] = q
            gu[i] = ax * (R[p, 0, 0] * v0 + R[p, 0, 1] * v1 + R[p, 0, 2] * v2 + t[p, 0]) * q + bx
            gv[i] = ay * (R[p, 1, 0] * v0 + R[p, 1, 1] * v1 + R[p, 1, 2] * v2 + t[p, 1]) * q + by
        if behind:
            ok[p] = False
            continue
        for f in range(M):
            a, b, c = F[f, 0], F[f, 1], F[f, 2]
            ua, ub, uc = gu[a], gu[b], gu[c]
            va, vb, vc = gv[a], gv[b], gv[c]
            area = (ub - ua) * (vc - va) - (uc - ua) * (vb - va)
            if area == 0.0 or (cull and area > 0.0):  # image y points down: front faces wind negatively
                continue
            # np.floor / np.ceil: one instruction each (math.floor and math.ceil go through libm calls)
            i0 = max(0, int(np.ceil(min(ua, min(ub, uc)))))
            i1 = min(w - 1, int(np.floor(max(ua, max(ub, uc)))))
            j0 = max(0, int(np.ceil(min(va, min(vb, vc)))))
            j1 = min(h - 1, int(np.floor(max(va, max(vb, vc)))))
            if i0 > i1 or j0 > j1:
                continue
            inv = 1.0 / area
            # Barycentrics of a and b, affine in the sample (i, j): l = c + di * i + dj * j.
            d0i, d0j = (vb - vc) * inv, (uc - ub) * inv
            c0 = ((vc - vb) * ub - (uc - ub) * vb) * inv
            d1i, d1j = (vc - va) * inv, (ua - uc) * inv
            c1 = ((va - vc) * uc - (ua - uc) * vc) * inv
            za, zb, zc = iz[a], iz[b], iz[c]
            for j in range(j0, j1 + 1):
                row = base + j * w
                l0 = c0 + d0j * j + d0i * i0
                l1 = c1 + d1j * j + d1i * i0
                for i in range(i0, i1 + 1):
                    l2 = 1.0 - l0 - l1
                    if l0 >= -1e-9 and l1 >= -1e-9 and l2 >= -1e-9:
                        depth = np.float32(1.0 / (l0 * za + l1 * zb + l2 * zc))
                        if depth < out[row + i]:
                            out[row + i] = depth
                    l0 += d0i
                    l1 += d1i
    return out, ok
