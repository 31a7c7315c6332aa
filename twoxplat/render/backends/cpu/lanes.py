"""Tile and lane helpers of the compositing kernels (:mod:`.forward`, :mod:`.backward`)."""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from twoxplat.render.backends.cpu.common import FASTMATH, F32, HALF, ZERO, TILE
from twoxplat.render.backends.cpu.jit import njit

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
_LOG2E = F32(1.4426950408889634)
_LN2_HI = F32(0.693359375)
_LN2_LO = F32(-2.12194440e-4)
_EXP_ARG_MAX = F32(30.0)
_INV_FACT = tuple(F32(1.0 / math.factorial(k)) for k in range(8))
BLOCK = 4
LANE_X = (np.arange(TILE) % BLOCK).astype(np.float32)  # pixel offsets of the 16 lanes inside a block
LANE_Y = (np.arange(TILE) // BLOCK).astype(np.float32)
NL = np.uint64(TILE)  # unsigned lane/offset arithmetic: no negative-index wraparound, so accesses stay contiguous
NPIX = np.uint64(TILE * TILE)


@intrinsic
def _f32_from_bits(typingctx, bits):
    """The float32 whose IEEE bits are the low 32 bits of the integer ``bits`` (an LLVM bitcast: it vectorises,
    unlike ``ldexp``)."""
    if not isinstance(bits, types.Integer):
        return None

    def codegen(context, builder, signature, args):
        low = builder.trunc(args[0], ir.IntType(32)) if bits.bitwidth > 32 else args[0]
        return builder.bitcast(low, ir.FloatType())

    return types.float32(bits), codegen


@njit(inline="always", fastmath=FASTMATH)
def exp_neg(s):
    """float32 ``exp(-s)`` for ``s >= 0`` (arguments are clamped to [0, 30]), relative error below 1e-7."""
    s = min(max(s, ZERO), _EXP_ARG_MAX)
    n = np.floor(s * _LOG2E + HALF)
    x = n * _LN2_HI - s + n * _LN2_LO  # -s = -n·ln2 + x, |x| ≤ ln2/2
    p = _INV_FACT[7]
    p = p * x + _INV_FACT[6]
    p = p * x + _INV_FACT[5]
    p = p * x + _INV_FACT[4]
    p = p * x + _INV_FACT[3]
    p = p * x + _INV_FACT[2]
    p = p * x + _INV_FACT[1]
    p = p * x + _INV_FACT[0]
    return p * _f32_from_bits((127 - np.int32(n)) << 23)  # × 2^-n, 0 ≤ n ≤ 44: exact


@njit(inline="always")
def lane_index(row, col):
    """Block-major index of tile-local pixel (row, col) in the per-pixel tile buffers."""
    return ((row // BLOCK) * (TILE // BLOCK) + col // BLOCK) * TILE + (row % BLOCK) * BLOCK + col % BLOCK


@njit(inline="always", fastmath=FASTMATH)
def tile_box(item, tiles_x, n_tiles, width, height):
    """View and pixel box ``(cam, x0, y0, x1, y1)`` (exclusive ends, clipped to the image) of tile ``item`` of the
    ``n_tiles`` per view (``tiles_x`` per row)."""
    cam = item // n_tiles
    tile = item % n_tiles
    px0 = (tile % tiles_x) * TILE
    py0 = (tile // tiles_x) * TILE
    return cam, px0, py0, min(px0 + TILE, width), min(py0 + TILE, height)
