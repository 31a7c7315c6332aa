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

import colorsys
import contextlib
import json
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from PIL import Image
from torch import Tensor

from twoxplat.cameras import Cameras, camera_centers, invert_se3, look_at_c2w, pixel_rays, scale_intrinsics
from twoxplat.errors import UsageError
from twoxplat.io.atomic import atomic_path, check_writable
from twoxplat.io.layout import EXAMPLE
from twoxplat.io.colmap import write_model

F64 = torch.float64
#: Default image width (4:3) and supersampling of the example: with the scene's multi-scale textures pycolmap SfM
#: registers all 24 default views at this size, and one ray per pixel keeps generation to a few CPU seconds
#: (240 px at 1 ray costs 5x fewer rays than 160 px at 3x3).
DEFAULT_SIZE = 240
DEFAULT_SUPERSAMPLE = 1
# Ray parameters below this are self-intersections (scene units; objects are ~0.2-1 across).
_T_MIN = 1e-7
_NO_HIT = -1
_GROUND = 0


# ---------------------------------------------------------------------------------------------- noise
class ValueNoise:
    """Seeded 3D value noise in ``[0, 1]``: hashed random lattice values, smoothstep-interpolated."""

    # Large primes of the classic spatial hash; their products decorrelate neighbouring lattice points.
    _PRIMES = (73856093, 19349663, 83492791)

    def __init__(self, generator: torch.Generator, table_bits: int = 16):
        self.mask = (1 << table_bits) - 1
        self.values = torch.rand(1 << table_bits, generator=generator, dtype=F64)

    def __call__(self, p: Tensor) -> Tensor:
        """Noise ``[...]`` at points ``p`` ``[..., 3]``."""
        base = torch.floor(p)
        f = p - base
        w = f * f * (3.0 - 2.0 * f)
        i = base.long()
        px, py, pz = self._PRIMES
        hx = (i[..., 0] * px, (i[..., 0] + 1) * px)
        hy = (i[..., 1] * py, (i[..., 1] + 1) * py)
        hz = (i[..., 2] * pz, (i[..., 2] + 1) * pz)
        wx, wy, wz = w.unbind(-1)

        def lerp(a: Tensor, b: Tensor, t: Tensor) -> Tensor:
            return a + t * (b - a)

        def at(a: int, b: int, c: int) -> Tensor:
            return self.values[(hx[a] ^ hy[b] ^ hz[c]) & self.mask]

        x00, x10 = lerp(at(0, 0, 0), at(1, 0, 0), wx), lerp(at(0, 1, 0), at(1, 1, 0), wx)
        x01, x11 = lerp(at(0, 0, 1), at(1, 0, 1), wx), lerp(at(0, 1, 1), at(1, 1, 1), wx)
        return lerp(lerp(x00, x10, wy), lerp(x01, x11, wy), wz)

    def fbm(self, p: Tensor, octaves: int, lacunarity: float = 2.0, gain: float = 0.5) -> Tensor:
        """Fractal sum of ``octaves`` noise layers, normalised to ``[0, 1]``; ``p`` ``[..., 3]``."""
        total = torch.zeros(p.shape[:-1], dtype=p.dtype)
        amplitude, norm = 1.0, 0.0
        for k in range(octaves):
            # An odd shift per octave keeps the lattices of different octaves from lining up.
            total = total + amplitude * self(p * lacunarity**k + 17.31 * k)
            norm += amplitude
            amplitude *= gain
        return total / norm


# ---------------------------------------------------------------------------------------------- scene
@dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float


@dataclass(frozen=True)
class Box:
    """A box rotated by ``yaw`` radians about the world z axis; ``half_size`` is in its own frame."""

    center: tuple[float, float, float]
    half_size: tuple[float, float, float]
    yaw: float


@dataclass(frozen=True)
class Material:
    """A solid texture: ``kind`` is ``marble``, ``patches`` or ``fbm``; ``palette`` ``[3, 3]`` RGB in [0, 1]."""

    kind: str
    palette: tuple[tuple[float, float, float], ...]
    frequency: float


