"""`2xplat splat` on bad inputs: clear one-line errors, documented exit codes, and nothing written."""

from __future__ import annotations

import hashlib
import itertools
import json
import shutil
from pathlib import Path

import pycolmap
import pytest
from typer.testing import CliRunner

from twoxplat import synthetic
from twoxplat.cli.main import app
from twoxplat.experts.refinement import optimize
from twoxplat.errors import (
    EXIT_BAD_INPUT, EXIT_MISSING_WEIGHTS, EXIT_OK, EXIT_OUTPUT_EXISTS, EXIT_USAGE, UsageError,
)
from twoxplat.io.ply import read_ply
from twoxplat.experts.refinement.optimize import CLASSICAL_STEPS
from twoxplat.pipeline import splat as stage

runner = CliRunner()


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    example = synthetic.generate(num_views=6, size=48, seed=0, num_points=500)
    out = tmp_path_factory.mktemp("splat_cli") / "scene"
    synthetic.write_example(example, out)
    return out


def _splat(scene: Path, out: Path, *extra: str, images: Path | None = None, poses: Path | None = None):
    args = ["splat", str(images or scene / "images"), "--poses", str(poses or scene / "sparse" / "0"),
            "-o", str(out), *extra]
    return runner.invoke(app, args, catch_exceptions=False)


def _nothing_written(out: Path) -> bool:
    return not out.exists() and not any(p.name.startswith(f".{out.name}") for p in out.parent.iterdir())


def test_help_shows_every_option_with_defaults():
    result = runner.invoke(app, ["splat", "--help"], terminal_width=250)
    assert result.exit_code == 0
    for option in ("--expert", "--checkpoint", "--views", "--resolution", "--prune-opacity", "--no-optimise",
                   "--budget-s", "--iterations", "--seed", "--overwrite", "--device", "--json"):
        assert option in result.output, option
    text = " ".join(result.output.replace("│", " ").split())
    assert "default: (no cap)" in text and f"default: (the expert's schedule, {CLASSICAL_STEPS})" in text
    assert f"a fixed schedule of {CLASSICAL_STEPS} optimisation steps" in text
    for stated in ("16<=x<=16384", "0 <= p < 1", "x>=1", "x>=0", "(> 0;", "0 < s <= 1", "N >= 2", "auto | fp32 | bf16"):
        assert stated in text, stated


def test_the_help_states_the_optimizer_schedule():
    from twoxplat.cli import splat as cli_splat

    assert cli_splat.CLASSICAL_STEPS == CLASSICAL_STEPS  # the CLI keeps a torch-free copy for --help


def test_classical_writes_a_ply(scene, tmp_path):
    out = tmp_path / "scene.ply"
    result = _splat(scene, out, "--expert", "classical", "--iterations", "3", "--json")
    assert result.exit_code == EXIT_OK, result.output
    assert out.is_file() and '"gaussians"' in result.stdout


def test_auto_without_a_checkpoint_announces_classical(scene, tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty-cache"))
    out = tmp_path / "auto.ply"
    result = _splat(scene, out, "--no-optimise")
    assert result.exit_code == EXIT_OK, result.output
    assert "appearance expert: classical" in result.output


def test_images_that_do_not_match_the_model_by_name(scene, tmp_path):
    renamed = tmp_path / "renamed"
    renamed.mkdir()
    for p in sorted((scene / "images").iterdir()):
        shutil.copy(p, renamed / f"x_{p.name}")
    out = tmp_path / "bad.ply"
    result = _splat(scene, out, "--expert", "classical", images=renamed)
    assert result.exit_code == EXIT_BAD_INPUT
    assert "no image here matches the names" in result.output
    assert _nothing_written(out)


def test_one_missing_context_image(scene, tmp_path):
    partial = tmp_path / "partial"
    shutil.copytree(scene / "images", partial)
    missing = sorted(partial.iterdir())[1]
    missing.unlink()
    out = tmp_path / "bad.ply"
    result = _splat(scene, out, "--expert", "classical", images=partial)
    assert result.exit_code == EXIT_BAD_INPUT and missing.name in result.output
    assert _nothing_written(out)


def _model_with(tmp_path: Path, camera: pycolmap.Camera, register: bool) -> Path:
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera)
    if register:
        rec.add_image_with_trivial_frame(pycolmap.Image(name="0000.png", camera_id=1, image_id=1), pycolmap.Rigid3d())
    model = tmp_path / "model"
    model.mkdir()
    rec.write_text(str(model))
    return model


