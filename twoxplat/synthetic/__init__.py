"""A procedural example scene with exact cameras and geometry, rendered by an analytic ray caster.

The scene is ground truth that does not depend on the Gaussian rasterizer: a textured ground plate at ``z = 0``
(world z is up) carrying spheres and yaw-rotated boxes with solid procedural textures (contrast-stretched
value-noise fBm, noise-warped marble, sharp-edged noise blotches). Nothing is periodic and every surface has
grey-level detail from its own size down to a few pixels, so SIFT finds many unambiguous matches. Shading is
Lambertian under one directional light plus ambient, with cast shadows, so it is view-independent and a splat
model can reproduce it; rays that miss everything see a constant background colour (a strip above the plate).

Cameras are PINHOLE with OpenCV axes and COLMAP pixel centres ``(u + 0.5, v + 0.5)`` (REFERENCE.md §2): an
orbit arc around the objects followed by a short forward-facing spiral in front of the arc's middle. Images are
anti-aliased by ``s × s`` supersampling with odd ``s``, so the middle sub-sample of every pixel is exactly its
centre ray, and the returned z-depth belongs to that centre ray.

Everything runs in float64 torch on the CPU; on one machine the outputs are bit-identical for a seed.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import Tensor

from twoxplat.cameras import Cameras, camera_centers, invert_se3, look_at_c2w
from twoxplat.errors import UsageError
from twoxplat.io.atomic import atomic_path, check_writable
from twoxplat.io.colmap import write_model
from twoxplat.io.layout import EXAMPLE
from twoxplat.synthetic.scene import (  # noqa: F401 - make_scene and render are this package's API too
    DEFAULT_SIZE, DEFAULT_SUPERSAMPLE, F64, GROUND, Box, Sphere, SyntheticScene, intersect, intra_op_threads,
    make_scene, render, shade, yaw_matrix,
)


# ---------------------------------------------------------------------------------------------- cameras
def example_image_size(size: int) -> tuple[int, int]:
    """``(width, height)`` of the example's 4:3 landscape images with ``size`` px on the long side."""
    return size, max(1, round(size * 3 / 4))


def make_cameras(
    num_views: int = 24, size: int = DEFAULT_SIZE, fov_x_deg: float = 55.0, arc_deg: float = 120.0
) -> Cameras:
    """One shared PINHOLE camera (``cx = W/2``, ``cy = H/2``, ``fx = fy``) and ``num_views`` poses.

    The first ``n_orbit = num_views - n_fwd`` views sweep an arc of ``arc_deg`` around the objects at radius 4.6,
    looking at ``(0, 0, 0.45)``, with the elevation swinging gently between 24° and 32°; the last
    ``n_fwd = max(2, round(num_views / 4))`` views form a forward-facing spiral (one shared rotation, centres on a
    small ellipse drifting along the view direction) in front of the arc's middle, so it sees what the middle
    orbit views see. An arc rather than a full circle keeps neighbouring views a few degrees apart, which SfM
    needs to register every view. Names are ``0000.png``, ``0001.png``, ... in that order.
    """
    if num_views < 4:
        raise UsageError(f"need at least 4 views (an orbit and a forward-facing path), got {num_views}")
    if size < 16:
        raise UsageError(f"the image size must be at least 16 px, got {size}")
    W, H = example_image_size(size)
    n_fwd = max(2, round(num_views / 4))
    n_orbit = num_views - n_fwd
    target = torch.tensor([0.0, 0.0, 0.45], dtype=F64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=F64)

    mid = -1.9  # azimuth of the arc's middle (radians)
    frac = torch.arange(n_orbit, dtype=F64) / (n_orbit - 1) - 0.5  # in [-1/2, 1/2]
    theta = mid + math.radians(arc_deg) * frac
    elev = torch.deg2rad(28.0 + 4.0 * torch.sin(2 * math.pi * frac))
    eye = target + 4.6 * torch.stack(
        [torch.cos(elev) * torch.cos(theta), torch.cos(elev) * torch.sin(theta), torch.sin(elev)], dim=-1
    )
    orbit = look_at_c2w(eye, target.expand_as(eye), up)

    base_eye = target + 4.0 * torch.tensor(
        [math.cos(math.radians(24)) * math.cos(mid), math.cos(math.radians(24)) * math.sin(mid),
         math.sin(math.radians(24))], dtype=F64,
    )
    base = look_at_c2w(base_eye, target, up)
    phi = 2 * math.pi * torch.arange(n_fwd, dtype=F64) / n_fwd
    right, down, fwd = base[:3, 0], base[:3, 1], base[:3, 2]
    drift = torch.linspace(-0.25, 0.25, n_fwd, dtype=F64)
    centers = (
        base_eye + 0.35 * torch.cos(phi)[:, None] * right + 0.2 * torch.sin(phi)[:, None] * down
        + drift[:, None] * fwd
    )
    forward = base.expand(n_fwd, 4, 4).clone()
    forward[:, :3, 3] = centers

    c2w = torch.cat([orbit, forward])
    w2c = invert_se3(c2w)
    fx = 0.5 * W / math.tan(math.radians(fov_x_deg) / 2)
    K = torch.tensor([[fx, 0.0, W / 2], [0.0, fx, H / 2], [0.0, 0.0, 1.0]], dtype=F64)
    return Cameras(
        names=[f"{i:04d}.png" for i in range(num_views)],
        w2c=w2c,
        K=K.expand(num_views, 3, 3).clone(),
        width=torch.full((num_views,), W, dtype=torch.int64),
        height=torch.full((num_views,), H, dtype=torch.int64),
    )


