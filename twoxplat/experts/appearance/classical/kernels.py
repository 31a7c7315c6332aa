"""numba kernels of the plane sweep: one fused pass per depth plane (warp, windowed ZNCC, best-k aggregation).

Fusing the steps keeps each plane's buffers in cache; the same computation as separate torch ops is 10-20x
slower on a small CPU. Images are float32 ``[H, W]``; pixel centres sit at ``+0.5`` (corner-origin coordinates).
"""

from __future__ import annotations

import numpy as np

# Imported through the renderer's CPU backend, which points numba's cache at a writable folder before numba loads.
from twoxplat.render.backends.cpu.jit import njit, prange

_F32 = np.float32


@njit(cache=True, fastmath=True)
def _running_mean(src, dst, radius):
    """``dst[i]`` = mean of ``src[i - r .. i + r]`` clipped to the 1-D array (a running sum)."""
    n = src.shape[0]
    acc = _F32(0.0)
    for i in range(min(radius, n - 1) + 1):
        acc += src[i]
    for i in range(n):
        lo, hi = i - radius, i + radius
        dst[i] = acc / _F32(min(hi, n - 1) - max(lo, 0) + 1)
        if hi + 1 < n:
            acc += src[hi + 1]
        if lo >= 0:
            acc -= src[lo]


@njit(cache=True, fastmath=True)
def box_mean(img, radius, row, out):
    """Mean of each channel of ``img`` ``[C, H, W]`` over the ``(2r+1)²`` window clipped to the image.

    ``row`` ``[C, H, W]`` is scratch space; the result goes to ``out`` ``[C, H, W]`` (separable: rows, then
    columns).
    """
    C, H, W = img.shape
    for c in range(C):
        for y in range(H):
            _running_mean(img[c, y], row[c, y], radius)
        for x in range(W):
            _running_mean(row[c, :, x], out[c, :, x], radius)


@njit(parallel=True, cache=True, fastmath=True)
def sweep_costs(ref, srcs, a, b, depths, radius, k, out):
    """Aggregated matching cost of every depth plane.

    Args:
        ref: ``[H, W]`` reference gray image. srcs: ``[S, H, W]`` source gray images.
        a, b: ``[S, 3, H·W]`` and ``[S, 3]``: the homogeneous source pixel of reference pixel p at depth d is
            ``d·a[s, :, p] + b[s]``.
        depths: ``[D]`` plane depths (reference camera z). radius: ZNCC window half-size. k: sources averaged.
        out: ``[D, H, W]`` receives the mean of the k smallest ``1 - ZNCC`` over the sources, where a window that
            leaves a source image (or lies behind it) costs 2.
    """
    S, H, W = srcs.shape
    D = depths.shape[0]
    stats_in = np.empty((2, H, W), np.float32)
    stats_in[0] = ref
    stats_in[1] = ref * ref
    stats = np.empty((2, H, W), np.float32)
    box_mean(stats_in, radius, np.empty((2, H, W), np.float32), stats)
    mu_r = stats[0]
    var_r = np.maximum(stats[1] - mu_r * mu_r, _F32(0.0))
    for di in prange(D):
        d = depths[di]
        best = np.full((k, H, W), _F32(2.0), np.float32)
        # Channels: warped w, w², w·ref, inside-the-source flag.
        chans = np.zeros((4, H, W), np.float32)
        row = np.empty((4, H, W), np.float32)
        means = np.empty((4, H, W), np.float32)
        for s in range(S):
            src = srcs[s]
            for y in range(H):
                for x in range(W):
                    p = y * W + x
                    pz = d * a[s, 2, p] + b[s, 2]
                    chans[0, y, x] = _F32(0.0)
                    chans[1, y, x] = _F32(0.0)
                    chans[2, y, x] = _F32(0.0)
                    chans[3, y, x] = _F32(0.0)
                    if pz <= 1e-6:
                        continue
                    # Continuous pixel index: the centre of pixel i is at i (coordinate i + 0.5).
                    u = (d * a[s, 0, p] + b[s, 0]) / pz - _F32(0.5)
                    v = (d * a[s, 1, p] + b[s, 1]) / pz - _F32(0.5)
                    if u < -0.5 or v < -0.5 or u > W - 0.5 or v > H - 0.5:
                        continue
                    u = min(max(u, _F32(0.0)), _F32(W - 1))
                    v = min(max(v, _F32(0.0)), _F32(H - 1))
                    x0 = min(int(u), W - 2) if W > 1 else 0
                    y0 = min(int(v), H - 2) if H > 1 else 0
                    fx = u - x0
                    fy = v - y0
                    x1 = min(x0 + 1, W - 1)
                    y1 = min(y0 + 1, H - 1)
                    top = src[y0, x0] * (1 - fx) + src[y0, x1] * fx
                    bot = src[y1, x0] * (1 - fx) + src[y1, x1] * fx
                    w = top * (1 - fy) + bot * fy
                    chans[0, y, x] = w
                    chans[1, y, x] = w * w
                    chans[2, y, x] = w * ref[y, x]
                    chans[3, y, x] = _F32(1.0)
            box_mean(chans, radius, row, means)
            for y in range(H):
                for x in range(W):
                    c = _F32(2.0)
                    if means[3, y, x] > 0.999:
                        mw = means[0, y, x]
                        var_w = max(means[1, y, x] - mw * mw, _F32(0.0))
                        cov = means[2, y, x] - mw * mu_r[y, x]
                        ncc = cov / np.sqrt(var_w * var_r[y, x] + _F32(1e-8))
                        c = _F32(1.0) - min(max(ncc, _F32(-1.0)), _F32(1.0))
                    for i in range(k):  # insertion into the sorted k best
                        lo = min(best[i, y, x], c)
                        c = max(best[i, y, x], c)
                        best[i, y, x] = lo
        for y in range(H):
            for x in range(W):
                acc = _F32(0.0)
                for i in range(k):
                    acc += best[i, y, x]
                out[di, y, x] = acc / _F32(k)


@njit(parallel=True, cache=True, fastmath=True)
def pick_planes(cost, exclude, best, c_best, c_minus, c_plus, c_second):
    """Per pixel of ``cost`` ``[D, H, W]``: the winning plane ``best`` ``[H, W]`` (int), its cost, the costs of the
    planes either side (the winner's own cost at the ends of the range) and the best cost more than ``exclude``
    planes away from the winner (4 when there is none)."""
    D, H, W = cost.shape
    for y in prange(H):
        for x in range(W):
            bi = 0
            for d in range(1, D):
                if cost[d, y, x] < cost[bi, y, x]:
                    bi = d
            best[y, x] = bi
            c_best[y, x] = cost[bi, y, x]
            c_minus[y, x] = cost[max(bi - 1, 0), y, x]
            c_plus[y, x] = cost[min(bi + 1, D - 1), y, x]
            second = _F32(4.0)
            for d in range(D):
                if abs(d - bi) > exclude and cost[d, y, x] < second:
                    second = cost[d, y, x]
            c_second[y, x] = second
