"""The compiled passes of :class:`.raycast.TexturedRaycaster`: its rasteriser and its shading (numba; imported
only when they run).

One pass per ray hit instead of a dozen (K, P, 3) numpy temporaries and fancy-index writes: depth,
the hit's model point, and its colour (texture, vertex colours or gray, times the camera-light
shading). Every value is computed with numpy's own types and operation order (float32 texture
coordinates and albedo, float64 shading, numpy's rounding, and the order in which numpy's
reductions and einsum add three terms), so the renders are the numpy path's bit for bit;
tests/plugins/verifiers/test_raycast.py checks that.

:func:`raster_hits` sets up its triangles as the PPF plugin's ``raster_windows`` does, written
again on purpose: numba's on-disk cache (``cache=True``) does not notice a change in a compiled
function imported from another file, so a kernel calling a shared helper would keep running the
helper's old code after an edit. Each module of compiled kernels therefore calls only its own.
"""
from __future__ import annotations

import numba
import numpy as np

__all__ = ["shade", "raster_hits"]


@numba.njit(cache=True, nogil=True)
def _sum3_f32(a, b, c):
    # numpy's sum of three float32s along an axis (add.reduce, np.linalg.norm): ((a + b) + c), in float32
    return np.float32(np.float32(a + b) + c)


@numba.njit(cache=True, nogil=True)
def shade(t_hit, normals, prim, bary, local, origins, sel, faces, uv, texture, colors, mode, ambient,
          rgb, depth, points):
    """Fill ``rgb`` (K, HW, 3) uint8, ``depth`` (K, HW) float32 and ``points`` (K, HW, 3) float32 (zeroed)
    at pixels ``sel`` (n,) from a cast of K x n rays.

    t_hit (K, n) float32, normals (K, n, 3) float32, prim (K, n) uint32, bary (K, n, 2) float32: the cast;
    local (K, n, 3) float64 ray directions in the model frame, origins (K, 3) float64; faces (F, 3) int64;
    mode 0: texture (H, W, 3) float32 at ``uv`` (V, 2) float32; 1: vertex ``colors`` (V, 3) float32; 2: gray.
    """
    K, n = t_hit.shape
    one = np.float32(1.0)
    th, tw = texture.shape[0], texture.shape[1]
    fw, fh = np.float32(tw - 1), np.float32(th - 1)
    for k in range(K):
        for i in range(n):
            t = t_hit[k, i]
            if not np.isfinite(t):
                continue
            p = sel[i]
            depth[k, p] = t
            td = np.float64(t)
            lx, ly, lz = local[k, i, 0], local[k, i, 1], local[k, i, 2]
            points[k, p, 0] = np.float32(origins[k, 0] + td * lx)
            points[k, p, 1] = np.float32(origins[k, 1] + td * ly)
            points[k, p, 2] = np.float32(origins[k, 2] + td * lz)
            nx, ny, nz = normals[k, i, 0], normals[k, i, 1], normals[k, i, 2]
            # np.einsum("ni,ni->n") of float32 normals and float64 directions sums the products as (x + z) + y
            dot = (np.float64(nx) * lx + np.float64(nz) * lz) + np.float64(ny) * ly
            norm_l = np.sqrt((lx * lx + ly * ly) + lz * lz)
            norm_n = np.sqrt(_sum3_f32(nx * nx, ny * ny, nz * nz))
            den = norm_l * np.float64(norm_n)
            if den < 1e-12:
                den = 1e-12
            light = ambient + (1.0 - ambient) * (abs(dot) / den)
            b1, b2 = bary[k, i, 0], bary[k, i, 1]
            w0 = np.float32(np.float32(one - b1) - b2)
            f = prim[k, i]
            c0, c1, c2 = faces[f, 0], faces[f, 1], faces[f, 2]
            for ch in range(3):
                if mode == 0:
                    if ch == 0:
                        u = _sum3_f32(uv[c0, 0] * w0, uv[c1, 0] * b1, uv[c2, 0] * b2)
                        v = _sum3_f32(uv[c0, 1] * w0, uv[c1, 1] * b1, uv[c2, 1] * b2)
                        col = min(max(np.round(np.float32(u * fw)), np.float32(0.0)), fw)
                        row = min(max(np.round(np.float32(np.float32(one - v) * fh)), np.float32(0.0)), fh)
                        ci, ri = np.int64(col), np.int64(row)
                    a = texture[ri, ci, ch]
                elif mode == 1:
                    a = _sum3_f32(colors[c0, ch] * w0, colors[c1, ch] * b1, colors[c2, ch] * b2)
                else:
                    a = np.float32(153.0)
                val = np.float64(a) * light
                if val < 0.0:
                    val = 0.0
                elif val > 255.0:
                    val = 255.0
                rgb[k, p, ch] = np.uint8(val)


