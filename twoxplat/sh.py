"""Real spherical harmonics in the gsplat / INRIA ordering and signs (degrees 0-3).

Used for view-dependent colour (renderer), view-dependent opacity (MVP) and for re-expressing SH coefficients in
another frame (scene normalisation inverse).
"""

from __future__ import annotations

import torch
from torch import Tensor

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (
    -0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
    -0.4570457994644658, 1.445305721320277, -0.5900435899266435,
)


def num_coeffs(degree: int) -> int:
    return (degree + 1) ** 2


def sh_basis(dirs: Tensor, degree: int) -> Tensor:
    """Real SH basis ``[..., (degree+1)²]`` at unit directions ``dirs`` ``[..., 3]`` (degree 0-3).

    Band 1 is ``(-C1·y, C1·z, -C1·x)``; band 2 uses ``0.9461747·z² − 0.3153916`` for m = 0, as gsplat evaluates it.
    """
    if not 0 <= degree <= 3:
        raise ValueError(f"SH degree must be 0-3, got {degree}")
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, C0)]
    if degree >= 1:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [
            C2[0] * x * y,
            C2[1] * y * z,
            0.9461746957575601 * zz - 0.3153915652525201,
            C2[3] * x * z,
            C2[4] * (xx - yy),
        ]
    if degree >= 3:
        out += [
            C3[0] * y * (3 * xx - yy),
            C3[1] * x * y * z,
            C3[2] * y * (4 * zz - xx - yy),
            C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            C3[4] * x * (4 * zz - xx - yy),
            C3[5] * z * (xx - yy),
            C3[6] * x * (xx - 3 * yy),
        ]
    return torch.stack(out, dim=-1)


def eval_sh(coeffs: Tensor, dirs: Tensor) -> Tensor:
    """``Σ_k coeffs_k · Y_k(normalize(dirs))``: coeffs ``[..., K, C]``, dirs ``[..., 3]`` -> ``[..., C]``.

    No ``+0.5`` offset and no clamp: callers add them where the convention asks (colour).
    """
    degree = int(round(coeffs.shape[-2] ** 0.5)) - 1
    basis = sh_basis(torch.nn.functional.normalize(dirs, dim=-1), degree)
    return (basis[..., :, None] * coeffs).sum(-2)


def rotate_sh(coeffs: Tensor, R: Tensor) -> Tensor:
    """Re-express SH functions in a rotated frame.

    Given coefficients ``[N, K, C]`` of ``f(d)`` in frame A and the rotation ``R`` ``[3, 3]`` that maps frame-A
    directions to frame-B directions, return coefficients of ``f'(d_B) = f(Rᵀ d_B)``. Each band is closed under
    rotation, so a least-squares fit on sample directions is exact up to rounding.
    """
    k = coeffs.shape[-2]
    degree = int(round(k**0.5)) - 1
    if degree == 0:
        return coeffs.clone()
    g = torch.Generator().manual_seed(0)
    dirs = torch.nn.functional.normalize(torch.randn(64, 3, generator=g, dtype=torch.float64), dim=-1)
    R64 = R.to(torch.float64).cpu()
    basis_b = sh_basis(dirs, degree)  # Y(d_B)
    basis_a = sh_basis(dirs @ R64, degree)  # Y(Rᵀ d_B), row-vector form
    M = torch.linalg.lstsq(basis_b, basis_a).solution  # Y(Rᵀ d) = Y(d) @ M
    M = M.to(dtype=coeffs.dtype, device=coeffs.device)
    return torch.einsum("jk,nkc->njc", M, coeffs)
