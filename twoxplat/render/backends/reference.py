"""Dense pure-PyTorch rasteriser: the test oracle (slow; never chosen by ``backend="auto"``).

Its projection and compositing are written independently of :mod:`twoxplat.render.projection` and
:mod:`twoxplat.render.backends.cpu`: the covariance is built with matrix products (``R·S·Sᵀ·Rᵀ``, ``W·Σ·Wᵀ``,
``J·Σ_c·Jᵀ``) and compositing evaluates **every** pixel of a block against every Gaussian whose footprint touches
the block, with transmittance from a cumulative product (SH colours are the torch ones of
:func:`twoxplat.render.projection.sh_colors`). Same semantics as gsplat 1.5 "classic" (see
:func:`twoxplat.render.rasterization`); tensor conventions as in :mod:`twoxplat.render.backends.base`. Works in
float64 for finite differences. With gradients enabled each block is checkpointed, so memory stays bounded at
benchmark sizes.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from twoxplat.render.backends.base import divide_expected_depth
from twoxplat.render.projection import ALPHA_THRESHOLD, MAX_ALPHA, MAX_EXTEND, TRANSMITTANCE_EPS, sh_colors


def _rotmat(quats: Tensor) -> Tensor:
    w, x, y, z = torch.nn.functional.normalize(quats, dim=-1).unbind(-1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return R.reshape(quats.shape[:-1] + (3, 3))


def reference_projection(
    means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, viewmats: Tensor, Ks: Tensor,
    width: int, height: int, near_plane: float = 0.01, far_plane: float = 1e10, eps2d: float = 0.3,
    radius_clip: float = 0.0,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Matrix-form projection, :meth:`~twoxplat.render.backends.base.Backend.project` (``opacities`` may also be
    ``[N]``). Returns ``means2d [C, N, 2]``, ``conics [C, N, 3]``, ``depths [C, N]``, ``radii [C, N, 2]`` int32
    (0 = culled)."""
    C = viewmats.shape[0]
    R = _rotmat(quats)
    S = torch.diag_embed(scales)
    cov = R @ S @ S.transpose(-1, -2) @ R.transpose(-1, -2)  # [N, 3, 3]
    Rv, tv = viewmats[:, None, :3, :3], viewmats[:, None, :3, 3]
    mean_c = (Rv @ means[None, :, :, None])[..., 0] + tv  # [C, N, 3]
    cov_c = Rv @ cov[None] @ Rv.transpose(-1, -2)
    x, y, z = mean_c.unbind(-1)
    in_depth = (z > near_plane) & (z < far_plane)
    z = torch.where(in_depth, z, torch.ones_like(z))
    fx, fy = Ks[:, None, 0, 0], Ks[:, None, 1, 1]
    cx, cy = Ks[:, None, 0, 2], Ks[:, None, 1, 2]
    lim_x = (cx / fx + 0.15 * width / fx, (width - cx) / fx + 0.15 * width / fx)
    lim_y = (cy / fy + 0.15 * height / fy, (height - cy) / fy + 0.15 * height / fy)
    tx = z * torch.clamp(x / z, -lim_x[0], lim_x[1])
    ty = z * torch.clamp(y / z, -lim_y[0], lim_y[1])
    zero = torch.zeros_like(z)
    J = torch.stack([fx / z, zero, -fx * tx / z**2, zero, fy / z, -fy * ty / z**2], dim=-1).reshape(C, -1, 2, 3)
    cov2d = J @ cov_c @ J.transpose(-1, -2) + eps2d * torch.eye(2, dtype=means.dtype)
    det = torch.linalg.det(cov2d)
    ok = in_depth & (det > 0)
    cov2d = torch.where(ok[..., None, None], cov2d, torch.eye(2, dtype=means.dtype))
    inv = torch.linalg.inv(cov2d)
    conics = torch.stack([inv[..., 0, 0], 0.5 * (inv[..., 0, 1] + inv[..., 1, 0]), inv[..., 1, 1]], dim=-1)
    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], dim=-1)
    with torch.no_grad():
        o = opacities.expand(z.shape)
        ok = ok & (o >= ALPHA_THRESHOLD)
        extend = torch.sqrt(2 * torch.log(o.clamp_min(ALPHA_THRESHOLD) * 255.0)).clamp_max(MAX_EXTEND)
        r = torch.ceil(extend[..., None] * torch.diagonal(cov2d, dim1=-2, dim2=-1).sqrt())
        ok = ok & ~((r <= radius_clip).all(-1))
        ok = ok & (means2d[..., 0] + r[..., 0] > 0) & (means2d[..., 0] - r[..., 0] < width)
        ok = ok & (means2d[..., 1] + r[..., 1] > 0) & (means2d[..., 1] - r[..., 1] < height)
        radii = torch.where(ok[..., None], r, torch.zeros_like(r)).to(torch.int32)
    return means2d, conics, mean_c[..., 2], radii


