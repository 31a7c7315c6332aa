"""The synthetic example scene: layout, camera/image consistency, determinism and the example script."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from twoxplat import synthetic
from twoxplat.cameras import pixel_rays
from twoxplat.errors import EXIT_OUTPUT_EXISTS, EXIT_USAGE, OutputExistsError, UsageError
from twoxplat.io.colmap import read_model

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "examples" / "make_scene.py"
VIEWS, SIZE = 8, 48


@pytest.fixture(scope="module")
def example() -> synthetic.SyntheticExample:
    return synthetic.generate(num_views=VIEWS, size=SIZE, seed=0, num_points=1500)


@pytest.fixture(scope="module")
def written(tmp_path_factory, example) -> Path:
    out = tmp_path_factory.mktemp("synthetic") / "scene"
    synthetic.write_example(example, out)
    return out


def _depth_points(cameras, depth: torch.Tensor, view: int) -> tuple[torch.Tensor, torch.Tensor]:
    """World points ``[H, W, 3]`` of the depth map of ``view`` through the pixel-centre rays, and its mask."""
    H, W = depth.shape[1:]
    origins, dirs = pixel_rays(cameras.c2w[view], cameras.K[view], H, W)
    along_axis = dirs @ cameras.c2w[view, :3, 2]  # z of a unit direction in the camera frame
    z = depth[view].double()
    seen = torch.isfinite(z)
    return origins + dirs * (torch.where(seen, z, 0.0) / along_axis)[..., None], seen


def test_layout_and_model_read_back(written, example):
    names = [f"{i:04d}.png" for i in range(VIEWS)]
    assert sorted(p.name for p in (written / "images").iterdir()) == names
    assert sorted(p.name for p in written.iterdir()) == [".2xplat-manifest.json", "SOURCE.md", "images", "sparse", "split.json"]
    assert {"cameras.txt", "images.txt", "points3D.txt"} <= {p.name for p in (written / "sparse" / "0").iterdir()}
    for i, name in enumerate(names):
        assert np.array_equal(np.asarray(Image.open(written / "images" / name)), example.images[i].numpy())

    rec = pycolmap.Reconstruction(str(written / "sparse" / "0"))
    assert sorted(im.name for im in rec.images.values()) == names
    assert len(rec.cameras) == 1
    cam = next(iter(rec.cameras.values()))
    W, H = synthetic.example_image_size(SIZE)
    assert (cam.model.name, cam.width, cam.height) == ("PINHOLE", W, H)
    assert cam.params[2] == W / 2 and cam.params[3] == H / 2

    model = read_model(written)
    assert model.cameras.names == names
    torch.testing.assert_close(model.cameras.w2c, example.cameras.w2c, atol=1e-12, rtol=0)
    torch.testing.assert_close(model.cameras.K, example.cameras.K, atol=1e-12, rtol=0)
    assert len(model.points) == len(example.points) > 500
    # pycolmap returns points in its own order: compare them sorted.
    got, want = np.lexsort(model.points.T), np.lexsort(example.points.T)
    np.testing.assert_allclose(model.points[got], example.points[want], atol=1e-12)
    assert np.array_equal(model.colors[got], example.colors[want])
    assert example.scene.sdf(torch.from_numpy(example.points)).abs().max() < 1e-9  # points lie on surfaces


def test_split_is_llff_every_8th(written):
    split = json.loads((written / "split.json").read_text())
    names = [f"{i:04d}.png" for i in range(VIEWS)]
    assert split["test"] == names[::8]
    assert split["train"] == [n for i, n in enumerate(names) if i % 8]
    assert synthetic.llff_split([f"{i:02d}" for i in range(17)])["test"] == ["00", "08", "16"]


def test_depth_backprojects_onto_the_analytic_surfaces(written, example):
    """Pixel-centre rays of the *written* cameras, scaled by the rendered z-depth, land on the scene exactly."""
    cameras = read_model(written).cameras
    for view in range(VIEWS):
        points, seen = _depth_points(cameras, example.depth, view)
        assert 0.3 < seen.float().mean() < 1.0  # the scene and some background are in view
        assert example.scene.sdf(points[seen]).abs().max() < 1e-4

    # A half-pixel error in the principal point (the classic pixel-centre bug) moves points off the surfaces.
    shifted = cameras.select(list(range(VIEWS)))
    shifted.K = shifted.K.clone()
    shifted.K[:, 0, 2] += 0.5
    points, seen = _depth_points(shifted, example.depth, 0)
    assert example.scene.sdf(points[seen]).abs().max() > 1e-2


def test_ray_caster_agrees_with_sphere_tracing(written, example):
    """An independent renderer (sphere tracing the scene's distance function) finds the same hits and misses."""
    cameras = read_model(written).cameras
    H, W = example.depth.shape[1:]
    for view in (0, VIEWS - 1):  # an orbit view and a forward-facing view
        origins, dirs = pixel_rays(cameras.c2w[view], cameras.K[view], H, W)
        origins, dirs = origins.reshape(-1, 3), dirs.reshape(-1, 3)
        t = torch.zeros(len(dirs), dtype=torch.float64)
        for _ in range(400):
            t = t + example.scene.sdf(origins + t[:, None] * dirs)
        dist = example.scene.sdf(origins + t[:, None] * dirs)
        hit, escaped = dist < 1e-7, t > 50.0
        assert (hit | escaped).float().mean() > 0.9  # the rest still creep along the ground at grazing angles
        depth = example.depth[view].reshape(-1).double()
        assert torch.isinf(depth[escaped]).all()
        assert torch.isfinite(depth[hit]).all()
        z = t * (dirs @ cameras.c2w[view, :3, 2])
        torch.testing.assert_close(z[hit], depth[hit], rtol=1e-5, atol=0)  # float32 depth (a float32 chain)


def test_scene_points_project_onto_pixels_with_matching_depth(written, example):
    """Model points, projected by the written cameras, meet pixel centres whose depth equals their camera z.

    For each (point, view) the four pixel centres around the projection are compared: a visible point agrees with
    one of them (within what a pixel step can change), and no point may lie in front of all four, since that would
    mean the pixel rays pass through it.
    """
    model = read_model(written)
    cams, pts = model.cameras, torch.from_numpy(model.points)
    H, W = example.depth.shape[1:]
    agree_any = torch.zeros(len(pts), dtype=torch.bool)
    color_errors = []
    for view in range(VIEWS):
        cam = pts @ cams.w2c[view, :3, :3].T + cams.w2c[view, :3, 3]
        z = cam[:, 2]
        uv = cam[:, :2] / z[:, None] @ cams.K[view, :2, :2].T + cams.K[view, :2, 2]
        # Pixel (i, j) has its centre at (i + 0.5, j + 0.5): the four centres around uv start at floor(uv - 0.5).
        u0, v0 = torch.floor(uv[:, 0] - 0.5).long(), torch.floor(uv[:, 1] - 0.5).long()
        inside = (z > 0) & (u0 >= 0) & (u0 + 1 < W) & (v0 >= 0) & (v0 + 1 < H)
        u0, v0, z = u0[inside], v0[inside], z[inside]
        rel = torch.stack([
            (example.depth[view, v0 + dv, u0 + du].double() - z) / z for dv in (0, 1) for du in (0, 1)
        ], dim=-1)
        assert (rel.amin(-1) < 0.02).all(), f"view {view}: a pixel ray passes behind a surface point"
        agree = rel.abs().amin(-1) < 0.05  # one 48-px pixel step on grazing ground changes z by a few %
        agree_any[inside.nonzero()[:, 0][agree]] = True
        nearest = torch.floor(uv[inside][agree]).long()
        color = example.images[view, nearest[:, 1], nearest[:, 0]].double()
        color_errors.append(color - torch.from_numpy(model.colors[inside.numpy()][agree.numpy()]).double())
    # The rest are seen in a single view only, next to an outline or the image border.
    assert agree_any.float().mean() > 0.95
    assert torch.cat(color_errors).abs().median() < 20


def test_generation_is_deterministic(written, example, tmp_path):
    again = synthetic.generate(num_views=VIEWS, size=SIZE, seed=0, num_points=1500)
    assert torch.equal(again.images, example.images)
    assert torch.equal(again.depth, example.depth)
    assert np.array_equal(again.points, example.points) and np.array_equal(again.colors, example.colors)
    synthetic.write_example(again, tmp_path / "again")
    for path in sorted(p for p in written.rglob("*") if p.is_file()):
        assert path.read_bytes() == (tmp_path / "again" / path.relative_to(written)).read_bytes(), path

    other = synthetic.render(synthetic.make_scene(seed=1), example.cameras.select([0]))[0]
    assert not torch.equal(other[0], example.images[0])


def test_cameras_orbit_then_face_forward():
    cams = synthetic.make_cameras(num_views=24, size=160)
    assert len(cams) == 24 and cams.names[0] == "0000.png"
    R = cams.w2c[:, :3, :3]
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(24, 3, 3))
    assert torch.allclose(torch.linalg.det(R), torch.ones(24, dtype=torch.float64))
    # Orbit views look at the target, so it projects to the principal point, and world up is image-up.
    target = torch.tensor([0.0, 0.0, 0.45], dtype=torch.float64)
    cam = (R[:18] @ target) + cams.w2c[:18, :3, 3]
    torch.testing.assert_close(cam[:, :2], torch.zeros(18, 2, dtype=torch.float64), atol=1e-12, rtol=0)
    assert (R[:18, 1, 2] < 0).all()
    # The last 6 share one rotation (forward-facing) with distinct centres.
    assert torch.equal(R[18:], R[18:19].expand(6, 3, 3))
    assert torch.cdist(cams.centers[18:], cams.centers[18:]).triu(1)[torch.ones(6, 6).triu(1).bool()].min() > 0.05
    # SfM needs strong overlap: consecutive orbit views turn by a few degrees only, and the forward-facing views
    # look the way the arc's middle does (the default example registers fully only with such a path).
    axes = cams.c2w[:, :3, 2]
    step = torch.rad2deg(torch.arccos((axes[:17] * axes[1:18]).sum(-1).clamp(-1.0, 1.0)))
    assert step.max() < 8.0, step
    to_orbit = torch.rad2deg(torch.arccos((axes[18:] @ axes[:18].T).clamp(-1.0, 1.0))).amin(-1)
    assert to_orbit.max() < 6.0, to_orbit
    with pytest.raises(UsageError):
        synthetic.make_cameras(num_views=3)


