"""Tile binning (footprint boxes, per-tile Gaussian lists in depth order) and the split of tiles over threads."""

from __future__ import annotations

import math

import numpy as np

from twoxplat.render.backends.cpu.common import CHUNKS, TILE, chunk_range
from twoxplat.render.backends.cpu.jit import njit, prange


@njit(parallel=True, cache=True)
def bin_tiles(means2d, conics, opacities, radii, width, height):
    """Bins ``means2d [C, N, 2]``, ``conics [C, N, 3]``, ``opacities [C, N]`` and ``radii [C, N, 2]`` into the T
    16×16 tiles of each view. Returns footprint boxes ``[C·N, 4]`` int32 (x0, x1, y0, y1; pixel indices,
    exclusive ends), tile offsets ``[C·T + 1]`` int64 and the flattened ids ``c·N + n`` int32 of every (tile,
    Gaussian) intersection. The Gaussians of each view must already be sorted front to back; every tile list keeps
    that order (a counting sort, chunk by chunk).

    The box is the exact extent of ``{σ ≤ ln(255·o)}`` (where α ≥ 1/255), ``√(2·ln(255·o)·Σ_ii)`` plus a rounding
    margin, clipped to gsplat's integer radius: up to a pixel tighter per side than the radius alone."""
    C, N = radii.shape[:2]
    tiles_x = (width + TILE - 1) // TILE
    n_tiles = tiles_x * ((height + TILE - 1) // TILE)
    bbox = np.zeros((C * N, 4), np.int32)
    counts = np.zeros((CHUNKS, C * n_tiles), np.int64)
    for ch in prange(CHUNKS):
        g0, g1 = chunk_range(ch, C * N)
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
        for ch in range(CHUNKS):
            n = counts[ch, t]
            counts[ch, t] = run
            run += n
        offsets[t + 1] = run
    ids = np.empty(offsets[-1], np.int32)
    for ch in prange(CHUNKS):
        g0, g1 = chunk_range(ch, C * N)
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
def schedule_tiles(offsets, n_slots):
    """First tile ``[n_slots + 1]`` of each of ``n_slots`` contiguous bands of the tiles of :func:`bin_tiles`'s
    ``offsets [C·T + 1]`` (raster order, views one after another) of about equal cost: intersections plus one per
    tile for writing its pixels. Contiguous bands keep neighbouring tiles, which share Gaussians, on the same
    core's cache."""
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