def warm() -> None:
    """Compile :func:`shade` (or load it from numba's cache) before the first image: one tiny hit, with
    read-only texture coordinates (a textured mesh's) and with writable ones (the untextured modes')."""
    f32 = np.float32
    uv = np.zeros((3, 2), f32)
    for writable in (True, False):
        uv.flags.writeable = writable
        shade(np.ones((1, 1), f32), np.ones((1, 1, 3), f32), np.zeros((1, 1), np.uint32), np.zeros((1, 1, 2), f32),
              np.ones((1, 1, 3)), np.zeros((1, 3)), np.zeros(1, np.int64), np.arange(3, dtype=np.int64)[None], uv,
              np.zeros((1, 1, 3), f32), np.zeros((1, 3), f32), 0, 0.45, np.zeros((1, 1, 3), np.uint8),
              np.zeros((1, 1), f32), np.zeros((1, 1, 3), f32))
    tri = np.array([[0.0, 0.0, 100.0], [10.0, 0.0, 100.0], [0.0, 10.0, 100.0]], f32)
    raster_hits(tri, np.arange(3, dtype=np.int64)[None], np.zeros((1, 3), f32), np.eye(3)[None], np.zeros((1, 3)),
                100.0, 100.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 4, 4, np.arange(16, dtype=np.int64))


