"""Front-to-back compositing kernel and the in-place expected depth (gsplat's "ED" modes)."""

from __future__ import annotations

import numpy as np

from twoxplat.render.backends.cpu.common import (ALPHA_CAP, ALPHA_MIN, ED_EPS, F32, FASTMATH, HALF, ONE, REC_FEAT,
                                                 T_EPS, TILE, ZERO)
from twoxplat.render.backends.cpu.jit import njit, prange
from twoxplat.render.backends.cpu.lanes import BLOCK, LANE_X, LANE_Y, NL, NPIX, exp_neg, lane_index, tile_box

_EXIT_CHECK = 8  # test for a finished tile every this many Gaussians


@njit(parallel=True, fastmath=FASTMATH, error_model="numpy", cache=True)
def rasterize_fwd(rec, D, offsets, ids, slot_offsets, width, height, backgrounds, colors_out, alphas_out, t_out,
                  last_out, lanes):
    """Front-to-back compositing of packed records ``rec [C·N, R]`` (:func:`pack_records`, ``D`` features), every
    tile of every view, tiles and intersections as :func:`bin_tiles` lists them (``offsets [C·T + 1]``, ``ids``),
    one band of tiles per thread slot (``slot_offsets [S + 1]``, :func:`schedule_tiles`). Writes the colours
    ``[C, H, W, D]`` (accumulated features + T·background ``[C, D]``), alphas ``[C, H, W, 1]`` = 1 − T, the final
    transmittance T ``[C, H, W]`` and the intersection index of the last contributing Gaussian per pixel
    ``[C, H, W]`` (-1 if none). ``lanes`` must be 16 (see the note above the kernels)."""
    tiles_x = (width + TILE - 1) // TILE
    n_tiles = tiles_x * ((height + TILE - 1) // TILE)
    for s in prange(slot_offsets.shape[0] - 1):
        T = np.empty(TILE * TILE, np.float32)  # tile-local per-pixel state, block-major (lane_index)
        live = np.empty(TILE * TILE, np.uint8)
        last = np.empty(TILE * TILE, np.int32)
        block_done = np.empty(TILE, np.bool_)  # all 16 pixels of the block are done (or outside the image)
        # w (one block of compositing weights) then the channel-major accumulators, in one buffer: LLVM then sees
        # constant distances between the reads and writes of the channel loop instead of two unrelated pointers.
        acc = np.empty(TILE + D * TILE * TILE, np.float32)
        for j in range(slot_offsets[s], slot_offsets[s + 1]):
            cam, px0, py0, px1, py1 = tile_box(j, tiles_x, n_tiles, width, height)
            T[:] = ONE
            last[:] = -1
            acc[:] = ZERO
            live[:] = 0
            for row in range(py1 - py0):
                for col in range(px1 - px0):
                    live[lane_index(row, col)] = 1
            fx0 = F32(px0) + HALF
            fy0 = F32(py0) + HALF
            start = offsets[j]
            for k in range(start, offsets[j + 1]):
                if (k - start) % _EXIT_CHECK == 0:
                    n_live = 0
                    for blk in range(TILE):
                        n = 0
                        for i in range(TILE):
                            n += live[blk * TILE + i]
                        block_done[blk] = n == 0
                        n_live += n
                    if n_live == 0:
                        break
                g = ids[k]
                mx, my, a, b, c, o = rec[g, 0], rec[g, 1], rec[g, 2], rec[g, 3], rec[g, 4], rec[g, 5]
                lx0 = max(rec[g, 6] - F32(px0), ZERO)
                lx1 = min(rec[g, 7], F32(px1)) - F32(px0)
                ly0 = max(rec[g, 8] - F32(py0), ZERO)
                ly1 = min(rec[g, 9], F32(py1)) - F32(py0)
                kk = np.int32(k)
                for by in range(int(ly0) // BLOCK, (int(ly1) - 1) // BLOCK + 1):
                    for bx in range(int(lx0) // BLOCK, (int(lx1) - 1) // BLOCK + 1):
                        if block_done[by * (TILE // BLOCK) + bx]:  # exact: every lane would be masked off
                            continue
                        base = np.uint64(by * (TILE // BLOCK) + bx) * NL
                        ox, oy = F32(bx * BLOCK), F32(by * BLOCK)
                        for i in range(NL):
                            p = base + i
                            li = ox + LANE_X[i]
                            lj = oy + LANE_Y[i]
                            dx = mx - (fx0 + li)
                            dy = my - (fy0 + lj)
                            sigma = HALF * (a * dx * dx + c * dy * dy) + b * dx * dy
                            alpha = min(ALPHA_CAP, o * exp_neg(sigma))
                            inside = (li >= lx0) & (li < lx1) & (lj >= ly0) & (lj < ly1)
                            ok = inside & (sigma >= ZERO) & (alpha >= ALPHA_MIN) & (live[p] != 0)
                            t = T[p]
                            next_t = t * (ONE - alpha)
                            hit = ok & (next_t > T_EPS)
                            acc[i] = alpha * t if hit else ZERO
                            T[p] = next_t if hit else t
                            live[p] = np.uint8(0) if ok & (next_t <= T_EPS) else live[p]
                            last[p] = kk if hit else last[p]
                        for d in range(D):
                            f = rec[g, REC_FEAT + d]
                            off = NL + np.uint64(d) * NPIX + base
                            for i in range(lanes):
                                acc[off + i] += acc[i] * f
            for py in range(py0, py1):
                for px in range(px0, px1):
                    p = lane_index(py - py0, px - px0)
                    t = T[p]
                    t_out[cam, py, px] = t
                    alphas_out[cam, py, px, 0] = ONE - t
                    last_out[cam, py, px] = last[p]
                    for d in range(D):
                        colors_out[cam, py, px, d] = acc[TILE + d * TILE * TILE + p] + t * backgrounds[cam, d]


@njit(parallel=True, cache=True)
def expected_depth_inplace(colors, alphas, raw):
    """In place: the last channel of ``colors`` ``[C, H, W, D]`` becomes itself / max(alpha, 1e-10) (the
    expected depth); its value before is kept in ``raw`` ``[C, H, W]``. No fastmath: the same rounding as torch."""
    C, H, W, D = colors.shape
    for task in prange(C * H):
        c, y = task // H, task % H
        for x in range(W):
            v = colors[c, y, x, D - 1]
            raw[c, y, x] = v
            colors[c, y, x, D - 1] = v / max(alphas[c, y, x, 0], ED_EPS)
