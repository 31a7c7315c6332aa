"""`2xplat run`: the whole chain into one workspace, stage skipping, and held-out scores."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from twoxplat.cli.main import app
from twoxplat.io.images import load_image
from twoxplat.metrics.image import psnr
from twoxplat.synthetic import make_example

runner = CliRunner()


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    out = tmp_path_factory.mktemp("example") / "scene"
    make_example(out, num_views=16)
    return out


def _mean_colour_psnr(example, held_out: list[str]) -> float:
    names = sorted(p.name for p in (example / "images").iterdir())
    images = {n: load_image(example / "images" / n) for n in names}
    mean = np.mean([images[n] for n in names if n not in held_out], axis=(0, 1, 2))
    gts = torch.stack([torch.from_numpy(images[n]).permute(2, 0, 1) for n in held_out])
    return float(psnr(torch.from_numpy(mean).float()[None, :, None, None].expand_as(gts), gts).mean())


def test_run_with_ground_truth_poses_scores_held_out_views_and_skips_done_stages(example, tmp_path):
    ws = tmp_path / "ws"
    # Any stage's output can be provided by hand: here the ground-truth model replaces the poses stage.
    shutil.copytree(example / "sparse", ws / "sparse")
    args = ["run", str(example / "images"), "-o", str(ws), "--holdout", "8", "--budget-s", "600", "--iterations", "60", "--quiet"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    for path in ("scene.ply", "renders/0001.png", "heldout/0000.png", "heldout/0008.png", "metrics.json", "run.json"):
        assert (ws / path).exists(), path
    summary = json.loads((ws / "run.json").read_text())
    assert summary["held_out"] == ["0000.png", "0008.png"] and summary["context_views"] == 14
    assert [s["status"] for s in summary["stages"]] == ["provided", "computed", "computed", "computed"]
    # Held-out views are never seen by the splat; a splat that generalises to new viewpoints must beat the best
    # constant prediction, the context views' mean colour, clearly (measured: 14.1 dB against 12.4 dB at 60 steps).
    assert summary["metrics"]["psnr"] > _mean_colour_psnr(example, summary["held_out"]) + 1.5, summary["metrics"]

    again = runner.invoke(app, args)
    assert again.exit_code == 0
    summary = json.loads((ws / "run.json").read_text())
    assert [s["status"] for s in summary["stages"]] == ["provided", "reused", "reused", "reused"]


def test_run_never_scores_views_it_trained_on(example, tmp_path):
    """Issue 9 §2: a .ply trained with another --holdout is not reused to score views it has seen."""
    ws = tmp_path / "ws"
    shutil.copytree(example / "sparse", ws / "sparse")
    base = ["run", str(example / "images"), "-o", str(ws), "--iterations", "5"]
    first = runner.invoke(app, base + ["--holdout", "8"])
    assert first.exit_code == 0, first.output
    assert "no counterpart" not in first.output  # the training views are not "missing" renders
    ply = (ws / "scene.ply").read_bytes()

    refused = runner.invoke(app, base + ["--holdout", "4", "-q"])
    assert refused.exit_code == 4, refused.output
    assert "scene.ply" in refused.output and "changed: images, options" in refused.output
    assert (ws / "scene.ply").read_bytes() == ply  # nothing replaced

    redone = runner.invoke(app, base + ["--holdout", "4", "--overwrite", "-q"])
    assert redone.exit_code == 0, redone.output
    summary = json.loads((ws / "run.json").read_text())
    assert summary["held_out"] == ["0000.png", "0004.png", "0008.png", "0012.png"] and summary["context_views"] == 12
    assert [s["status"] for s in summary["stages"]] == ["provided", "computed", "computed", "computed"]
    splat_row = summary["stages"][1]
    used = {p.rsplit("/", 1)[-1] for p, _, _ in splat_row["inputs"]["images"]}
    assert used.isdisjoint(summary["held_out"]) and len(used) == 12


def test_run_refuses_an_empty_folder(tmp_path):
    (tmp_path / "images").mkdir()
    result = runner.invoke(app, ["run", str(tmp_path / "images"), "-o", str(tmp_path / "ws")])
    assert result.exit_code == 3 and not (tmp_path / "ws").exists()


def test_run_refuses_an_unknown_precision_before_the_first_stage(example, tmp_path):
    result = runner.invoke(app, ["run", str(example / "images"), "-o", str(tmp_path / "ws"), "--geometry", "sfm",
                                 "--precision", "fp16"])
    assert result.exit_code == 2, result.output
    errors = [line for line in result.output.splitlines() if line.startswith("2xplat: error:")]
    assert len(errors) == 1 and "--precision fp16: expected one of auto, fp32, bf16" in errors[0]
    assert not (tmp_path / "ws").exists()


def test_run_hands_its_precision_to_both_learned_stages(example, tmp_path):
    from twoxplat.pipeline import run

    _, poses_config, splat_config = run._check(example / "images", tmp_path / "ws", run.RunConfig(
        geometry="sfm", appearance="classical", precision="bf16"))
    assert poses_config.precision == splat_config.precision == "bf16"
    assert not (tmp_path / "ws").exists()  # checked, nothing written


def test_run_says_when_held_out_views_cannot_be_scored(example, tmp_path):
    """A held-out view without a camera (it did not register) is not silently dropped from the score."""
    from twoxplat.io.colmap import read_cameras, write_model

    cams = read_cameras(example / "sparse" / "0")
    write_model(cams.select_names([n for n in cams.names if n != "0000.png"]), tmp_path / "ws" / "sparse" / "0")
    result = runner.invoke(app, ["run", str(example / "images"), "-o", str(tmp_path / "ws"), "--holdout", "8",
                                 "--iterations", "2"])
    assert result.exit_code == 0, result.output
    assert "1 of 2 held-out views did not register and are not scored (0000.png)" in result.output
    assert json.loads((tmp_path / "ws" / "run.json").read_text())["held_out"] == ["0008.png"]
