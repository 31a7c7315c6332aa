"""Pixel-aligned Gaussians from MVS depth maps: one flat Gaussian per kept pixel, duplicates across views removed.

Position from the depth along the pixel ray, colour from the pixel, tangential size from the pixel footprint
(depth / focal length), orientation from the local normal of the depth map (a thin disc facing the surface normal,
which stays hole-free when seen obliquely from another view).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from twoxplat.cameras import invert_se3, project_points, rotmat_to_quat_wxyz
from twoxplat.errors import ReconstructionError
from twoxplat.gaussians import SH_C0, Gaussians


def camera_points(depth: Tensor, K: Tensor) -> Tensor:
    """Camera-frame points ``[H, W, 3]`` of a z-depth map ``[H, W]`` (pixel centres at ``+0.5``)."""
    H, W = depth.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=depth.dtype) + 0.5, torch.arange(W, dtype=depth.dtype) + 0.5,
                          indexing="ij")
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return torch.stack([x, y, torch.ones_like(x)], dim=-1) * depth[..., None]


def depth_normals(points: Tensor, valid: Tensor) -> Tensor:
    """Unit normals ``[H, W, 3]`` (camera frame, facing the camera) from camera points ``[H, W, 3]``.

    Central differences where both neighbours are ``valid``, one-sided otherwise; pixels without a usable
    neighbour pair get the direction back to the camera.
    """
    def diff(axis: int) -> Tensor:
        fwd = torch.roll(points, -1, dims=axis) - points
        bwd = points - torch.roll(points, 1, dims=axis)
        ok_f = valid & torch.roll(valid, -1, dims=axis)
        ok_b = valid & torch.roll(valid, 1, dims=axis)
        # torch.roll wraps around: the first/last row or column has no neighbour on one side.
        n = points.shape[axis]
        edge = torch.arange(n)
        shape = [1, 1]
        shape[axis] = n
        ok_f = ok_f & (edge != n - 1).reshape(shape)
        ok_b = ok_b & (edge != 0).reshape(shape)
        d = torch.where((ok_f & ok_b)[..., None], 0.5 * (fwd + bwd), torch.where(ok_f[..., None], fwd, bwd))
        return d, ok_f | ok_b

    du, ok_u = diff(1)
    dv, ok_v = diff(0)
    n = torch.cross(du, dv, dim=-1)
    toward = -F.normalize(points, dim=-1)
    n = torch.where(((n * toward).sum(-1) < 0)[..., None], -n, n)
    norm = n.norm(dim=-1, keepdim=True)
    good = (ok_u & ok_v)[..., None] & (norm > 1e-12)
    return torch.where(good, n / norm.clamp_min(1e-12), toward)


def frame_from_normal(normals: Tensor) -> Tensor:
    """Rotations ``[..., 3, 3]`` whose third column is the unit normal ``[..., 3]`` (tangent axes arbitrary)."""
    helper = torch.zeros_like(normals)
    use_x = normals[..., 0].abs() < 0.9
    helper[..., 0] = use_x.to(normals.dtype)
    helper[..., 1] = (~use_x).to(normals.dtype)
    t1 = F.normalize(torch.cross(helper, normals, dim=-1), dim=-1)
    t2 = torch.cross(normals, t1, dim=-1)
    return torch.stack([t1, t2, normals], dim=-1)


def _covered(points_world: Tensor, depth: Tensor, w2c: Tensor, K: Tensor, rel_tol: float) -> Tensor:
    """``[H, W]`` bool: an earlier Gaussian already sits on this pixel's surface point (within ``rel_tol``, or at
    any depth when ``rel_tol`` is infinite).

    Earlier points are z-buffered into the view (nearest pixel, nearest depth, then a 3×3 minimum so that
    points from a slightly different sampling grid still cover their neighbours).
    """
    H, W = depth.shape
    if len(points_world) == 0:
        return torch.zeros(H, W, dtype=torch.bool)
    uv, z = project_points(points_world, w2c, K)
    u, v = uv.floor().long().unbind(-1)
    ok = (z > 1e-9) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    zbuf = torch.full((H * W,), float("inf"), dtype=depth.dtype)
    zbuf.scatter_reduce_(0, (v[ok] * W + u[ok]), z[ok].to(depth.dtype), reduce="amin")
    zbuf = -F.max_pool2d(-zbuf.reshape(1, 1, H, W), 3, stride=1, padding=1)[0, 0]
    return (zbuf - depth).abs() < rel_tol * depth if math.isfinite(rel_tol) else torch.isfinite(zbuf)


def free_space_violations(points: Tensor, depth: Tensor, mask: Tensor, w2c: Tensor, K: Tensor,
                          margin: float = 0.05) -> Tensor:
    """``[P]`` bool: the world point would hide a matched surface of some view (it projects onto a pixel with a
    kept depth, in front of it by more than ``margin`` relative). depth, mask: ``[V, H, W]``."""
    V, H, W = depth.shape
    bad = torch.zeros(len(points), dtype=torch.bool)
    for v in range(V):
        uv, z = project_points(points, w2c[v], K[v])
        u, y = uv.floor().long().unbind(-1)
        ok = (z > 1e-9) & (u >= 0) & (u < W) & (y >= 0) & (y < H)
        u, y = u.clamp(0, W - 1), y.clamp(0, H - 1)
        bad |= ok & mask[v][y, u] & (z < (1 - margin) * depth[v][y, u])
    return bad


def gaussians_from_depths(
    images: Tensor,
    w2c: Tensor,
    K: Tensor,
    depth: Tensor,
    mask: Tensor,
    order: list[int] | None = None,
    fills: Sequence[tuple[Tensor, Tensor, float]] = (),
    footprint_scale: float = 0.8,
    thickness: float = 0.1,
    opacity: float = 0.8,
    dedup_tol: float = 0.05,
) -> Gaussians:
    """Pixel-aligned Gaussians of all views' kept depths, each surface point taken from the first view that sees it.

    Args:
        images: ``[V, 3, H, W]`` colours in ``[0, 1]`` at the depth-map resolution.
        w2c: ``[V, 4, 4]``; K: ``[V, 3, 3]`` at that resolution; depth, mask: ``[V, H, W]``.
        order: the order in which views contribute (default 0..V-1).
        fills: layers of guessed depths ``(depth [V, H, W], allowed [V, H, W] bool, footprint)``, in turn after
            every view's kept pixels: an allowed pixel that no Gaussian covers yet gets one at the guessed depth
            (which the optimisation can correct), ``footprint`` times the usual size (for a layer on a sparser pixel
            grid), unless it would hide a matched surface of another view (:func:`free_space_violations`; this
            keeps guesses from e.g. the sky of an orbit from covering the objects seen from the other side).
        footprint_scale: tangential standard deviation in pixel footprints (depth / focal length).
        thickness: normal-direction standard deviation as a fraction of the tangential one.
        opacity: initial opacity; dedup_tol: relative depth within which a pixel counts as already covered.
    Returns:
        Gaussians (SH degree 0) in the world frame of ``w2c``.
    """
    V = len(w2c)
    order = list(range(V)) if order is None else order
    c2w = invert_se3(w2c)
    means, colors, scales, rots = [], [], [], []
    so_far = torch.zeros(0, 3, dtype=depth.dtype)
    passes = [(v, depth[v], mask[v], 1.0) for v in order]
    passes += [(v, guess[v], allowed[v] & ~mask[v], size) for guess, allowed, size in fills for v in order]
    for i, (v, d, m, size) in enumerate(passes):
        # Filled depths are guesses: they only go where no Gaussian at all projects yet.
        tol = dedup_tol if i < len(order) else math.inf
        keep = m & (d > 0) & ~_covered(so_far, d, w2c[v], K[v], tol)
        if not keep.any():
            continue
        pts = camera_points(d, K[v])
        R = c2w[v, :3, :3].to(depth.dtype)
        world_map = pts @ R.T + c2w[v, :3, 3].to(depth.dtype)  # [H, W, 3]
        if i >= len(order):
            hides = torch.zeros_like(keep)
            hides[keep] = free_space_violations(world_map[keep], depth, mask, w2c, K)
            keep = keep & ~hides
        world = world_map[keep]
        R_cam = frame_from_normal(depth_normals(pts, m)[keep])
        focal = math.sqrt(float(K[v, 0, 0]) * float(K[v, 1, 1]))
        sigma = d[keep] / focal * footprint_scale * size
        means.append(world)
        colors.append(images[v].permute(1, 2, 0)[keep])
        scales.append(torch.stack([sigma, sigma, sigma * thickness], dim=-1))
        rots.append(R @ R_cam)
        so_far = torch.cat([so_far, world])
    if not means:
        raise ReconstructionError(
            "multi-view stereo matched no pixel across the context views (too little overlap or texture, or wrong "
            "poses): nothing to make Gaussians from"
        )
    means_t = torch.cat(means)
    n = len(means_t)
    logit = math.log(opacity / (1.0 - opacity))
    return Gaussians(
        means=means_t,
        quats=rotmat_to_quat_wxyz(torch.cat(rots).double()).to(means_t.dtype),
        log_scales=torch.cat(scales).log(),
        opacity_logits=torch.full((n,), logit, dtype=means_t.dtype),
        sh=((torch.cat(colors) - 0.5) / SH_C0)[:, None, :].to(means_t.dtype),
    )
