"""Back-to-front replay of the compositing kernel (gradients per Gaussian and background) and the expected-depth
vector-Jacobian product."""

from __future__ import annotations

import numpy as np

from twoxplat.render.backends.cpu.common import (
    _ALPHA_MIN,
    _ED_EPS,
    _F32,
    _FASTMATH,
    _HALF,
    _MAX_ALPHA,
    _ONE,
    _REC_FEAT,
    _ZERO,
    TILE,
)
from twoxplat.render.backends.cpu.jit import njit, prange
from twoxplat.render.backends.cpu.lanes import _BLOCK, _LANE_X, _LANE_Y, _NL, _NP, _exp_neg, _lane_index, _tile_box


@njit(inline="always", fastmath=_FASTMATH)
def _sum16(buf, o):
    """``buf[o:o + 16].sum()`` as a tree (4 dependent adds instead of 15; no array view in the hot loop)."""
    a0, a1, a2, a3 = buf[o] + buf[o + 8], buf[o + 1] + buf[o + 9], buf[o + 2] + buf[o + 10], buf[o + 3] + buf[o + 11]
    a4, a5, a6, a7 = buf[o + 4] + buf[o + 12], buf[o + 5] + buf[o + 13], buf[o + 6] + buf[o + 14], buf[o + 7] + buf[o + 15]
    return ((a0 + a4) + (a2 + a6)) + ((a1 + a5) + (a3 + a7))


_B_INV, _B_W, _B_M = _NL, np.uint64(2) * _NL, np.uint64(3) * _NL  # backward buffer layout (after t at 0)
_B_VA, _B_GS, _B_G6 = np.uint64(4) * _NL, np.uint64(5) * _NL, np.uint64(6) * _NL
_B_GF = np.uint64(12) * _NL