@dataclass
class SyntheticScene:
    """Primitives, materials and lighting. Object ids: 0 ground, then spheres, then boxes (-1 = background)."""

    spheres: list[Sphere]
    boxes: list[Box]
    materials: list[Material]  # one per sphere, then one per box
    ground_half_size: float
    ground_palette: tuple[tuple[float, float, float], ...]
    light_dir: tuple[float, float, float]  # unit vector towards the light
    ambient: float
    background: tuple[float, float, float]
    noise: ValueNoise

    def sdf(self, points: Tensor) -> Tensor:
        """Distance ``[...]`` of ``points`` ``[..., 3]`` to the nearest surface (negative inside a solid)."""
        return self.object_sdf(points).amin(-1)

    def object_sdf(self, points: Tensor) -> Tensor:
        """Signed distance ``[..., 1 + spheres + boxes]`` of ``points`` ``[..., 3]`` to every object, by id."""
        h = self.ground_half_size
        outside = (points[..., :2].abs() - h).clamp(min=0.0)
        dists = [torch.sqrt((outside * outside).sum(-1) + points[..., 2] ** 2)]
        for s in self.spheres:
            dists.append(torch.linalg.norm(points - torch.tensor(s.center, dtype=F64), dim=-1) - s.radius)
        for b in self.boxes:
            q = _to_box(points, b).abs() - torch.tensor(b.half_size, dtype=F64)
            dists.append(torch.linalg.norm(q.clamp(min=0.0), dim=-1) + q.amax(-1).clamp(max=0.0))
        return torch.stack(dists, dim=-1)


def _dot(x: Tensor, y: Tensor) -> Tensor:
    """Row-wise dot product ``[M]`` of ``[M, 3]`` tensors (written out: much faster than ``(x * y).sum(-1)``)."""
    return x[:, 0] * y[:, 0] + x[:, 1] * y[:, 1] + x[:, 2] * y[:, 2]


def _yaw_matrix(yaw: float) -> Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=F64)


def _to_box(points: Tensor, box: Box) -> Tensor:
    """World points ``[..., 3]`` -> the box's frame (centred, axis-aligned)."""
    return (points - torch.tensor(box.center, dtype=F64)) @ _yaw_matrix(box.yaw)


def _palette(generator: torch.Generator, hue: float) -> tuple[tuple[float, float, float], ...]:
    """Three colours for a texture: light and dark shades near ``hue`` and a contrasting accent."""
    r = torch.rand(6, generator=generator, dtype=F64).tolist()
    return (
        colorsys.hsv_to_rgb(hue % 1.0, 0.25 + 0.4 * r[0], 0.75 + 0.2 * r[1]),
        colorsys.hsv_to_rgb((hue + 0.06) % 1.0, 0.5 + 0.4 * r[2], 0.25 + 0.2 * r[3]),
        colorsys.hsv_to_rgb((hue + 0.3 + 0.2 * r[4]) % 1.0, 0.5 + 0.3 * r[5], 0.6),
    )


def make_scene(seed: int = 0) -> SyntheticScene:
    """The example scene for ``seed``: a fixed, collision-free layout with seeded jitter, colours and noise.

    Objects stand within 1.6 units of the origin and up to 1.4 units high; the ground plate spans
    ``[-3, 3]²`` at ``z = 0``.
    """
    g = torch.Generator().manual_seed(seed)

    def jitter(scale: float) -> float:
        return scale * (2.0 * torch.rand((), generator=g, dtype=F64).item() - 1.0)

    def xy(x: float, y: float) -> tuple[float, float]:
        # Layout margins between objects are >= 0.17, so +-0.04 per coordinate never makes them touch.
        return x + jitter(0.04), y + jitter(0.04)

    spheres, boxes = [], []
    for (x, y), r in (((-0.95, 0.45), 0.55), ((0.85, 0.85), 0.42), ((0.3, -1.2), 0.33)):
        spheres.append(Sphere((*xy(x, y), r), r))
    for (x, y), half, yaw in (
        ((0.95, -0.45), (0.32, 0.28, 0.5), 0.5),
        ((-0.55, -0.75), (0.38, 0.26, 0.2), -0.35),
        ((0.05, 0.35), (0.18, 0.18, 0.7), 0.8),
    ):
        boxes.append(Box((*xy(x, y), half[2]), half, yaw + jitter(0.2)))
    # A small ball resting on the low box's top face.
    low = boxes[1]
    spheres.append(Sphere((low.center[0], low.center[1], 2 * low.half_size[2] + 0.2), 0.2))

    kinds = ["marble", "patches", "fbm"]
    order = torch.randperm(len(spheres) + len(boxes), generator=g).tolist()
    hue0 = torch.rand((), generator=g, dtype=F64).item()
    materials = []
    for k in range(len(spheres) + len(boxes)):
        hue = (hue0 + 0.618034 * order[k]) % 1.0
        frequency = 2.5 + 2.0 * torch.rand((), generator=g, dtype=F64).item()
        materials.append(Material(kinds[order[k] % 3], _palette(g, hue), frequency))

    light = torch.tensor([-0.5 + jitter(0.15), -0.35 + jitter(0.15), 0.8], dtype=F64)
    light = light / torch.linalg.norm(light)
    return SyntheticScene(
        spheres=spheres,
        boxes=boxes,
        materials=materials,
        ground_half_size=3.0,
        ground_palette=_palette(g, (hue0 + 0.5) % 1.0),
        light_dir=tuple(light.tolist()),
        ambient=0.3,
        background=(0.62, 0.72, 0.85),
        noise=ValueNoise(g),
    )