@pytest.mark.parametrize("camera_model,params,register,options,message", [
    ("PINHOLE", [40.0, 40.0, 24.0, 18.0], False, (), "no registered images"),  # a model without registered images
    # a camera with distortion, which the stage is told not to undistort
    ("SIMPLE_RADIAL", [40.0, 24.0, 18.0, 0.1], True, ("--no-undistort",), "SIMPLE_RADIAL"),
])
def test_unusable_model(scene, tmp_path, camera_model, params, register, options, message):
    camera = pycolmap.Camera(camera_id=1, model=camera_model, width=48, height=36, params=params)
    model = _model_with(tmp_path, camera, register=register)
    out = tmp_path / "bad.ply"
    result = _splat(scene, out, "--expert", "classical", *options, poses=model)
    assert result.exit_code == EXIT_BAD_INPUT and message in result.output
    assert _nothing_written(out) and not (tmp_path / "bad_undistorted").exists()


def test_unknown_context_view_name(scene, tmp_path):
    out = tmp_path / "bad.ply"
    result = _splat(scene, out, "--expert", "classical", "--views", "0000.png,nope.png")
    assert result.exit_code == EXIT_BAD_INPUT and "nope.png" in result.output
    assert _nothing_written(out)


def test_output_must_be_a_ply_and_is_not_replaced(scene, tmp_path):
    result = _splat(scene, tmp_path / "scene.txt", "--expert", "classical")
    assert result.exit_code == EXIT_USAGE
    existing = tmp_path / "exists.ply"
    existing.write_text("keep")
    result = _splat(scene, existing, "--expert", "classical")
    assert result.exit_code == EXIT_OUTPUT_EXISTS and existing.read_text() == "keep"


def test_mvp_expert_needs_readable_weights(scene, tmp_path):
    out = tmp_path / "mvp.ply"
    result = _splat(scene, out, "--expert", "mvp", "--checkpoint", str(tmp_path / "missing.safetensors"))
    assert result.exit_code == EXIT_MISSING_WEIGHTS
    weights = tmp_path / "mvp.safetensors"
    weights.write_bytes(b"\0" * 16)
    result = _splat(scene, out, "--expert", "mvp", "--checkpoint", str(weights))
    assert result.exit_code == EXIT_BAD_INPUT and "mvp.safetensors" in result.output
    assert _nothing_written(out)


# --------------------------------------------------------------------------------------------- option ranges
BAD_OPTIONS = [
    ("--prune-opacity", "2"), ("--prune-opacity", "1"), ("--prune-opacity", "-0.1"), ("--prune-opacity", "nan"),
    ("--resolution", "0"), ("--resolution", "1"), ("--resolution", "15"), ("--max-gaussians", "0"),
    ("--iterations", "-1"), ("--budget-s", "0"), ("--budget-s", "-5"), ("--budget-s", "inf"),
    ("--mvs-scale", "0"), ("--mvs-scale", "1.5"), ("--views", "1"), ("--views", "0"), ("--views", "-3"),
]


@pytest.mark.parametrize("option, value", BAD_OPTIONS)
def test_out_of_range_options_are_usage_errors_at_parse_time(scene, tmp_path, option, value):
    out = tmp_path / "bad.ply"
    result = _splat(scene, out, "--expert", "classical", option, value)
    assert result.exit_code == EXIT_USAGE, result.output
    assert option in result.output and "Invalid value" in result.output
    assert _nothing_written(out)