@njit(parallel=True, fastmath=_FASTMATH, error_model="numpy", cache=True)
def _backward(rec, D, offsets, ids, slot_offsets, width, height, t_final, last_in, backgrounds, v_colors,
              v_alphas, grads, v_bg_parts):
    """Back-to-front replay of :func:`_forward` given ∂L/∂colours ``v_colors [C, H, W, D]`` and ∂L/∂alphas
    ``v_alphas [C, H, W, 1]``. Adds (∂mx, ∂my, ∂a, ∂b, ∂c, ∂o, ∂feats...) of every Gaussian into
    ``grads[slot, g]`` and ∂L/∂background into ``v_bg_parts[slot] [C, D]`` (float64)."""
    tiles_x = (width + TILE - 1) // TILE
    n_tiles = tiles_x * ((height + TILE - 1) // TILE)
    for s in prange(slot_offsets.shape[0] - 1):
        T = np.empty(TILE * TILE, np.float32)
        vt = np.empty(TILE * TILE, np.float32)  # ∂L/∂T_final · T_final
        last = np.empty(TILE * TILE, np.int32)
        block_last = np.empty(TILE, np.int32)  # max(last) of each block: later Gaussians cannot touch it
        # One buffer (see _forward): per-block lane scratch (t, 1/(1-α), weight, gradient mask, ∂L/∂α, G = exp(-σ)),
        # per-lane gradient sums of one Gaussian in one tile (6 parameters, D features), then per pixel ∂L/∂acc and
        # "behind" (Σ weight·feature of the Gaussians behind).
        vo0 = _B_GF + np.uint64(D) * _NL
        be0 = vo0 + np.uint64(D) * _NP
        buf = np.empty(int(be0 + np.uint64(D) * _NP), np.float32)
        g_sums, g_end = int(_B_G6), int(vo0)  # the per-lane gradient sums: 6 parameters then D features
        for j in range(slot_offsets[s], slot_offsets[s + 1]):
            cam, px0, py0, px1, py1 = _tile_box(j, tiles_x, n_tiles, width, height)
            last[:] = -1
            T[:] = _ONE
            vt[:] = _ZERO
            buf[:] = _ZERO
            k_max = -1
            for py in range(py0, py1):
                for px in range(px0, px1):
                    p = _lane_index(py - py0, px - px0)
                    tf = t_final[cam, py, px]
                    T[p] = tf
                    last[p] = last_in[cam, py, px]
                    k_max = max(k_max, last_in[cam, py, px])
                    v_t = -v_alphas[cam, py, px, 0]  # colours = acc + T·bg, alphas = 1 − T
                    for d in range(D):
                        vc = v_colors[cam, py, px, d]
                        buf[int(vo0) + d * TILE * TILE + p] = vc
                        v_t += vc * backgrounds[cam, d]
                        v_bg_parts[s, cam, d] += np.float64(vc) * np.float64(tf)
                    vt[p] = v_t * tf
            for blk in range(TILE):
                block_last[blk] = last[blk * TILE:(blk + 1) * TILE].max()
            fx0 = _F32(px0) + _HALF
            fy0 = _F32(py0) + _HALF
            for k in range(k_max, offsets[j] - 1, -1):
                g = ids[k]
                mx, my, a, b, c, o = rec[g, 0], rec[g, 1], rec[g, 2], rec[g, 3], rec[g, 4], rec[g, 5]
                lx0 = max(rec[g, 6] - _F32(px0), _ZERO)
                lx1 = min(rec[g, 7], _F32(px1)) - _F32(px0)
                ly0 = max(rec[g, 8] - _F32(py0), _ZERO)
                ly1 = min(rec[g, 9], _F32(py1)) - _F32(py0)
                kk = np.int32(k)
                touched = False
                for by in range(int(ly0) // _BLOCK, (int(ly1) - 1) // _BLOCK + 1):
                    for bx in range(int(lx0) // _BLOCK, (int(lx1) - 1) // _BLOCK + 1):
                        if kk > block_last[by * (TILE // _BLOCK) + bx]:  # exact: every lane would add zeros
                            continue
                        if not touched:
                            for i in range(g_sums, g_end):
                                buf[i] = _ZERO
                            touched = True
                        base = np.uint64(by * (TILE // _BLOCK) + bx) * _NL
                        ox, oy = _F32(bx * _BLOCK), _F32(by * _BLOCK)
                        for i in range(_NL):
                            p = base + i
                            li = ox + _LANE_X[i]
                            lj = oy + _LANE_Y[i]
                            dx = mx - (fx0 + li)
                            dy = my - (fy0 + lj)
                            sigma = _HALF * (a * dx * dx + c * dy * dy) + b * dx * dy
                            gauss = _exp_neg(sigma)
                            raw = o * gauss
                            alpha = min(_MAX_ALPHA, raw)
                            inside = (li >= lx0) & (li < lx1) & (lj >= ly0) & (lj < ly1)
                            ok = inside & (sigma >= _ZERO) & (alpha >= _ALPHA_MIN) & (kk <= last[p])
                            inv = _ONE / (_ONE - alpha)
                            t = T[p] * inv  # transmittance in front of this Gaussian
                            T[p] = t if ok else T[p]
                            okf = _ONE if ok else _ZERO
                            buf[i] = t
                            buf[_B_INV + i] = inv
                            buf[_B_W + i] = alpha * t * okf
                            buf[_B_M + i] = okf if raw <= _MAX_ALPHA else _ZERO  # a clamped α has no σ/o gradient
                            buf[_B_VA + i] = -vt[p] * inv
                            buf[_B_GS + i] = gauss
                        for d in range(D):
                            f = rec[g, _REC_FEAT + d]
                            off = np.uint64(d) * _NP + base
                            goff = np.uint64(d) * _NL
                            for i in range(_NL):
                                vod = buf[vo0 + off + i]
                                buf[_B_VA + i] += vod * (f * buf[i] - buf[be0 + off + i] * buf[_B_INV + i])
                                buf[be0 + off + i] += f * buf[_B_W + i]
                                buf[_B_GF + goff + i] += buf[_B_W + i] * vod
                        for i in range(_NL):
                            dx = mx - (fx0 + (ox + _LANE_X[i]))
                            dy = my - (fy0 + (oy + _LANE_Y[i]))
                            v_alpha = buf[_B_VA + i] * buf[_B_M + i]
                            v_sigma = -o * buf[_B_GS + i] * v_alpha
                            buf[_B_G6 + i] += (a * dx + b * dy) * v_sigma
                            buf[_B_G6 + _NL + i] += (b * dx + c * dy) * v_sigma
                            buf[_B_G6 + 2 * _NL + i] += _HALF * dx * dx * v_sigma
                            buf[_B_G6 + 3 * _NL + i] += dx * dy * v_sigma
                            buf[_B_G6 + 4 * _NL + i] += _HALF * dy * dy * v_sigma
                            buf[_B_G6 + 5 * _NL + i] += buf[_B_GS + i] * v_alpha
                if touched:
                    for q in range(6 + D):
                        grads[s, g, q] += _sum16(buf, g_sums + q * TILE)


@njit(parallel=True, cache=True)
def _expected_depth_vjp(v_colors, v_alphas, raw, t_final):
    """Gradients with respect to the colours and alphas before :func:`_expected_depth`, given those after it
    (new arrays): ∂/∂raw = g / α', ∂/∂α += −g·raw / α'² where α ≥ 1e-10 (torch's division and clamp_min rules)."""
    C, H, W, D = v_colors.shape
    vc = v_colors.copy()
    va = v_alphas.copy()
    for task in prange(C * H):
        c, y = task // H, task % H
        for x in range(W):
            alpha = _ONE - t_final[c, y, x]
            a = max(alpha, _ED_EPS)
            g = v_colors[c, y, x, D - 1]
            vc[c, y, x, D - 1] = g / a
            if alpha >= _ED_EPS:
                va[c, y, x, 0] -= g * raw[c, y, x] / (a * a)
    return vc, va
