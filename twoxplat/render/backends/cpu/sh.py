"""Spherical-harmonics colour kernels (forward and backward), float64 inside."""

from __future__ import annotations

import math

import numpy as np

from twoxplat.render.backends.cpu.common import CHUNKS, chunk_range
from twoxplat.render.backends.cpu.jit import njit, prange
from twoxplat.sh import C0 as _SH_C0
from twoxplat.sh import C1 as _SH_C1
from twoxplat.sh import C2 as _SH_C2
from twoxplat.sh import C3 as _SH_C3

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
def sh_fwd(coeffs, means, campos, degree, rgb):
    """``rgb[c, n] = max(Σ_k coeffs[n, k]·Y_k(normalize(means[n] − campos[c])) + 0.5, 0)`` ``[C, N, 3]``."""
    C, N, K = campos.shape[0], means.shape[0], (degree + 1) ** 2
    for ch in prange(CHUNKS):
        basis = np.empty(16)
        n0, n1 = chunk_range(ch, N)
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
def sh_bwd(coeffs, means, campos, degree, v_rgb, v_coeffs, v_means, v_campos_parts):
    """Backward of :func:`sh_fwd`: writes ``v_coeffs [N, K, 3]`` (first (degree+1)² rows; the others are left
    alone), ``v_means [N, 3]`` and per fixed chunk ``v_campos_parts [chunks, C, 3]``. A clamped colour
    (``rgb == 0``) passes no gradient, like torch's ``clamp_min``, which passes it where the sum is ≥ 0."""
    C, N, K = campos.shape[0], means.shape[0], (degree + 1) ** 2
    for ch in prange(CHUNKS):
        basis = np.empty(16)
        vb = np.empty(16)
        vc = np.empty((16, 3))  # float64 sums over the views of one Gaussian
        n0, n1 = chunk_range(ch, N)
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
