"""The procedural scene of the example (:mod:`twoxplat.synthetic`): objects, solid textures, the analytic ray
caster and its shading. Float64 torch on the CPU; bit-identical for a seed on one machine."""

from __future__ import annotations

import colorsys
import contextlib
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Iterator

import torch
from torch import Tensor

from twoxplat.cameras import Cameras, pixel_rays, scale_intrinsics
from twoxplat.errors import UsageError

F64 = torch.float64
#: Default image width (4:3) and supersampling of the example: with the scene's multi-scale textures pycolmap SfM
#: registers all 24 default views at this size, and one ray per pixel keeps generation to a few CPU seconds
#: (240 px at 1 ray costs 5x fewer rays than 160 px at 3x3).
DEFAULT_SIZE = 240
DEFAULT_SUPERSAMPLE = 1
# Ray parameters below this are self-intersections (scene units; objects are ~0.2-1 across).
_T_MIN = 1e-7
_NO_HIT = -1
GROUND = 0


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


def yaw_matrix(yaw: float) -> Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=F64)


def _to_box(points: Tensor, box: Box) -> Tensor:
    """World points ``[..., 3]`` -> the box's frame (centred, axis-aligned)."""
    return (points - torch.tensor(box.center, dtype=F64)) @ yaw_matrix(box.yaw)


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
        ids = torch.where(ok, GROUND, ids)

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
    R = yaw_matrix(box.yaw)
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
    normals[ids == GROUND, 2] = 1.0
    for k, s in enumerate(scene.spheres, start=1):
        sel = ids == k
        normals[sel] = (points[sel] - torch.tensor(s.center, dtype=F64)) / s.radius
    for k, b in enumerate(scene.boxes, start=1 + len(scene.spheres)):
        sel = ids == k
        q = _to_box(points[sel], b) / torch.tensor(b.half_size, dtype=F64)
        axis = q.abs().argmax(-1)
        n_local = torch.nn.functional.one_hot(axis, 3).to(F64) * torch.sign(q.gather(-1, axis[:, None]))
        normals[sel] = n_local @ yaw_matrix(b.yaw).T
    return normals


def _albedo(scene: SyntheticScene, points: Tensor, obj: int) -> Tensor:
    """Diffuse colour ``[M, 3]`` in [0, 1] of object ``obj`` at world ``points`` ``[M, 3]``."""
    noise = scene.noise
    if obj == GROUND:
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
def intra_op_threads(n: int) -> Iterator[None]:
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
    with intra_op_threads(1), ThreadPoolExecutor(max_workers=torch.get_num_threads()) as pool:
        results = list(pool.map(lambda views: _render_batch(scene, cameras.select(views), supersample), batches))
    return torch.cat([r[0] for r in results]), torch.cat([r[1] for r in results])