# ---------------------------------------------------------------------------------------- point cloud
def visibility(scene: SyntheticScene, cameras: Cameras, points: Tensor) -> Tensor:
    """``[N, P]`` bool: point ``p`` projects inside view ``n`` (in front of it) and nothing occludes it.

    ``points`` ``[P, 3]`` must lie on surfaces; a point counts as visible when the first hit along the ray from
    the camera centre is within ``1e-6`` (relative) of the point.
    """
    centers = camera_centers(cameras.w2c)
    out = torch.zeros((len(cameras), points.shape[0]), dtype=torch.bool)
    for i in range(len(cameras)):
        cam = points @ cameras.w2c[i, :3, :3].T + cameras.w2c[i, :3, 3]
        z = cam[:, 2]
        uv = (cam[:, :2] / z.clamp(min=1e-12)[:, None]) @ cameras.K[i, :2, :2].T + cameras.K[i, :2, 2]
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cameras.width[i]) & (uv[:, 1] >= 0)
        inside &= uv[:, 1] < cameras.height[i]
        t, _ = intersect(scene, centers[i].expand_as(points), points - centers[i])
        out[i] = inside & (t >= 1.0 - 1e-6)
    return out


def _sample_ground(scene: SyntheticScene, n: int, g: torch.Generator) -> tuple[Tensor, Tensor]:
    h = scene.ground_half_size
    p = torch.zeros((n, 3), dtype=F64)
    p[:, :2] = (2.0 * torch.rand((n, 2), generator=g, dtype=F64) - 1.0) * h
    n_up = torch.zeros_like(p)
    n_up[:, 2] = 1.0
    return p, n_up


def _sample_sphere(s: Sphere, n: int, g: torch.Generator) -> tuple[Tensor, Tensor]:
    normals = torch.nn.functional.normalize(torch.randn((n, 3), generator=g, dtype=F64), dim=-1)
    return torch.tensor(s.center, dtype=F64) + s.radius * normals, normals


def _sample_box(b: Box, n: int, g: torch.Generator) -> tuple[Tensor, Tensor]:
    """Uniform on the five faces other than the bottom (which rests on the ground and is never seen)."""
    hx, hy, hz = b.half_size
    # Faces: +x, -x, +y, -y, +z with their areas as sampling weights.
    areas = torch.tensor([hy * hz, hy * hz, hx * hz, hx * hz, hx * hy], dtype=F64)
    face = torch.multinomial(areas, n, replacement=True, generator=g)
    uv = 2.0 * torch.rand((n, 3), generator=g, dtype=F64) - 1.0
    axis = torch.tensor([0, 0, 1, 1, 2])[face]
    sign = torch.tensor([1.0, -1.0, 1.0, -1.0, 1.0], dtype=F64)[face]
    local = uv.clone()
    local.scatter_(1, axis[:, None], sign[:, None])
    local = local * torch.tensor(b.half_size, dtype=F64)
    n_local = torch.nn.functional.one_hot(axis, 3).to(F64) * sign[:, None]
    R = yaw_matrix(b.yaw)
    return local @ R.T + torch.tensor(b.center, dtype=F64), n_local @ R.T