# ------------------------------------------------------------------------------------------ ray casting
def intersect(
    scene: SyntheticScene, origins: Tensor, dirs: Tensor, *, ground: bool = True
) -> tuple[Tensor, Tensor]:
    """Nearest hit of rays ``origins``, ``dirs`` ``[M, 3]`` (world, float64; ``dirs`` need not be unit).

    Returns ray parameters ``t`` ``[M]`` (the hit is ``origins + t · dirs``; ``inf`` on a miss) and object ids
    ``[M]`` int64 (-1 on a miss). ``ground=False`` skips the ground plate (shadow rays: the plate cannot shadow
    anything above it).
    """
    M = origins.shape[0]
    t_best = torch.full((M,), math.inf, dtype=F64)
    ids = torch.full((M,), _NO_HIT, dtype=torch.long)
    if ground:
        dz = dirs[:, 2]
        t = -origins[:, 2] / torch.where(dz == 0, 1.0, dz)
        hit_xy = origins[:, :2] + t[:, None] * dirs[:, :2]
        ok = (dz != 0) & (t > _T_MIN) & (hit_xy.abs() <= scene.ground_half_size).all(-1)
        t_best = torch.where(ok, t, t_best)
        ids = torch.where(ok, _GROUND, ids)

    # Every object is first tested against its bounding sphere on all rays (a few fused [M] operations via
    # shared dot products); the exact test then runs on the few candidate rays only.
    a, od, oo = _dot(dirs, dirs), _dot(origins, dirs), _dot(origins, origins)
    bounds = [(s.center, s.radius, None) for s in scene.spheres]
    bounds += [(b.center, math.sqrt(sum(h * h for h in b.half_size)), b) for b in scene.boxes]
    for obj, (center, radius, box) in enumerate(bounds, start=1):
        c = torch.tensor(center, dtype=F64)
        half_b = od - dirs @ c  # (o - c)·d
        disc = half_b * half_b - a * (oo - 2.0 * (origins @ c) + c @ c - radius * radius)
        cand = torch.nonzero(disc >= 0).squeeze(1)
        if cand.numel() == 0:
            continue
        if box is None:
            root = torch.sqrt(disc[cand])
            t_near, t_far = (-half_b[cand] - root) / a[cand], (-half_b[cand] + root) / a[cand]
            t = torch.where(t_near > _T_MIN, t_near, t_far)
        else:
            t = _box_hit(box, origins[cand], dirs[cand])
        t = torch.where(t > _T_MIN, t, math.inf)
        closer = t < t_best[cand]
        t_best[cand] = torch.where(closer, t, t_best[cand])
        ids[cand] = torch.where(closer, obj, ids[cand])
    return t_best, ids


def _box_hit(box: Box, origins: Tensor, dirs: Tensor) -> Tensor:
    """Slab test: ray parameter ``[M]`` of the first box surface hit after ``_T_MIN`` (``inf`` on a miss)."""
    R = _yaw_matrix(box.yaw)
    o = _to_box(origins, box)
    d = dirs @ R
    d = torch.where(d == 0, 1e-300, d)  # the slab formulas then give +-inf, as they should
    half = torch.tensor(box.half_size, dtype=F64)
    t1, t2 = (-half - o) / d, (half - o) / d
    t_enter = torch.minimum(t1, t2).amax(-1)
    t_exit = torch.maximum(t1, t2).amin(-1)
    t = torch.where(t_enter > _T_MIN, t_enter, t_exit)
    return torch.where(t_enter <= t_exit, t, math.inf)


def surface_normals(scene: SyntheticScene, points: Tensor, ids: Tensor) -> Tensor:
    """Outward unit normals ``[M, 3]`` at surface ``points`` ``[M, 3]`` of objects ``ids`` ``[M]`` (zero where -1).

    The ground plate's normal is +z (every camera of the example is above it).
    """
    normals = torch.zeros_like(points)
    normals[ids == _GROUND, 2] = 1.0
    for k, s in enumerate(scene.spheres, start=1):
        sel = ids == k
        normals[sel] = (points[sel] - torch.tensor(s.center, dtype=F64)) / s.radius
    for k, b in enumerate(scene.boxes, start=1 + len(scene.spheres)):
        sel = ids == k
        q = _to_box(points[sel], b) / torch.tensor(b.half_size, dtype=F64)
        axis = q.abs().argmax(-1)
        n_local = torch.nn.functional.one_hot(axis, 3).to(F64) * torch.sign(q.gather(-1, axis[:, None]))
        normals[sel] = n_local @ _yaw_matrix(b.yaw).T
    return normals


