"""Depth-ordered packed records of the projected Gaussians, and the scatter of their gradients back."""

from __future__ import annotations

import numpy as np

from twoxplat.render.backends.cpu.common import CHUNKS, REC_FEAT, chunk_range
from twoxplat.render.backends.cpu.jit import njit, prange


@njit(parallel=True, cache=True)
def pack_records(order, means2d, conics, opacities, radii, features):
    """Gather ``means2d [C, N, 2]``, ``conics [C, N, 3]``, ``opacities [C, N]`` and ``features [C, N, D]`` of every
    view in depth ``order [C, N]`` into records ``[C·N, R]`` float32, one per (view, rank), with R = 10 + D
    padded to whole 64-byte cache lines (the kernels touch a single line per intersection instead of one per
    array), and ``radii [C, N, 2]`` into that order. The footprint box (columns 6-9) is filled in after binning."""
    C, N = order.shape
    D = features.shape[-1]
    width = -(-(REC_FEAT + D) // 16) * 16
    rec = np.zeros((C * N, width), np.float32)
    radii_r = np.empty((C, N, 2), np.int32)
    for task in prange(C * CHUNKS):
        c = task // CHUNKS
        n0, n1 = chunk_range(task % CHUNKS, N)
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
                rec[g, REC_FEAT + d] = features[c, i, d]
            radii_r[c, n, 0] = radii[c, i, 0]
            radii_r[c, n, 1] = radii[c, i, 1]
    return rec, radii_r


@njit(parallel=True, cache=True)
def unpack_grads(grads, order, v_means2d, v_conics, v_opacities, v_features):
    """Sum the per-slot gradients ``grads [S, C·N, 6 + D]`` (depth-rank order, slot order fixed) and scatter them
    back to the input order: ``v_means2d [C, N, 2]``, ``v_conics [C, N, 3]``, ``v_opacities [C, N]``,
    ``v_features [C, N, D]``."""
    S, _, Q = grads.shape
    C, N = order.shape
    for task in prange(C * CHUNKS):
        c = task // CHUNKS
        n0, n1 = chunk_range(task % CHUNKS, N)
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
