"""Back-to-front replay of the compositing kernel (gradients per Gaussian and background) and the expected-depth
vector-Jacobian product."""

from __future__ import annotations

import numpy as np

from twoxplat.render.backends.cpu.common import (ALPHA_CAP, ALPHA_MIN, ED_EPS, F32, FASTMATH, HALF, ONE, REC_FEAT,
                                                 TILE, ZERO)
from twoxplat.render.backends.cpu.jit import njit, prange
from twoxplat.render.backends.cpu.lanes import BLOCK, LANE_X, LANE_Y, NL, NPIX, exp_neg, lane_index, tile_box


@njit(inline="always", fastmath=FASTMATH)
def _sum16(buf, o):
    """``buf[o:o + 16].sum()`` as a tree (4 dependent adds instead of 15; no array view in the hot loop)."""
    a0, a1, a2, a3 = buf[o] + buf[o + 8], buf[o + 1] + buf[o + 9], buf[o + 2] + buf[o + 10], buf[o + 3] + buf[o + 11]
    a4, a5, a6, a7 = buf[o + 4] + buf[o + 12], buf[o + 5] + buf[o + 13], buf[o + 6] + buf[o + 14], buf[o + 7] + buf[o + 15]
    return ((a0 + a4) + (a2 + a6)) + ((a1 + a5) + (a3 + a7))


_B_INV, _B_W, _B_M = NL, np.uint64(2) * NL, np.uint64(3) * NL  # backward buffer layout (after t at 0)
_B_VA, _B_GS, _B_G6 = np.uint64(4) * NL, np.uint64(5) * NL, np.uint64(6) * NL
_B_GF = np.uint64(12) * NL


