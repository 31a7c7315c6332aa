"""``--masks DIR`` (COLMAP's convention: ``DIR/<image name>.png``, black = ignored): a passer-by painted into every
training view and masked does not reach the splat, masked pixels count in no loss nor score, SIFT avoids them, bad
masks are exit 3 naming the file, and ``run --masks`` works end to end."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch
import torch.nn.functional as F
from PIL import Image
from typer.testing import CliRunner

from twoxplat import synthetic
from twoxplat.cli.main import app
from twoxplat.errors import EXIT_BAD_INPUT, EXIT_OK
from twoxplat.experts.appearance.classical import ClassicalConfig, classical_gaussians
from twoxplat.experts.refinement.epa import image_loss
from twoxplat.experts.refinement.optimize import CLASSICAL, OptimizeConfig, _loss
from twoxplat.gaussians import SH_C0
from twoxplat.io.colmap import read_model
from twoxplat.io.images import list_images
from twoxplat.io.masks import fit_mask, load_mask
from twoxplat.io.ply import read_ply
from twoxplat.io.preprocess import plan_resize_crop
from twoxplat.pipeline import splat
from twoxplat.pipeline.poses import select_views

runner = CliRunner()
SIZE, VIEWS, STEPS = 80, 12, 100
PASSER_BY = (255, 0, 0)


def _paint(images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A solid red square (a passer-by) over the middle ninth of every image ``[V, H, W, 3]`` uint8, and its masks
    ``[V, H, W]`` uint8 (0 on the square, 255 elsewhere)."""
    h, w = images.shape[1:3]
    top, left = h // 2 - h // 6, w // 2 - w // 6
    painted, masks = images.copy(), np.full(images.shape[:3], 255, np.uint8)
    painted[:, top : top + h // 3, left : left + w // 3] = PASSER_BY
    masks[:, top : top + h // 3, left : left + w // 3] = 0
    return painted, masks


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The synthetic orbit (clean ``images/`` and model) with ``painted/`` images and their ``masks/``."""
    example = synthetic.generate(num_views=VIEWS, size=SIZE, seed=0, num_points=1500)
    root = tmp_path_factory.mktemp("masked") / "scene"
    synthetic.write_example(example, root)
    painted, masks = _paint(example.images.numpy())
    for folder in ("painted", "masks"):
        (root / folder).mkdir()
    for name, image, mask in zip(example.cameras.names, painted, masks):
        Image.fromarray(image).save(root / "painted" / name)
        Image.fromarray(mask).save(root / "masks" / f"{name}.png")
    return root, example


def _splat(root: Path, example, images: str, out: Path, masks: str | None) -> float:
    """Mean held-out PSNR (dB, against the clean images) of a classical splat of the training views of ``images``."""
    sky = tuple(example.scene.background)
    config = splat.SplatConfig(expert="classical", views=",".join(example.split["train"]), resolution=SIZE,
                               mvs_scale=1.0, iterations=STEPS, background=sky, masks=masks)
    summary = splat.main(root / images, root / "sparse" / "0", out, config)
    assert summary["masks"] == masks
    test = read_model(root / "sparse" / "0").cameras.select_names(example.split["test"])
    return float(np.mean(splat.heldout_psnr(read_ply(out), root / "images", test, SIZE, sky)))


def test_a_masked_passer_by_does_not_reach_the_held_out_views(scene, tmp_path):
    root, example = scene
    masks = str(root / "masks")
    clean = _splat(root, example, "images", tmp_path / "clean.ply", None)
    unmasked = _splat(root, example, "painted", tmp_path / "painted.ply", None)
    masked = _splat(root, example, "painted", tmp_path / "masked.ply", masks)
    # Measured (2 cores, 100 steps): clean 18.73 dB, painted 15.06 dB, painted + masks 17.72 dB.
    assert masked > unmasked + 1.5 and masked > clean - 2.0, (clean, unmasked, masked)
    assert read_ply(tmp_path / "masked.ply").metadata["options"]["masks"] == masks
    again = _splat(root, example, "painted", tmp_path / "again.ply", masks)
    assert again == masked and (tmp_path / "again.ply").read_bytes() == (tmp_path / "masked.ply").read_bytes()


def test_no_gaussian_starts_from_a_masked_pixel(scene):
    """The MVS start: without masks the red square gives red Gaussians (matched, filled or on the shell); with
    them, none."""
    _, example = scene
    painted, masks = _paint(example.images.numpy())
    images = torch.from_numpy(painted).permute(0, 3, 1, 2).float() / 255
    points = torch.from_numpy(example.points).float()
    counts = {}
    for keep in (None, torch.from_numpy(masks > 0)):
        g, _ = classical_gaussians(images, example.cameras, points, ClassicalConfig(optimise=False, mvs_scale=1.0),
                                   masks=keep)
        rgb = g.sh[:, 0] * SH_C0 + 0.5
        counts[keep is None] = int(((rgb[:, 0] > 0.9) & (rgb[:, 1:] < 0.1).all(-1)).sum())
    assert counts[True] > 100 and counts[False] == 0, counts


@pytest.mark.parametrize("kind", ["l1+ssim", "mse"])
def test_masked_pixels_weigh_nothing_in_the_losses(kind):
    """Anything in the masked pixels of the target changes neither the loss nor its gradient, which is 0 on masked
    pixels beyond the reach of a kept pixel's SSIM window; the masked MSE is the mean over the kept pixels."""
    g = torch.Generator().manual_seed(0)
    pred, gt = torch.rand(3, 20, 24, generator=g), torch.rand(3, 20, 24, generator=g)
    mask = torch.ones(20, 24, dtype=torch.bool)
    mask[5:12, 3:15] = False
    other = gt.clone()
    other[:, ~mask] = torch.rand(3, int((~mask).sum()), generator=g)
    config = CLASSICAL if kind == "l1+ssim" else OptimizeConfig(loss="mse")
    grads = []
    for target in (gt, other):
        p = pred.clone().requires_grad_(True)
        loss = _loss(p, target, config, None, mask)
        loss.backward()
        grads.append((float(loss.detach()), p.grad))
    assert grads[0][0] == pytest.approx(grads[1][0], abs=1e-7) and torch.allclose(grads[0][1], grads[1][1])
    reach = F.max_pool2d(mask.float()[None], 7, stride=1, padding=3)[0] > 0 if kind == "l1+ssim" else mask
    assert (~reach).any() and (grads[0][1][:, ~reach] == 0).all()
    _, mse = image_loss([pred], [gt], masks=[mask])
    assert float(mse[0]) == pytest.approx(float((pred - gt).square()[:, mask].mean()), rel=1e-6)


# ----------------------------------------------------------------------------------------------------- masks
def test_masks_follow_the_resize_and_crop_of_their_images(tmp_path):
    """A kept left half at 40x30 -> the cover resize to 20² (a 27x20 resize, then a centred crop of 20): kept only
    where every source pixel is."""
    mask = np.zeros((30, 40), np.uint8)
    mask[:, :20] = 200  # any non-zero grey keeps
    Image.fromarray(np.stack([mask] * 3, -1)).convert("RGBA").save(tmp_path / "a.jpg.png")
    stored = load_mask(tmp_path, "a.jpg", (30, 40))
    assert stored.dtype == bool and stored[:, :20].all() and not stored[:, 20:].any()
    plan = plan_resize_crop(30, 40, 20)
    fitted = fit_mask(stored, plan)
    assert fitted.shape == (20, 20)
    # Resized column c of 27 covers source columns [c·40/27, (c+1)·40/27): fully kept up to column 12; crop left 3.
    assert fitted[:, : 13 - plan.left].all() and not fitted[:, 13 - plan.left :].any()


# ------------------------------------------------------------------------------------------------------ eval
def test_eval_masked_psnr_ignores_a_corrupted_masked_region(tmp_path):
    gt_dir, render_dir, mask_dir = (tmp_path / d for d in ("gt", "renders", "masks"))
    for d in (gt_dir, render_dir, mask_dir):
        d.mkdir()
    gt = np.full((32, 40, 3), 128, np.uint8)
    gt[4:14, 6:20] = (0, 255, 0)  # corrupted: masked below
    mask = np.full((32, 40), 255, np.uint8)
    mask[4:14, 6:20] = 0
    Image.fromarray(gt).save(gt_dir / "v.png")
    Image.fromarray(np.full((32, 40, 3), 153, np.uint8)).save(render_dir / "v.png")
    Image.fromarray(mask).save(mask_dir / "v.png.png")
    out = tmp_path / "metrics.json"
    result = runner.invoke(app, ["eval", "--renders", str(render_dir), "--images", str(gt_dir), "--masks",
                                 str(mask_dir), "--no-lpips", "-o", str(out), "--quiet"])
    assert result.exit_code == EXIT_OK, result.output
    images = json.loads(out.read_text())["images"]
    row = images["per_image"][0]
    # Every kept pixel differs by 25 levels in each channel: -10 log10((25/255)^2).
    assert row["psnr"] == pytest.approx(-20 * math.log10(25 / 255), abs=1e-4)
    assert row["kept_fraction"] == pytest.approx(1 - 140 / 1280)
    assert images["masked"] is True and images["masks"] == str(mask_dir)
    plain = runner.invoke(app, ["eval", "--renders", str(render_dir), "--images", str(gt_dir), "--no-lpips",
                                "--json", "--quiet"])
    unmasked = json.loads(plain.stdout)["images"]
    assert unmasked["masked"] is False and unmasked["per_image"][0]["psnr"] < row["psnr"] - 5
    assert unmasked["per_image"][0]["ssim"] < row["ssim"]


# ------------------------------------------------------------------------------------------------ bad masks
def _bad(masks: Path, kind: str) -> str:
    """Spoil the masks folder; returns the name of the file the error must name."""
    first = sorted(masks.iterdir())[0]
    width, height = Image.open(first).size
    if kind == "missing":
        first.unlink()
    elif kind == "wrong size":
        Image.fromarray(np.full((10, 12), 255, np.uint8)).save(first)
    elif kind == "all black":
        Image.fromarray(np.zeros((height, width), np.uint8)).save(first)
    else:
        first.write_bytes(b"not a png")
    return first.name


@pytest.mark.parametrize("command", ["splat", "eval", "poses"])
@pytest.mark.parametrize("kind", ["missing", "wrong size", "all black", "unreadable"])
def test_bad_masks_are_exit_3_naming_the_file(scene, tmp_path, command, kind):
    root, example = scene
    masks = tmp_path / "masks"
    shutil.copytree(root / "masks", masks)
    name = _bad(masks, kind)
    out = tmp_path / "out"
    args = {
        "splat": ["splat", str(root / "painted"), "--poses", str(root / "sparse" / "0"), "-o", str(out / "s.ply"),
                  "--expert", "classical", "--iterations", "1"],
        "eval": ["eval", "--renders", str(root / "images"), "--images", str(root / "painted"), "--no-lpips",
                 "-o", str(out / "metrics.json")],
        "poses": ["poses", str(root / "painted"), "-o", str(out), "--expert", "sfm"],
    }[command]
    result = runner.invoke(app, [*args, "--masks", str(masks)])
    assert result.exit_code == EXIT_BAD_INPUT, result.output
    errors = [line for line in result.output.splitlines() if line.startswith("2xplat: error:")]
    assert len(errors) == 1 and name in errors[0], result.output
    assert "Traceback" not in result.output and not out.exists()


# ---------------------------------------------------------------------------------------------------- poses
def test_sfm_extracts_no_feature_from_masked_pixels(data_dir, tmp_path):
    images = data_dir / "fern" / "images"
    names = select_views(list_images(images), 5)
    masks = tmp_path / "masks"
    masks.mkdir()
    for name in names:  # fern is 504x378: the left half is masked
        mask = np.full((378, 504), 255, np.uint8)
        mask[:, :252] = 0
        Image.fromarray(mask).save(masks / f"{name}.png")
    xs = {}
    for masked in (False, True):
        ws = tmp_path / f"ws{masked}"
        args = ["poses", str(images), "-o", str(ws), "--expert", "sfm", "--max-views", "5", "--resolution", "256",
                "--quiet", *(["--masks", str(masks)] if masked else [])]
        result = runner.invoke(app, args)
        assert result.exit_code == EXIT_OK, result.output
        rec = pycolmap.Reconstruction(str(ws / "sparse" / "0"))
        assert rec.num_reg_images() >= 2
        xs[masked] = np.array([p.xy[0] for im in rec.images.values() for p in im.points2D])
        record = json.loads((ws / "2xplat.json").read_text())["poses"]
        assert record["masks"] == (str(masks) if masked else None)
    # Measured: keypoints from x = 0.6 px without masks, from x = 252.2 px with them.
    assert (xs[False] < 200).sum() > 100 and len(xs[True]) > 100 and xs[True].min() >= 251, (
        xs[False].min(), xs[True].min())


# ------------------------------------------------------------------------------------------------------ run
def test_run_with_masks_end_to_end(scene, tmp_path):
    root, example = scene
    ws = tmp_path / "ws"
    shutil.copytree(root / "sparse", ws / "sparse")  # the cameras as given: the stages after poses are under test
    masks = str(root / "masks")
    result = runner.invoke(app, ["run", str(root / "painted"), "-o", str(ws), "--holdout", "8", "--appearance",
                                 "classical", "--iterations", "20", "--refine", "--masks", masks, "--quiet"])
    assert result.exit_code == EXIT_OK, result.output
    summary = json.loads((ws / "run.json").read_text())
    stages = {s["stage"]: s for s in summary["stages"]}
    assert stages["splat"]["inputs"]["options"]["masks"] == masks and stages["splat"]["inputs"]["masks"]
    assert read_ply(ws / "scene.ply").metadata["options"]["masks"] == masks
    assert json.loads((ws / "refined" / "2xplat.json").read_text())["refine"]["masks"] == masks
    metrics = json.loads((ws / "metrics.json").read_text())["images"]
    assert metrics["masked"] is True and metrics["masks"] == masks
    assert all(0.8 < row["kept_fraction"] < 0.95 for row in metrics["per_image"])