def test_write_refuses_existing_output_atomically(written, example):
    before = {p: p.read_bytes() for p in written.rglob("*") if p.is_file()}
    with pytest.raises(OutputExistsError):
        synthetic.write_example(example, written)
    assert {p: p.read_bytes() for p in written.rglob("*") if p.is_file()} == before
    assert [p.name for p in written.parent.iterdir()] == ["scene"]  # no temporary folder left behind


def _load_script():
    spec = importlib.util.spec_from_file_location("make_scene", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_script_creates_refuses_and_overwrites(tmp_path):
    out = tmp_path / "scene"
    args = [str(out), "--views", "4", "--size", "24", "--seed", "3"]
    done = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert len(list((out / "images").iterdir())) == 4
    first = (out / "images" / "0000.png").read_bytes()

    runner = CliRunner()
    app = _load_script().app
    refused = runner.invoke(app, args)
    assert refused.exit_code == EXIT_OUTPUT_EXISTS
    assert "output exists" in refused.output and "--overwrite" in refused.output
    assert (out / "images" / "0000.png").read_bytes() == first

    replaced = runner.invoke(app, [*args[:-1], "4", "--overwrite"])
    assert replaced.exit_code == 0, replaced.output
    assert (out / "images" / "0000.png").read_bytes() != first

    even = runner.invoke(app, [str(tmp_path / "even"), "--views", "4", "--size", "24", "--supersample", "2"])
    assert even.exit_code == EXIT_USAGE and "supersample" in even.output, even.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]
