"""Harder test scenes derived from the bundled ones, to check that defaults tuned on fern generalise.

- ``lego-table``: lego's object over a dark, textured table instead of its white backdrop. Every pixel's ray is
  intersected with the plane ``z = TABLE_Z`` below the object (Blender world, z up) and coloured by a solid noise
  texture there, so the table is consistent across views like a real one; rays above the horizon see a dark wall
  colour. The object's coverage is read off the white backdrop (``alpha`` ramps from 0 at white to 1 at
  ``1 - min(r, g, b) = EDGE``), and ``c' = c - (1 - alpha)(1 - table)`` replaces the white behind it.
- ``<scene>-ends``: the same images with the first and last ``k`` views of the capture order held out, so every
  held-out camera lies beyond the context views' trajectory (where floaters in front of the cameras show).

Each derived scene is a regular scene folder (``images/``, ``sparse/0``, ``split.json``). A scene whose model has no
points (lego, fox) gets SIFT points triangulated at its ground-truth cameras over all its images, as a user's SfM
model would have them (``--no-points`` keeps the model as it is)::

    python benchmarks/scenes.py --out /tmp/scenes        # lego-table, fox-ends, fern-ends
    python benchmarks/splat_baseline.py --scenes /tmp/scenes/*
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import torch

from twoxplat.cameras import invert_se3, pixel_rays, scale_intrinsics
from twoxplat.experts.geometry.sfm.reconstruct import SfMOptions, triangulate
from twoxplat.io.colmap import read_model
from twoxplat.io.images import load_image, write_image
from twoxplat.synthetic.scene import ValueNoise

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
TABLE_Z = -0.5  #: below lego's lowest point (its base sits at about z = -0.35)
EDGE = 0.08  #: 1 - min(r, g, b) at which a pixel counts as fully object
WALL = (0.08, 0.07, 0.06)
SUPERSAMPLE = 3


def table_colors(origins: torch.Tensor, dirs: torch.Tensor, noise: ValueNoise) -> torch.Tensor:
    """Colours ``[N, 3]`` of rays ``origins``, ``dirs`` ``[N, 3]`` (world) on the dark table or the wall behind."""
    t = (TABLE_Z - origins[:, 2]) / dirs[:, 2]
    hit = (dirs[:, 2] < 0) & (t > 0)
    p = origins + t.clamp_min(0)[:, None] * dirs
    xy = torch.cat([p[:, :2], torch.zeros_like(p[:, :1])], dim=1)
    grain = noise.fbm(xy * torch.tensor([1.5, 9.0, 0.0], dtype=xy.dtype), octaves=5)  # wood-like streaks
    blotch = noise.fbm(xy * 4.0 + 13.0, octaves=4)
    value = (0.05 + 0.35 * grain * (0.4 + 0.6 * blotch))[:, None]
    wood = value * torch.tensor([1.0, 0.75, 0.55], dtype=xy.dtype)
    return torch.where(hit[:, None], wood, torch.tensor(WALL, dtype=xy.dtype))


def lego_table(src: Path, out: Path, seed: int = 0) -> None:
    """Write ``out`` as lego ``src`` over the dark table (see the module docstring)."""
    model = read_model(src / "sparse" / "0")
    noise = ValueNoise(torch.Generator().manual_seed(seed))
    (out / "images").mkdir(parents=True)
    c2w = invert_se3(model.cameras.w2c.double())
    for i, name in enumerate(model.cameras.names):
        rgb = torch.from_numpy(load_image(src / "images" / name)).double()
        H, W = rgb.shape[:2]
        # SUPERSAMPLE² rays per pixel (the pixel grid of intrinsics scaled by it): a real lens averages the far
        # table's texture instead of aliasing it.
        K = scale_intrinsics(model.cameras.K[i].double(), SUPERSAMPLE, SUPERSAMPLE)
        origins, dirs = pixel_rays(c2w[i], K, H * SUPERSAMPLE, W * SUPERSAMPLE)
        table = table_colors(origins.reshape(-1, 3), dirs.reshape(-1, 3), noise)
        table = table.reshape(H, SUPERSAMPLE, W, SUPERSAMPLE, 3).mean(dim=(1, 3))
        alpha = ((1 - rgb.amin(-1, keepdim=True)) / EDGE).clamp(0, 1)
        write_image(out / "images" / name, (rgb - (1 - alpha) * (1 - table)).clamp(0, 1).float())
    shutil.copytree(src / "sparse", out / "sparse")
    shutil.copy(src / "split.json", out / "split.json")


def add_points(scene: Path, seed: int) -> int:
    """Replace ``scene``'s point-less model by one with points triangulated at its cameras; returns how many."""
    model_dir = scene / "sparse" / "0"
    cameras = read_model(model_dir).cameras
    rec = triangulate(cameras, scene / "images", SfMOptions(seed=seed))
    for f in model_dir.iterdir():
        f.unlink()
    rec.write_text(str(model_dir))
    return rec.num_points3D()


def held_out_ends(src: Path, out: Path, k: int) -> None:
    """Write ``out`` as ``src`` with the first and last ``k`` images (sorted names) held out, the rest context."""
    names = sorted(read_model(src / "sparse" / "0").cameras.names)
    if len(names) < 2 * k + 2:
        raise SystemExit(f"{src}: {len(names)} views cannot hold out {k} at each end")
    shutil.copytree(src / "images", out / "images")
    shutil.copytree(src / "sparse", out / "sparse")
    split = {"train": names[k:-k], "test": names[:k] + names[-k:]}
    (out / "split.json").write_text(json.dumps(split, indent=1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="folder to write the scenes into (must not exist)")
    parser.add_argument("--data", type=Path, default=DATA, help="the bundled scenes (default: %(default)s)")
    parser.add_argument("--ends", type=int, default=2, help="views held out at each end (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="table texture and SIFT seed (default: %(default)s)")
    parser.add_argument("--no-points", dest="points", action="store_false",
                        help="keep point-less models as they are (default: triangulate points)")
    args = parser.parse_args()
    args.out.mkdir(parents=True)
    lego_table(args.data / "lego", args.out / "lego-table", args.seed)
    for scene in ("fox", "fern"):
        held_out_ends(args.data / scene, args.out / f"{scene}-ends", args.ends)
    for scene in sorted(args.out.iterdir()):
        if args.points and len(read_model(scene / "sparse" / "0").points) == 0:
            print(f"{scene.name}: {add_points(scene, args.seed)} points triangulated at the ground-truth cameras")
    print(f"wrote {', '.join(sorted(p.name for p in args.out.iterdir()))} to {args.out}")


if __name__ == "__main__":
    main()
