"""Front-to-back compositing kernel and the in-place expected depth (gsplat's "ED" modes)."""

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
    _T_EPS,
    _ZERO,
    TILE,
)
from twoxplat.render.backends.cpu.jit import njit, prange
from twoxplat.render.backends.cpu.lanes import _BLOCK, _LANE_X, _LANE_Y, _NL, _NP, _exp_neg, _lane_index, _tile_box

_EXIT_CHECK = 8  # test for a finished tile every this many Gaussians


@njit(parallel=True, fastmath=_FASTMATH, error_model="numpy", cache=True)
def _forward(rec, D, offsets, ids, slot_offsets, width, height, backgrounds, colors_out, alphas_out, t_out,
             last_out, lanes):
    """Front-to-back compositing of packed records ``[G, R]`` (:func:`_pack`), every tile of every view.
    Writes the colours ``[C, H, W, D]`` (accumulated features + T·background ``[C, D]``), alphas ``[C, H, W, 1]``
    = 1 − T, the final transmittance T ``[C, H, W]`` and the intersection index of the last contributing
    Gaussian per pixel ``[C, H, W]`` (-1 if none). ``lanes`` must be 16 (see the note above the kernels)."""
    tiles_x = (width + TILE - 1) // TILE
    n_tiles = tiles_x * ((height + TILE - 1) // TILE)
    for s in prange(slot_offsets.shape[0] - 1):
        T = np.empty(TILE * TILE, np.float32)  # tile-local per-pixel state, block-major (_lane_index)
        live = np.empty(TILE * TILE, np.uint8)
        last = np.empty(TILE * TILE, np.int32)
        block_done = np.empty(TILE, np.bool_)  # all 16 pixels of the block are done (or outside the image)
        # w (one block of compositing weights) then the channel-major accumulators, in one buffer: LLVM then sees
        # constant distances between the reads and writes of the channel loop instead of two unrelated pointers.
        acc = np.empty(TILE + D * TILE * TILE, np.float32)
        for j in range(slot_offsets[s], slot_offsets[s + 1]):
            cam, px0, py0, px1, py1 = _tile_box(j, tiles_x, n_tiles, width, height)
            T[:] = _ONE
            last[:] = -1
            acc[:] = _ZERO
            live[:] = 0
            for row in range(py1 - py0):
                for col in range(px1 - px0):
                    live[_lane_index(row, col)] = 1
            fx0 = _F32(px0) + _HALF
            fy0 = _F32(py0) + _HALF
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
                lx0 = max(rec[g, 6] - _F32(px0), _ZERO)
                lx1 = min(rec[g, 7], _F32(px1)) - _F32(px0)
                ly0 = max(rec[g, 8] - _F32(py0), _ZERO)
                ly1 = min(rec[g, 9], _F32(py1)) - _F32(py0)
                kk = np.int32(k)
                for by in range(int(ly0) // _BLOCK, (int(ly1) - 1) // _BLOCK + 1):
                    for bx in range(int(lx0) // _BLOCK, (int(lx1) - 1) // _BLOCK + 1):
                        if block_done[by * (TILE // _BLOCK) + bx]:  # exact: every lane would be masked off
                            continue
                        base = np.uint64(by * (TILE // _BLOCK) + bx) * _NL
                        ox, oy = _F32(bx * _BLOCK), _F32(by * _BLOCK)
                        for i in range(_NL):
                            p = base + i
                            li = ox + _LANE_X[i]
                            lj = oy + _LANE_Y[i]
                            dx = mx - (fx0 + li)
                            dy = my - (fy0 + lj)
                            sigma = _HALF * (a * dx * dx + c * dy * dy) + b * dx * dy
                            alpha = min(_MAX_ALPHA, o * _exp_neg(sigma))
                            inside = (li >= lx0) & (li < lx1) & (lj >= ly0) & (lj < ly1)
                            ok = inside & (sigma >= _ZERO) & (alpha >= _ALPHA_MIN) & (live[p] != 0)
                            t = T[p]
                            next_t = t * (_ONE - alpha)
                            hit = ok & (next_t > _T_EPS)
                            acc[i] = alpha * t if hit else _ZERO
                            T[p] = next_t if hit else t
                            live[p] = np.uint8(0) if ok & (next_t <= _T_EPS) else live[p]
                            last[p] = kk if hit else last[p]
                        for d in range(D):
                            f = rec[g, _REC_FEAT + d]
                            off = _NL + np.uint64(d) * _NP + base
                            for i in range(lanes):
                                acc[off + i] += acc[i] * f
            for py in range(py0, py1):
                for px in range(px0, px1):
                    p = _lane_index(py - py0, px - px0)
                    t = T[p]
                    t_out[cam, py, px] = t
                    alphas_out[cam, py, px, 0] = _ONE - t
                    last_out[cam, py, px] = last[p]
                    for d in range(D):
                        colors_out[cam, py, px, d] = acc[TILE + d * TILE * TILE + p] + t * backgrounds[cam, d]


@njit(parallel=True, cache=True)
def _expected_depth(colors, alphas, raw):
    """In place: the last channel of ``colors`` ``[C, H, W, D]`` becomes itself / max(alpha, 1e-10) (the
    expected depth); its value before is kept in ``raw`` ``[C, H, W]``. No fastmath: the same rounding as torch."""
    C, H, W, D = colors.shape
    for task in prange(C * H):
        c, y = task // H, task % H
        for x in range(W):
            v = colors[c, y, x, D - 1]
            raw[c, y, x] = v
            colors[c, y, x, D - 1] = v / max(alphas[c, y, x, 0], _ED_EPS)