@pytest.mark.parametrize("change, message", [
    ({"prune_opacity": 2.0}, "--prune-opacity 2.0: expected an opacity p with 0 <= p < 1"),
    ({"resolution": 8}, "--resolution 8: expected at least 16 pixels"),
    ({"max_gaussians": 0}, "--max-gaussians 0: expected at least 1"),
    ({"iterations": -1}, "--iterations -1: expected 0 (no optimisation) or more"),
    ({"budget_s": 0.0}, "--budget-s 0.0: expected a number of seconds > 0"),
    ({"mvs_scale": 0.0}, "--mvs-scale 0.0: expected a value in (0, 1]"),
    ({"views": "-2"}, "--views -2: need at least 2 context views"),
    ({"precision": "fp16"}, "--precision fp16: expected auto, fp32 or bf16"),
])
def test_the_python_api_validates_too(scene, tmp_path, change, message):
    out = tmp_path / "bad.ply"
    with pytest.raises(UsageError) as err:
        stage.main(scene / "images", scene / "sparse" / "0", out, stage.SplatConfig(expert="classical", **change))
    assert str(err.value) == message
    assert _nothing_written(out)


def test_prune_opacity_reports_the_real_count(scene, tmp_path):
    out = tmp_path / "pruned.ply"
    result = _splat(scene, out, "--expert", "classical", "--iterations", "8", "--prune-opacity", "0.8", "--json")
    assert result.exit_code == EXIT_OK, result.output
    summary = json.loads(result.stdout)
    pruned = summary["stats"]["initial_gaussians"] - summary["gaussians"]
    assert pruned > 0 and summary["pruned"] == pruned
    assert f"wrote {summary['gaussians']} Gaussians to {out} ({pruned} pruned below opacity 0.8)" in result.output


def test_the_smallest_resolution_works(scene, tmp_path):
    out = tmp_path / "small.ply"
    result = _splat(scene, out, "--expert", "classical", "--resolution", "16", "--iterations", "2", "--json")
    assert result.exit_code == EXIT_OK, result.output
    assert json.loads(result.stdout)["resolution"] == [16, 12]


def test_an_mvs_grid_too_small_to_match_is_a_usage_error(scene, tmp_path):
    out = tmp_path / "tiny.ply"
    result = _splat(scene, out, "--expert", "classical", "--resolution", "16", "--mvs-scale", "0.1")
    assert result.exit_code == EXIT_USAGE
    assert "--mvs-scale 0.1 of 16x12 px working images gives a 1x1 px MVS grid; it needs at least 4 px" in result.output
    assert _nothing_written(out)


# ------------------------------------------------------------------------------------- determinism, budget
def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_the_same_seed_gives_the_same_bytes(scene, tmp_path):
    runs = []
    for name, seed in (("a", "7"), ("b", "7"), ("c", "8")):
        out = tmp_path / f"{name}.ply"
        result = _splat(scene, out, "--expert", "classical", "--resolution", "64", "--iterations", "5",
                        "--seed", seed, "--json")
        assert result.exit_code == EXIT_OK, result.output
        runs.append((out, json.loads(result.stdout)))
    (a, summary), (b, _), (c, _) = runs
    assert _sha256(a) == _sha256(b)
    assert _sha256(a) != _sha256(c)  # the seed is used (the order of the views)
    header = a.read_bytes().split(b"end_header")[0].decode()
    assert "seconds" not in header and "memory" not in header
    assert summary["seconds"]["optimise"] > 0 and summary["stats"]["optimise"]["seconds"] > 0  # timings: JSON only


def test_a_budget_that_cuts_the_schedule_says_so(scene, tmp_path, monkeypatch):
    ticks = itertools.count()
    monkeypatch.setattr(optimize, "_clock", lambda: float(next(ticks)))  # one second per reading, one per step
    out = tmp_path / "capped.ply"
    result = _splat(scene, out, "--expert", "classical", "--iterations", "10", "--budget-s", "3.5", "--json")
    assert result.exit_code == EXIT_OK, result.output
    opt = json.loads(result.stdout)["stats"]["optimise"]
    assert (opt["steps_done"], opt["steps_planned"], opt["stopped_by_budget"]) == (3, 10, True)
    assert result.output.count("stopped at step 3 of 10: --budget-s 3.5 reached") == 1
    assert read_ply(out).metadata["stats"]["optimise"]["stopped_by_budget"] is True
