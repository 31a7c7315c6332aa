"""Plane-sweep multi-view stereo over posed pinhole views (the geometry of the classical appearance expert).

For every reference view: fronto-parallel depth planes, uniform in inverse depth, are swept through a few
neighbouring source views; the photometric cost of a hypothesis is ``1 - ZNCC`` over a square window of the
grayscale images; per pixel and plane the best half of the sources is averaged (occlusion robustness); the
winner is refined to sub-plane precision with a parabola. A depth is kept when its matching score is high, its
cost profile has a clear minimum (peak ratio against the best hypothesis outside the winner's neighbourhood),
and enough neighbours agree with it geometrically (forward-backward reprojection, COLMAP-fusion style).

Conventions: images ``[V, H, W]`` grayscale or ``[V, 3, H, W]`` RGB in ``[0, 1]``; ``w2c`` ``[V, 4, 4]`` OpenCV axes;
``K`` ``[V, 3, 3]`` in pixels of these images (corner-origin, pixel centres at ``+0.5``); depths are camera z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from twoxplat import console
from twoxplat.cameras import camera_centers, invert_se3, project_points
from twoxplat.experts.appearance.classical.kernels import box_mean, pick_planes, sweep_costs
from twoxplat.render.backends.cpu.jit import announce_compilation

#: ITU-R BT.601 luma weights for the matching images.
LUMA = (0.299, 0.587, 0.114)


@dataclass
class MVSConfig:
    num_sources: int = 4  #: source views per reference view
    num_depths: int = 64  #: depth planes (uniform in inverse depth)
    window: int = 7  #: ZNCC window side in pixels (odd)
    min_ncc: float = 0.35  #: minimum aggregated ZNCC of the winner
    min_peak_ratio: float = 1.05  #: (1 - second-best NCC) / (1 - best NCC) must exceed this
    min_texture: float = 0.01  #: minimum 3x3 std of the reference image (textureless pixels are skipped)
    reproj_px: float = 1.0  #: forward-backward reprojection tolerance, pixels
    rel_depth: float = 0.03  #: forward-backward relative depth tolerance (about one plane step at 64 planes)
    min_consistent: int = 1  #: neighbours that must agree (capped by the number of sources)


@dataclass
class DepthMaps:
    """Per-view MVS result at the matching resolution.

    Attributes:
        depth: ``[V, H, W]`` camera-z depth of the winning hypothesis (0 where no hypothesis is valid).
        ncc: ``[V, H, W]`` aggregated ZNCC of the winner (-1 where invalid).
        mask: ``[V, H, W]`` bool, depth passed every photometric and geometric test.
        sources: per view, the indices of its source views.
        depth_range: ``[V, 2]`` (near, far) used for each view's sweep.
    """

    depth: Tensor
    ncc: Tensor
    mask: Tensor
    sources: list[list[int]]
    depth_range: Tensor


def to_gray(images: Tensor) -> Tensor:
    """``[V, 3, H, W]`` RGB -> ``[V, H, W]`` luma (grayscale input passes through)."""
    if images.ndim == 3:
        return images
    w = torch.tensor(LUMA, dtype=images.dtype, device=images.device)
    return (images * w[None, :, None, None]).sum(1)


def select_sources(w2c: Tensor, num_sources: int, max_angle_deg: float = 60.0) -> list[list[int]]:
    """For every view, the ``num_sources`` nearest other camera centres whose optical axes differ by < max_angle.

    Falls back to the nearest centres regardless of angle when too few qualify. ``w2c`` is ``[V, 4, 4]``.
    """
    centers = camera_centers(w2c)
    axes = w2c[:, 2, :3]  # world direction of each camera's +z
    dist = torch.cdist(centers, centers)
    cos = axes @ axes.T
    out = []
    for i in range(len(w2c)):
        order = [j for j in torch.argsort(dist[i], stable=True).tolist() if j != i]
        good = [j for j in order if cos[i, j] > math.cos(math.radians(max_angle_deg))]
        picked = (good + [j for j in order if j not in good])[:num_sources]
        out.append(picked)
    return out


def depth_range_from_points(points: Tensor, w2c: Tensor, K: Tensor, height: int, width: int) -> Tensor | None:
    """Per-view (near, far) ``[V, 2]`` from the sparse points ``[P, 3]`` visible in each view, with margins.

    Uses the 1st/99th depth percentiles of the points projecting inside the image, widened by 20 % / 30 %.
    Returns None when a view sees fewer than 20 points.
    """
    out = []
    for v in range(len(w2c)):
        uv, z = project_points(points, w2c[v], K[v])
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
        if int(inside.sum()) < 20:
            return None
        zs = z[inside]
        near, far = torch.quantile(zs, 0.01) * 0.8, torch.quantile(zs, 0.99) * 1.3
        out.append(torch.stack([near, far]))
    return torch.stack(out)


def _box(x: Tensor, window: int) -> Tensor:
    """Windowed mean of ``[B, H, W]`` (borders averaged over the pixels inside the image), separable."""
    r = window // 2
    y = F.avg_pool2d(x[:, None], (1, window), stride=1, padding=(0, r), count_include_pad=False)
    return F.avg_pool2d(y, (window, 1), stride=1, padding=(r, 0), count_include_pad=False)[:, 0]


def textured(gray: Tensor, min_std: float) -> Tensor:
    """``[V, H, W]`` bool: the 3×3 neighbourhood of the pixel in ``gray`` ``[V, H, W]`` has std ≥ ``min_std``."""
    var = (_box(gray * gray, 3) - _box(gray, 3) ** 2).clamp_min(0)
    return var.sqrt() >= min_std


def _ref_rays(K: Tensor, height: int, width: int) -> Tensor:
    """Camera-frame rays ``[3, H·W]`` with z = 1 through the pixel centres of a view with intrinsics ``K``."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=K.dtype) + 0.5, torch.arange(width, dtype=K.dtype) + 0.5, indexing="ij"
    )
    pix = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(height * width, dtype=K.dtype)])
    return torch.linalg.inv(K) @ pix


