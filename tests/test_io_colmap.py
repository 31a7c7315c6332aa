"""COLMAP model I/O (twoxplat.io.colmap): round trips, folder discovery, old layouts, refusals, real scenes."""

from __future__ import annotations

import shutil

import numpy as np
import pycolmap
import pytest
import torch

from twoxplat.cameras import Cameras, quat_wxyz_to_rotmat
from twoxplat.errors import BadInputError, OutputExistsError
from twoxplat.io import colmap
from twoxplat.io.colmap import find_model_dir, read_cameras, read_model, write_model


def _random_w2c(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    w2c = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    w2c[:, :3, :3] = quat_wxyz_to_rotmat(q / q.norm(dim=-1, keepdim=True))
    w2c[:, :3, 3] = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return w2c


def _cameras(names=("c.png", "a.png", "b.png"), shared=True):
    n = len(names)
    K = torch.tensor([[60.0, 0, 20.5], [0, 61.5, 15.25], [0, 0, 1]], dtype=torch.float64).repeat(n, 1, 1)
    if not shared:
        K[:, 0, 0] += torch.arange(n, dtype=torch.float64)
    return Cameras(
        names=list(names), w2c=_random_w2c(n), K=K,
        width=torch.full((n,), 40, dtype=torch.int64), height=torch.full((n,), 30, dtype=torch.int64),
    )


def _assert_cameras_close(a: Cameras, b: Cameras, atol):
    order = [a.names.index(n) for n in b.names]
    assert sorted(a.names) == b.names
    torch.testing.assert_close(b.w2c, a.w2c[order], atol=atol, rtol=0)
    torch.testing.assert_close(b.K, a.K[order], atol=atol, rtol=0)
    assert torch.equal(b.width, a.width[order]) and torch.equal(b.height, a.height[order])


@pytest.mark.parametrize("text", [False, True])
def test_round_trip(tmp_path, text):
    cams = _cameras(shared=False)
    points = np.random.default_rng(0).normal(size=(5, 3))
    colors = np.random.default_rng(1).integers(0, 256, (5, 3), dtype=np.uint8)
    out = write_model(cams, tmp_path / "sparse" / "0", text=text, points=points, colors=colors)
    ext = ".txt" if text else ".bin"
    assert {"cameras", "images", "points3D"} <= {p.stem for p in out.iterdir() if p.suffix == ext}
    model = read_model(out)
    _assert_cameras_close(cams, model.cameras, atol=1e-12 if text else 1e-14)  # R goes through a quaternion
    assert model.cameras.names == ["a.png", "b.png", "c.png"]  # name order, not insertion order
    assert model.cameras.w2c.dtype == torch.float64 and model.cameras.K.dtype == torch.float64
    order = np.argsort(model.points[:, 0])
    np.testing.assert_allclose(model.points[order], points[np.argsort(points[:, 0])], atol=1e-12)
    assert np.array_equal(model.colors[order], colors[np.argsort(points[:, 0])])
    assert len(set(model.camera_ids)) == 3


def test_camera_modes_and_atomic_overwrite(tmp_path):
    cams = _cameras()
    assert read_model(write_model(cams, tmp_path / "auto")).camera_ids == [1, 1, 1]
    assert len(set(read_model(write_model(cams, tmp_path / "per", camera_mode="per-image")).camera_ids)) == 3
    with pytest.raises(OutputExistsError):
        write_model(cams, tmp_path / "auto")
    write_model(cams.select([0, 1]), tmp_path / "auto", overwrite=True)
    assert len(read_cameras(tmp_path / "auto")) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["auto", "per"]  # no temporary folders left


def test_discovery_order(tmp_path):
    cams = _cameras()
    write_model(cams, tmp_path / "ws" / "sparse" / "0")
    assert find_model_dir(tmp_path / "ws") == tmp_path / "ws" / "sparse" / "0"
    assert find_model_dir(tmp_path / "ws" / "sparse") == tmp_path / "ws" / "sparse" / "0"
    assert find_model_dir(tmp_path / "ws" / "sparse" / "0") == tmp_path / "ws" / "sparse" / "0"
    write_model(cams, tmp_path / "vggt" / "sparse")  # VGGT writes sparse/ directly
    assert find_model_dir(tmp_path / "vggt") == tmp_path / "vggt" / "sparse"
    assert len(read_cameras(tmp_path / "vggt")) == 3
    with pytest.raises(BadInputError, match="no such file or folder"):
        find_model_dir(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BadInputError, match="empty: no COLMAP model here"):
        read_model(tmp_path / "empty")


def test_binary_preferred_over_text(tmp_path):
    write_model(_cameras(names=("bin.png",)), tmp_path / "m")
    colmap.build_reconstruction(_cameras(names=("txt.png",))).write_text(str(tmp_path / "m"))
    assert read_cameras(tmp_path / "m").names == ["bin.png"]


@pytest.mark.parametrize("ext", ["txt", "bin"])
def test_colmap3_three_file_layout(tmp_path, ext):
    cams = _cameras()
    full = write_model(cams, tmp_path / "full", text=ext == "txt")
    old = tmp_path / "old"
    old.mkdir()
    for stem in ("cameras", "images", "points3D"):  # no rigs.* / frames.*
        shutil.copy(full / f"{stem}.{ext}", old / f"{stem}.{ext}")
    _assert_cameras_close(cams, read_cameras(old), atol=1e-12)


@pytest.mark.parametrize("text", [False, True])
def test_distortion_model_refused(tmp_path, text):
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(camera_id=1, model="SIMPLE_RADIAL", width=40, height=30, params=[50.0, 20.0, 15.0, 0.01])
    )
    rec.add_image_with_trivial_frame(pycolmap.Image(name="a.png", camera_id=1, image_id=1), pycolmap.Rigid3d())
    (tmp_path / "m").mkdir()
    (rec.write_text if text else rec.write_binary)(str(tmp_path / "m"))
    with pytest.raises(BadInputError) as exc:
        read_model(tmp_path / "m")
    message = str(exc.value)
    assert "\n" not in message
    assert message.startswith(str(tmp_path / "m" / ("cameras.txt" if text else "cameras.bin")))
    assert "SIMPLE_RADIAL" in message and "'a.png'" in message and "undistort" in message


