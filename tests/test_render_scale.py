"""Rendering and scoring at another resolution: ``render --resolution/--downscale`` (cameras scaled with the pixel
grid) and ``eval --resolution/--downscale`` (both images resized with one box filter, recorded in the JSON)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from twoxplat.cameras import Cameras, invert_se3, look_at_c2w, scaled_size
from twoxplat.cli.main import app
from twoxplat.errors import EXIT_BAD_INPUT, EXIT_USAGE
from twoxplat.gaussians import SH_C0, Gaussians
from twoxplat.io.colmap import write_model
from twoxplat.io.images import load_image
from twoxplat.io.ply import write_ply
from twoxplat.io.preprocess import resize_area
from twoxplat.metrics.image import psnr

runner = CliRunner()
W, H = 96, 72


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A cloud of coloured Gaussians, two cameras at 96x72, and noisy 'photos' named like the cameras."""
    root = tmp_path_factory.mktemp("scale")
    g = torch.Generator().manual_seed(0)
    n = 400
    rgb = torch.rand(n, 3, generator=g)
    gaussians = Gaussians(
        means=torch.rand(n, 3, generator=g) - 0.5, quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        log_scales=torch.full((n, 3), -3.0), opacity_logits=torch.full((n,), 3.0),
        sh=((rgb - 0.5) / SH_C0)[:, None, :])
    write_ply(root / "scene.ply", gaussians)
    eye = torch.tensor([[0.0, 0.0, -2.5], [0.8, 0.2, -2.3]], dtype=torch.float64)
    c2w = look_at_c2w(eye, torch.zeros(3, dtype=torch.float64), torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64))
    K = torch.tensor([[90.0, 0, W / 2], [0, 90.0, H / 2], [0, 0, 1]], dtype=torch.float64).repeat(2, 1, 1)
    cams = Cameras(names=["a.png", "b.png"], w2c=invert_se3(c2w), K=K, width=torch.tensor([W, W]),
                   height=torch.tensor([H, H]))
    write_model(cams, root / "sparse" / "0")
    (root / "images").mkdir()
    rng = np.random.default_rng(1)
    for name in cams.names:
        Image.fromarray(rng.integers(0, 256, (H, W, 3), dtype=np.uint8)).save(root / "images" / name)
    return root, cams


def _render(root, out, *extra):
    return runner.invoke(app, ["render", str(root / "scene.ply"), "--poses", str(root / "sparse" / "0"), "-o",
                               str(out), "--alpha", "--json", "--quiet", *extra])


def _eval(root, renders, out, *extra):
    return runner.invoke(app, ["eval", "--renders", str(renders), "--images", str(root / "images"), "-o", str(out),
                               "--no-lpips", "--quiet", "--json", *extra])


def _centroid(alpha: np.ndarray) -> np.ndarray:
    """Alpha-weighted centre of an ``[H, W]`` mask in corner-origin pixel coordinates."""
    ys, xs = np.mgrid[: alpha.shape[0], : alpha.shape[1]] + 0.5
    return np.array([(xs * alpha).sum(), (ys * alpha).sum()]) / alpha.sum()


def test_scaled_size_and_cameras():
    assert scaled_size(504, 378) == (504, 378)
    assert scaled_size(504, 378, downscale=2) == (252, 189)
    assert scaled_size(504, 378, resolution=256) == (256, 192)
    assert scaled_size(3, 1, downscale=8) == (1, 1)  # never below one pixel
    with pytest.raises(ValueError):
        scaled_size(10, 10, resolution=5, downscale=2)
    cams = Cameras(["a"], torch.eye(4, dtype=torch.float64)[None],
                   torch.tensor([[[400.0, 0, 252], [0, 410.0, 189], [0, 0, 1]]], dtype=torch.float64),
                   torch.tensor([504]), torch.tensor([378]))
    half = cams.scaled(downscale=2)
    assert (half.width.item(), half.height.item()) == (252, 189)
    torch.testing.assert_close(half.K[0], torch.tensor([[200.0, 0, 126], [0, 205.0, 94.5], [0, 0, 1]],
                                                       dtype=torch.float64))
    assert torch.equal(half.w2c, cams.w2c) and torch.equal(cams.scaled().K, cams.K)


def test_box_filter_is_the_block_mean_for_integer_factors():
    image = np.random.default_rng(0).random((6, 8, 3), dtype=np.float32)
    np.testing.assert_allclose(resize_area(image, 4, 3), image.reshape(3, 2, 4, 2, 3).mean(axis=(1, 3)), rtol=1e-6)
    assert resize_area(image, 8, 6) is image


@pytest.mark.parametrize("flags,size", [(("--downscale", "2"), (48, 36)), (("--resolution", "64"), (64, 48)),
                                        (("--downscale", "0.5"), (192, 144))])
