"""``torch.autograd.Function`` glue over the CPU kernels: numpy views in, tensors out, hand-written backwards."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from twoxplat.render.backends.cpu.backward import rasterize_bwd, expected_depth_vjp
from twoxplat.render.backends.cpu.bins import bin_tiles, schedule_tiles
from twoxplat.render.backends.cpu.common import CHUNKS
from twoxplat.render.backends.cpu.forward import expected_depth_inplace, rasterize_fwd
from twoxplat.render.backends.cpu.jit import announce_compilation, numba
from twoxplat.render.backends.cpu.lanes import NL
from twoxplat.render.backends.cpu.pack import pack_records, unpack_grads
from twoxplat.render.backends.cpu.project import project_bwd, project_fwd
from twoxplat.render.backends.cpu.sh import sh_bwd, sh_fwd
from twoxplat.render.backends.cpu.sort import depth_order
from twoxplat.cameras import camera_centers
from twoxplat.render.projection import Projected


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
            announce_compilation(project_fwd)
            project_fwd(*arrays, width, height, near, far, eps2d, _np(opacities), radius_clip,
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
        v_view = np.zeros((CHUNKS, C, 3, 4))
        v_K = np.zeros((CHUNKS, C, 4))
        zeros = np.zeros((C, N, 3))
        if N > 0:
            announce_compilation(project_bwd)
            project_bwd(means, quats, scales, viewmats, Ks, width, height, eps2d, ctx.valid,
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


class _SHColors(torch.autograd.Function):
    """Inputs reach the kernels in their own dtype (float64 maths inside), outputs and gradients leave in it."""

    @staticmethod
    def forward(ctx, coeffs, means, campos, degree):
        arrays = (_np(coeffs), _np(means), _np64(campos))
        C, N = campos.shape[0], means.shape[0]
        rgb = torch.empty(C, N, 3, dtype=coeffs.dtype)
        if N > 0 and C > 0:
            announce_compilation(sh_fwd)
            sh_fwd(*arrays, degree, rgb.numpy())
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
        v_campos = np.zeros((CHUNKS, C, 3))
        if N > 0 and C > 0:
            announce_compilation(sh_bwd)
            sh_bwd(coeffs, means, campos, ctx.degree, _np(v_rgb), v_coeffs.numpy(), v_means.numpy(), v_campos)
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


class _Rasterize(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, features, backgrounds, radii, depths, width, height, expected):
        C, N = depths.shape
        D = features.shape[-1]
        radii_np = _np(radii.to(torch.int32))
        # Relabel every view's Gaussians by depth rank (culled ones last): tile lists then walk memory forwards.
        announce_compilation(depth_order, pack_records, bin_tiles, schedule_tiles, rasterize_fwd)
        order = depth_order(_np(depths), (radii_np[..., 0] > 0) & (radii_np[..., 1] > 0))
        rec, radii_r = pack_records(order, _np32(means2d), _np32(conics), _np32(opacities), radii_np, _np32(features))
        bbox, offsets, ids = bin_tiles(
            rec[:, 0:2].reshape(C, N, 2), rec[:, 2:5].reshape(C, N, 3), rec[:, 5].reshape(C, N), radii_r,
            width, height,
        )
        rec[:, 6:10] = bbox  # pixel indices: exact in float32
        slot_offsets = schedule_tiles(offsets, numba.get_num_threads())

        bg = _np32(backgrounds)
        colors = torch.empty(C, height, width, D)
        alphas = torch.empty(C, height, width, 1)
        t_final = np.empty((C, height, width), np.float32)
        last = np.empty((C, height, width), np.int32)
        rasterize_fwd(rec, D, offsets, ids, slot_offsets, width, height, bg, colors.numpy(), alphas.numpy(),
                      t_final, last, NL)
        raw = None
        if expected:
            raw = np.empty((C, height, width), np.float32)
            expected_depth_inplace(colors.numpy(), alphas.numpy(), raw)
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
            v_colors, v_alphas = expected_depth_vjp(v_colors, v_alphas, raw, t_final)
        announce_compilation(rasterize_bwd, unpack_grads)
        rasterize_bwd(rec, D, offsets, ids, slot_offsets, width, height, t_final, last, bg, v_colors, v_alphas, grads,
                      v_bg)
        out = (torch.empty(C, N, 2), torch.empty(C, N, 3), torch.empty(C, N), torch.empty(C, N, D))
        unpack_grads(grads, order, *(t.numpy() for t in out))  # fixed slot order: deterministic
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