def sample_points(
    scene: SyntheticScene, cameras: Cameras, num_points: int = 4000, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """A sparse surface point cloud with its shaded colours, for splat initialisation.

    ``num_points`` candidates are drawn uniformly by area over the ground plate, the spheres and the box faces;
    candidates inside another object or not visible in any view are dropped. Returns ``xyz`` ``[P, 3]`` float64
    world points and ``rgb`` ``[P, 3]`` uint8 (the radiance the images show at those points).
    """
    with intra_op_threads(1):  # see render()
        return _sample_points(scene, cameras, num_points, seed)


def _sample_points(
    scene: SyntheticScene, cameras: Cameras, num_points: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    if num_points < 1:
        raise UsageError(f"num_points must be positive, got {num_points}")
    g = torch.Generator().manual_seed(seed)
    h = scene.ground_half_size
    areas = [4 * h * h] + [4 * math.pi * s.radius**2 for s in scene.spheres]
    for b in scene.boxes:
        hx, hy, hz = b.half_size
        areas.append(8 * hz * (hx + hy) + 4 * hx * hy)
    counts = torch.multinomial(torch.tensor(areas, dtype=F64), num_points, replacement=True, generator=g)
    counts = torch.bincount(counts, minlength=len(areas)).tolist()
    pts, nrm, ids = [], [], []
    for obj, count in enumerate(counts):
        if count == 0:
            continue
        if obj == GROUND:
            p, n = _sample_ground(scene, count, g)
        elif obj <= len(scene.spheres):
            p, n = _sample_sphere(scene.spheres[obj - 1], count, g)
        else:
            p, n = _sample_box(scene.boxes[obj - 1 - len(scene.spheres)], count, g)
        pts.append(p)
        nrm.append(n)
        ids.append(torch.full((count,), obj, dtype=torch.long))
    points, normals, ids = torch.cat(pts), torch.cat(nrm), torch.cat(ids)

    others = scene.object_sdf(points)
    others.scatter_(1, ids[:, None], math.inf)
    keep = (others.amin(-1) > 1e-6) & visibility(scene, cameras, points).any(0)
    points, normals, ids = points[keep], normals[keep], ids[keep]
    colors = torch.round(shade(scene, points, normals, ids) * 255.0).to(torch.uint8)
    return points.numpy(), colors.numpy()


# ------------------------------------------------------------------------------------------ the example
def llff_split(names: list[str], every: int = 8) -> dict[str, list[str]]:
    """LLFF hold-out: every ``every``-th image of the sorted names (indices 0, 8, 16, ...) is a test view."""
    ordered = sorted(names)
    return {
        "train": [n for i, n in enumerate(ordered) if i % every != 0],
        "test": [n for i, n in enumerate(ordered) if i % every == 0],
    }


@dataclass
class SyntheticExample:
    """Everything one example scene consists of (see :func:`generate`).

    Attributes:
        images: ``[N, H, W, 3]`` uint8 RGB; ``depth``: ``[N, H, W]`` float32 pixel-centre z-depth (``inf``:
            background); ``points`` ``[P, 3]`` float64 and ``colors`` ``[P, 3]`` uint8: the sparse cloud.
    """

    scene: SyntheticScene
    cameras: Cameras
    images: Tensor
    depth: Tensor
    points: np.ndarray
    colors: np.ndarray
    split: dict[str, list[str]]
    seed: int
    supersample: int


def generate(
    num_views: int = 24, size: int = DEFAULT_SIZE, seed: int = 0, supersample: int = DEFAULT_SUPERSAMPLE,
    num_points: int = 4000,
) -> SyntheticExample:
    """Build, render and sample the example scene. Deterministic: the same arguments give identical outputs."""
    scene = make_scene(seed)
    cameras = make_cameras(num_views, size)
    images, depth = render(scene, cameras, supersample)
    points, colors = sample_points(scene, cameras, num_points, seed)
    return SyntheticExample(
        scene, cameras, images, depth, points, colors, llff_split(cameras.names), seed, supersample
    )


def write_example(example: SyntheticExample, out_dir: str | Path, overwrite: bool = False) -> Path:
    """Write ``images/NNNN.png``, ``sparse/0`` (text COLMAP model with the point cloud), ``split.json`` and
    ``SOURCE.md`` into ``out_dir``, atomically (built in a temporary sibling folder, then renamed).

    Raises :class:`OutputExistsError` when ``out_dir`` exists and ``overwrite`` is false.
    """
    with atomic_path(out_dir, overwrite=overwrite, is_dir=True, by=EXAMPLE) as tmp:
        (tmp / "images").mkdir()
        for name, image in zip(example.cameras.names, example.images):
            Image.fromarray(image.numpy()).save(tmp / "images" / name, format="PNG")
        write_model(example.cameras, tmp / "sparse" / "0", text=True, points=example.points,
                    colors=example.colors, camera_mode="single")
        (tmp / "split.json").write_text(json.dumps(example.split, indent=1) + "\n")
        W, H = int(example.cameras.width[0]), int(example.cameras.height[0])
        (tmp / "SOURCE.md").write_text(
            "# Synthetic example scene (2xplat)\n\n"
            f"Generated by `twoxplat.synthetic` with seed {example.seed}: {len(example.cameras)} views at {W}x{H}, "
            f"{example.supersample}x{example.supersample} supersampling, {len(example.points)} surface points.\n"
            "Ground-truth cameras and geometry are exact (analytic ray casting, not Gaussian rasterisation).\n"
            "World z is up; cameras use OpenCV axes and COLMAP pixel centres. Every 8th view is a test view.\n\n"
            f"Regenerate with `python examples/make_scene.py OUT --views {len(example.cameras)} --size {W} "
            f"--supersample {example.supersample} --seed {example.seed}`.\n"
        )
    return Path(out_dir)


def make_example(
    out_dir: str | Path, num_views: int = 24, size: int = DEFAULT_SIZE, seed: int = 0, overwrite: bool = False,
    supersample: int = DEFAULT_SUPERSAMPLE,
) -> SyntheticExample:
    """Generate the example and write it to ``out_dir``; refuses an existing ``out_dir`` before rendering."""
    check_writable(out_dir, overwrite, is_dir=True, by=EXAMPLE)
    example = generate(num_views, size, seed, supersample)
    write_example(example, out_dir, overwrite)
    return example
