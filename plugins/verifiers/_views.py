"""The compiled scoring pass of :meth:`.views.ViewDatabase.score` (numba; imported only when it runs).

From the descriptor distances of the scene keypoints to the database on, one pass instead of a
dozen (J, P) numpy temporaries and a ``np.maximum.at``: each scene keypoint's nearest database
descriptors and typical distance, their agreement, and per candidate pose the projection, the
viewing-angle test and the best weight per scene keypoint. The same arithmetic as the numpy
path, term by term (float64, the same operations), so the counts are the same but where a
rounding of the last bit decides a threshold.
"""
from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["view_support", "warm"]


@numba.njit(cache=True, nogil=True, inline="always")
def _distance(d, na, nb, s, c, binary):
    if binary:
        return d[s, c]
    return max(np.float32(np.float32(na[s] + nb[c]) - np.float32(np.float32(2.0) * d[s, c])), np.float32(0.0))


@numba.njit(cache=True, nogil=True)
def view_support(d, na, nb, ref_cols, nearest, ratio, binary, points, seen, T, scene_img, K, tol, cos_lim):
    """(J,) hard and (J,) soft counts of :meth:`.views.ViewDatabase.score`.

    d: (Ns, M) float32: Hamming distances when ``binary``, else the dot products of the scene's and the
    database's descriptors, with their squared norms na (Ns,) and nb (M,) float32 (the squared distance
    ``na + nb - 2 d`` as :func:`.features.distances` rounds it, without its three temporaries); ref_cols: (C,) int64 columns
    the typical distance is the median over; nearest: candidates per scene keypoint; points, seen:
    (M, 3) float64 database model points and viewing directions; T: (J, 4, 4) float64 candidate poses;
    scene_img: (Ns, 2) float64 scene keypoints' image pixels; K: (3, 3) float64.
    """
    ns, m = d.shape
    J = T.shape[0]
    k = min(nearest, m)
    best = np.zeros((J, ns))
    idx = np.empty(k, np.int64)
    val = np.empty(k, np.float64)
    refs = np.empty(len(ref_cols), np.float32)
    ratio32, tiny = np.float32(ratio), np.float32(1e-9)
    one, zero = np.float32(1.0), np.float32(0.0)
    for s in range(ns):
        # the k nearest columns (by value; insertion into a sorted list of k)
        n_in = 0
        for c in range(m):
            x = np.float64(_distance(d, na, nb, s, c, binary))
            if n_in == k and x >= val[k - 1]:
                continue
            pos = n_in if n_in < k else k - 1
            while pos > 0 and val[pos - 1] > x:
                val[pos] = val[pos - 1]
                idx[pos] = idx[pos - 1]
                pos -= 1
            val[pos] = x
            idx[pos] = c
            if n_in < k:
                n_in += 1
        # numpy's float32 arithmetic: square roots, the median, the ratio and the agreement in float32
        for r in range(len(ref_cols)):
            x = _distance(d, na, nb, s, ref_cols[r], binary)
            refs[r] = x if binary else np.float32(math.sqrt(x))
        h = len(refs) // 2
        part = np.partition(refs, h)
        if len(refs) % 2:
            ref = part[h]
        else:  # numpy's median: the mean of the two middle values, in float32
            ref = np.float32(np.float32(part[:h].max() + part[h]) / np.float32(2.0))
        lim = max(np.float32(ratio32 * ref), tiny)
        u_s, v_s = scene_img[s, 0], scene_img[s, 1]
        for q in range(k):
            near = np.float32(val[q]) if binary else np.float32(math.sqrt(np.float32(val[q])))
            a = min(max(np.float32(one - np.float32(near / lim)), zero), one)
            if a <= zero:
                continue
            p = idx[q]
            X0, X1, X2 = points[p, 0], points[p, 1], points[p, 2]
            for j in range(J):
                c0 = T[j, 0, 0] * X0 + T[j, 0, 1] * X1 + T[j, 0, 2] * X2 + T[j, 0, 3]
                c1 = T[j, 1, 0] * X0 + T[j, 1, 1] * X1 + T[j, 1, 2] * X2 + T[j, 1, 3]
                c2 = T[j, 2, 0] * X0 + T[j, 2, 1] * X1 + T[j, 2, 2] * X2 + T[j, 2, 3]
                if c2 <= 0.0:
                    continue
                z = max(c2, 1e-6)
                du = K[0, 0] * c0 / z + K[0, 2] - u_s
                dv = K[1, 1] * c1 / z + K[1, 2] - v_s
                err = math.sqrt(du * du + dv * dv)
                if not err < tol:
                    continue
                # the camera centre in model coordinates, -R^T t, minus the point
                e0 = -(T[j, 0, 0] * T[j, 0, 3] + T[j, 1, 0] * T[j, 1, 3] + T[j, 2, 0] * T[j, 2, 3]) - X0
                e1 = -(T[j, 0, 1] * T[j, 0, 3] + T[j, 1, 1] * T[j, 1, 3] + T[j, 2, 1] * T[j, 2, 3]) - X1
                e2 = -(T[j, 0, 2] * T[j, 0, 3] + T[j, 1, 2] * T[j, 1, 3] + T[j, 2, 2] * T[j, 2, 3]) - X2
                norm = max(math.sqrt(e0 * e0 + e1 * e1 + e2 * e2), 1e-9)
                if (e0 * seen[p, 0] + e1 * seen[p, 1] + e2 * seen[p, 2]) / norm < cos_lim:
                    continue
                w = np.float64(a) * (1.0 - (err / tol) ** 2)
                if w > best[j, s]:
                    best[j, s] = w
    hard = np.zeros(J, np.int64)
    soft = np.zeros(J)
    for j in range(J):
        for s in range(ns):
            if best[j, s] > 0.0:
                hard[j] += 1
                soft[j] += best[j, s]
    return hard, soft


def warm() -> None:
    """Compile :func:`view_support` (or load it from numba's cache) on a tiny problem, before the first image."""
    f32, f64 = np.float32, np.float64
    view_support(np.ones((1, 2), f32), np.ones(1, f32), np.ones(2, f32), np.arange(2), 1, 0.7, False,
                 np.zeros((2, 3), f64), np.ones((2, 3), f64), np.eye(4)[None], np.zeros((1, 2), f64), np.eye(3),
                 5.0, 0.5)