@numba.njit(cache=True, nogil=True)
def raster_hits(V, F, FN, R, t, fx, fy, cx, cy, u0, v0, su, sv, w, h, sel):
    """What a ray cast through every pixel of a regular (h, w) grid reports, by z-buffered rasterisation.

    Pixel (i, j) of the grid is the ray through image point (u0 + su * j, v0 + sv * i) (the grids of
    :func:`.raycast.pixel_grid`). For each of the K poses (R (K, 3, 3), t (K, 3) float64,
    object-to-camera, mm) and each selected pixel ``sel`` (n,) of the h * w: the hit's ray parameter
    (the camera z, the rays having z = 1; inf: no triangle), its triangle's unit normal ``FN`` (M, 3)
    float32 in the model frame, the triangle's index and the hit's barycentric coordinates (b1, b2) of the
    triangle's 2nd and 3rd corners, perspective-correct: what open3d's ``cast_rays`` returns as t_hit,
    primitive_normals, primitive_ids and primitive_uvs. The nearest triangle wins; a pixel centre on an
    edge shared by two triangles counts for both (no gaps), the first in face order at equal depth.

    V: (N, 3) vertices (mm, read as float64); F: (M, 3) int64 faces. Returns t_hit (K, n) float32,
    normals (K, n, 3) float32, prim (K, n) uint32, bary (K, n, 2) float32 and ok (K,) bool: False for a
    pose with a vertex at or behind the camera plane, whose pixels are left empty (ray cast it instead).
    """
    K = R.shape[0]
    N = V.shape[0]
    M = F.shape[0]
    n = sel.shape[0]
    t_hit = np.full((K, n), np.inf, dtype=np.float32)
    normals = np.zeros((K, n, 3), dtype=np.float32)
    prim = np.zeros((K, n), dtype=np.uint32)
    bary = np.zeros((K, n, 2), dtype=np.float32)
    ok = np.ones(K, dtype=np.bool_)
    gu = np.empty(N)
    gv = np.empty(N)
    iz = np.empty(N)
    zbuf = np.empty(h * w)
    face = np.empty(h * w, dtype=np.int64)
    b1s = np.empty(h * w)
    b2s = np.empty(h * w)
    ax, bx, ay, by = fx / su, (cx - u0) / su, fy / sv, (cy - v0) / sv  # camera coordinates -> grid
    for k in range(K):
        behind = False
        for i in range(N):
            x0, x1, x2 = np.float64(V[i, 0]), np.float64(V[i, 1]), np.float64(V[i, 2])
            z = R[k, 2, 0] * x0 + R[k, 2, 1] * x1 + R[k, 2, 2] * x2 + t[k, 2]
            if z <= 1e-6:
                behind = True
                break
            q = 1.0 / z
            iz[i] = q
            gu[i] = ax * (R[k, 0, 0] * x0 + R[k, 0, 1] * x1 + R[k, 0, 2] * x2 + t[k, 0]) * q + bx
            gv[i] = ay * (R[k, 1, 0] * x0 + R[k, 1, 1] * x1 + R[k, 1, 2] * x2 + t[k, 1]) * q + by
        if behind:
            ok[k] = False
            continue
        zbuf[:] = np.inf
        face[:] = -1
        for f in range(M):
            a, b, c = F[f, 0], F[f, 1], F[f, 2]
            ua, ub, uc = gu[a], gu[b], gu[c]
            va, vb, vc = gv[a], gv[b], gv[c]
            area = (ub - ua) * (vc - va) - (uc - ua) * (vb - va)
            if area == 0.0:
                continue
            i0 = max(0, int(np.ceil(min(ua, min(ub, uc)))))
            i1 = min(w - 1, int(np.floor(max(ua, max(ub, uc)))))
            j0 = max(0, int(np.ceil(min(va, min(vb, vc)))))
            j1 = min(h - 1, int(np.floor(max(va, max(vb, vc)))))
            if i0 > i1 or j0 > j1:
                continue
            inv = 1.0 / area
            # screen barycentrics of a and b, affine in the pixel (i, j)
            d0i, d0j = (vb - vc) * inv, (uc - ub) * inv
            c0 = ((vc - vb) * ub - (uc - ub) * vb) * inv
            d1i, d1j = (vc - va) * inv, (ua - uc) * inv
            c1 = ((va - vc) * uc - (ua - uc) * vc) * inv
            za, zb, zc = iz[a], iz[b], iz[c]
            for j in range(j0, j1 + 1):
                row = j * w
                for i in range(i0, i1 + 1):
                    l0 = c0 + d0j * j + d0i * i
                    l1 = c1 + d1j * j + d1i * i
                    l2 = 1.0 - l0 - l1
                    if l0 >= -1e-9 and l1 >= -1e-9 and l2 >= -1e-9:
                        s = l0 * za + l1 * zb + l2 * zc
                        depth = 1.0 / s
                        if depth < zbuf[row + i]:
                            zbuf[row + i] = depth
                            face[row + i] = f
                            b1s[row + i] = l1 * zb * depth  # perspective-correct: screen weight x 1/z, renormalised
                            b2s[row + i] = l2 * zc * depth
        for m in range(n):
            p = sel[m]
            f = face[p]
            if f < 0:
                continue
            t_hit[k, m] = np.float32(zbuf[p])
            prim[k, m] = np.uint32(f)
            bary[k, m, 0] = np.float32(b1s[p])
            bary[k, m, 1] = np.float32(b2s[p])
            normals[k, m, 0] = FN[f, 0]
            normals[k, m, 1] = FN[f, 1]
            normals[k, m, 2] = FN[f, 2]
    return t_hit, normals, prim, bary, ok