def _warp_coeffs(w2c_ref: Tensor, w2c_src: Tensor, K_ref: Tensor, K_src: Tensor, rays: Tensor):
    """Source pixel ``p(d) = (d·a + b)`` (homogeneous) of the reference ray points at depth d: returns (a, b)."""
    rel = w2c_src @ invert_se3(w2c_ref)
    a = K_src @ rel[:3, :3] @ rays  # [3, HW]
    b = K_src @ rel[:3, 3]  # [3]
    return a, b


def sweep_view(
    ref: int,
    gray: Tensor,
    w2c: Tensor,
    K: Tensor,
    sources: list[int],
    near: float,
    far: float,
    config: MVSConfig,
) -> tuple[Tensor, Tensor, Tensor]:
    """Plane sweep for one reference view.

    Args:
        gray: ``[V, H, W]`` grayscale images; ``w2c`` ``[V, 4, 4]``; ``K`` ``[V, 3, 3]`` (float32).
    Returns:
        depth ``[H, W]`` (sub-plane refined), ncc ``[H, W]`` (aggregated ZNCC of the winner) and
        peak_ratio ``[H, W]`` (``(1 - second best) / (1 - best)`` in NCC, second best outside ±2 planes).
    """
    _, H, W = gray.shape
    D, win = config.num_depths, config.window
    inv_depths = torch.linspace(1.0 / near, 1.0 / far, D, dtype=gray.dtype)
    depths = 1.0 / inv_depths
    rays = _ref_rays(K[ref], H, W)
    a = torch.empty(len(sources), 3, H * W)
    b = torch.empty(len(sources), 3)
    for i, s in enumerate(sources):
        a[i], b[i] = _warp_coeffs(w2c[ref], w2c[s], K[ref], K[s], rays)
    cost = torch.empty(D, H, W)
    k = max(1, math.ceil(len(sources) / 2))
    announce_compilation(sweep_costs, box_mean, pick_planes)
    sweep_costs(
        gray[ref].numpy(), gray[sources].contiguous().numpy(), a.numpy(), b.numpy(), depths.numpy(),
        win // 2, k, cost.numpy(),
    )
    best = torch.empty(H, W, dtype=torch.int64)
    c0, cm, cp, second = (torch.empty(H, W) for _ in range(4))
    pick_planes(cost.numpy(), 2, best.numpy(), c0.numpy(), cm.numpy(), cp.numpy(), second.numpy())
    denom = cm - 2 * c0 + cp
    interior = (best > 0) & (best < D - 1) & (denom > 1e-9)
    offset = torch.where(interior, 0.5 * (cm - cp) / denom.clamp_min(1e-9), torch.zeros_like(c0)).clamp(-0.5, 0.5)
    step = inv_depths[1] - inv_depths[0]
    inv = inv_depths[best] + offset * step
    depth = 1.0 / inv.clamp_min(1e-12)
    peak_ratio = (second + 1e-6) / (c0 + 1e-6)
    ncc = 1.0 - c0
    # Textureless pixels and winners at the ends of the range are unreliable. Texture is judged on the pixel's own
    # 3x3 neighbourhood: a window that merely overlaps an edge would hand the edge's depth to flat pixels beside it
    # (e.g. sky next to an object).
    bad = ~textured(gray[ref][None], config.min_texture)[0] | (c0 >= 1.999) | ~interior
    ncc = torch.where(bad, torch.full_like(ncc, -1.0), ncc)
    return depth, ncc, peak_ratio


