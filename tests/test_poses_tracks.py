"""SfM building blocks the learned backend reuses (triangulation and BA of given cameras), determinism, and
images that do not register."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from PIL import Image

from twoxplat.io.colmap import read_model
from twoxplat.pipeline.poses import PosesConfig, main
from twoxplat.experts.geometry.sfm.reconstruct import SfMOptions, bundle_adjust, triangulate

FOX_VIEWS = ["0001.jpg", "0008.jpg", "0016.jpg", "0022.jpg", "0029.jpg", "0033.jpg"]


def _poses_by_name(rec) -> dict[str, np.ndarray]:
    return {im.name: im.cam_from_world().matrix() for im in rec.images.values()}


def test_triangulate_and_bundle_adjust_ground_truth_cameras(data_dir):
    gt = read_model(data_dir / "fox" / "sparse" / "0").cameras.select_names(FOX_VIEWS)
    rec = triangulate(gt, data_dir / "fox" / "images", SfMOptions(seed=0))
    assert sorted(im.name for im in rec.images.values()) == FOX_VIEWS
    assert rec.num_points3D() > 200
    assert min(p.track.length() for p in rec.points3D.values()) >= 2
    assert rec.compute_mean_track_length() > 2.5
    # The README of the data measured 0.52 px mean for triangulate_points with the GT fixed (all 67 views).
    assert rec.compute_mean_reprojection_error() < 0.8
    for i, name in enumerate(gt.names):  # poses and intrinsics are kept exactly
        np.testing.assert_allclose(_poses_by_name(rec)[name], gt.w2c[i, :3].numpy(), atol=1e-12)
    K = gt.K[0].numpy()
    assert {tuple(c.params) for c in rec.cameras.values()} == {(K[0, 0], K[1, 1], K[0, 2], K[1, 2])}

    before = rec.compute_mean_reprojection_error()
    assert bundle_adjust(rec, refine_poses=False) <= before + 1e-9  # points only: poses stay put
    for i, name in enumerate(gt.names):
        np.testing.assert_allclose(_poses_by_name(rec)[name], gt.w2c[i, :3].numpy(), atol=1e-12)
    after = bundle_adjust(rec)  # full BA: the GT is already near the optimum
    assert after <= before + 1e-9
    for i, name in enumerate(gt.names):
        R_ba, R_gt = _poses_by_name(rec)[name][:, :3], gt.w2c[i, :3, :3].numpy()
        angle = np.degrees(np.arccos(np.clip((np.trace(R_ba.T @ R_gt) - 1) / 2, -1, 1)))
        assert angle < 0.5


@pytest.fixture(scope="module")
def fox_with_noise(data_dir, tmp_path_factory):
    folder = tmp_path_factory.mktemp("fox_noise") / "images"
    folder.mkdir()
    for name in FOX_VIEWS:
        shutil.copy(data_dir / "fox" / "images" / name, folder / name)
    noise = np.random.default_rng(0).integers(0, 255, (512, 288, 3), dtype=np.uint8)
    Image.fromarray(noise).save(folder / "0010.png")  # same size, no geometry: cannot register
    return folder


def test_unregistered_images_are_left_out_and_given_intrinsics_kept(fox_with_noise, tmp_path, data_dir):
    K = read_model(data_dir / "fox" / "sparse" / "0").cameras.K[0].numpy()
    fxfycxcy = (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    summary = main(fox_with_noise, tmp_path / "ws", PosesConfig(expert="sfm", seed=3, intrinsics=fxfycxcy))
    assert summary["images"] == 7 and summary["registered"] == 6 and summary["unregistered"] == ["0010.png"]
    model = read_model(tmp_path / "ws")
    assert model.cameras.names == FOX_VIEWS
    np.testing.assert_allclose(model.cameras.K.numpy(), np.broadcast_to(K, (6, 3, 3)), rtol=0, atol=1e-9)
    record = json.loads((tmp_path / "ws" / "2xplat.json").read_text())["poses"]
    assert record["unregistered"] == ["0010.png"] and record["seed"] == 3


def test_same_seed_same_model_with_per_image_cameras_and_sequential_matching(fox_with_noise, tmp_path):
    files = []
    config = PosesConfig(expert="sfm", seed=1, max_views=5, camera_mode="per-image", matcher="sequential",
                         resolution=400)
    for run in ("a", "b"):
        summary = main(fox_with_noise, tmp_path / run, config)
        model = tmp_path / run / "sparse" / "0"
        files.append({p.name: p.read_bytes() for p in sorted(model.iterdir())})
    assert files[0] == files[1]
    model = read_model(tmp_path / "a" / "undistorted")
    assert len(set(model.camera_ids)) == len(model.camera_ids) == 4  # the noise image does not register
    assert summary["mean_reprojection_error_px"] < 1.0
    record = json.loads((tmp_path / "a" / "2xplat.json").read_text())["poses"]
    assert record["backend"]["matcher"] == "sequential" and record["options"]["resolution"] == 400
