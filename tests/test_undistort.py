"""Distorted cameras in, undistorted work inside: pycolmap undistortion of SIMPLE_RADIAL / OPENCV models for splat,
render, refine and run, and ``poses --camera-model``."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pycolmap
import pytest
from typer.testing import CliRunner

from twoxplat.cli.main import app
from twoxplat.io.images import load_image, write_image
from twoxplat.io.undistort import undistort

runner = CliRunner()
W, H, F = 200, 150, 120.0


def pattern(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth grey pattern of normalised image coordinates (what an ideal pinhole camera would see)."""
    return 0.5 + 0.22 * np.sin(2 * np.pi * (3.0 * x + 1.2 * y)) + 0.22 * np.cos(2 * np.pi * (2.5 * y - 0.8 * x))


def _rays(camera: pycolmap.Camera, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised (undistorted) coordinates of the pixel positions ``u, v`` (COLMAP: centres at +0.5)."""
    xy = camera.cam_from_img(np.stack([u.ravel(), v.ravel()], -1).astype(np.float64))
    return xy[:, 0].reshape(u.shape), xy[:, 1].reshape(u.shape)


def _key(camera: pycolmap.Camera) -> tuple:
    return camera.model_name, camera.width, camera.height, list(camera.params)


def _grid(camera: pycolmap.Camera) -> tuple[np.ndarray, np.ndarray]:
    return np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5)


@pytest.fixture(scope="module")
def distorted_scene(tmp_path_factory):
    """Three views of the pattern through a strongly distorted OPENCV lens (k1 -0.25, k2 0.08, p1, p2), as a
    COLMAP model and PNGs rendered exactly from the pattern (no interpolation)."""
    root = tmp_path_factory.mktemp("distorted")
    camera = pycolmap.Camera(camera_id=1, model="OPENCV", width=W, height=H,
                             params=[F, F, W / 2, H / 2, -0.25, 0.08, 0.001, -0.0005])
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera)
    for i in range(3):
        name = f"{i:04d}.png"
        pose = pycolmap.Rigid3d(np.hstack([np.eye(3), [[0.1 * i], [0.0], [0.0]]]))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=i + 1), pose)
        write_image(root / "images" / name, np.repeat(pattern(*_rays(camera, *_grid(camera)))[..., None], 3, -1))
    (root / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(root / "sparse" / "0"))
    return root, camera


def _tile_shifts(image: np.ndarray, camera: pycolmap.Camera, tiles: int = 4) -> np.ndarray:
    """Least-squares displacement (px) per tile that best explains ``image`` as the pattern seen by the pinhole
    ``camera``: ``image ≈ ideal + ∇ideal · d`` (first order, valid for small d)."""
    u, v = _grid(camera)
    ideal = pattern(*_rays(camera, u, v))
    gx = (pattern(*_rays(camera, u + 0.5, v)) - pattern(*_rays(camera, u - 0.5, v)))
    gy = (pattern(*_rays(camera, u, v + 0.5)) - pattern(*_rays(camera, u, v - 0.5)))
    shifts = []
    for ty in range(tiles):
        for tx in range(tiles):
            sl = (slice(4 + ty * (camera.height - 8) // tiles, 4 + (ty + 1) * (camera.height - 8) // tiles),
                  slice(4 + tx * (camera.width - 8) // tiles, 4 + (tx + 1) * (camera.width - 8) // tiles))
            A = np.stack([gx[sl].ravel(), gy[sl].ravel()], -1)
            d, *_ = np.linalg.lstsq(A, (image[sl] - ideal[sl]).ravel(), rcond=None)
            shifts.append(d)
    return np.array(shifts)


def test_known_distortion_is_undistorted_to_sub_pixel(distorted_scene, tmp_path):
    root, camera = distorted_scene
    # the distorted images really are distorted: read as if pinhole, the corners are pixels off
    pinhole_guess = pycolmap.Camera(camera_id=1, model="PINHOLE", width=W, height=H, params=[F, F, W / 2, H / 2])
    raw = load_image(root / "images" / "0001.png")[..., 0]
    assert np.abs(_tile_shifts(raw, pinhole_guess)).max() > 2.0
    ws = undistort(root / "sparse" / "0", root / "images", tmp_path / "ws")
    rec = pycolmap.Reconstruction(str(ws / "sparse" / "0"))
    pinhole = rec.cameras[1]
    assert pinhole.model_name == "PINHOLE"
    for name in ("0000.png", "0001.png", "0002.png"):
        image = load_image(ws / "images" / name)[..., 0]
        assert image.shape == (pinhole.height, pinhole.width)
        shifts = _tile_shifts(image, pinhole)
        assert np.abs(shifts).max() < 0.1, shifts  # every part of the image within a tenth of a pixel
        u, v = _grid(pinhole)
        err = (image - pattern(*_rays(pinhole, u, v)))[4:-4, 4:-4]
        assert np.sqrt(np.mean(err ** 2)) < 0.01  # bilinear resampling and 8-bit rounding only
    # poses are unchanged, and the cameras-only path (render) gives the same cameras
    assert {im.name: im.cam_from_world().matrix().tolist() for im in rec.images.values()} == {
        im.name: im.cam_from_world().matrix().tolist()
        for im in pycolmap.Reconstruction(str(root / "sparse" / "0")).images.values()}
    cams = undistort(root / "sparse" / "0", None, tmp_path / "cams")
    assert _key(pycolmap.Reconstruction(str(cams / "sparse" / "0")).cameras[1]) == _key(pinhole)
    assert not (cams / "images").exists()


def test_an_undistorted_workspace_is_reused_only_while_its_inputs_are_unchanged(distorted_scene, tmp_path):
    root, _ = distorted_scene
    images = tmp_path / "images"
    shutil.copytree(root / "images", images)
    ws = undistort(root / "sparse" / "0", images, tmp_path / "ws")
    stamp = (ws / "images" / "0000.png").stat().st_mtime_ns
    assert undistort(root / "sparse" / "0", images, ws) == ws  # up to date: not written again
    assert (ws / "images" / "0000.png").stat().st_mtime_ns == stamp

    def splat(*options):
        return runner.invoke(app, ["splat", str(images), "--poses", str(root), "-o", str(tmp_path / "scene.ply"),
                                   "--expert", "classical", "--iterations", "1", *options])

    assert splat().exit_code == 0 and (tmp_path / "scene_undistorted").is_dir()
    (tmp_path / "scene.ply").unlink()
    st = (images / "0000.png").stat()
    os.utime(images / "0000.png", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # an input changed
    stale = splat()
    assert stale.exit_code == 4 and "scene_undistorted" in stale.output and "--overwrite" in stale.output
    assert not (tmp_path / "scene.ply").exists()
    assert splat("--overwrite").exit_code == 0
    (tmp_path / "scene_undistorted" / "notes.txt").write_text("mine")
    os.utime(images / "0000.png", ns=(st.st_atime_ns, st.st_mtime_ns + 2 * 10**9))
    kept = splat("--overwrite")
    assert kept.exit_code == 4 and "scene_undistorted" in kept.output  # a folder holding a file it did not write
    assert (tmp_path / "scene_undistorted" / "notes.txt").read_text() == "mine"


def test_splat_render_and_refine_undistort_a_distorted_model(distorted_scene, tmp_path):
    root, _ = distorted_scene
    ply = tmp_path / "scene.ply"
    result = runner.invoke(app, ["splat", str(root / "images"), "--poses", str(root), "-o", str(ply),
                                 "--expert", "classical", "--iterations", "5", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout[result.stdout.index("{"):])["undistorted"] == str(tmp_path / "scene_undistorted")
    fitted = pycolmap.Reconstruction(str(tmp_path / "scene_undistorted" / "sparse" / "0")).cameras[1]
    assert b"PINHOLE, undistorted: scene_undistorted/sparse/0" in ply.read_bytes()[:4096]
    renders = tmp_path / "renders"
    result = runner.invoke(app, ["render", str(ply), "--poses", str(root), "-o", str(renders)])
    assert result.exit_code == 0, result.output
    assert _key(pycolmap.Reconstruction(str(tmp_path / "renders_undistorted" / "sparse" / "0")).cameras[1]) == \
        _key(fitted)
    assert load_image(renders / "0001.png").shape[:2] == (fitted.height, fitted.width)
    result = runner.invoke(app, ["refine", str(ply), "--poses", str(root), "--images", str(root / "images"),
                                 "-o", str(tmp_path / "refined"), "--targets", "0001.png", "--iters", "2"])
    assert result.exit_code == 0, result.output
    assert pycolmap.Reconstruction(str(tmp_path / "refined" / "sparse" / "0")).cameras[1].model_name == "PINHOLE"
    refused = runner.invoke(app, ["splat", str(root / "images"), "--poses", str(root), "-o", str(tmp_path / "b.ply"),
                                  "--expert", "classical", "--no-undistort"])
    assert refused.exit_code == 3 and "is OPENCV" in refused.output and "Traceback" not in refused.output
    assert not (tmp_path / "b.ply").exists() and not (tmp_path / "b_undistorted").exists()


@pytest.fixture(scope="module")
def fox_sfm(data_dir, tmp_path_factory):
    """A real SIMPLE_RADIAL model: pycolmap SfM of 8 fox images (``poses --expert sfm``, its default camera)."""
    root = tmp_path_factory.mktemp("fox")
    images = root / "images"
    images.mkdir()
    for path in sorted((data_dir / "fox" / "images").glob("*.jpg"))[::8][:8]:
        shutil.copy(path, images / path.name)
    result = runner.invoke(app, ["poses", str(images), "-o", str(root / "ws"), "--expert", "sfm", "--json"])
    assert result.exit_code == 0, result.output
    return images, root / "ws", json.loads(result.stdout[result.stdout.index("{"):])


def test_sfm_writes_the_raw_model_and_its_undistorted_workspace(fox_sfm):
    images, ws, summary = fox_sfm
    raw = pycolmap.Reconstruction(str(ws / "sparse" / "0"))
    assert {c.model_name for c in raw.cameras.values()} == {"SIMPLE_RADIAL"} == set(summary["camera_models"])
    assert summary["undistorted"] == str(ws / "undistorted")
    pinhole = pycolmap.Reconstruction(str(ws / "undistorted" / "sparse" / "0"))
    assert {c.model_name for c in pinhole.cameras.values()} == {"PINHOLE"}
    assert sorted(p.name for p in (ws / "undistorted" / "images").iterdir()) == sorted(
        im.name for im in raw.images.values())
    # the same points seen by the pinhole cameras at the undistorted observations: the same sub-pixel fit
    assert pinhole.compute_mean_reprojection_error() == pytest.approx(raw.compute_mean_reprojection_error(),
                                                                      abs=0.05)
    assert raw.compute_mean_reprojection_error() < 1.0


def test_run_on_a_simple_radial_model(fox_sfm, tmp_path):
    images, sfm_ws, _ = fox_sfm
    ws = tmp_path / "ws"
    shutil.copytree(sfm_ws / "sparse", ws / "sparse")  # the user's own COLMAP model, as run takes one
    result = runner.invoke(app, ["run", str(images), "-o", str(ws), "--iterations", "5", "--holdout", "4"])
    assert result.exit_code == 0, result.output
    record = json.loads((ws / "run.json").read_text())
    assert [(r["stage"], r["status"]) for r in record["stages"]][:3] == [
        ("poses", "provided"), ("undistort", "computed"), ("splat", "computed")]
    camera = next(iter(pycolmap.Reconstruction(str(ws / "undistorted" / "sparse" / "0")).cameras.values()))
    test = record["held_out"]
    assert test and load_image(ws / "heldout" / test[0].replace(".jpg", ".png")).shape[:2] == (camera.height,
                                                                                                camera.width)
    assert all(np.isfinite(s["psnr"]) for s in json.loads((ws / "metrics.json").read_text())["images"]["per_image"])
    assert record["contact_sheet"] == str(ws / "metrics_contact_sheet.png") and load_image(record["contact_sheet"]).size
    shutil.copytree(sfm_ws / "sparse", tmp_path / "ws2" / "sparse")
    no = runner.invoke(app, ["run", str(images), "-o", str(tmp_path / "ws2"), "--iterations", "5", "--no-undistort"])
    assert no.exit_code == 3 and "is SIMPLE_RADIAL" in no.output and not (tmp_path / "ws2" / "undistorted").exists()


@pytest.mark.parametrize("options,message", [
    (["--camera-model", "FISHEYE_X"], "--camera-model FISHEYE_X"),
    (["--camera-model", "OPENCV", "--intrinsics", "300,300,144,256"], "known intrinsics are a PINHOLE camera"),
])
def test_bad_camera_models_are_refused_before_any_work(fox_sfm, tmp_path, options, message):
    images, _, _ = fox_sfm
    result = runner.invoke(app, ["poses", str(images), "-o", str(tmp_path / "ws"), "--expert", "sfm", *options])
    assert result.exit_code == 2 and message in result.output
    assert not (tmp_path / "ws").exists()


def test_a_pinhole_camera_model_needs_no_undistortion(fox_sfm, tmp_path):
    images, _, _ = fox_sfm
    result = runner.invoke(app, ["poses", str(images), "-o", str(tmp_path / "ws"), "--expert", "sfm",
                                 "--camera-model", "PINHOLE"])
    assert result.exit_code == 0, result.output
    rec = pycolmap.Reconstruction(str(tmp_path / "ws" / "sparse" / "0"))
    assert {c.model_name for c in rec.cameras.values()} == {"PINHOLE"}
    assert not (tmp_path / "ws" / "undistorted").exists()


def test_masks_are_undistorted_with_their_images(distorted_scene, tmp_path):
    root, camera = distorted_scene
    masks = tmp_path / "masks"
    keep = np.ones((H, W), np.float32)
    keep[:, : W // 3] = 0.0  # the left third ignored
    for name in ("0000.png", "0001.png", "0002.png"):
        write_image(masks / f"{name}.png", keep)
    result = runner.invoke(app, ["splat", str(root / "images"), "--poses", str(root), "-o", str(tmp_path / "s.ply"),
                                 "--expert", "classical", "--iterations", "2", "--masks", str(masks)])
    assert result.exit_code == 0, result.output
    ws = tmp_path / "s_undistorted"
    pinhole = pycolmap.Reconstruction(str(ws / "sparse" / "0")).cameras[1]
    undistorted = load_image(ws / "masks" / "0001.png.png")[..., 0] > 0.5
    assert undistorted.shape == (pinhole.height, pinhole.width)
    # every kept pixel comes from the kept part of the distorted mask, and nearly all of that part is kept
    u, v = _grid(pinhole)
    x, y = _rays(pinhole, u, v)
    source = camera.img_from_cam(np.stack([x.ravel(), y.ravel(), np.ones(x.size)], -1))[:, 0].reshape(x.shape)
    assert (source[undistorted] >= W // 3 - 1).all()
    assert undistorted[source >= W // 3 + 1].mean() > 0.99


def test_a_broken_or_resized_image_of_a_distorted_model_is_bad_input(fox_sfm, tmp_path):
    images, ws, _ = fox_sfm
    broken = tmp_path / "broken"
    shutil.copytree(images, broken)
    name = sorted(p.name for p in broken.iterdir())[1]
    (broken / name).write_bytes((images / name).read_bytes()[:1000])  # pycolmap would decode it half grey
    result = runner.invoke(app, ["splat", str(broken), "--poses", str(ws), "-o", str(tmp_path / "b.ply"),
                                 "--expert", "classical", "--iterations", "1"])
    assert result.exit_code == 3 and name in result.output and "Traceback" not in result.output
    resized = tmp_path / "resized"  # the undistorted photos given with the distorted model
    result = runner.invoke(app, ["splat", str(ws / "undistorted" / "images"), "--poses", str(ws), "-o",
                                 str(tmp_path / "r.ply"), "--expert", "classical", "--iterations", "1"])
    assert result.exit_code == 3 and "but its camera is" in result.output, result.output
    assert not resized.exists() and not (tmp_path / "b.ply").exists() and not (tmp_path / "r.ply").exists()


def test_poses_then_run_and_run_without_undistortion(fox_sfm, tmp_path):
    images, sfm_ws, _ = fox_sfm
    ws = tmp_path / "ws"
    assert runner.invoke(app, ["poses", str(images), "-o", str(ws), "--expert", "sfm"]).exit_code == 0
    result = runner.invoke(app, ["run", str(images), "-o", str(ws), "--iterations", "2"])
    assert result.exit_code == 0, result.output
    stages = [(r["stage"], r["status"]) for r in json.loads((ws / "run.json").read_text())["stages"]]
    assert stages[:2] == [("poses", "provided"), ("undistort", "provided")]
    before = sorted(p.relative_to(ws) for p in (ws / "undistorted").rglob("*"))
    refused = runner.invoke(app, ["run", str(images), "-o", str(ws), "--iterations", "2", "--no-undistort"])
    assert refused.exit_code == 3 and "is SIMPLE_RADIAL" in refused.output
    assert sorted(p.relative_to(ws) for p in (ws / "undistorted").rglob("*")) == before  # nothing removed


def test_early_errors_leave_no_undistorted_copy(fox_sfm, tmp_path):
    images, ws, _ = fox_sfm
    ply = tmp_path / "s.ply"
    assert runner.invoke(app, ["splat", str(images), "--poses", str(ws), "-o", str(ply), "--expert", "classical",
                               "--iterations", "1"]).exit_code == 0
    missing = runner.invoke(app, ["splat", str(images), "--poses", str(ws), "-o", str(tmp_path / "m.ply"),
                                  "--expert", "mvp", "--checkpoint", str(tmp_path / "none.pt")])
    bad_name = runner.invoke(app, ["render", str(ply), "--poses", str(ws), "-o", str(tmp_path / "r"),
                                   "--names", "nope.jpg"])
    bad_backend = runner.invoke(app, ["render", str(ply), "--poses", str(ws), "-o", str(tmp_path / "q"),
                                      "--backend", "nope"])
    assert (missing.exit_code, bad_name.exit_code, bad_backend.exit_code) == (5, 3, 2)
    assert not any(p.name.endswith("_undistorted") and p.name != "s_undistorted" for p in tmp_path.iterdir())


def test_poses_replacing_a_distorted_model_removes_its_undistorted_workspace(fox_sfm, tmp_path):
    images, sfm_ws, _ = fox_sfm
    ws = tmp_path / "ws"
    shutil.copytree(sfm_ws, ws)
    result = runner.invoke(app, ["poses", str(images), "-o", str(ws), "--expert", "sfm", "--camera-model", "PINHOLE",
                                 "--overwrite"])
    assert result.exit_code == 0, result.output
    assert not (ws / "undistorted").exists()  # it was of the SIMPLE_RADIAL model just replaced