def consistency_counts(depth: Tensor, mask: Tensor, w2c: Tensor, K: Tensor, sources: list[list[int]],
                       reproj_px: float, rel_depth: float) -> Tensor:
    """Number of source views whose depth maps agree with each pixel's depth (forward-backward check).

    A pixel of view r with depth d is lifted to 3D, projected into source s, the depth of s is read there (nearest
    pixel, only where ``mask`` of s is set) and lifted again; it agrees when the re-projection into r lands within
    ``reproj_px`` pixels and its depth within ``rel_depth`` (relative) of d. Returns ``[V, H, W]`` int counts.
    """
    V, H, W = depth.shape
    counts = torch.zeros(V, H, W, dtype=torch.int64)
    rays = [_ref_rays(K[v], H, W) for v in range(V)]
    v_idx, u_idx = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    u0 = (u_idx.reshape(-1) + 0.5).to(depth.dtype)
    v0 = (v_idx.reshape(-1) + 0.5).to(depth.dtype)
    for r in range(V):
        d = depth[r].reshape(-1)
        for s in sources[r]:
            a, b = _warp_coeffs(w2c[r], w2c[s], K[r], K[s], rays[r])
            p = d[None] * a + b[:, None]
            z = p[2].clamp_min(1e-9)
            us, vs = p[0] / z, p[1] / z
            ui, vi = us.floor().long(), vs.floor().long()
            inside = (p[2] > 1e-9) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
            ui, vi = ui.clamp(0, W - 1), vi.clamp(0, H - 1)
            ds = depth[s][vi, ui]
            ok_s = mask[s][vi, ui] & inside
            # Lift the source depth at the integer pixel centre and bring it back into r.
            ray_s = rays[s][:, vi * W + ui]
            a2, b2 = _warp_coeffs(w2c[s], w2c[r], K[s], K[r], ray_s)
            q = ds[None] * a2 + b2[:, None]
            zq = q[2]
            uq, vq = q[0] / zq.clamp_min(1e-9), q[1] / zq.clamp_min(1e-9)
            err = torch.sqrt((uq - u0) ** 2 + (vq - v0) ** 2)
            agree = ok_s & (zq > 0) & (err < reproj_px) & ((zq - d).abs() < rel_depth * d)
            counts[r] += agree.reshape(H, W).long()
    return counts


def coarse_depth_range(gray: Tensor, w2c: Tensor, K: Tensor, sources: list[list[int]], config: MVSConfig) -> Tensor:
    """(near, far) ``[V, 2]`` without sparse points: a wide sweep at quarter resolution, then robust percentiles.

    The wide range runs from half the median neighbour baseline to a thousand baselines (uniform in inverse depth).
    """
    centers = camera_centers(w2c)
    baseline = torch.stack([torch.linalg.norm(centers[s] - centers[v], dim=-1).min() for v, s in enumerate(sources)])
    b = float(baseline.median().clamp_min(1e-9))
    small = F.interpolate(gray[:, None], scale_factor=0.25, mode="area")[:, 0]
    Ks = K.clone()
    Ks[:, :2] *= torch.tensor([small.shape[2] / gray.shape[2], small.shape[1] / gray.shape[1]])[:, None]
    coarse = MVSConfig(**{**config.__dict__, "window": 5, "num_depths": 96})
    found = []
    for v in range(len(w2c)):
        depth, ncc, ratio = sweep_view(v, small, w2c, Ks, sources[v], 0.5 * b, 1000.0 * b, coarse)
        good = (ncc > max(config.min_ncc, 0.5)) & (ratio > config.min_peak_ratio)
        found.append(depth[good])
    all_depths = torch.cat(found)
    if all_depths.numel() < 50:
        return torch.tensor([[0.5 * b, 1000.0 * b]] * len(w2c), dtype=gray.dtype)
    near = torch.quantile(all_depths, 0.02) * 0.7
    far = torch.quantile(all_depths, 0.98) * 1.5
    return torch.stack([near, far])[None].repeat(len(w2c), 1)