def _composite_block(pix: Tensor, means2d: Tensor, conics: Tensor, opac: Tensor, feats: Tensor) -> tuple[Tensor, Tensor]:
    """Dense compositing of pixels ``[P, 2]`` (centres) with depth-sorted Gaussians ``[G, ...]``.
    Returns accumulated features ``[P, D]`` and the final transmittance ``[P]``."""
    d = means2d[None, :, :] - pix[:, None, :]  # [P, G, 2]
    dx, dy = d[..., 0], d[..., 1]
    a, b, c = conics[:, 0], conics[:, 1], conics[:, 2]
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    alpha = torch.clamp(opac * torch.exp(-sigma), max=MAX_ALPHA)
    alpha = torch.where((sigma >= 0) & (alpha >= ALPHA_THRESHOLD), alpha, torch.zeros_like(alpha))
    t_after = torch.cumprod(1.0 - alpha, dim=1)
    keep = (t_after > TRANSMITTANCE_EPS).to(alpha.dtype)  # once below, it stays below: the stop rule
    alpha = alpha * keep
    t_after = torch.cumprod(1.0 - alpha, dim=1)
    t_before = torch.cat([torch.ones_like(t_after[:, :1]), t_after[:, :-1]], dim=1)
    weights = alpha * t_before
    return weights @ feats, t_after[:, -1]


def reference_rasterize(
    means2d: Tensor, conics: Tensor, opacities: Tensor, features: Tensor, radii: Tensor, depths: Tensor,
    width: int, height: int, backgrounds: Tensor | None = None, expected_depth: bool = False, block: int = 16,
) -> tuple[Tensor, Tensor]:
    """Dense compositing, block by block: :meth:`~twoxplat.render.backends.base.Backend.rasterize`
    (``means2d [C, N, 2]``, ``conics [C, N, 3]``, ``opacities [C, N]`` or ``[N]``, ``features [C, N, D]``,
    ``radii [C, N, 2]``, ``depths [C, N]``, ``backgrounds [C, D]`` or None; returns ``colors [C, H, W, D]`` and
    ``alphas [C, H, W, 1]``).

    Each ``block × block`` pixel block is composited with all Gaussians whose ``mean ± radius`` box touches it
    (every contributing Gaussian does), in stable depth order. ``block >= max(width, height)`` is fully dense.
    """
    C, N = depths.shape
    D = features.shape[-1]
    opacities = opacities.expand(C, N)
    colors_rows, t_rows = [], []
    for cam in range(C):
        vis = (radii[cam] > 0).all(-1)
        idx = torch.nonzero(vis)[:, 0]
        idx = idx[torch.sort(depths[cam, idx].detach(), stable=True).indices]
        m2, r = means2d[cam, idx], radii[cam, idx].to(means2d.dtype)
        lo, hi = (m2 - r).detach(), (m2 + r).detach()
        cam_blocks = []
        for y0 in range(0, height, block):
            row_blocks = []
            for x0 in range(0, width, block):
                x1, y1 = min(x0 + block, width), min(y0 + block, height)
                sel = (hi[:, 0] >= x0) & (lo[:, 0] <= x1) & (hi[:, 1] >= y0) & (lo[:, 1] <= y1)
                g = idx[sel]
                ys, xs = torch.meshgrid(
                    torch.arange(y0, y1, dtype=means2d.dtype), torch.arange(x0, x1, dtype=means2d.dtype),
                    indexing="ij",
                )
                pix = torch.stack([xs, ys], dim=-1).reshape(-1, 2) + 0.5
                args = (pix, means2d[cam, g], conics[cam, g], opacities[cam, g], features[cam, g])
                if torch.is_grad_enabled() and g.numel() > 0:
                    acc, t = checkpoint(_composite_block, *args, use_reentrant=False)
                elif g.numel() > 0:
                    acc, t = _composite_block(*args)
                else:
                    acc = features.new_zeros(pix.shape[0], D)
                    t = features.new_ones(pix.shape[0])
                row_blocks.append((acc.reshape(y1 - y0, x1 - x0, D), t.reshape(y1 - y0, x1 - x0)))
            cam_blocks.append(
                (torch.cat([b[0] for b in row_blocks], dim=1), torch.cat([b[1] for b in row_blocks], dim=1))
            )
        colors_rows.append(torch.cat([b[0] for b in cam_blocks], dim=0))
        t_rows.append(torch.cat([b[1] for b in cam_blocks], dim=0))
    acc = torch.stack(colors_rows)
    t_final = torch.stack(t_rows)
    if backgrounds is not None:
        acc = acc + t_final[..., None] * backgrounds[:, None, None, :]
    alphas = (1.0 - t_final)[..., None]
    return (divide_expected_depth(acc, alphas) if expected_depth else acc), alphas


class ReferenceBackend:
    """:class:`~twoxplat.render.backends.base.Backend` of the oracle: any device, any floating dtype."""

    project = staticmethod(reference_projection)
    sh_colors = staticmethod(sh_colors)
    rasterize = staticmethod(reference_rasterize)

    def unavailable(self, device: torch.device, warn_on_failure: bool) -> str | None:
        return None


BACKEND = ReferenceBackend()