def test_render_writes_the_scaled_size_and_keeps_the_geometry(scene, tmp_path, flags, size):
    root, _ = scene
    full, scaled = _render(root, tmp_path / "full"), _render(root, tmp_path / "scaled", *flags)
    assert full.exit_code == 0 and scaled.exit_code == 0, scaled.output
    assert json.loads(scaled.stdout)["sizes"] == [list(size)]
    for name in ("a.png", "b.png"):
        image = np.asarray(Image.open(tmp_path / "scaled" / name))
        assert image.shape == (size[1], size[0], 3)
        # The same picture at another sampling: the alpha centre moves with the pixel grid.
        a_full = load_image(tmp_path / "full" / "alpha" / name)[..., 0]
        a_scaled = load_image(tmp_path / "scaled" / "alpha" / name)[..., 0]
        np.testing.assert_allclose(_centroid(a_scaled) * W / size[0], _centroid(a_full), atol=0.25)


@pytest.mark.parametrize("flags,message", [
    (("--downscale", "0"), "--downscale 0: expected a factor > 0"),
    (("--downscale", "nan"), "--downscale nan: expected a factor > 0"),
    (("--resolution", "5"), "--resolution 5: expected 16..16384 pixels"),
    (("--resolution", "64", "--downscale", "2"), "--resolution and --downscale set the same size"),
    (("--downscale", "0.001"), "--downscale 0.001: the images would be 96000x72000 px, more than 16384 a side"),
])
def test_render_refuses_bad_scales(scene, tmp_path, flags, message):
    root, _ = scene
    result = _render(root, tmp_path / "out", *flags)
    assert result.exit_code == EXIT_USAGE and message in result.output
    assert not (tmp_path / "out").exists()


def test_eval_scores_both_images_at_the_scale_and_records_it(scene, tmp_path):
    root, cams = scene
    assert _render(root, tmp_path / "renders").exit_code == 0
    result = _eval(root, tmp_path / "renders", tmp_path / "m.json", "--downscale", "2")
    assert result.exit_code == 0, result.output
    metrics = json.loads((tmp_path / "m.json").read_text())["images"]
    assert metrics["resolution"] == [[48, 36]]
    assert metrics["scale"]["downscale"] == 2 and metrics["scale"]["filter"].startswith("box")
    for row in metrics["per_image"]:  # the block means of both images, scored as at the stored size
        pred, gt = (load_image(folder / row["name"]).reshape(36, 2, 48, 2, 3).mean(axis=(1, 3))
                    for folder in (tmp_path / "renders", root / "images"))
        expected = float(psnr(torch.from_numpy(pred).permute(2, 0, 1), torch.from_numpy(gt).permute(2, 0, 1)))
        assert row["psnr"] == pytest.approx(expected, abs=1e-4)
    stored = json.loads(_eval(root, tmp_path / "renders", tmp_path / "s.json").stdout)["images"]
    assert stored["scale"] is None and stored["resolution"] == [[W, H]]


def test_eval_of_renders_made_at_the_scale(scene, tmp_path):
    """A half-size render scored against full-size photos with --downscale 2 (the photos are resized)."""
    root, _ = scene
    assert _render(root, tmp_path / "half", "--downscale", "2").exit_code == 0
    result = _eval(root, tmp_path / "half", tmp_path / "m.json", "--resolution", "48")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["images"]["resolution"] == [[48, 36]]


@pytest.mark.parametrize("render_flags,eval_flags,code,message", [
    (("--downscale", "2"), (), EXIT_BAD_INPUT, "render is 48x36 but a.png is 96x72"),
    (("--downscale", "2"), ("--downscale", "1.5"), EXIT_BAD_INPUT, "smaller than the 64x48 it is scored at"),
    (("--resolution", "64"), ("--resolution", "200"), EXIT_USAGE, "larger than a.png (96x72); eval never upsamples"),
    ((), ("--downscale", "0.5"), EXIT_USAGE, "--downscale 0.5: expected a factor >= 1"),
])
def test_eval_refuses_what_it_cannot_score(scene, tmp_path, render_flags, eval_flags, code, message):
    root, _ = scene
    assert _render(root, tmp_path / "renders", *render_flags).exit_code == 0
    result = _eval(root, tmp_path / "renders", tmp_path / "m.json", *eval_flags)
    assert result.exit_code == code and message in result.output, result.output
    assert not (tmp_path / "m.json").exists()


def test_eval_refuses_a_render_of_another_aspect(scene, tmp_path):
    root, _ = scene
    (tmp_path / "renders").mkdir()
    for name in ("a.png", "b.png"):
        Image.new("RGB", (48, 48)).save(tmp_path / "renders" / name)
    result = _eval(root, tmp_path / "renders", tmp_path / "m.json", "--downscale", "2")
    assert result.exit_code == EXIT_BAD_INPUT and "not the aspect of a.png (96x72)" in result.output