def plane_sweep_mvs(
    images: Tensor, w2c: Tensor, K: Tensor, config: MVSConfig | None = None, points: Tensor | None = None
) -> DepthMaps:
    """Depth maps with confidence for every view (see the module docstring).

    Args:
        images: ``[V, 3, H, W]`` (or ``[V, H, W]`` gray) in ``[0, 1]``; ``w2c`` ``[V, 4, 4]``; ``K`` ``[V, 3, 3]``.
        points: optional ``[P, 3]`` sparse world points that bound each view's depth range.
    """
    config = config or MVSConfig()
    V = len(w2c)
    if V < 2:
        raise ValueError("plane-sweep MVS needs at least two views")
    gray = to_gray(images.float())
    w2c = w2c.float()
    K = K.float()
    _, H, W = gray.shape
    sources = select_sources(w2c, min(config.num_sources, V - 1))
    ranges = None
    if points is not None and len(points):
        ranges = depth_range_from_points(points.float(), w2c, K, H, W)
    if ranges is None:
        ranges = coarse_depth_range(gray, w2c, K, sources, config)
    depth = torch.zeros(V, H, W)
    ncc = torch.zeros(V, H, W)
    photometric = torch.zeros(V, H, W, dtype=torch.bool)
    for v in console.track(range(V), "MVS: plane sweep", unit="views"):
        d, c, ratio = sweep_view(v, gray, w2c, K, sources[v], float(ranges[v, 0]), float(ranges[v, 1]), config)
        depth[v], ncc[v] = d, c
        photometric[v] = (c >= config.min_ncc) & (ratio >= config.min_peak_ratio)
    needed = min(config.min_consistent, min(len(s) for s in sources))
    counts = consistency_counts(depth, photometric, w2c, K, sources, config.reproj_px, config.rel_depth)
    mask = photometric & (counts >= needed)
    return DepthMaps(depth=depth, ncc=ncc, mask=mask, sources=sources, depth_range=ranges)


def fill_depth(depth: Tensor, mask: Tensor) -> Tensor:
    """Fill the pixels outside ``mask`` of a depth map ``[H, W]`` by push-pull interpolation of inverse depth.

    Valid inverse depths are averaged down a 2× pyramid until every coarse cell has support, then brought back up
    (bilinear) into the holes only; kept pixels are unchanged. Returns ``[H, W]``, 0 where nothing could be filled
    (all of it when mask is empty; a pyramid that reaches one pixel a side before every cell has support).
    """
    if not mask.any():
        return torch.zeros_like(depth)
    inv = torch.where(mask, 1.0 / depth.clamp_min(1e-12), torch.zeros_like(depth))
    filled = _push_pull(inv[None, None], mask[None, None].to(depth.dtype))[0, 0]
    return torch.where(filled > 0, 1.0 / filled.clamp_min(1e-12), torch.zeros_like(filled))


def _push_pull(values: Tensor, weights: Tensor) -> Tensor:
    H, W = values.shape[-2:]
    if bool((weights > 0).all()) or min(H, W) <= 1:
        return values
    w = F.avg_pool2d(weights, 2, ceil_mode=True)
    vw = F.avg_pool2d(values * weights, 2, ceil_mode=True)
    coarse = _push_pull(torch.where(w > 0, vw / w.clamp_min(1e-12), torch.zeros_like(w)), (w > 0).to(w.dtype))
    up = F.interpolate(coarse, size=(H, W), mode="bilinear", align_corners=False)
    return torch.where(weights > 0, values, up)


def depth_error_against_points(depth: Tensor, mask: Tensor, points: np.ndarray | Tensor, w2c: Tensor, K: Tensor):
    """Median relative depth error and coverage of ``mask`` at the projections of sparse points (diagnostics).

    Returns ``(median |d_mvs - z| / z over masked hits, fraction of projected points with a masked depth)``.
    """
    pts = torch.as_tensor(points, dtype=torch.float32)
    V, H, W = depth.shape
    errs, hits, total = [], 0, 0
    for v in range(V):
        uv, z = project_points(pts, w2c[v].float(), K[v].float())
        ui, vi = uv[:, 0].floor().long(), uv[:, 1].floor().long()
        inside = (z > 0) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
        ui, vi, z = ui[inside], vi[inside], z[inside]
        m = mask[v][vi, ui]
        total += int(inside.sum())
        hits += int(m.sum())
        errs.append(((depth[v][vi, ui] - z).abs() / z)[m])
    e = torch.cat(errs)
    return (float(e.median()) if e.numel() else float("nan")), hits / max(total, 1)
