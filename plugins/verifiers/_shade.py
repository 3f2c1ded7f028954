"""The compiled shading pass of :class:`.raycast.TexturedRaycaster` (numba; imported only when it runs).

One pass per ray hit instead of a dozen (K, P, 3) numpy temporaries and fancy-index writes: depth,
the hit's model point, and its colour (texture, vertex colours or gray, times the camera-light
shading). Every value is computed with numpy's own types and operation order (float32 texture
coordinates and albedo, float64 shading, numpy's rounding, and the order in which numpy's
reductions and einsum add three terms), so the renders are the numpy path's bit for bit;
tests/plugins/verifiers/test_raycast.py checks that.
"""
from __future__ import annotations

import numba
import numpy as np

__all__ = ["shade"]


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