@njit(parallel=True, fastmath=FASTMATH, error_model="numpy", cache=True)
def rasterize_bwd(rec, D, offsets, ids, slot_offsets, width, height, t_final, last_in, backgrounds, v_colors,
                  v_alphas, grads, v_bg_parts):
    """Back-to-front replay of :func:`rasterize_fwd` given ∂L/∂colours ``v_colors [C, H, W, D]`` and ∂L/∂alphas
    ``v_alphas [C, H, W, 1]``, with the forward pass's ``t_final [C, H, W]`` and ``last_in [C, H, W]``. Adds
    (∂mx, ∂my, ∂a, ∂b, ∂c, ∂o, ∂feats...) of every Gaussian into ``grads [S, C·N, 6 + D]`` (per slot, records in
    depth-rank order) and ∂L/∂background into ``v_bg_parts [S, C, D]`` (float64)."""
    tiles_x = (width + TILE - 1) // TILE
    n_tiles = tiles_x * ((height + TILE - 1) // TILE)
    for s in prange(slot_offsets.shape[0] - 1):
        T = np.empty(TILE * TILE, np.float32)
        vt = np.empty(TILE * TILE, np.float32)  # ∂L/∂T_final · T_final
        last = np.empty(TILE * TILE, np.int32)
        block_last = np.empty(TILE, np.int32)  # max(last) of each block: later Gaussians cannot touch it
        # One buffer (see rasterize_fwd): per-block lane scratch (t, 1/(1-α), weight, gradient mask, ∂L/∂α,
        # G = exp(-σ)), per-lane gradient sums of one Gaussian in one tile (6 parameters, D features), then per
        # pixel ∂L/∂acc and "behind" (Σ weight·feature of the Gaussians behind).
        vo0 = _B_GF + np.uint64(D) * NL
        be0 = vo0 + np.uint64(D) * NPIX
        buf = np.empty(int(be0 + np.uint64(D) * NPIX), np.float32)
        g_sums, g_end = int(_B_G6), int(vo0)  # the per-lane gradient sums: 6 parameters then D features
        for j in range(slot_offsets[s], slot_offsets[s + 1]):
            cam, px0, py0, px1, py1 = tile_box(j, tiles_x, n_tiles, width, height)
            last[:] = -1
            T[:] = ONE
            vt[:] = ZERO
            buf[:] = ZERO
            k_max = -1
            for py in range(py0, py1):
                for px in range(px0, px1):
                    p = lane_index(py - py0, px - px0)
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
            fx0 = F32(px0) + HALF
            fy0 = F32(py0) + HALF
            for k in range(k_max, offsets[j] - 1, -1):
                g = ids[k]
                mx, my, a, b, c, o = rec[g, 0], rec[g, 1], rec[g, 2], rec[g, 3], rec[g, 4], rec[g, 5]
                lx0 = max(rec[g, 6] - F32(px0), ZERO)
                lx1 = min(rec[g, 7], F32(px1)) - F32(px0)
                ly0 = max(rec[g, 8] - F32(py0), ZERO)
                ly1 = min(rec[g, 9], F32(py1)) - F32(py0)
                kk = np.int32(k)
                touched = False
                for by in range(int(ly0) // BLOCK, (int(ly1) - 1) // BLOCK + 1):
                    for bx in range(int(lx0) // BLOCK, (int(lx1) - 1) // BLOCK + 1):
                        if kk > block_last[by * (TILE // BLOCK) + bx]:  # exact: every lane would add zeros
                            continue
                        if not touched:
                            for i in range(g_sums, g_end):
                                buf[i] = ZERO
                            touched = True
                        base = np.uint64(by * (TILE // BLOCK) + bx) * NL
                        ox, oy = F32(bx * BLOCK), F32(by * BLOCK)
                        for i in range(NL):
                            p = base + i
                            li = ox + LANE_X[i]
                            lj = oy + LANE_Y[i]
                            dx = mx - (fx0 + li)
                            dy = my - (fy0 + lj)
                            # alpha as forward.py computes it, recomputed rather than stored (a float per
                            # Gaussian and pixel): the one deliberate repeat of the forward kernel
                            sigma = HALF * (a * dx * dx + c * dy * dy) + b * dx * dy
                            gauss = exp_neg(sigma)
                            raw = o * gauss
                            alpha = min(ALPHA_CAP, raw)
                            inside = (li >= lx0) & (li < lx1) & (lj >= ly0) & (lj < ly1)
                            ok = inside & (sigma >= ZERO) & (alpha >= ALPHA_MIN) & (kk <= last[p])
                            inv = ONE / (ONE - alpha)
                            t = T[p] * inv  # transmittance in front of this Gaussian
                            T[p] = t if ok else T[p]
                            okf = ONE if ok else ZERO
                            buf[i] = t
                            buf[_B_INV + i] = inv
                            buf[_B_W + i] = alpha * t * okf
                            buf[_B_M + i] = okf if raw <= ALPHA_CAP else ZERO  # a clamped α has no σ/o gradient
                            buf[_B_VA + i] = -vt[p] * inv
                            buf[_B_GS + i] = gauss
                        for d in range(D):
                            f = rec[g, REC_FEAT + d]
                            off = np.uint64(d) * NPIX + base
                            goff = np.uint64(d) * NL
                            for i in range(NL):
                                vod = buf[vo0 + off + i]
                                buf[_B_VA + i] += vod * (f * buf[i] - buf[be0 + off + i] * buf[_B_INV + i])
                                buf[be0 + off + i] += f * buf[_B_W + i]
                                buf[_B_GF + goff + i] += buf[_B_W + i] * vod
                        for i in range(NL):
                            dx = mx - (fx0 + (ox + LANE_X[i]))
                            dy = my - (fy0 + (oy + LANE_Y[i]))
                            v_alpha = buf[_B_VA + i] * buf[_B_M + i]
                            v_sigma = -o * buf[_B_GS + i] * v_alpha
                            buf[_B_G6 + i] += (a * dx + b * dy) * v_sigma
                            buf[_B_G6 + NL + i] += (b * dx + c * dy) * v_sigma
                            buf[_B_G6 + 2 * NL + i] += HALF * dx * dx * v_sigma
                            buf[_B_G6 + 3 * NL + i] += dx * dy * v_sigma
                            buf[_B_G6 + 4 * NL + i] += HALF * dy * dy * v_sigma
                            buf[_B_G6 + 5 * NL + i] += buf[_B_GS + i] * v_alpha
                if touched:
                    for q in range(6 + D):
                        grads[s, g, q] += _sum16(buf, g_sums + q * TILE)


@njit(parallel=True, cache=True)
def expected_depth_vjp(v_colors, v_alphas, raw, t_final):
    """Gradients with respect to the colours and alphas before :func:`expected_depth_inplace`, given those after
    it (new arrays): ∂/∂raw = g / α', ∂/∂α += −g·raw / α'² where α ≥ 1e-10 (torch's division and clamp_min
    rules)."""
    C, H, W, D = v_colors.shape
    vc = v_colors.copy()
    va = v_alphas.copy()
    for task in prange(C * H):
        c, y = task // H, task % H
        for x in range(W):
            alpha = ONE - t_final[c, y, x]
            a = max(alpha, ED_EPS)
            g = v_colors[c, y, x, D - 1]
            vc[c, y, x, D - 1] = g / a
            if alpha >= ED_EPS:
                va[c, y, x, 0] -= g * raw[c, y, x] / (a * a)
    return vc, va