def _albedo(scene: SyntheticScene, points: Tensor, obj: int) -> Tensor:
    """Diffuse colour ``[M, 3]`` in [0, 1] of object ``obj`` at world ``points`` ``[M, 3]``."""
    noise = scene.noise
    if obj == _GROUND:
        # Multi-scale colour noise and nothing periodic: repeated tiles or stripes would give SIFT many
        # ambiguous matches. Every octave is contrast-stretched (fBm values cluster around 0.5), so that the
        # grey level SIFT sees varies at every scale from the plate's size down to a few pixels.
        pal = torch.tensor(scene.ground_palette, dtype=F64)
        a = _stretch(noise.fbm(points * 0.9 + 5.0, octaves=3))[:, None]
        b = _stretch(noise.fbm(points * 2.3 + 11.0, octaves=3))[:, None]
        base = (pal[0] * (1 - a) + pal[1] * a) * (1 - 0.6 * b) + pal[2] * 0.6 * b
        blotch = _stretch(noise.fbm(points * 4.5 + 29.0, octaves=2), 4.0)[:, None]
        detail = _stretch(noise.fbm(points * 9.0, octaves=2))[:, None]
        return (base * (0.55 + 0.5 * blotch) * (0.7 + 0.6 * detail)).clamp(0.0, 1.0)

    n_spheres = len(scene.spheres)
    mat = scene.materials[obj - 1]
    if obj <= n_spheres:
        local = points - torch.tensor(scene.spheres[obj - 1].center, dtype=F64)
    else:
        local = _to_box(points, scene.boxes[obj - 1 - n_spheres])
    pal = torch.tensor(mat.palette, dtype=F64)
    p = local * mat.frequency + 7.0 * obj  # shift so objects do not share texture
    if mat.kind == "marble":
        warp = noise.fbm(p * 0.6, octaves=4)
        s = (0.5 + 0.5 * torch.sin(3.0 * p[:, 2] + 2.0 * p[:, 0] + 8.0 * warp))[:, None]
        color = pal[0] * (1 - s) + pal[1] * s
    elif mat.kind == "patches":
        # Sharp-edged blotches of two colours with accent speckles: corners for SIFT without any period.
        s = _stretch(noise.fbm(p, octaves=3), 6.0)[:, None]
        speck = _stretch(noise.fbm(p * 3.1 + 5.3, octaves=2), 4.0)[:, None]
        color = pal[0] * (1 - s) + pal[1] * s
        color = color * (1 - 0.6 * speck) + pal[2] * 0.6 * speck
    else:
        a = noise.fbm(p, octaves=5)[:, None]
        b = noise.fbm(p * 2.1 + 3.7, octaves=3)[:, None]
        color = pal[0] * (1 - a) + pal[1] * a
        color = color * (1 - b) + pal[2] * b
    detail = _stretch(noise.fbm(p * 3.0, octaves=2))[:, None]
    return (color * (0.6 + 0.7 * detail)).clamp(0.0, 1.0)


def _stretch(x: Tensor, gain: float = 3.0) -> Tensor:
    """Contrast-stretch noise values ``x`` about 0.5 by ``gain`` and clip to [0, 1] (same shape)."""
    return ((x - 0.5) * gain + 0.5).clamp(0.0, 1.0)


def shade(scene: SyntheticScene, points: Tensor, normals: Tensor, ids: Tensor) -> Tensor:
    """View-independent radiance ``[M, 3]`` in [0, 1] at surface ``points`` ``[M, 3]`` of objects ``ids`` ``[M]``.

    ``albedo · (ambient + (1 - ambient) · max(n·l, 0) · lit)``; background (id -1) gets the background colour.
    """
    light = torch.tensor(scene.light_dir, dtype=F64)
    out = torch.tensor(scene.background, dtype=F64).expand(points.shape[0], 3).clone()
    hit = ids >= 0
    if not hit.any():
        return out
    p, n, obj_ids = points[hit], normals[hit], ids[hit]
    cos = (n @ light).clamp(min=0.0)
    # Shadow rays (only where the light faces the surface) leave slightly above it to avoid hitting it again.
    facing = cos > 0
    t_shadow, _ = intersect(scene, p[facing] + 1e-6 * n[facing], light.expand_as(p[facing]), ground=False)
    lit = torch.zeros_like(facing)
    lit[facing] = torch.isinf(t_shadow)
    albedo = torch.zeros_like(p)
    for obj in torch.unique(obj_ids).tolist():
        sel = obj_ids == obj
        albedo[sel] = _albedo(scene, p[sel], obj)
    radiance = albedo * (scene.ambient + (1.0 - scene.ambient) * (cos * lit)[:, None])
    out[hit] = radiance
    return out


