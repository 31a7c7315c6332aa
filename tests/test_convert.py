"""``2xplat convert`` on the shared scenes: original pose files -> COLMAP == the GT sparse/0, and back."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from twoxplat.cli.main import app
from twoxplat.io.colmap import read_model

runner = CliRunner()


def _convert(*args):
    return runner.invoke(app, ["convert", *map(str, args), "--quiet"])


def _assert_same_cameras(ours, gt, pose_atol=1e-6):
    assert ours.names == gt.names
    torch.testing.assert_close(ours.w2c, gt.w2c, atol=pose_atol, rtol=0)
    torch.testing.assert_close(ours.K, gt.K, atol=1e-9, rtol=0)
    assert torch.equal(ours.width, gt.width) and torch.equal(ours.height, gt.height)


@pytest.mark.parametrize(
    "scene,source,extra",
    [
        ("lego", "original", []),  # transforms_train.json + transforms_test.json merged, file_path without .png
        ("fox", "original/transforms.json", []),  # instant-ngp fl_x/fl_y/cx/cy/w/h, off-centre principal point
        ("fern", "original/poses_bounds.npy", ["--images", "images"]),  # LLFF hwf, names from the image folder
    ],
)
def test_original_files_convert_to_the_ground_truth_model(data_dir, tmp_path, scene, source, extra):
    root = data_dir / scene
    extra = [str(root / e) if e == "images" else e for e in extra]
    result = _convert(root / source, "-o", tmp_path / "ws", *extra)
    assert result.exit_code == 0, result.output
    model_dir = tmp_path / "ws" / "sparse" / "0"
    assert {"cameras.bin", "images.bin", "points3D.bin"} <= {p.name for p in model_dir.glob("*.bin")}
    ours, gt = read_model(model_dir), read_model(root / "sparse" / "0")
    _assert_same_cameras(ours.cameras, gt.cameras)


def test_text_output_and_colmap_to_colmap_keeps_points(data_dir, tmp_path):
    result = _convert(data_dir / "fern", "-o", tmp_path / "ws", "--text")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "ws" / "sparse" / "0" / "images.txt").is_file()
    ours, gt = read_model(tmp_path / "ws"), read_model(data_dir / "fern")
    _assert_same_cameras(ours.cameras, gt.cameras, pose_atol=1e-12)
    # Point ids are renumbered, and fern has duplicate positions: sort by position and colour.
    order_ours = np.lexsort(np.c_[ours.points, ours.colors].T)
    order_gt = np.lexsort(np.c_[gt.points, gt.colors].T)
    np.testing.assert_allclose(ours.points[order_ours], gt.points[order_gt], atol=1e-12)
    np.testing.assert_array_equal(ours.colors[order_ours], gt.colors[order_gt])


@pytest.mark.parametrize("scene", ["lego", "fox"])
def test_colmap_to_transforms_and_back(data_dir, tmp_path, scene):
    gt = read_model(data_dir / scene).cameras
    out = tmp_path / "scene" / "transforms.json"
    assert _convert(data_dir / scene, "--to", "transforms", "-o", out).exit_code == 0
    meta = json.loads(out.read_text())
    assert {"fl_x", "fl_y", "cx", "cy", "w", "h"} <= set(meta)
    first_image = (out.parent / meta["frames"][0]["file_path"]).resolve()
    assert first_image == (data_dir / scene / "images" / gt.names[0]).resolve()
    # transform_matrix is the OpenGL c2w: its z axis points backwards from the OpenCV viewing direction.
    c2w_gl = np.array(meta["frames"][0]["transform_matrix"])
    np.testing.assert_allclose(c2w_gl[:3, 2], -gt.c2w[0, :3, 2].numpy(), atol=1e-12)
    assert _convert(out, "-o", tmp_path / "back").exit_code == 0
    _assert_same_cameras(read_model(tmp_path / "back").cameras, gt, pose_atol=1e-12)


def test_transforms_match_the_original_file(data_dir, tmp_path):
    out = tmp_path / "t.json"
    assert _convert(data_dir / "fox", "--to", "transforms", "-o", out).exit_code == 0
    ours = json.loads(out.read_text())["frames"]
    original = json.loads((data_dir / "fox" / "original" / "transforms.json").read_text())["frames"]
    assert [f["file_path"].rsplit("/", 1)[1] for f in ours] == [f["file_path"].rsplit("/", 1)[1] for f in original]
    # The GT model was re-orthonormalised from these matrices (SOURCE.md), hence 1e-5 and not exact.
    np.testing.assert_allclose(
        [f["transform_matrix"] for f in ours], [f["transform_matrix"] for f in original], atol=1e-5
    )


def test_colmap_to_llff_and_back(data_dir, tmp_path):
    out = tmp_path / "poses_bounds.npy"
    assert _convert(data_dir / "fern", "--to", "llff", "-o", out).exit_code == 0
    ours = np.load(out)
    original = np.load(data_dir / "fern" / "original" / "poses_bounds.npy")
    np.testing.assert_allclose(ours[:, :15], original[:, :15], atol=1e-6)
    # Bounds come from the projected points (no tracks): close to the dataset's own, not equal.
    np.testing.assert_allclose(ours[:, 15:], original[:, 15:], rtol=0.1)
    assert _convert(out, "--images", data_dir / "fern" / "images", "-o", tmp_path / "back").exit_code == 0
    _assert_same_cameras(read_model(tmp_path / "back").cameras, read_model(data_dir / "fern").cameras)


def test_llff_output_needs_bounds_without_points(data_dir, tmp_path):
    out = tmp_path / "pb.npy"
    result = _convert(data_dir / "fox", "--to", "llff", "-o", out)
    assert result.exit_code == 3 and "--bounds" in result.output and not out.exists()
    result = _convert(data_dir / "fox", "--to", "llff", "-o", out, "--bounds", "0.5,20")
    assert result.exit_code == 0, result.output
    rows = np.load(out)
    assert rows.shape == (67, 17) and np.all(rows[:, 15:] == [0.5, 20.0])
    assert _convert(data_dir / "fox", "--to", "llff", "-o", out, "--bounds", "5,1").exit_code == 2


def _write_transforms(folder, **overrides):
    frame = {"file_path": "img.png", "transform_matrix": np.eye(4).tolist()}
    meta = {"fl_x": 50.0, "w": 64, "h": 48, "frames": [frame]}
    meta.update(overrides)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "transforms.json").write_text(json.dumps(meta))
    return folder / "transforms.json"


def test_per_frame_intrinsics_and_defaults(tmp_path):
    frames = [
        {"file_path": "a.png", "transform_matrix": np.eye(4).tolist()},
        {"file_path": "b.png", "transform_matrix": np.eye(4)[:3].tolist(), "fl_x": 80.0, "fl_y": 81.0, "cx": 30.0},
    ]
    path = _write_transforms(tmp_path / "t", frames=frames)
    assert _convert(path, "-o", tmp_path / "ws").exit_code == 0
    cams = read_model(tmp_path / "ws").cameras
    assert cams.names == ["a.png", "b.png"]
    fxfycxcy = cams.K[:, [0, 1, 0, 1], [0, 1, 2, 2]]
    expected = torch.tensor([[50.0, 50.0, 32.0, 24.0], [80.0, 81.0, 30.0, 24.0]], dtype=torch.float64)
    torch.testing.assert_close(fxfycxcy, expected)
    # Identity OpenGL c2w looks down -z: the OpenCV w2c flips y and z.
    torch.testing.assert_close(cams.w2c[0], torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64)))


@pytest.mark.parametrize(
    "overrides,message",
    [
        ({"k1": 0.01}, "lens distortion"),
        ({"camera_model": "OPENCV_FISHEYE"}, "not a pinhole"),
        ({"fl_x": None, "frames": [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}]}, "no focal length"),
        ({"frames": [{"file_path": "a.png", "transform_matrix": [[1, 0], [0, 1]]}]}, "transform_matrix"),
        ({"frames": []}, "frames"),
        ({"frames": [{"file_path": "no_extension", "transform_matrix": np.eye(4).tolist()}]}, "no image file"),
    ],
)
def test_bad_transforms_are_refused_with_one_line(tmp_path, overrides, message):
    path = _write_transforms(tmp_path / "t", **overrides)
    if overrides.get("fl_x", 1) is None:
        meta = json.loads(path.read_text())
        del meta["fl_x"]
        path.write_text(json.dumps(meta))
    result = _convert(path, "-o", tmp_path / "ws")
    assert result.exit_code == 3, result.output
    assert message in result.output and len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "ws").exists()


def test_bad_inputs_and_existing_outputs(data_dir, tmp_path):
    assert _convert(tmp_path / "missing", "-o", tmp_path / "ws").exit_code == 3
    junk = tmp_path / "cams.txt"
    junk.write_text("?")
    assert _convert(junk, "-o", tmp_path / "ws").exit_code == 3
    # LLFF rows must pair with the images.
    images = tmp_path / "few_images"
    images.mkdir()
    for name in sorted(p.name for p in (data_dir / "fern" / "images").iterdir())[:3]:
        shutil.copy(data_dir / "fern" / "images" / name, images / name)
    result = _convert(data_dir / "fern" / "original" / "poses_bounds.npy", "--images", images, "-o", tmp_path / "ws")
    assert result.exit_code == 3 and "20 poses but 3 images" in result.output
    assert not (tmp_path / "ws").exists()
    # A folder with two camera formats is ambiguous.
    both = tmp_path / "both"
    shutil.copytree(data_dir / "fox" / "sparse", both / "sparse")
    shutil.copy(data_dir / "fox" / "original" / "transforms.json", both / "transforms.json")
    result = _convert(both, "-o", tmp_path / "ws")
    assert result.exit_code == 2 and "--from" in result.output
    # Existing outputs are kept unless --overwrite.
    assert _convert(data_dir / "fox", "-o", tmp_path / "ws").exit_code == 0
    assert _convert(data_dir / "fox", "-o", tmp_path / "ws").exit_code == 4
    assert _convert(data_dir / "fox", "-o", tmp_path / "ws", "--overwrite").exit_code == 0


def test_images_option_finds_moved_images_and_duplicates_must_agree(data_dir, tmp_path):
    lego = data_dir / "lego"
    moved = tmp_path / "moved"
    moved.mkdir()
    shutil.copy(lego / "original" / "transforms_train.json", moved)  # ../images/<name> no longer resolves
    assert _convert(moved, "-o", tmp_path / "no").exit_code == 3
    result = _convert(moved, "--images", lego / "images", "-o", tmp_path / "ws")
    assert result.exit_code == 0, result.output
    train = json.loads((lego / "split.json").read_text())["train"]
    gt = read_model(lego).cameras.select_names(sorted(train))
    _assert_same_cameras(read_model(tmp_path / "ws").cameras, gt)
    # The same image listed twice with different poses is refused.
    meta = json.loads((moved / "transforms_train.json").read_text())
    meta["frames"][1]["file_path"] = meta["frames"][0]["file_path"]
    (moved / "transforms_test.json").write_text(json.dumps(meta))
    result = _convert(moved, "--images", lego / "images", "-o", tmp_path / "ws2")
    assert result.exit_code == 3 and "appears again" in result.output


def test_llff_scene_folder_is_detected_and_uses_its_images(data_dir, tmp_path):
    scene = tmp_path / "fern"
    scene.mkdir()
    shutil.copy(data_dir / "fern" / "original" / "poses_bounds.npy", scene)
    assert _convert(scene, "-o", tmp_path / "ws").exit_code == 3  # no scene/images yet
    (scene / "images").symlink_to(data_dir / "fern" / "images")
    result = runner.invoke(app, ["convert", str(scene), "-o", str(tmp_path / "ws"), "--json", "--quiet"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["from"] == "llff" and summary["views"] == 20
    _assert_same_cameras(read_model(tmp_path / "ws").cameras, read_model(data_dir / "fern").cameras)