def test_unregistered_images_skipped(tmp_path, monkeypatch):
    # pycolmap never writes unregistered images to disk, so hand read_model an in-memory model with one.
    rec = colmap.build_reconstruction(_cameras())
    unregistered = next(im for im in rec.images.values() if im.name == "b.png")
    rec.deregister_frame(unregistered.frame_id)
    write_model(_cameras(), tmp_path / "m")
    monkeypatch.setattr(colmap.pycolmap, "Reconstruction", lambda path: rec)
    assert read_cameras(tmp_path / "m").names == ["a.png", "c.png"]
    for image in list(rec.images.values()):
        if image.has_pose:
            rec.deregister_frame(image.frame_id)
    with pytest.raises(BadInputError, match="no registered images"):
        read_model(tmp_path / "m")


def test_malformed_model_is_bad_input(tmp_path):
    write_model(_cameras(), tmp_path / "m", text=True)
    (tmp_path / "m" / "cameras.txt").write_text("1 PINHOLE forty thirty 1 2 3 4\n")
    with pytest.raises(BadInputError, match="cannot read the COLMAP model") as exc:
        read_model(tmp_path / "m")
    assert "\n" not in str(exc.value)


def _parse_text_model(model_dir):
    """Independent parse of the classic text format (PINHOLE only) -> {name: (w2c, K, w, h)}."""
    cams = {}
    for line in (model_dir / "cameras.txt").read_text().splitlines():
        if line and not line.startswith("#"):
            cid, model, w, h, fx, fy, cx, cy = line.split()
            assert model == "PINHOLE"
            cams[cid] = (np.array([[float(fx), 0, float(cx)], [0, float(fy), float(cy)], [0, 0, 1]]), int(w), int(h))
    out = {}
    lines = [line for line in (model_dir / "images.txt").read_text().splitlines() if not line.startswith("#")]
    for line in lines[::2]:
        _, qw, qx, qy, qz, tx, ty, tz, cid, name = line.split()
        w2c = np.eye(4)
        w2c[:3, :3] = quat_wxyz_to_rotmat(torch.tensor([float(v) for v in (qw, qx, qy, qz)], dtype=torch.float64))
        w2c[:3, 3] = [float(tx), float(ty), float(tz)]
        out[name] = (w2c, *cams[cid])
    return out


@pytest.mark.parametrize("scene,count,size,points", [("lego", 32, (400, 400), 0), ("fern", 20, (378, 504), 10091),
                                                      ("fox", 67, (512, 288), 0)])  # fmt: skip
def test_shared_scenes(data_dir, scene, count, size, points):
    model = read_model(data_dir / scene)  # the scene folder is a workspace: sparse/0 is found
    cams = model.cameras
    assert len(cams) == count and cams.names == sorted(cams.names) and len(model.points) == points
    assert set(cams.height.tolist()) == {size[0]} and set(cams.width.tolist()) == {size[1]}
    reference = _parse_text_model(data_dir / scene / "sparse" / "0")
    for i, name in enumerate(cams.names):
        w2c, K, w, h = reference[name]
        np.testing.assert_allclose(cams.w2c[i].numpy(), w2c, atol=1e-9)
        np.testing.assert_allclose(cams.K[i].numpy(), K, rtol=1e-15)
        assert (int(cams.width[i]), int(cams.height[i])) == (w, h)
