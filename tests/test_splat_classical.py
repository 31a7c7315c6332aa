"""The classical appearance expert and the splat stage: MVS accuracy, held-out PSNR, determinism, metadata.

Thresholds come from measured runs of exactly these settings (the measured value is quoted beside each one); they
sit a few dB below it so that a broken frame, MVS or optimiser fails while numerical noise does not.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from dataclasses import replace

import numpy as np
import pytest
import torch

from twoxplat import synthetic
from twoxplat.experts.appearance.classical.mvs import (
    MVSConfig, coarse_depth_range, depth_error_against_points, fill_depth, plane_sweep_mvs, select_sources, to_gray,
)
from twoxplat.io.colmap import read_model
from twoxplat.io.preprocess import load_views
from twoxplat.io.ply import read_ply
from twoxplat.metrics.image import psnr
from twoxplat.pipeline import splat

FERN_RES, FERN_STEPS = 128, 30
SYNTH_VIEWS, SYNTH_SIZE = 12, 80


def _heldout(scene: Path, ply: Path, resolution: int, background=(1.0, 1.0, 1.0)) -> float:
    split = json.loads((scene / "split.json").read_text())
    test = read_model(scene / "sparse" / "0").cameras.select_names(split["test"])
    return float(np.mean(splat.heldout_psnr(read_ply(ply), scene / "images", test, resolution, background)))


def _mean_color_psnr(scene: Path, resolution: int) -> float:
    """PSNR of rendering every held-out view as the mean colour of the context views (the trivial baseline)."""
    split = json.loads((scene / "split.json").read_text())
    cams = read_model(scene / "sparse" / "0").cameras
    h, w = splat.working_size(int(cams.height[0]), int(cams.width[0]), resolution)
    train = load_views(scene / "images", cams.select_names(split["train"]), (h, w), square_crop=False).images
    test = load_views(scene / "images", cams.select_names(split["test"]), (h, w), square_crop=False).images
    mean = train.mean(dim=(0, 2, 3))[None, :, None, None].expand_as(test)
    return float(psnr(mean, test).mean())


def _run(scene: Path, out: Path, **options) -> dict:
    split = json.loads((scene / "split.json").read_text())
    config = splat.SplatConfig(expert="classical", views=",".join(split["train"]), **options)
    return splat.main(scene / "images", scene / "sparse" / "0", out, config)


# ---------------------------------------------------------------------------------------------- fern (real)
@pytest.fixture(scope="module")
def fern_run(data_dir, tmp_path_factory):
    scene = data_dir / "fern"
    out = tmp_path_factory.mktemp("fern") / "fern.ply"
    summary = _run(scene, out, resolution=FERN_RES, iterations=FERN_STEPS, seed=3)
    return scene, out, summary


def test_fern_heldout_psnr(fern_run):
    scene, out, summary = fern_run
    value = _heldout(scene, out, FERN_RES)
    # Measured 20.6 dB at these settings (rendering the mean colour: 12.5 dB).
    assert value > 18.5, value
    assert value > _mean_color_psnr(scene, FERN_RES) + 5
    assert summary["gaussians"] > 1000


def test_fern_ply_metadata_and_frame(fern_run):
    scene, out, summary = fern_run
    g = read_ply(out)
    meta = g.metadata
    split = json.loads((scene / "split.json").read_text())
    assert meta["expert"] == "classical"
    assert meta["context_views"] == split["train"]
    assert meta["seed"] == 3
    assert meta["options"]["resolution"] == FERN_RES and meta["options"]["iterations"] == FERN_STEPS
    assert meta["stats"]["optimise"]["steps_done"] == meta["stats"]["optimise"]["steps_planned"] == FERN_STEPS
    assert not meta["stats"]["optimise"]["stopped_by_budget"]
    # Same world frame as the COLMAP model: the Gaussians sit where the model's sparse points are (measured: the
    # median point has a Gaussian within 0.07 of the points' spread at this small size; the far-shell background
    # lies elsewhere).
    points = torch.from_numpy(read_model(scene / "sparse" / "0").points).float()
    spread = (points - points.median(0).values).norm(dim=-1).median()
    nearest = torch.cat([torch.cdist(chunk, g.means).amin(-1) for chunk in points.split(2048)])
    assert nearest.median() < 0.2 * spread, (float(nearest.median()), float(spread))


def test_fern_is_deterministic_for_a_seed(fern_run, tmp_path):
    scene, out, _ = fern_run
    again = tmp_path / "again.ply"
    _run(scene, again, resolution=FERN_RES, iterations=FERN_STEPS, seed=3)
    assert hashlib.sha256(again.read_bytes()).digest() == hashlib.sha256(out.read_bytes()).digest()


def test_mvs_depth_matches_fern_points(data_dir):
    scene = data_dir / "fern"
    model = read_model(scene / "sparse" / "0")
    cams = model.cameras.select(list(range(0, 20, 4)))
    views = load_views(scene / "images", cams, (48, 64), square_crop=False)
    maps = plane_sweep_mvs(views.images, cams.w2c, views.K, MVSConfig(),
                           torch.from_numpy(model.points))
    assert maps.mask.float().mean() > 0.3
    # Median relative error of the kept depths at the projections of the dataset's own COLMAP points.
    err, coverage = depth_error_against_points(maps.depth, maps.mask, model.points, cams.w2c, views.K)
    # Measured: 5.0 % median error (about one plane step at this size) with 71 % of the points covered.
    assert err < 0.07 and coverage > 0.5, (err, coverage)


# ------------------------------------------------------------------------------------------ synthetic scene
@pytest.fixture(scope="module")
def synthetic_scene(tmp_path_factory) -> tuple[Path, synthetic.SyntheticExample]:
    example = synthetic.generate(num_views=SYNTH_VIEWS, size=SYNTH_SIZE, seed=0, num_points=1500)
    out = tmp_path_factory.mktemp("synthetic") / "scene"
    synthetic.write_example(example, out)
    return out, example


def test_synthetic_mvs_depth_is_close_to_ground_truth(synthetic_scene):
    scene, example = synthetic_scene
    cams = example.cameras
    images = example.images.permute(0, 3, 1, 2).float() / 255
    maps = plane_sweep_mvs(images, cams.w2c, cams.K, MVSConfig(num_depths=48), torch.from_numpy(example.points))
    gt = example.depth
    kept = maps.mask & torch.isfinite(gt)
    rel = ((maps.depth - gt).abs() / gt)[kept]
    # Measured: 2.0 % median error against the exact depth on the 29 % of pixels kept (the sky and flat areas go).
    assert kept.float().mean() > 0.2
    assert float(rel.median()) < 0.05, float(rel.median())
    filled = fill_depth(maps.depth[0], maps.mask[0])
    assert torch.isfinite(filled).all() and torch.equal(filled[maps.mask[0]], maps.depth[0][maps.mask[0]])


def test_fill_depth_leaves_what_it_cannot_reach_empty():
    """A one-row map (the pyramid ends at once): the unsupported pixels stay 0 (no Gaussian), never infinite."""
    depth = torch.tensor([[2.0, 0.0, 0.0, 0.0]])
    filled = fill_depth(depth, depth > 0)
    assert torch.equal(filled, depth)
    assert torch.equal(fill_depth(depth, torch.zeros_like(depth, dtype=torch.bool)), torch.zeros_like(depth))


def test_depth_range_without_points_brackets_the_scene(synthetic_scene):
    _, example = synthetic_scene
    cams = example.cameras
    gray = to_gray(example.images.permute(0, 3, 1, 2).float() / 255)
    ranges = coarse_depth_range(gray, cams.w2c.float(), cams.K.float(), select_sources(cams.w2c.float(), 4),
                                MVSConfig())
    finite = example.depth[torch.isfinite(example.depth)]
    near, far = float(ranges[:, 0].min()), float(ranges[:, 1].max())
    assert near < float(finite.quantile(0.05)) and far > float(finite.quantile(0.95)), (near, far)
    assert far / near < 100


def test_synthetic_heldout_psnr(synthetic_scene, tmp_path):
    scene, example = synthetic_scene
    sky = tuple(example.scene.background)
    out = tmp_path / "synthetic.ply"
    _run(scene, out, resolution=SYNTH_SIZE, mvs_scale=1.0, iterations=40, background=sky)
    value = _heldout(scene, out, SYNTH_SIZE, sky)
    # Measured 14.5 dB against 11.8 dB for the mean colour: a small 12-view orbit at 80 px, where fronto-parallel
    # plane sweep keeps only 29 % of the pixels (slanted ground, textureless sky), is hard for this expert.
    assert value > 13.5 and value > _mean_color_psnr(scene, SYNTH_SIZE) + 1.5, value


def test_the_far_shell_covers_the_background_from_beyond_every_camera(synthetic_scene):
    """Without a match or texture (the synthetic sky), a pixel gets a Gaussian on the far shell: the MVS start then
    covers the context views' sky (measured alpha 0.93 there, 0.26 without; PSNR 16.3 against 13.7 dB), and the
    shell lies past every other camera, so that no background Gaussian can sit in front of one."""
    from twoxplat.cameras import camera_centers
    from twoxplat.experts.appearance.classical import ClassicalConfig, classical_gaussians, shell_depths
    from twoxplat.render.scene import render_gaussians

    _, example = synthetic_scene
    cams, images = example.cameras, example.images.permute(0, 3, 1, 2).float() / 255
    sky = ~torch.isfinite(example.depth)
    results = {}
    for shell in (False, True):
        g, _ = classical_gaussians(images, cams, torch.from_numpy(example.points).float(),
                                   ClassicalConfig(optimise=False, far_shell=shell))
        out = render_gaussians(g, cams, render_mode="RGB", backend="cpu")
        results[shell] = (float(out["alpha"][..., 0][sky].mean()), float(psnr(out["rgb"].permute(0, 3, 1, 2),
                                                                               images).mean()))
    assert results[True][0] > 0.8 > 0.5 > results[False][0], results
    assert results[True][1] > results[False][1] + 1.5, results
    centers = camera_centers(cams.w2c.double())
    far = torch.full((len(cams),), 3.0, dtype=torch.float64)
    depths = shell_depths(cams, far)
    assert (depths >= far).all() and (depths >= 2 * torch.cdist(centers, centers).amax(-1) - 1e-9).all()


@pytest.mark.parametrize("options", [{"optimise": False}, {"iterations": 0}])
def test_no_optimise_writes_the_mvs_gaussians(synthetic_scene, tmp_path, options):
    scene, _ = synthetic_scene
    summary = _run(scene, tmp_path / "init.ply", resolution=SYNTH_SIZE, **options)
    assert "optimise" not in summary["stats"] and summary["gaussians"] == summary["stats"]["initial_gaussians"]


def test_the_default_is_the_fixed_schedule(monkeypatch, synthetic_scene, tmp_path):
    """SplatConfig's defaults: CLASSICAL_STEPS steps and no time cap (checked on the optimiser settings that
    reach the expert, without running the 1000 steps)."""
    from twoxplat.experts.appearance import classical
    from twoxplat.experts.refinement.optimize import CLASSICAL_STEPS

    seen = {}
    real = classical.classical_gaussians

    def spy(images, cameras, points, config, generator, masks=None):
        seen["optimiser"] = config.optimizer
        return real(images, cameras, points, replace(config, optimise=False), generator, masks)

    monkeypatch.setattr(classical, "classical_gaussians", spy)
    scene, _ = synthetic_scene
    _run(scene, tmp_path / "default.ply", resolution=SYNTH_SIZE)
    assert (seen["optimiser"].iterations, seen["optimiser"].budget_s) == (CLASSICAL_STEPS, None)
    _run(scene, tmp_path / "set.ply", resolution=SYNTH_SIZE, iterations=7, budget_s=30.0, overwrite=True)
    assert (seen["optimiser"].iterations, seen["optimiser"].budget_s) == (7, 30.0)


# ------------------------------------------------------------------------------------------- view selection
def test_farthest_point_sampling_spreads_the_views():
    line = torch.tensor([[float(i), 0.0, 0.0] for i in range(11)])
    assert splat.farthest_point_sampling(line, 3) == [0, 5, 10]
    assert splat.farthest_point_sampling(line, 20) == list(range(11))


def test_select_context_views(data_dir):
    cams = read_model(data_dir / "fern" / "sparse" / "0").cameras
    poses = data_dir / "fern" / "sparse" / "0"
    assert splat.select_context_views(cams, "all", poses) == cams.names
    four = splat.select_context_views(cams, "4", poses)
    assert len(four) == 4 and len(set(four)) == 4 and four == sorted(four)
    assert splat.select_context_views(cams, "IMG_4030.jpg,IMG_4027.jpg", poses) == ["IMG_4030.jpg", "IMG_4027.jpg"]


def test_working_size_keeps_aspect_and_never_upsamples():
    assert splat.working_size(378, 504, 252) == (189, 252)
    assert splat.working_size(120, 160, 1000) == (120, 160)

