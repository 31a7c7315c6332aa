"""Per-view stable front-to-back depth order (radix sort) of the Gaussians."""

from __future__ import annotations

import numpy as np

from twoxplat.render.backends.cpu.jit import njit, prange

_DIGIT_BITS = 11  # 2048 bins: the histogram stays in L1
_SIGN = np.uint64(1 << 63)


@njit(parallel=True, cache=True)
def depth_order(depths, visible):
    """Per view, the stable front-to-back order ``[C, N]`` int32 of the Gaussians with ``visible [C, N]`` by
    ``depths [C, N]``, followed by the culled ones (in index order):
    ``torch.sort(depths.masked_fill(~visible, inf), stable=True)``, as an LSD radix sort of the float64 bit patterns
    (11-bit digits; passes whose digit is the same for all keys are skipped)."""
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