def _render_batch(scene: SyntheticScene, cameras: Cameras, s: int) -> tuple[Tensor, Tensor]:
    """:func:`render` for a few views at once (one set of tensor operations over all their rays)."""
    B, H, W = len(cameras), int(cameras.height[0]), int(cameras.width[0])
    mid = s // 2
    # Sub-pixel rays are the pixel-centre rays of the s-times finer grid: fine pixel (s·u + j) has its centre at
    # u + (j + 0.5)/s in coarse pixels, and j = (s - 1)/2 gives the coarse centre.
    origins, dirs = pixel_rays(cameras.c2w, scale_intrinsics(cameras.K, s, s), s * H, s * W)
    origins, dirs = origins.reshape(-1, 3), dirs.reshape(-1, 3)
    t, ids = intersect(scene, origins, dirs)
    hits = origins + t.clamp(max=1e30)[:, None] * dirs
    color = shade(scene, hits, surface_normals(scene, hits, ids), ids).reshape(B, H, s, W, s, 3).mean(dim=(2, 4))
    center_hits = hits.reshape(B, H, s, W, s, 3)[:, :, mid, :, mid]
    z = torch.einsum("bhwc,bc->bhw", center_hits, cameras.w2c[:, 2, :3]) + cameras.w2c[:, 2, 3, None, None]
    seen = ids.reshape(B, H, s, W, s)[:, :, mid, :, mid] >= 0
    return torch.round(color * 255.0).to(torch.uint8), torch.where(seen, z, math.inf).float()


@contextlib.contextmanager
def _intra_op_threads(n: int) -> Iterator[None]:
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def render(
    scene: SyntheticScene, cameras: Cameras, supersample: int = 3, max_rays: int = 1 << 19
) -> tuple[Tensor, Tensor]:
    """Ray-cast every view with ``supersample × supersample`` box-filtered sub-pixel rays.

    Args:
        supersample: odd, so that the middle sub-sample of each pixel is its centre ``(u + 0.5, v + 0.5)``.
        max_rays: views are cast in batches of at most about this many rays.
    Returns:
        images ``[N, H, W, 3]`` uint8 RGB and depth ``[N, H, W]`` float32: camera-space z of the pixel-centre
        ray's hit, ``inf`` where it sees the background. All views must share one image size.
    """
    if supersample < 1 or supersample % 2 == 0:
        raise UsageError(f"supersample must be a positive odd number, got {supersample}")
    if len(torch.unique(cameras.width)) != 1 or len(torch.unique(cameras.height)) != 1:
        raise UsageError("render: all views must have the same image size")
    rays_per_view = supersample**2 * int(cameras.height[0]) * int(cameras.width[0])
    # The batches depend on the image size only, not on the thread count: vectorised and scalar code paths of
    # some kernels (sin, sqrt) can differ in the last bit, so a different batching could change a pixel.
    per_batch = max(1, max_rays // rays_per_view)
    batches = [list(range(i, min(i + per_batch, len(cameras)))) for i in range(0, len(cameras), per_batch)]
    # Batches run on a pool of single-threaded workers: the caster issues many mid-sized tensor operations, and
    # intra-op threads would synchronise at each of them (badly so on a busy machine).
    with _intra_op_threads(1), ThreadPoolExecutor(max_workers=torch.get_num_threads()) as pool:
        results = list(pool.map(lambda views: _render_batch(scene, cameras.select(views), supersample), batches))
    return torch.cat([r[0] for r in results]), torch.cat([r[1] for r in results])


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
    R = _yaw_matrix(b.yaw)
    return local @ R.T + torch.tensor(b.center, dtype=F64), n_local @ R.T


def sample_points(
    scene: SyntheticScene, cameras: Cameras, num_points: int = 4000, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """A sparse surface point cloud with its shaded colours, for splat initialisation.

    ``num_points`` candidates are drawn uniformly by area over the ground plate, the spheres and the box faces;
    candidates inside another object or not visible in any view are dropped. Returns ``xyz`` ``[P, 3]`` float64
    world points and ``rgb`` ``[P, 3]`` uint8 (the radiance the images show at those points).
    """
    with _intra_op_threads(1):  # see render()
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
        if obj == _GROUND:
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
