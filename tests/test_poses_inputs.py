"""``2xplat poses``: bad inputs give one clear line, the documented exit code, and write nothing; frame helpers."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pycolmap
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from twoxplat.cameras import Cameras, look_at_c2w, invert_se3
from twoxplat.cli.main import app
from twoxplat.io.colmap import build_reconstruction
from twoxplat.pipeline.poses import ENV_DA3_CHECKPOINT, anchor_to_view, select_views

runner = CliRunner()


@pytest.fixture(autouse=True)
def _no_da3_checkpoint(monkeypatch):
    monkeypatch.delenv(ENV_DA3_CHECKPOINT, raising=False)


def _write_images(folder, sizes, seed=0):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i, (w, h) in enumerate(sizes):
        Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(folder / f"{i:03d}.png")
    return folder


def _poses(*args):
    return runner.invoke(app, ["poses", *map(str, args), "--quiet"])


def _error_line(result) -> str:
    lines = [line for line in result.output.splitlines() if line.startswith("2xplat: error:")]
    assert len(lines) == 1, result.output
    return lines[0]


@pytest.mark.parametrize(
    "case, expected",
    [
        ("empty", "no images found"),
        ("one", "at least 2 images"),
        ("corrupt", "001.jpg: corrupt or unreadable image"),
        ("mixed", "differs from"),
        ("not_images", "no images found"),
        ("missing", "image folder not found"),
    ],
)
def test_bad_image_folders_fail_with_exit_3_and_write_nothing(tmp_path, case, expected):
    images = tmp_path / "images"
    if case == "empty":
        images.mkdir()
    elif case == "one":
        _write_images(images, [(64, 48)])
    elif case == "corrupt":
        _write_images(images, [(64, 48)] * 2)
        (images / "001.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not a jpeg")
    elif case == "mixed":
        _write_images(images, [(64, 48), (64, 48), (48, 64)])
    elif case == "not_images":
        images.mkdir()
        (images / "notes.txt").write_text("hello")
        (images / "poses_bounds.npy").write_bytes(b"\x93NUMPY")
    workspace = tmp_path / "ws"
    result = _poses(images, "-o", workspace, "--expert", "sfm")
    assert result.exit_code == 3, result.output
    assert expected in _error_line(result)
    assert not workspace.exists()


def test_option_errors(tmp_path):
    images = _write_images(tmp_path / "images", [(64, 48)] * 2)
    workspace = tmp_path / "ws"
    for args, code, expected in [
        (["--intrinsics", "1,2,3"], 2, "expected 4 comma-separated numbers"),
        (["--intrinsics", "50,50,100,24"], 2, "principal point inside the 64x48 images"),
        (["--mapper", "glomap"], 2, "--mapper glomap: expected one of incremental, global"),
        (["--camera-mode", "shared"], 2, "--camera-mode shared"),
        (["--device", "gpu"], 2, "--device gpu: expected auto, cpu, cuda or cuda:N"),  # sfm would not use it
        (["--precision", "fp16"], 2, "--precision fp16: expected one of auto, fp32, bf16"),
        (["--max-views", "1"], 2, "--max-views': Input should be greater than or equal to 2"),
        (["--vocab-tree", str(tmp_path / "tree.bin")], 3, "vocabulary tree file not found"),
        (["--expert", "da3"], 5, "no DA3 checkpoint"),
        (["--expert", "da3", "--checkpoint", str(tmp_path / "nope.safetensors")], 5, "checkpoint not found"),
    ]:
        result = _poses(images, "-o", workspace, *args)
        assert result.exit_code == code, (args, result.output)
        assert expected in _error_line(result), args
        assert not workspace.exists()


def test_auto_picks_da3_when_a_checkpoint_exists_and_names_an_unreadable_one(tmp_path, monkeypatch):
    images = _write_images(tmp_path / "images", [(64, 48)] * 2)
    checkpoint = tmp_path / "da3.safetensors"
    checkpoint.write_bytes(b"")
    monkeypatch.setenv(ENV_DA3_CHECKPOINT, str(checkpoint))
    result = _poses(images, "-o", tmp_path / "ws")  # auto picks da3 when a checkpoint is found
    assert result.exit_code == 3 and "da3.safetensors" in _error_line(result)
    assert not (tmp_path / "ws").exists()


def test_existing_output_is_refused_before_any_work(tmp_path):
    images = _write_images(tmp_path / "images", [(64, 48)] * 2)
    model = tmp_path / "ws" / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "keep.txt").write_text("mine")
    result = _poses(images, "-o", tmp_path / "ws", "--expert", "sfm")
    assert result.exit_code == 4 and "--overwrite" in _error_line(result)
    assert [p.name for p in model.iterdir()] == ["keep.txt"]


def test_unmatchable_images_fail_with_exit_8(tmp_path):
    # Independent noise images share no geometry: SfM cannot start a model.
    images = _write_images(tmp_path / "images", [(96, 64)] * 3)
    result = _poses(images, "-o", tmp_path / "ws", "--expert", "sfm")
    assert result.exit_code == 8, result.output
    assert "registered" in _error_line(result) or "no initial image pair" in _error_line(result)
    assert not (tmp_path / "ws").exists()
    # pycolmap's own (C++) log of that failure would be a second error line on stderr; only a real process shows it.
    proc = subprocess.run([sys.executable, "-m", "twoxplat.cli.main", "poses", str(images), "-o", str(tmp_path / "ws"),
                           "--expert", "sfm", "--quiet"], capture_output=True, text=True)
    assert proc.returncode == 8 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_global_mapper_without_focal_prior_is_refused(tmp_path):
    images = _write_images(tmp_path / "images", [(96, 64)] * 2)
    result = _poses(images, "-o", tmp_path / "ws", "--expert", "sfm", "--mapper", "global")
    assert result.exit_code == 2 and "needs a focal prior" in _error_line(result)
    assert not (tmp_path / "ws").exists()
    # Without EXIF that is known only after feature extraction; with --no-focal-prior it is known before any.
    result = runner.invoke(app, ["poses", str(images), "-o", str(tmp_path / "ws"), "--expert", "sfm",
                                 "--mapper", "global", "--no-focal-prior"])
    assert result.exit_code == 2 and "needs a focal prior" in _error_line(result)
    assert "SIFT features" not in result.output and not (tmp_path / "ws").exists()


def test_select_views_spreads_evenly_and_keeps_the_ends():
    names = [f"{i:02d}.jpg" for i in range(20)]
    assert select_views(names, None) == names
    assert select_views(names, 30) == names
    picked = select_views(names, 5)
    assert picked == ["00.jpg", "05.jpg", "10.jpg", "14.jpg", "19.jpg"]


def test_anchor_to_view_gives_identity_reference_unit_scale_and_keeps_projections():
    n = 5
    angles = torch.linspace(0, 1.2, n, dtype=torch.float64)
    eye = torch.stack([3 * torch.sin(angles), 0.3 * torch.ones(n), -3 * torch.cos(angles)], -1) + 7.0
    target, up = torch.full((n, 3), 7.0, dtype=torch.float64), torch.tensor([0, -1.0, 0], dtype=torch.float64)
    c2w = look_at_c2w(eye, target, up)
    K = torch.tensor([[100.0, 0, 40], [0, 100, 30], [0, 0, 1]], dtype=torch.float64).expand(n, 3, 3)
    cams = Cameras(
        names=[f"{i}.png" for i in range(n)], w2c=invert_se3(c2w), K=K.clone(),
        width=torch.full((n,), 80), height=torch.full((n,), 60),
    )
    points = np.random.default_rng(0).normal(7.0, 0.5, (50, 3))
    rec = build_reconstruction(cams, points)
    ref = "2.png"

    def project(rec):
        out = []
        for im in sorted(rec.images.values(), key=lambda im: im.name):
            cam = rec.cameras[im.camera_id]
            X = np.array([p.xyz for p in rec.points3D.values()])
            x = (im.cam_from_world().matrix() @ np.c_[X, np.ones(len(X))].T).T
            out.append(np.array([cam.img_from_cam(v) for v in x]))
        return np.stack(out)

    before = project(rec)
    scale = anchor_to_view(rec, ref, cams.names, unit_scale=True)
    assert scale > 0
    np.testing.assert_allclose(rec.find_image_with_name(ref).cam_from_world().matrix(), np.eye(4)[:3], atol=1e-12)
    centers = np.stack([rec.find_image_with_name(n).projection_center() for n in cams.names])
    assert np.linalg.norm(centers, axis=-1).max() == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(project(rec), before, atol=1e-9)
    assert isinstance(rec, pycolmap.Reconstruction)


def test_text_output_refuses_names_with_whitespace_before_any_work(tmp_path):
    """Issue 9 §3: COLMAP's text format would store "my photo.png" as "my"; refused up front (exit 2)."""
    images = _write_images(tmp_path / "images", [(96, 64)] * 3)
    (images / "001.png").rename(images / "my photo.png")
    result = _poses(images, "-o", tmp_path / "ws", "--expert", "sfm", "--text")
    # Noise images cannot be matched (exit 8 after SfM): exit 2 shows that nothing ran before the refusal.
    assert result.exit_code == 2, result.output
    line = _error_line(result)
    assert "'my photo.png' contains whitespace" in line and "drop --text" in line
    assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "ws").exists()
