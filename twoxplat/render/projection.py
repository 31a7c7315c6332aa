"""EWA projection of 3D Gaussians and SH colours, in elementwise torch autograd (gsplat 1.5 "classic" conventions).

Everything here is differentiable with plain autograd, so gradients reach means, quats, scales, SH coefficients,
**viewmats and Ks** without hand-written backward code (REFERENCE.md §8.2 recipe, step 1). The numba and gsplat
backends only rasterise what this module returns.

Conventions: viewmats ``[C, 4, 4]`` world-to-camera with OpenCV axes; Ks ``[C, 3, 3]`` in pixels; pixel centres at
``(x + 0.5, y + 0.5)``; quats wxyz, not necessarily unit.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from twoxplat.cameras import camera_centers, quat_wxyz_to_rotmat
from twoxplat.sh import eval_sh

#: gsplat's compositing constants (float32 in its kernels).
ALPHA_THRESHOLD = 1.0 / 255.0
MAX_ALPHA = 0.999
TRANSMITTANCE_EPS = 1e-4
#: Cap on the opacity-aware extent of the footprint, in standard deviations.
MAX_EXTEND = 3.33


@dataclass
class Projected:
    """Per-view 2D Gaussians.

    Attributes:
        means2d: ``[C, N, 2]`` pixel coordinates of the projected centres (corner-origin pixels).
        conics: ``[C, N, 3]`` upper triangle ``(a, b, c)`` of the inverse dilated 2D covariance.
        depths: ``[C, N]`` camera-space z.
        cov2d: ``[C, N, 3]`` dilated 2D covariance ``(xx, xy, yy)`` (``eps2d`` already added).
        valid: ``[C, N]`` bool, z inside ``(near, far)`` and a positive determinant (before opacity culling).
        radii: ``[C, N, 2]`` int32 footprint radii (:func:`compute_radii`) when the projection computed them.
    """

    means2d: Tensor
    conics: Tensor
    depths: Tensor
    cov2d: Tensor
    valid: Tensor
    radii: Tensor | None = None


def project_gaussians(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
) -> Projected:
    """Project ``N`` Gaussians into ``C`` pinhole views.

    Args:
        means: ``[N, 3]`` world centres.
        quats: ``[N, 4]`` wxyz rotations (normalised here).
        scales: ``[N, 3]`` activated standard deviations.
        viewmats: ``[C, 4, 4]`` world-to-camera, OpenCV axes.
        Ks: ``[C, 3, 3]`` intrinsics in pixels.
    Returns:
        :class:`Projected`. The 2D covariance is ``J·W·Σ·Wᵀ·Jᵀ + eps2d·I`` with gsplat's clamped-FoV Jacobian:
        the ray direction used in ``J`` is clamped to 1.3× the half field of view, ``means2d`` is not.
    """
    R = quat_wxyz_to_rotmat(quats)  # [N, 3, 3]
    M = R * scales[:, None, :]  # Σ = M·Mᵀ
    W = viewmats[:, :3, :3]
    t = viewmats[:, :3, 3]
    mean_c = torch.einsum("cij,nj->cni", W, means) + t[:, None, :]  # [C, N, 3]
    M_c = torch.einsum("cij,njk->cnik", W, M)  # [C, N, 3, 3], Σ_c = M_c·M_cᵀ
    x, y, z = mean_c.unbind(-1)

    valid = (z > near_plane) & (z < far_plane)
    # Culled entries get a harmless depth so that no inf/NaN enters the backward pass (0·inf = NaN).
    z_safe = torch.where(valid, z, torch.ones_like(z))
    inv_z = 1.0 / z_safe

    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]  # [C, 1]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    tx = z_safe * torch.minimum(torch.maximum(x * inv_z, -lim_x_neg), lim_x_pos)
    ty = z_safe * torch.minimum(torch.maximum(y * inv_z, -lim_y_neg), lim_y_pos)

    # Rows of J·M_c with J = [[fx/z, 0, -fx·tx/z²], [0, fy/z, -fy·ty/z²]].
    inv_z2 = inv_z * inv_z
    u = (fx * inv_z)[..., None] * M_c[..., 0, :] - (fx * tx * inv_z2)[..., None] * M_c[..., 2, :]
    v = (fy * inv_z)[..., None] * M_c[..., 1, :] - (fy * ty * inv_z2)[..., None] * M_c[..., 2, :]
    cxx = (u * u).sum(-1) + eps2d
    cxy = (u * v).sum(-1)
    cyy = (v * v).sum(-1) + eps2d
    det = cxx * cyy - cxy * cxy
    valid = valid & (det > 0) & torch.isfinite(det) & torch.isfinite(x) & torch.isfinite(y)
    inv_det = 1.0 / torch.where(valid, det, torch.ones_like(det))

    conics = torch.stack([cyy * inv_det, -cxy * inv_det, cxx * inv_det], dim=-1)
    means2d = torch.stack([fx * x * inv_z + cx, fy * y * inv_z + cy], dim=-1)
    cov2d = torch.stack([cxx, cxy, cyy], dim=-1)
    return Projected(means2d=means2d, conics=conics, depths=z, cov2d=cov2d, valid=valid)


@torch.no_grad()
def compute_radii(
    proj: Projected, opacities: Tensor, width: int, height: int, radius_clip: float = 0.0
) -> Tensor:
    """Opacity-aware per-axis footprint radii ``[C, N, 2]`` int32; 0 marks a culled Gaussian.

    ``r = ceil(extend·√Σ_ii)`` with ``extend = min(3.33, √(2·ln(255·o)))``, so every pixel with α ≥ 1/255 lies
    inside ``mean ± r``. Culled: invalid projection, ``o < 1/255``, both radii ≤ ``radius_clip``, or a footprint
    entirely off the image. ``opacities`` is ``[C, N]`` (per-view) or ``[N]``.
    """
    o = opacities.expand(proj.depths.shape).to(proj.cov2d.dtype)
    keep = proj.valid & (o >= ALPHA_THRESHOLD)
    extend = torch.sqrt(2.0 * torch.log(o.clamp_min(ALPHA_THRESHOLD) / ALPHA_THRESHOLD)).clamp_max(MAX_EXTEND)
    rx = torch.ceil(extend * proj.cov2d[..., 0].clamp_min(0).sqrt())
    ry = torch.ceil(extend * proj.cov2d[..., 2].clamp_min(0).sqrt())
    mx, my = proj.means2d[..., 0], proj.means2d[..., 1]
    keep &= ~((rx <= radius_clip) & (ry <= radius_clip))
    keep &= (mx + rx > 0) & (mx - rx < width) & (my + ry > 0) & (my - ry < height)
    keep &= torch.isfinite(rx) & torch.isfinite(ry)
    radii = torch.stack([rx, ry], dim=-1)
    radii = torch.where(keep[..., None], radii, torch.zeros_like(radii))
    return radii.to(torch.int32)


def sh_colors(coeffs: Tensor, means: Tensor, viewmats: Tensor, sh_degree: int) -> Tensor:
    """View-dependent RGB ``[C, N, 3]`` = ``max(Σ_k c_k·Y_k(normalize(μ − C_c)) + 0.5, 0)``.

    Args:
        coeffs: ``[N, K, 3]`` coefficient-major SH, ``K ≥ (sh_degree + 1)²`` (extra coefficients are ignored).
        means: ``[N, 3]`` world centres; viewmats ``[C, 4, 4]`` world-to-camera (centre ``-Rᵀt``).
    """
    k = (sh_degree + 1) ** 2
    if coeffs.shape[-2] < k:
        raise ValueError(f"sh_degree={sh_degree} needs {k} SH coefficients, got {coeffs.shape[-2]}")
    dirs = means[None, :, :] - camera_centers(viewmats)[:, None, :]  # [C, N, 3]
    rgb = eval_sh(coeffs[None, :, :k, :], dirs)
    return (rgb + 0.5).clamp_min(0.0)
