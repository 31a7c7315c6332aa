"""Render a :class:`~twoxplat.gaussians.Gaussians` scene from :class:`~twoxplat.cameras.Cameras`."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from twoxplat.cameras import Cameras, camera_centers
from twoxplat.gaussians import MODE_KEY, Gaussians
from twoxplat.render.api import RASTERIZE_MODES, rasterization
from twoxplat.sh import eval_sh


def view_dependent_opacity(opacity_sh: Tensor, means: Tensor, centers: Tensor) -> Tensor:
    """MVP view-dependent opacity ``[C, N]`` = ``sigmoid(Σ_m a_m·Y_m(normalize(μ − C_c)))``.

    Args:
        opacity_sh: ``[N, M]`` opacity-logit SH coefficients (gsplat ordering, ``M = (degree + 1)²``).
        means: ``[N, 3]`` Gaussian centres; centers ``[C, 3]`` camera centres, same frame.
    """
    dirs = means[None, :, :] - centers[:, None, :]
    logits = eval_sh(opacity_sh[None, :, :, None], dirs)[..., 0]
    return torch.sigmoid(logits)


def fitted_mode(gaussians: Gaussians) -> str:
    """The rasterize mode recorded in ``gaussians.metadata`` (:data:`MODE_KEY`), ``classic`` when none is."""
    mode = gaussians.metadata.get(MODE_KEY, "classic")
    if mode not in RASTERIZE_MODES:
        raise ValueError(f"unknown {MODE_KEY} {mode!r} in the Gaussians' metadata; expected one of "
                         f"{', '.join(RASTERIZE_MODES)}")
    return mode


def render_gaussians(
    gaussians: Gaussians,
    cameras: Cameras,
    background: Sequence[float] | None = (1.0, 1.0, 1.0),
    render_mode: str = "RGB+ED",
    backend: str = "auto",
    device: torch.device | str | None = None,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    rasterize_mode: str = "auto",
    meta: list[dict] | None = None,
) -> dict[str, Tensor | list[Tensor]]:
    """Render every camera of ``cameras`` (activations applied here: exp scales, sigmoid opacity, unit quats).

    With ``gaussians.opacity_sh`` set, the opacity is view dependent (:func:`view_dependent_opacity`, one value per
    camera). Cameras are rendered in groups of equal image size with :func:`~twoxplat.render.api.rasterization`.

    Args:
        gaussians: ``N`` Gaussians before activation (means ``[N, 3]``, quats ``[N, 4]`` wxyz, log_scales
            ``[N, 3]``, opacity_logits ``[N]``, optional opacity_sh ``[N, M]``, sh ``[N, K, 3]``), in the cameras'
            world frame.
        cameras: ``C`` pinhole cameras: w2c ``[C, 4, 4]`` world-to-camera with OpenCV axes, K ``[C, 3, 3]`` in
            pixels, width / height ``[C]`` (cast to the Gaussians' dtype and device here).
        background: RGB behind the Gaussians (one for every camera), or None (black).
        render_mode, backend, near_plane, far_plane: as in :func:`~twoxplat.render.api.rasterization`.
        rasterize_mode: "classic", "antialiased", or "auto": the mode the Gaussians were fitted in
            (:func:`fitted_mode`), so that a splat is seen as it was optimised.
        meta: when a list, each group of equal-size cameras appends ``(indices, rasterization meta)`` to it, with
            ``meta["means2d"]`` keeping its gradient (``retain_grad``) for densification statistics.
        device: where to render (default: the Gaussians' device).
    Returns:
        ``{"rgb": [C, H, W, 3], "alpha": [C, H, W, 1], "depth": [C, H, W, 1]}`` in camera order; "rgb" only for
        modes with RGB, "depth" only for modes with D/ED (camera z; expected depth for ED). When the cameras
        have different sizes each entry is instead a list of ``[H_i, W_i, ·]`` tensors.
    """
    if len(cameras) == 0:
        raise ValueError("render_gaussians: no cameras to render")
    if rasterize_mode == "auto":
        rasterize_mode = fitted_mode(gaussians)
    device = torch.device(device) if device is not None else gaussians.means.device
    g = gaussians.to(device)
    dtype = g.means.dtype
    quats = torch.nn.functional.normalize(g.quats, dim=-1)
    scales = torch.exp(g.log_scales)
    viewmats = cameras.w2c.to(device=device, dtype=dtype)
    Ks = cameras.K.to(device=device, dtype=dtype)
    has_rgb = render_mode.startswith("RGB")
    has_depth = "D" in render_mode

    sizes = list(zip(cameras.width.tolist(), cameras.height.tolist()))
    out: dict[str, list[Tensor | None]] = {k: [None] * len(cameras) for k in ("rgb", "alpha", "depth")}
    for size in sorted(set(sizes)):
        idx = [i for i, s in enumerate(sizes) if s == size]
        vm, K = viewmats[idx], Ks[idx]
        if g.opacity_sh is not None:
            opacities = view_dependent_opacity(g.opacity_sh, g.means, camera_centers(vm))
        else:
            opacities = torch.sigmoid(g.opacity_logits)
        bgs = None
        if background is not None and has_rgb:
            bgs = torch.tensor(background, dtype=dtype, device=device).expand(len(idx), 3)
        colors, alphas, group_meta = rasterization(
            g.means, quats, scales, opacities, g.sh, vm, K, size[0], size[1], near_plane=near_plane,
            far_plane=far_plane, sh_degree=g.sh_degree, backgrounds=bgs, render_mode=render_mode, backend=backend,
            rasterize_mode=rasterize_mode,
        )
        if meta is not None:
            if group_meta["means2d"].requires_grad:
                group_meta["means2d"].retain_grad()
            meta.append((idx, group_meta))
        for j, i in enumerate(idx):
            out["alpha"][i] = alphas[j]
            if has_rgb:
                out["rgb"][i] = colors[j, ..., :3]
            if has_depth:
                out["depth"][i] = colors[j, ..., -1:]
    keys = ["alpha"] + (["rgb"] if has_rgb else []) + (["depth"] if has_depth else [])
    same_size = len(set(sizes)) <= 1
    return {k: torch.stack(out[k]) if same_size else out[k] for k in keys}
