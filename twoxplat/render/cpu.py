"""CPU backend: numba projection, binning and exact alpha compositing, each with its backward pass.

Design (REFERENCE.md §8.2, "B2/C"): one stable depth sort per view (a radix sort; Gaussians are relabelled by
depth rank and packed into one cache-line record each), a counting sort into 16×16 tiles (so every tile list stays
front to back), then per tile a Gaussian-outer loop over the 4×4-pixel blocks of its footprint box ∩ tile with
per-pixel state in tile-local buffers; each block is processed as 16 vectorised lanes, and blocks whose pixels are
all done are skipped. Tiles are split into one contiguous band per thread slot, and the backward pass accumulates
per-Gaussian gradients into per-slot buffers that are summed at the end: no atomics, deterministic for a fixed
thread count. Memory is O(Gaussians + intersections + pixels); nothing is stored per (pixel, Gaussian) pair.

:func:`project_gaussians_cpu` is the numba twin of :func:`twoxplat.render.projection.project_gaussians` (same
maths, hand-written backward to means, quats, scales, viewmats and Ks) and :func:`sh_colors_cpu` that of
:func:`twoxplat.render.projection.sh_colors`; :func:`rasterize_to_pixels` composites projected Gaussians with
gradients to ``means2d``, ``conics``, ``opacities``, ``features`` and ``backgrounds``. All three are
``torch.autograd.Function``s over numpy views.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from twoxplat.cameras import camera_centers
from twoxplat.sh import C0 as _SH_C0
from twoxplat.sh import C1 as _SH_C1
from twoxplat.sh import C2 as _SH_C2
from twoxplat.sh import C3 as _SH_C3
from twoxplat.render.backends.cpu.jit import announce_compilation, njit, numba, prange
from twoxplat.render.projection import ALPHA_THRESHOLD, MAX_ALPHA, MAX_EXTEND, TRANSMITTANCE_EPS, Projected

TILE = 16
# No 'nnan'/'ninf' (they would let LLVM drop the σ < 0 / threshold tests on NaN) and no 'reassoc' (forward and
# backward must round σ and α identically so that the backward pass replays the forward decisions).
_FASTMATH = {"nsz", "arcp", "contract", "afn"}

_F32 = np.float32
_HALF = _F32(0.5)
_ONE = _F32(1.0)
_ZERO = _F32(0.0)
_MAX_ALPHA = _F32(MAX_ALPHA)
_ALPHA_MIN = _F32(ALPHA_THRESHOLD)
_T_EPS = _F32(TRANSMITTANCE_EPS)


# ------------------------------------------------------------------------------------------ depth order
_DIGIT_BITS = 11  # 2048 bins: the histogram stays in L1
_SIGN = np.uint64(1 << 63)


@njit(parallel=True, cache=True)
def _depth_order(depths, visible):
    """Per view, the stable front-to-back order ``[C, N]`` int32 of the visible Gaussians followed by the culled
    ones (in index order): ``torch.sort(depths.masked_fill(~visible, inf), stable=True)``, as an LSD radix sort
    of the float64 bit patterns (11-bit digits; passes whose digit is the same for all keys are skipped)."""
    C, N = depths.shape
    order = np.empty((C, N), np.int32)
    n_bins = 1 << _DIGIT_BITS
    for c in prange(C):
        d = np.empty(N, np.float64)
        for n in range(N):
            d[n] = np.float64(depths[c, n]) + 0.0  # -0 -> +0, which compare equal
        keys = d.view(np.uint64)  # in place: order-preserving map of the IEEE bits to unsigned integers
        for n in range(N):
            bits = keys[n]
            keys[n] = (~bits if bits & _SIGN else bits | _SIGN) if visible[c, n] else ~np.uint64(0)
        idx = np.arange(N).astype(np.int32)
        tmp = np.empty(N, np.int32)
        counts = np.empty(n_bins + 1, np.int64)
        for shift in range(0, 64, _DIGIT_BITS):
            sh = np.uint64(shift)
            counts[:] = 0
            for n in range(N):
                counts[1 + ((keys[n] >> sh) & np.uint64(n_bins - 1))] += 1
            if counts.max() == N:  # every key has this digit: the pass would not move anything
                continue
            for b in range(n_bins):
                counts[b + 1] += counts[b]
            for n in range(N):
                i = idx[n]
                b = (keys[i] >> sh) & np.uint64(n_bins - 1)
                tmp[counts[b]] = i
                counts[b] += 1
            idx, tmp = tmp, idx
        order[c] = idx
    return order


# ------------------------------------------------------------------------------------------------ binning
_CHUNKS = 64  # fixed work chunks over Gaussians: parallel even for one view, and deterministic for any thread count


@njit(inline="always")
def _chunk(ch, total):
    """Range ``[start, end)`` of chunk ``ch`` of :data:`_CHUNKS` over ``total`` items."""
    size = (total + _CHUNKS - 1) // _CHUNKS
    return ch * size, min(total, (ch + 1) * size)


@njit(parallel=True, cache=True)
def _bin_tiles(means2d, conics, opacities, radii, width, height):
    """Footprint boxes ``[C·N, 4]`` (x0, x1, y0, y1; pixel indices, exclusive ends), tile offsets
    ``[C·T + 1]`` and the flattened ids ``c·N + n`` of every (tile, Gaussian) intersection. The Gaussians of each
    view must already be sorted front to back; every tile list keeps that order (a counting sort, chunk by chunk).

    The box is the exact extent of ``{σ ≤ ln(255·o)}`` (where α ≥ 1/255), ``√(2·ln(255·o)·Σ_ii)`` plus a rounding
    margin, clipped to gsplat's integer radius: up to a pixel tighter per side than the radius alone."""
    C, N = radii.shape[:2]
    tiles_x = (width + TILE - 1) // TILE
    n_tiles = tiles_x * ((height + TILE - 1) // TILE)
    bbox = np.zeros((C * N, 4), np.int32)
    counts = np.zeros((_CHUNKS, C * n_tiles), np.int64)
    for ch in prange(_CHUNKS):
        g0, g1 = _chunk(ch, C * N)
        for g in range(g0, g1):
            c, n = g // N, g % N
            rx = radii[c, n, 0]
            ry = radii[c, n, 1]
            if rx <= 0 or ry <= 0:
                continue
            mx = np.float64(means2d[c, n, 0])
            my = np.float64(means2d[c, n, 1])
            a, b, cc = np.float64(conics[c, n, 0]), np.float64(conics[c, n, 1]), np.float64(conics[c, n, 2])
            det = a * cc - b * b
            s_max = 2.0 * math.log(max(255.0 * np.float64(opacities[c, n]), 1.0))
            ex, ey = float(rx), float(ry)
            if det > 0:  # Σ = conic⁻¹: Σxx = c / det, Σyy = a / det
                ex = min(ex, math.sqrt(s_max * cc / det) * (1.0 + 1e-4) + 1e-3)
                ey = min(ey, math.sqrt(s_max * a / det) * (1.0 + 1e-4) + 1e-3)
            # Pixels whose centre (i + 0.5) lies within mean ± extent.
            x0 = max(0, int(math.ceil(mx - ex - 0.5)))
            x1 = min(width, int(math.floor(mx + ex - 0.5)) + 1)
            y0 = max(0, int(math.ceil(my - ey - 0.5)))
            y1 = min(height, int(math.floor(my + ey - 0.5)) + 1)
            if x0 >= x1 or y0 >= y1:
                continue
            bbox[g, 0] = x0
            bbox[g, 1] = x1
            bbox[g, 2] = y0
            bbox[g, 3] = y1
            for ty in range(y0 // TILE, (y1 - 1) // TILE + 1):
                for tx in range(x0 // TILE, (x1 - 1) // TILE + 1):
                    counts[ch, c * n_tiles + ty * tiles_x + tx] += 1
    offsets = np.zeros(C * n_tiles + 1, np.int64)
    for t in range(C * n_tiles):  # each chunk's first slot in each tile list: its own cursor
        run = offsets[t]
        for ch in range(_CHUNKS):
            n = counts[ch, t]
            counts[ch, t] = run
            run += n
        offsets[t + 1] = run
    ids = np.empty(offsets[-1], np.int32)
    for ch in prange(_CHUNKS):
        g0, g1 = _chunk(ch, C * N)
        for g in range(g0, g1):
            x0, x1, y0, y1 = bbox[g, 0], bbox[g, 1], bbox[g, 2], bbox[g, 3]
            if x0 >= x1:
                continue
            for ty in range(y0 // TILE, (y1 - 1) // TILE + 1):
                for tx in range(x0 // TILE, (x1 - 1) // TILE + 1):
                    t = (g // N) * n_tiles + ty * tiles_x + tx
                    ids[counts[ch, t]] = g
                    counts[ch, t] += 1
    return bbox, offsets, ids


@njit(cache=True)
def _schedule(offsets, n_slots):
    """First tile ``[n_slots + 1]`` of each of ``n_slots`` contiguous bands of tiles (raster order, views one after
    another) of about equal cost: intersections plus one per tile for writing its pixels. Contiguous bands keep
    neighbouring tiles, which share Gaussians, on the same core's cache."""
    cost = offsets[1:] - offsets[:-1] + 1
    cum = np.cumsum(cost)
    total = cum[-1] if cum.shape[0] > 0 else 0
    slot_offsets = np.zeros(n_slots + 1, np.int64)
    j = 0
    for s in range(1, n_slots):
        while j < cost.shape[0] and cum[j] * n_slots <= total * s:
            j += 1
        slot_offsets[s] = j
    slot_offsets[n_slots] = cost.shape[0]
    return slot_offsets


# ----------------------------------------------------------------------------------------------- kernels
# Compositing works on whole 4×4-pixel blocks of a tile (per-pixel tile state is stored block-major, so a block is
# 16 contiguous lanes; 4×4 blocks waste about a third fewer lanes on small footprints than 16×1 rows): the lane
# loops below have a fixed trip count of 16 (LLVM does not vectorise shorter ones), no data-dependent branches and
# no integer reductions, so LLVM vectorises them (8 float32 lanes); exp() is a polynomial because libm calls would
# block vectorisation. error_model="numpy" removes the division-by-zero checks for the same reason. The forward
# channel loop is the exception: it runs over ``lanes`` (= 16, passed at run time on purpose). With a constant count
# LLVM unrolls it fully and, unable to rule out that the weights and the accumulators (one buffer, offsets known
# only at run time) overlap, leaves it scalar; with a run-time count the loop vectoriser adds one overlap check and
# emits vector code (the kernel runs about 30 % faster, with identical results; the backward pass gains nothing).
_LOG2E = _F32(1.4426950408889634)
_LN2_HI = _F32(0.693359375)
_LN2_LO = _F32(-2.12194440e-4)
_EXP_ARG_MAX = _F32(30.0)
_INV_FACT = tuple(_F32(1.0 / math.factorial(k)) for k in range(8))
_BLOCK = 4
_LANE_X = (np.arange(TILE) % _BLOCK).astype(np.float32)  # pixel offsets of the 16 lanes inside a block
_LANE_Y = (np.arange(TILE) // _BLOCK).astype(np.float32)
_EXIT_CHECK = 8  # test for a finished tile every this many Gaussians
_NL = np.uint64(TILE)  # unsigned lane/offset arithmetic: no negative-index wraparound, so accesses stay contiguous
_NP = np.uint64(TILE * TILE)


@njit(inline="always", fastmath=_FASTMATH)
def _exp_neg(s):
    """float32 ``exp(-s)`` for ``s >= 0`` (arguments are clamped to [0, 30]), relative error below 1e-7."""
    s = min(max(s, _ZERO), _EXP_ARG_MAX)
    n = np.floor(s * _LOG2E + _HALF)
    x = n * _LN2_HI - s + n * _LN2_LO  # -s = -n·ln2 + x, |x| ≤ ln2/2
    p = _INV_FACT[7]
    p = p * x + _INV_FACT[6]
    p = p * x + _INV_FACT[5]
    p = p * x + _INV_FACT[4]
    p = p * x + _INV_FACT[3]
    p = p * x + _INV_FACT[2]
    p = p * x + _INV_FACT[1]
    p = p * x + _INV_FACT[0]
    k = np.int32(n)  # 0 ≤ k ≤ 44: 2^-k from its bits, exact and branch-free
    p *= _F32(0.5) if k & 1 else _ONE
    p *= _F32(0.25) if k & 2 else _ONE
    p *= _F32(2.0**-4) if k & 4 else _ONE
    p *= _F32(2.0**-8) if k & 8 else _ONE
    p *= _F32(2.0**-16) if k & 16 else _ONE
    p *= _F32(2.0**-32) if k & 32 else _ONE
    return p


_REC_FEAT = 10  # record layout: mx, my, a, b, c, o, x0, x1, y0, y1, features...


@njit(parallel=True, cache=True)
def _pack(order, means2d, conics, opacities, radii, features):
    """Gather the Gaussians of every view in depth ``order`` ``[C, N]`` into one float32 record per (view, rank),
    padded to whole 64-byte cache lines (the kernels touch a single line per intersection instead of one per
    array), and their radii ``[C, N, 2]``. The footprint box (columns 6-9) is filled in after binning."""
    C, N = order.shape
    D = features.shape[-1]
    width = -(-(_REC_FEAT + D) // 16) * 16
    rec = np.zeros((C * N, width), np.float32)
    radii_r = np.empty((C, N, 2), np.int32)
    for task in prange(C * _CHUNKS):
        c = task // _CHUNKS
        n0, n1 = _chunk(task % _CHUNKS, N)
        for n in range(n0, n1):
            g = c * N + n
            i = order[c, n]
            rec[g, 0] = means2d[c, i, 0]
            rec[g, 1] = means2d[c, i, 1]
            rec[g, 2] = conics[c, i, 0]
            rec[g, 3] = conics[c, i, 1]
            rec[g, 4] = conics[c, i, 2]
            rec[g, 5] = opacities[c, i]
            for d in range(D):
                rec[g, _REC_FEAT + d] = features[c, i, d]
            radii_r[c, n, 0] = radii[c, i, 0]
            radii_r[c, n, 1] = radii[c, i, 1]
    return rec, radii_r


@njit(parallel=True, cache=True)
def _unpack_grads(grads, order, v_means2d, v_conics, v_opacities, v_features):
    """Sum the per-slot gradients ``grads [S, C·N, 6 + D]`` (depth-rank order, slot order fixed) and scatter them
    back to the input order: ``v_means2d [C, N, 2]``, ``v_conics [C, N, 3]``, ``v_opacities [C, N]``,
    ``v_features [C, N, D]``."""
    S, _, Q = grads.shape
    C, N = order.shape
    for task in prange(C * _CHUNKS):
        c = task // _CHUNKS
        n0, n1 = _chunk(task % _CHUNKS, N)
        total = np.empty(Q, np.float32)
        for n in range(n0, n1):
            g = c * N + n
            for q in range(Q):
                total[q] = grads[0, g, q]
            for s in range(1, S):
                for q in range(Q):
                    total[q] += grads[s, g, q]
            i = order[c, n]
            v_means2d[c, i, 0] = total[0]
            v_means2d[c, i, 1] = total[1]
            v_conics[c, i, 0] = total[2]
            v_conics[c, i, 1] = total[3]
            v_conics[c, i, 2] = total[4]
            v_opacities[c, i] = total[5]
            for d in range(Q - 6):
                v_features[c, i, d] = total[6 + d]


@njit(inline="always")
def _lane_index(row, col):
    """Block-major index of tile-local pixel (row, col) in the per-pixel tile buffers."""
    return ((row // _BLOCK) * (TILE // _BLOCK) + col // _BLOCK) * TILE + (row % _BLOCK) * _BLOCK + col % _BLOCK


@njit(inline="always", fastmath=_FASTMATH)
def _tile_box(item, tiles_x, n_tiles, width, height):
    cam = item // n_tiles
    tile = item % n_tiles
    px0 = (tile % tiles_x) * TILE
    py0 = (tile // tiles_x) * TILE
    return cam, px0, py0, min(px0 + TILE, width), min(py0 + TILE, height)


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


# -------------------------------------------------------------------------------------------- projection
# The same maths as :func:`twoxplat.render.projection.project_gaussians` (float64, one (view, Gaussian) pair at a
# time) with a hand-written backward pass: torch autograd of the elementwise version costs ~50 ms at 50k Gaussians.


@njit(inline="always")
def _rotation(quats, n, R):
    """Unit-normalised wxyz quaternion ``n`` -> rotation R (in place); returns the normalised q and 1/|q|."""
    qw, qx, qy, qz = np.float64(quats[n, 0]), np.float64(quats[n, 1]), np.float64(quats[n, 2]), np.float64(quats[n, 3])
    inv = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw * inv, qx * inv, qy * inv, qz * inv
    R[0, 0] = 1 - 2 * (qy * qy + qz * qz)
    R[0, 1] = 2 * (qx * qy - qw * qz)
    R[0, 2] = 2 * (qx * qz + qw * qy)
    R[1, 0] = 2 * (qx * qy + qw * qz)
    R[1, 1] = 1 - 2 * (qx * qx + qz * qz)
    R[1, 2] = 2 * (qy * qz - qw * qx)
    R[2, 0] = 2 * (qx * qz - qw * qy)
    R[2, 1] = 2 * (qy * qz + qw * qx)
    R[2, 2] = 1 - 2 * (qx * qx + qy * qy)
    return qw, qx, qy, qz, inv


@njit(parallel=True, fastmath=_FASTMATH, cache=True)
def _project_fwd(means, quats, scales, viewmats, Ks, width, height, near, far, eps2d, opacities, radius_clip,
                 means2d, conics, depths, cov2d, valid, radii):
    """float64 maths; outputs may be float32. ``radii`` ``[C, N, 2]`` as
    :func:`twoxplat.render.projection.compute_radii` computes them from ``opacities`` ``[C, N]`` (0 = culled)."""
    C = viewmats.shape[0]
    N = means.shape[0]
    for ch in prange(_CHUNKS):
        R = np.empty((3, 3))
        M = np.empty((3, 3))
        Mc = np.empty((3, 3))
        n0, n1 = _chunk(ch, N)
        for n in range(n0, n1):
            _rotation(quats, n, R)
            for i in range(3):
                for j in range(3):
                    M[i, j] = R[i, j] * scales[n, j]
            for c in range(C):
                V = viewmats[c]
                X = V[0, 0] * means[n, 0] + V[0, 1] * means[n, 1] + V[0, 2] * means[n, 2] + V[0, 3]
                Y = V[1, 0] * means[n, 0] + V[1, 1] * means[n, 1] + V[1, 2] * means[n, 2] + V[1, 3]
                Z = V[2, 0] * means[n, 0] + V[2, 1] * means[n, 1] + V[2, 2] * means[n, 2] + V[2, 3]
                depths[c, n] = Z
                valid[c, n] = False
                radii[c, n, 0] = 0
                radii[c, n, 1] = 0
                if not (Z > near and Z < far):
                    continue
                for i in range(3):
                    for j in range(3):
                        Mc[i, j] = V[i, 0] * M[0, j] + V[i, 1] * M[1, j] + V[i, 2] * M[2, j]
                fx, fy, cx, cy = Ks[c, 0, 0], Ks[c, 1, 1], Ks[c, 0, 2], Ks[c, 1, 2]
                txc = min(max(X / Z, -(cx + 0.15 * width) / fx), (1.15 * width - cx) / fx)
                tyc = min(max(Y / Z, -(cy + 0.15 * height) / fy), (1.15 * height - cy) / fy)
                A = fx / Z
                B = fy / Z
                cxx = eps2d
                cxy = 0.0
                cyy = eps2d
                for j in range(3):
                    u = A * (Mc[0, j] - txc * Mc[2, j])
                    w = B * (Mc[1, j] - tyc * Mc[2, j])
                    cxx += u * u
                    cxy += u * w
                    cyy += w * w
                det = cxx * cyy - cxy * cxy
                if not (det > 0 and math.isfinite(det) and math.isfinite(X) and math.isfinite(Y)):
                    continue
                valid[c, n] = True
                mx = fx * X / Z + cx
                my = fy * Y / Z + cy
                means2d[c, n, 0] = mx
                means2d[c, n, 1] = my
                conics[c, n, 0] = cyy / det
                conics[c, n, 1] = -cxy / det
                conics[c, n, 2] = cxx / det
                cov2d[c, n, 0] = cxx
                cov2d[c, n, 1] = cxy
                cov2d[c, n, 2] = cyy
                o = np.float64(opacities[c, n])
                if not o >= ALPHA_THRESHOLD:
                    continue
                extend = min(math.sqrt(2.0 * math.log(o / ALPHA_THRESHOLD)), MAX_EXTEND)
                rx = np.ceil(extend * math.sqrt(max(cxx, 0.0)))
                ry = np.ceil(extend * math.sqrt(max(cyy, 0.0)))
                if (rx <= radius_clip and ry <= radius_clip) or not (math.isfinite(rx) and math.isfinite(ry)):
                    continue
                if mx + rx > 0 and mx - rx < width and my + ry > 0 and my - ry < height:
                    radii[c, n, 0] = np.int32(rx)
                    radii[c, n, 1] = np.int32(ry)


@njit(parallel=True, fastmath=_FASTMATH, cache=True)
def _project_bwd(means, quats, scales, viewmats, Ks, width, height, eps2d, valid, v_means2d, v_conics, v_depths,
                 v_means, v_quats, v_scales, v_view_parts, v_K_parts):
    """Backward of :func:`_project_fwd`. Per-Gaussian gradients are written directly; per-view gradients
    (``v_view_parts [chunks, C, 3, 4]``, ``v_K_parts [chunks, C, 4]`` = fx, fy, cx, cy) per fixed chunk."""
    C = viewmats.shape[0]
    N = means.shape[0]
    for ch in prange(_CHUNKS):
        R = np.empty((3, 3))
        M = np.empty((3, 3))
        Mc = np.empty((3, 3))
        v_Mc = np.empty((3, 3))
        v_M = np.empty((3, 3))
        n0, n1 = _chunk(ch, N)
        for n in range(n0, n1):
            qw, qx, qy, qz, inv = _rotation(quats, n, R)
            for i in range(3):
                for j in range(3):
                    M[i, j] = R[i, j] * scales[n, j]
            v_M[:, :] = 0.0
            vmx = vmy = vmz = 0.0
            for c in range(C):
                if not valid[c, n]:
                    continue
                V = viewmats[c]
                X = V[0, 0] * means[n, 0] + V[0, 1] * means[n, 1] + V[0, 2] * means[n, 2] + V[0, 3]
                Y = V[1, 0] * means[n, 0] + V[1, 1] * means[n, 1] + V[1, 2] * means[n, 2] + V[1, 3]
                Z = V[2, 0] * means[n, 0] + V[2, 1] * means[n, 1] + V[2, 2] * means[n, 2] + V[2, 3]
                for i in range(3):
                    for j in range(3):
                        Mc[i, j] = V[i, 0] * M[0, j] + V[i, 1] * M[1, j] + V[i, 2] * M[2, j]
                fx, fy, cx, cy = Ks[c, 0, 0], Ks[c, 1, 1], Ks[c, 0, 2], Ks[c, 1, 2]
                lxp = (1.15 * width - cx) / fx
                lxn = (cx + 0.15 * width) / fx
                lyp = (1.15 * height - cy) / fy
                lyn = (cy + 0.15 * height) / fy
                rx, ry = X / Z, Y / Z
                txc = min(max(rx, -lxn), lxp)
                tyc = min(max(ry, -lyn), lyp)
                A, B = fx / Z, fy / Z
                u0 = A * (Mc[0, 0] - txc * Mc[2, 0])
                u1 = A * (Mc[0, 1] - txc * Mc[2, 1])
                u2 = A * (Mc[0, 2] - txc * Mc[2, 2])
                w0 = B * (Mc[1, 0] - tyc * Mc[2, 0])
                w1 = B * (Mc[1, 1] - tyc * Mc[2, 1])
                w2 = B * (Mc[1, 2] - tyc * Mc[2, 2])
                cxx = eps2d + u0 * u0 + u1 * u1 + u2 * u2
                cxy = u0 * w0 + u1 * w1 + u2 * w2
                cyy = eps2d + w0 * w0 + w1 * w1 + w2 * w2
                det = cxx * cyy - cxy * cxy
                id2 = 1.0 / (det * det)
                va, vb, vc = v_conics[c, n, 0], v_conics[c, n, 1], v_conics[c, n, 2]
                # conic (a, b, c) = (cyy, -cxy, cxx) / det
                v_cxx = -va * cyy * cyy * id2 + vb * cxy * cyy * id2 + vc * (1.0 / det - cxx * cyy * id2)
                v_cyy = va * (1.0 / det - cyy * cxx * id2) + vb * cxy * cxx * id2 - vc * cxx * cxx * id2
                v_cxy = 2.0 * cxy * id2 * (va * cyy + vc * cxx) - vb * (1.0 / det + 2.0 * cxy * cxy * id2)
                vu0 = 2.0 * v_cxx * u0 + v_cxy * w0
                vu1 = 2.0 * v_cxx * u1 + v_cxy * w1
                vu2 = 2.0 * v_cxx * u2 + v_cxy * w2
                vw0 = 2.0 * v_cyy * w0 + v_cxy * u0
                vw1 = 2.0 * v_cyy * w1 + v_cxy * u1
                vw2 = 2.0 * v_cyy * w2 + v_cxy * u2
                # u_j = A (Mc0j - txc Mc2j), w_j = B (Mc1j - tyc Mc2j)
                v_Mc[0, 0], v_Mc[0, 1], v_Mc[0, 2] = A * vu0, A * vu1, A * vu2
                v_Mc[1, 0], v_Mc[1, 1], v_Mc[1, 2] = B * vw0, B * vw1, B * vw2
                v_Mc[2, 0] = -A * txc * vu0 - B * tyc * vw0
                v_Mc[2, 1] = -A * txc * vu1 - B * tyc * vw1
                v_Mc[2, 2] = -A * txc * vu2 - B * tyc * vw2
                v_txc = -A * (Mc[2, 0] * vu0 + Mc[2, 1] * vu1 + Mc[2, 2] * vu2)
                v_tyc = -B * (Mc[2, 0] * vw0 + Mc[2, 1] * vw1 + Mc[2, 2] * vw2)
                v_A = (u0 * vu0 + u1 * vu1 + u2 * vu2) / A
                v_B = (w0 * vw0 + w1 * vw1 + w2 * vw2) / B
                v_fx = v_A / Z
                v_fy = v_B / Z
                v_Z = -(v_A * fx + v_B * fy) / (Z * Z)
                v_cx = 0.0
                v_cy = 0.0
                v_rx = 0.0
                v_ry = 0.0
                if rx < -lxn:  # clamped: the gradient goes to the limit (cx + 0.15 W) / fx
                    v_cx -= v_txc / fx
                    v_fx += v_txc * (cx + 0.15 * width) / (fx * fx)
                elif rx > lxp:  # limit (1.15 W - cx) / fx
                    v_cx -= v_txc / fx
                    v_fx -= v_txc * (1.15 * width - cx) / (fx * fx)
                else:
                    v_rx = v_txc
                if ry < -lyn:
                    v_cy -= v_tyc / fy
                    v_fy += v_tyc * (cy + 0.15 * height) / (fy * fy)
                elif ry > lyp:
                    v_cy -= v_tyc / fy
                    v_fy -= v_tyc * (1.15 * height - cy) / (fy * fy)
                else:
                    v_ry = v_tyc
                # means2d = (fx X / Z + cx, fy Y / Z + cy)
                vm0, vm1 = v_means2d[c, n, 0], v_means2d[c, n, 1]
                v_fx += vm0 * rx
                v_fy += vm1 * ry
                v_cx += vm0
                v_cy += vm1
                v_rx += vm0 * fx
                v_ry += vm1 * fy
                v_X = v_rx / Z
                v_Y = v_ry / Z
                v_Z += -(v_rx * X + v_ry * Y) / (Z * Z) + v_depths[c, n]
                # p = V mean + t ; Mc = V M
                for i in range(3):
                    vp = v_X if i == 0 else (v_Y if i == 1 else v_Z)
                    for j in range(3):
                        v_view_parts[ch, c, i, j] += vp * means[n, j] + \
                            v_Mc[i, 0] * M[j, 0] + v_Mc[i, 1] * M[j, 1] + v_Mc[i, 2] * M[j, 2]
                    v_view_parts[ch, c, i, 3] += vp
                vmx += V[0, 0] * v_X + V[1, 0] * v_Y + V[2, 0] * v_Z
                vmy += V[0, 1] * v_X + V[1, 1] * v_Y + V[2, 1] * v_Z
                vmz += V[0, 2] * v_X + V[1, 2] * v_Y + V[2, 2] * v_Z
                for i in range(3):
                    for j in range(3):
                        v_M[i, j] += V[0, i] * v_Mc[0, j] + V[1, i] * v_Mc[1, j] + V[2, i] * v_Mc[2, j]
                v_K_parts[ch, c, 0] += v_fx
                v_K_parts[ch, c, 1] += v_fy
                v_K_parts[ch, c, 2] += v_cx
                v_K_parts[ch, c, 3] += v_cy
            v_means[n, 0] = vmx
            v_means[n, 1] = vmy
            v_means[n, 2] = vmz
            # M_ij = R_ij s_j
            for j in range(3):
                v_scales[n, j] = v_M[0, j] * R[0, j] + v_M[1, j] * R[1, j] + v_M[2, j] * R[2, j]
            g00, g01, g02 = v_M[0, 0] * scales[n, 0], v_M[0, 1] * scales[n, 1], v_M[0, 2] * scales[n, 2]
            g10, g11, g12 = v_M[1, 0] * scales[n, 0], v_M[1, 1] * scales[n, 1], v_M[1, 2] * scales[n, 2]
            g20, g21, g22 = v_M[2, 0] * scales[n, 0], v_M[2, 1] * scales[n, 1], v_M[2, 2] * scales[n, 2]
            vw = 2.0 * (-qz * g01 + qy * g02 + qz * g10 - qx * g12 - qy * g20 + qx * g21)
            vx = 2.0 * (qy * g01 + qz * g02 + qy * g10 - 2 * qx * g11 - qw * g12 + qz * g20 + qw * g21 - 2 * qx * g22)
            vy = 2.0 * (-2 * qy * g00 + qx * g01 + qw * g02 + qx * g10 + qz * g12 - qw * g20 + qz * g21 - 2 * qy * g22)
            vz = 2.0 * (-2 * qz * g00 - qw * g01 + qx * g02 + qw * g10 - 2 * qz * g11 + qy * g12 + qx * g20 + qy * g21)
            # q̂ = q / |q|
            dot = qw * vw + qx * vx + qy * vy + qz * vz
            v_quats[n, 0] = (vw - qw * dot) * inv
            v_quats[n, 1] = (vx - qx * dot) * inv
            v_quats[n, 2] = (vy - qy * dot) * inv
            v_quats[n, 3] = (vz - qz * dot) * inv


# ------------------------------------------------------------------------------------------- SH colours
# :func:`twoxplat.render.projection.sh_colors` in numba (float64 inside), with its backward: the elementwise torch
# version costs ~15 ms forward + ~25 ms backward at 50k Gaussians, this one a few ms.
_SH_Z2 = (0.9461746957575601, 0.3153915652525201)  # band 2, m = 0: Z2[0]·z² − Z2[1], as in twoxplat.sh.sh_basis
_NORM_EPS = 1e-12  # torch.nn.functional.normalize's eps


@njit(inline="always")
def _sh_basis(x, y, z, degree, out):
    """Real SH basis at the unit direction (x, y, z) in twoxplat.sh order and signs -> out[:(degree+1)²]."""
    out[0] = _SH_C0
    if degree >= 1:
        out[1] = -_SH_C1 * y
        out[2] = _SH_C1 * z
        out[3] = -_SH_C1 * x
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out[4] = _SH_C2[0] * x * y
        out[5] = _SH_C2[1] * y * z
        out[6] = _SH_Z2[0] * zz - _SH_Z2[1]
        out[7] = _SH_C2[3] * x * z
        out[8] = _SH_C2[4] * (xx - yy)
        if degree >= 3:
            out[9] = _SH_C3[0] * y * (3 * xx - yy)
            out[10] = _SH_C3[1] * x * y * z
            out[11] = _SH_C3[2] * y * (4 * zz - xx - yy)
            out[12] = _SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy)
            out[13] = _SH_C3[4] * x * (4 * zz - xx - yy)
            out[14] = _SH_C3[5] * z * (xx - yy)
            out[15] = _SH_C3[6] * x * (xx - 3 * yy)


@njit(inline="always")
def _sh_basis_vjp(x, y, z, degree, vb):
    """(∂/∂x, ∂/∂y, ∂/∂z) of Σ_k vb[k]·Y_k(x, y, z) (unconstrained: the caller projects onto the sphere)."""
    gx = gy = gz = 0.0
    if degree >= 1:
        gx -= _SH_C1 * vb[3]
        gy -= _SH_C1 * vb[1]
        gz += _SH_C1 * vb[2]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        gx += _SH_C2[0] * y * vb[4] + _SH_C2[3] * z * vb[7] + 2 * _SH_C2[4] * x * vb[8]
        gy += _SH_C2[0] * x * vb[4] + _SH_C2[1] * z * vb[5] - 2 * _SH_C2[4] * y * vb[8]
        gz += _SH_C2[1] * y * vb[5] + 2 * _SH_Z2[0] * z * vb[6] + _SH_C2[3] * x * vb[7]
        if degree >= 3:
            gx += (_SH_C3[0] * 6 * x * y * vb[9] + _SH_C3[1] * y * z * vb[10] - _SH_C3[2] * 2 * x * y * vb[11]
                   - _SH_C3[3] * 6 * x * z * vb[12] + _SH_C3[4] * (4 * zz - 3 * xx - yy) * vb[13]
                   + _SH_C3[5] * 2 * x * z * vb[14] + _SH_C3[6] * 3 * (xx - yy) * vb[15])
            gy += (_SH_C3[0] * 3 * (xx - yy) * vb[9] + _SH_C3[1] * x * z * vb[10]
                   + _SH_C3[2] * (4 * zz - xx - 3 * yy) * vb[11] - _SH_C3[3] * 6 * y * z * vb[12]
                   - _SH_C3[4] * 2 * x * y * vb[13] - _SH_C3[5] * 2 * y * z * vb[14] - _SH_C3[6] * 6 * x * y * vb[15])
            gz += (_SH_C3[1] * x * y * vb[10] + _SH_C3[2] * 8 * y * z * vb[11]
                   + _SH_C3[3] * (6 * zz - 3 * xx - 3 * yy) * vb[12] + _SH_C3[4] * 8 * x * z * vb[13]
                   + _SH_C3[5] * (xx - yy) * vb[14])
    return gx, gy, gz


@njit(inline="always")
def _unit_dir(means, campos, n, c):
    dx = means[n, 0] - campos[c, 0]
    dy = means[n, 1] - campos[c, 1]
    dz = means[n, 2] - campos[c, 2]
    norm = max(math.sqrt(dx * dx + dy * dy + dz * dz), _NORM_EPS)
    return dx / norm, dy / norm, dz / norm, norm


@njit(parallel=True, cache=True)
def _sh_fwd(coeffs, means, campos, degree, rgb):
    """``rgb[c, n] = max(Σ_k coeffs[n, k]·Y_k(normalize(means[n] − campos[c])) + 0.5, 0)`` ``[C, N, 3]``."""
    C, N, K = campos.shape[0], means.shape[0], (degree + 1) ** 2
    for ch in prange(_CHUNKS):
        basis = np.empty(16)
        n0, n1 = _chunk(ch, N)
        for n in range(n0, n1):
            for c in range(C):
                x, y, z, _ = _unit_dir(means, campos, n, c)
                _sh_basis(x, y, z, degree, basis)
                for e in range(3):
                    v = 0.5
                    for k in range(K):
                        v += basis[k] * coeffs[n, k, e]
                    rgb[c, n, e] = max(v, 0.0)


@njit(parallel=True, cache=True)
def _sh_bwd(coeffs, means, campos, degree, v_rgb, v_coeffs, v_means, v_campos_parts):
    """Backward of :func:`_sh_fwd`: writes ``v_coeffs [N, K, 3]`` (first (degree+1)² rows; the others are left
    alone), ``v_means [N, 3]`` and per fixed chunk ``v_campos_parts [chunks, C, 3]``. A clamped colour
    (``rgb == 0``) passes no gradient, like torch's ``clamp_min``, which passes it where the sum is ≥ 0."""
    C, N, K = campos.shape[0], means.shape[0], (degree + 1) ** 2
    for ch in prange(_CHUNKS):
        basis = np.empty(16)
        vb = np.empty(16)
        vc = np.empty((16, 3))  # float64 sums over the views of one Gaussian
        n0, n1 = _chunk(ch, N)
        for n in range(n0, n1):
            vc[:K] = 0.0
            vmx = vmy = vmz = 0.0
            for c in range(C):
                x, y, z, norm = _unit_dir(means, campos, n, c)
                _sh_basis(x, y, z, degree, basis)
                vb[:] = 0.0
                for e in range(3):
                    g = v_rgb[c, n, e]
                    if g == 0.0:
                        continue
                    v = 0.5
                    for k in range(K):
                        v += basis[k] * coeffs[n, k, e]
                    if v < 0.0:
                        continue
                    for k in range(K):
                        vc[k, e] += basis[k] * g
                        vb[k] += coeffs[n, k, e] * g
                gx, gy, gz = _sh_basis_vjp(x, y, z, degree, vb)
                dot = gx * x + gy * y + gz * z
                if norm > _NORM_EPS:  # d(d/|d|) = (I − u·uᵀ)/|d|
                    gx, gy, gz = (gx - x * dot) / norm, (gy - y * dot) / norm, (gz - z * dot) / norm
                else:  # normalize divides by the constant eps
                    gx, gy, gz = gx / _NORM_EPS, gy / _NORM_EPS, gz / _NORM_EPS
                vmx += gx
                vmy += gy
                vmz += gz
                v_campos_parts[ch, c, 0] -= gx
                v_campos_parts[ch, c, 1] -= gy
                v_campos_parts[ch, c, 2] -= gz
            for k in range(K):
                for e in range(3):
                    v_coeffs[n, k, e] = vc[k, e]
            v_means[n, 0] = vmx
            v_means[n, 1] = vmy
            v_means[n, 2] = vmz


class _SHColors(torch.autograd.Function):
    """Inputs reach the kernels in their own dtype (float64 maths inside), outputs and gradients leave in it."""

    @staticmethod
    def forward(ctx, coeffs, means, campos, degree):
        arrays = (_np(coeffs), _np(means), _np64(campos))
        C, N = campos.shape[0], means.shape[0]
        rgb = torch.empty(C, N, 3, dtype=coeffs.dtype)
        if N > 0 and C > 0:
            announce_compilation(_sh_fwd)
            _sh_fwd(*arrays, degree, rgb.numpy())
        ctx.arrays = arrays
        ctx.degree = degree
        ctx.dtypes = (coeffs.dtype, means.dtype, campos.dtype)
        return rgb

    @staticmethod
    def backward(ctx, v_rgb):
        coeffs, means, campos = ctx.arrays
        C, N = campos.shape[0], means.shape[0]
        v_coeffs = torch.zeros(coeffs.shape, dtype=ctx.dtypes[0])
        v_means = torch.empty(means.shape, dtype=ctx.dtypes[1])
        v_campos = np.zeros((_CHUNKS, C, 3))
        if N > 0 and C > 0:
            announce_compilation(_sh_bwd)
            _sh_bwd(coeffs, means, campos, ctx.degree, _np(v_rgb), v_coeffs.numpy(), v_means.numpy(), v_campos)
        return v_coeffs, v_means, torch.from_numpy(v_campos.sum(0)).to(ctx.dtypes[2]), None


def sh_colors_cpu(coeffs: Tensor, means: Tensor, viewmats: Tensor, sh_degree: int) -> Tensor:
    """numba version of :func:`twoxplat.render.projection.sh_colors` (same arguments and result ``[C, N, 3]``,
    float64 inside) with a hand-written backward to coeffs, means and (through the camera centres) viewmats."""
    k = (sh_degree + 1) ** 2
    if not 0 <= sh_degree <= 3:
        raise ValueError(f"SH degree must be 0-3, got {sh_degree}")
    if coeffs.shape[-2] < k:
        raise ValueError(f"sh_degree={sh_degree} needs {k} SH coefficients, got {coeffs.shape[-2]}")
    return _SHColors.apply(coeffs, means, camera_centers(viewmats), int(sh_degree))


# ------------------------------------------------------------------------------------------ torch wrapper
def _np32(t: Tensor) -> np.ndarray:
    return t.detach().to(torch.float32).contiguous().numpy()


def _np64(t: Tensor) -> np.ndarray:
    return t.detach().to(torch.float64).contiguous().numpy()


def _np(t: Tensor) -> np.ndarray:
    """A numpy view of ``t`` in its own dtype (the kernels compile one version per dtype)."""
    return t.detach().contiguous().numpy()


class _Project(torch.autograd.Function):
    """Gaussian inputs reach the kernels in their own dtype (float64 maths inside; cameras as float64), outputs
    and gradients leave in it."""

    @staticmethod
    def forward(ctx, means, quats, scales, viewmats, Ks, opacities, width, height, near, far, eps2d, radius_clip):
        C, N = viewmats.shape[0], means.shape[0]
        arrays = (_np(means), _np(quats), _np(scales), _np64(viewmats), _np64(Ks))
        f = dict(dtype=means.dtype)
        outputs = (torch.zeros(C, N, 2, **f), torch.zeros(C, N, 3, **f), torch.zeros(C, N, **f),
                   torch.zeros(C, N, 3, **f), torch.zeros(C, N, dtype=torch.bool), torch.zeros(C, N, 2, dtype=torch.int32))
        if N > 0:
            announce_compilation(_project_fwd)
            _project_fwd(*arrays, width, height, near, far, eps2d, _np(opacities), radius_clip,
                         *(t.numpy() for t in outputs))
        ctx.arrays = arrays
        ctx.consts = (width, height, eps2d)
        ctx.valid = outputs[4].numpy()
        ctx.dtypes = [t.dtype for t in (means, quats, scales, viewmats, Ks)]
        ctx.mark_non_differentiable(*outputs[3:])  # cov2d, valid, radii: only used for culling
        return outputs

    @staticmethod
    def backward(ctx, v_means2d, v_conics, v_depths, _v_cov2d, _v_valid, _v_radii):
        means, quats, scales, viewmats, Ks = ctx.arrays
        width, height, eps2d = ctx.consts
        C, N = viewmats.shape[0], means.shape[0]
        grads = [torch.empty(N, k, dtype=dt) for k, dt in zip((3, 4, 3), ctx.dtypes)]
        v_view = np.zeros((_CHUNKS, C, 3, 4))
        v_K = np.zeros((_CHUNKS, C, 4))
        zeros = np.zeros((C, N, 3))
        if N > 0:
            announce_compilation(_project_bwd)
            _project_bwd(means, quats, scales, viewmats, Ks, width, height, eps2d, ctx.valid,
                         zeros[..., :2] if v_means2d is None else _np(v_means2d),
                         zeros if v_conics is None else _np(v_conics),
                         zeros[..., 0] if v_depths is None else _np(v_depths),
                         *(g.numpy() for g in grads), v_view, v_K)
        g_view = torch.zeros(C, 4, 4, dtype=torch.float64)
        g_view[:, :3, :] = torch.from_numpy(v_view.sum(0))
        vk = v_K.sum(0)
        g_K = torch.zeros(C, 3, 3, dtype=torch.float64)
        g_K[:, 0, 0], g_K[:, 1, 1], g_K[:, 0, 2], g_K[:, 1, 2] = [torch.from_numpy(vk[:, i]) for i in range(4)]
        return (*grads, g_view.to(ctx.dtypes[3]), g_K.to(ctx.dtypes[4]), None, None, None, None, None, None, None)


def project_gaussians_cpu(
    means: Tensor, quats: Tensor, scales: Tensor, viewmats: Tensor, Ks: Tensor, width: int, height: int,
    near_plane: float = 0.01, far_plane: float = 1e10, eps2d: float = 0.3, opacities: Tensor | None = None,
    radius_clip: float = 0.0,
) -> Projected:
    """numba version of :func:`twoxplat.render.projection.project_gaussians` (same arguments and result, float64
    inside) with a hand-written backward to means, quats, scales, viewmats and Ks. Given ``opacities`` (``[N]``
    or ``[C, N]``), the result also holds the radii of
    :func:`~twoxplat.render.projection.compute_radii` (computed from the float64 covariances)."""
    C, N = viewmats.shape[0], means.shape[0]
    opac = means.new_ones(()) if opacities is None else opacities
    means2d, conics, depths, cov2d, valid, radii = _Project.apply(
        means, quats, scales, viewmats, Ks, opac.detach().expand(C, N), int(width), int(height), float(near_plane),
        float(far_plane), float(eps2d), float(radius_clip),
    )
    return Projected(means2d=means2d, conics=conics, depths=depths, cov2d=cov2d, valid=valid,
                     radii=None if opacities is None else radii)


#: Expected depth divides by ``max(alpha, 1e-10)`` (as ``render / alphas.clamp_min(1e-10)`` in torch).
_ED_EPS = _F32(1e-10)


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


class _Rasterize(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, features, backgrounds, radii, depths, width, height, expected):
        C, N = depths.shape
        D = features.shape[-1]
        radii_np = _np(radii.to(torch.int32))
        # Relabel every view's Gaussians by depth rank (culled ones last): tile lists then walk memory forwards.
        announce_compilation(_depth_order, _pack, _bin_tiles, _schedule, _forward)
        order = _depth_order(_np(depths), (radii_np[..., 0] > 0) & (radii_np[..., 1] > 0))
        rec, radii_r = _pack(order, _np32(means2d), _np32(conics), _np32(opacities), radii_np, _np32(features))
        bbox, offsets, ids = _bin_tiles(
            rec[:, 0:2].reshape(C, N, 2), rec[:, 2:5].reshape(C, N, 3), rec[:, 5].reshape(C, N), radii_r,
            width, height,
        )
        rec[:, 6:10] = bbox  # pixel indices: exact in float32
        slot_offsets = _schedule(offsets, numba.get_num_threads())

        bg = _np32(backgrounds)
        colors = torch.empty(C, height, width, D)
        alphas = torch.empty(C, height, width, 1)
        t_final = np.empty((C, height, width), np.float32)
        last = np.empty((C, height, width), np.int32)
        _forward(rec, D, offsets, ids, slot_offsets, width, height, bg, colors.numpy(), alphas.numpy(),
                 t_final, last, _NL)
        raw = None
        if expected:
            raw = np.empty((C, height, width), np.float32)
            _expected_depth(colors.numpy(), alphas.numpy(), raw)
        ctx.kernel_inputs = (rec, offsets, ids, slot_offsets, t_final, last, bg, order, raw)
        ctx.dtypes = (means2d.dtype, conics.dtype, opacities.dtype, features.dtype, backgrounds.dtype)
        return colors.to(features.dtype), alphas.to(features.dtype)

    @staticmethod
    def backward(ctx, v_colors, v_alphas):
        rec, offsets, ids, slot_offsets, t_final, last, bg, order, raw = ctx.kernel_inputs
        C, N = order.shape
        D = bg.shape[1]
        height, width = t_final.shape[1:]
        slots = slot_offsets.shape[0] - 1
        grads = np.zeros((slots, C * N, 6 + D), np.float32)
        v_bg = np.zeros((slots, C, D))
        v_colors, v_alphas = _np32(v_colors), _np32(v_alphas)
        if raw is not None:
            v_colors, v_alphas = _expected_depth_vjp(v_colors, v_alphas, raw, t_final)
        announce_compilation(_backward, _unpack_grads)
        _backward(rec, D, offsets, ids, slot_offsets, width, height, t_final, last, bg, v_colors, v_alphas, grads,
                  v_bg)
        out = (torch.empty(C, N, 2), torch.empty(C, N, 3), torch.empty(C, N), torch.empty(C, N, D))
        _unpack_grads(grads, order, *(t.numpy() for t in out))  # fixed slot order: deterministic
        v_bg = torch.from_numpy(v_bg.sum(0))
        return (*(g.to(dt) for g, dt in zip((*out, v_bg), ctx.dtypes)), None, None, None, None, None)


def rasterize_to_pixels(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    features: Tensor,
    radii: Tensor,
    depths: Tensor,
    width: int,
    height: int,
    backgrounds: Tensor | None = None,
    expected_depth: bool = False,
) -> tuple[Tensor, Tensor]:
    """Composite projected Gaussians front to back on the CPU (exact, gsplat "classic" semantics).

    Args:
        means2d: ``[C, N, 2]`` pixel positions; conics ``[C, N, 3]`` (a, b, c) of the inverse 2D covariance.
        opacities: ``[C, N]`` activated per-view opacities.
        features: ``[C, N, D]`` per-view features (RGB, depth, ...).
        radii: ``[C, N, 2]`` int footprint radii, 0 = culled (:func:`~twoxplat.render.projection.compute_radii`).
        depths: ``[C, N]`` camera z used for the front-to-back order (ties keep the Gaussian order).
        backgrounds: ``[C, D]`` or None (zeros).
        expected_depth: divide the last channel by ``max(alpha, 1e-10)`` (gsplat's "ED" modes) in the kernels
            instead of in torch ops.
    Returns:
        ``colors [C, H, W, D]`` (accumulated features + T·background) and ``alphas [C, H, W, 1]`` = 1 − T.
        Differentiable w.r.t. means2d, conics, opacities, features and backgrounds; computed in float32.
    """
    C, N = depths.shape
    if backgrounds is None:
        backgrounds = features.new_zeros(C, features.shape[-1])
    return _Rasterize.apply(
        means2d, conics, opacities.expand(C, N), features, backgrounds.to(features.dtype), radii, depths,
        int(width), int(height), bool(expected_depth),
    )
