"""Constants and helpers shared by the CPU kernels (numba freezes them into each kernel when it compiles).

See the cache note in :mod:`twoxplat.render.backends.cpu.jit`: kernels in other files inline these.
"""

from __future__ import annotations

import numpy as np

from twoxplat.render.backends.cpu.jit import njit
from twoxplat.render.projection import ALPHA_THRESHOLD, MAX_ALPHA, TRANSMITTANCE_EPS

TILE = 16
# No 'nnan'/'ninf' (they would let LLVM drop the σ < 0 / threshold tests on NaN) and no 'reassoc' (forward and
# backward must round σ and α identically so that the backward pass replays the forward decisions).
FASTMATH = {"nsz", "arcp", "contract", "afn"}

# float32 copies: numba keeps the kernels' arithmetic in float32 only when every constant is float32.
F32 = np.float32
HALF = F32(0.5)
ONE = F32(1.0)
ZERO = F32(0.0)
ALPHA_CAP = F32(MAX_ALPHA)
ALPHA_MIN = F32(ALPHA_THRESHOLD)
T_EPS = F32(TRANSMITTANCE_EPS)

CHUNKS = 64  # fixed work chunks over Gaussians: parallel even for one view, and deterministic for any thread count


@njit(inline="always")
def chunk_range(ch, total):
    """Range ``[start, end)`` of chunk ``ch`` of :data:`CHUNKS` over ``total`` items."""
    size = (total + CHUNKS - 1) // CHUNKS
    return ch * size, min(total, (ch + 1) * size)


REC_FEAT = 10  # record layout: mx, my, a, b, c, o, x0, x1, y0, y1, features...

#: Expected depth divides by ``max(alpha, 1e-10)`` (as ``render / alphas.clamp_min(1e-10)`` in torch).
ED_EPS = F32(1e-10)
