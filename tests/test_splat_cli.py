"""`2xplat splat` on bad inputs: clear one-line errors, documented exit codes, and nothing written."""

from __future__ import annotations

import shutil
from pathlib import Path

import pycolmap
import pytest
from typer.testing import CliRunner

from twoxplat import synthetic
from twoxplat.cli.main import app
from twoxplat.errors import (
    EXIT_BAD_INPUT, EXIT_MISSING_WEIGHTS, EXIT_OK, EXIT_OUTPUT_EXISTS, EXIT_USAGE,
)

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
    assert "default: 60.0" in result.output.replace("[", "").replace("]", "")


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


def test_model_without_registered_images(scene, tmp_path):
    camera = pycolmap.Camera(camera_id=1, model="PINHOLE", width=48, height=36, params=[40.0, 40.0, 24.0, 18.0])
    model = _model_with(tmp_path, camera, register=False)
    out = tmp_path / "bad.ply"
    result = _splat(scene, out, "--expert", "classical", poses=model)
    assert result.exit_code == EXIT_BAD_INPUT and "no registered images" in result.output
    assert _nothing_written(out)


def test_unsupported_camera_model(scene, tmp_path):
    camera = pycolmap.Camera(camera_id=1, model="SIMPLE_RADIAL", width=48, height=36, params=[40.0, 24.0, 18.0, 0.1])
    model = _model_with(tmp_path, camera, register=True)
    out = tmp_path / "bad.ply"
    result = _splat(scene, out, "--expert", "classical", poses=model)
    assert result.exit_code == EXIT_BAD_INPUT and "SIMPLE_RADIAL" in result.output
    assert _nothing_written(out)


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
