"""No silent wrong result from a bad input (issue 9 §3): COLMAP poses and intrinsics, image names in the text
format, and images that do not decode completely are refused or repaired at read time, the same for every stage."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch
from PIL import Image

from twoxplat.experts.geometry.sfm import reconstruct as sfm
from twoxplat.cameras import Cameras, quat_wxyz_to_rotmat
from twoxplat.errors import BadInputError, UsageError
from twoxplat.io import images as images_mod
from twoxplat.io.colmap import check_text_names, read_model, read_poses, write_model
from twoxplat.io.images import list_images, load_image, verify_images
from twoxplat.io.preprocess import load_views

FORMATS = ["bin", "txt", "txt-colmap3"]  # binary; text with rigs/frames (COLMAP 4); text without (COLMAP 3)


def _cameras(names=("a.png", "b.png", "c.png")) -> Cameras:
    n = len(names)
    g = torch.Generator().manual_seed(0)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    w2c = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    w2c[:, :3, :3] = quat_wxyz_to_rotmat(q / q.norm(dim=-1, keepdim=True))
    w2c[:, :3, 3] = torch.randn(n, 3, generator=g, dtype=torch.float64)
    K = torch.tensor([[60.0, 0, 20.5], [0, 61.5, 15.25], [0, 0, 1]], dtype=torch.float64).repeat(n, 1, 1)
    return Cameras(names=list(names), w2c=w2c, K=K, width=torch.full((n,), 40), height=torch.full((n,), 30))


def _model(tmp_path: Path, fmt: str, edit) -> Path:
    """A model of :func:`_cameras` written in ``fmt`` after ``edit(rec)`` changed it in memory (pycolmap stores
    and writes quaternions and parameters as given)."""
    rec = pycolmap.Reconstruction(str(write_model(_cameras(), tmp_path / "good")))
    edit(rec)
    out = tmp_path / f"model-{fmt}"
    out.mkdir()
    (rec.write_binary if fmt == "bin" else rec.write_text)(str(out))
    if fmt == "txt-colmap3":
        for stem in ("rigs", "frames"):
            (out / f"{stem}.txt").unlink()
    return out


def _pose_file(model: Path, fmt: str) -> Path:
    return model / {"bin": "frames.bin", "txt": "frames.txt", "txt-colmap3": "images.txt"}[fmt]


def _set_pose(rec, name: str, quat_wxyz, translation=None) -> None:
    im = rec.find_image_with_name(name)
    pose = rec.frames[im.frame_id].rig_from_world
    q = np.asarray(quat_wxyz, dtype=np.float64)[[1, 2, 3, 0]]
    t = pose.translation if translation is None else np.asarray(translation, dtype=np.float64)
    rec.frames[im.frame_id].rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(q), t)


def _unit_quat(rec, name: str) -> np.ndarray:
    return rec.find_image_with_name(name).cam_from_world().rotation.quat[[3, 0, 1, 2]]


# ---------------------------------------------------------------------------------------------- poses
@pytest.mark.parametrize("fmt", FORMATS)
def test_scaled_quaternions_normalized_with_one_warning(tmp_path, capsys, fmt):
    def scale(rec):
        _set_pose(rec, "a.png", 2.0 * _unit_quat(rec, "a.png"))
        _set_pose(rec, "c.png", 0.5 * _unit_quat(rec, "c.png"))
        _set_pose(rec, "b.png", (1 + 1e-5) * _unit_quat(rec, "b.png"))  # within the tolerance: silent

    model = _model(tmp_path, fmt, scale)
    cams = read_model(model).cameras
    torch.testing.assert_close(cams.w2c, _cameras().w2c, atol=1e-12, rtol=0)  # rotations, not sheared ones
    err = capsys.readouterr().err
    assert err.count("warning:") == 1
    assert f"{_pose_file(model, fmt)}: normalised the rotation quaternions of 2 of 3 images" in err
    assert "'a.png', norm 2" in err
    torch.testing.assert_close(read_poses(model)["a.png"], _cameras().w2c[0], atol=1e-12, rtol=0)


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("quat,translation,problem", [
    ((0.0, 0.0, 0.0, 0.0), None, "has a zero rotation quaternion"),
    ((np.nan, 0.0, 0.0, 1.0), None, "has a non-finite pose"),
    ((1.0, 0.0, 0.0, 0.0), (0.0, np.inf, 0.0), "has a non-finite pose"),
])  # fmt: skip
def test_bad_pose_refused_naming_file_and_image(tmp_path, fmt, quat, translation, problem):
    model = _model(tmp_path, fmt, lambda rec: _set_pose(rec, "b.png", quat, translation))
    for read in (read_model, read_poses):
        with pytest.raises(BadInputError) as exc:
            read(model)
        message = str(exc.value)
        assert message.startswith(f"{_pose_file(model, fmt)}: ") and "\n" not in message
        assert "'b.png'" in message and problem in message


def _set_camera(**values):
    def edit(rec):
        cam = rec.cameras[1]
        for key, value in values.items():
            setattr(cam, key, value)

    return edit


@pytest.mark.parametrize("fmt", ["bin", "txt"])
@pytest.mark.parametrize("values,problem", [
    (dict(params=[-60.0, 61.5, 20.5, 15.25]), "has focal length -60, 61.5; focal lengths must be positive"),
    (dict(params=[60.0, 0.0, 20.5, 15.25]), "has focal length 60, 0; focal lengths must be positive"),
    (dict(params=[60.0, 61.5, np.nan, 15.25]), "non-finite parameters"),
    (dict(params=[np.inf, 61.5, 20.5, 15.25]), "non-finite parameters"),
    (dict(width=0), "has size 0x30; width and height must be positive"),
    (dict(model="SIMPLE_PINHOLE", params=[0.0, 20.5, 15.25]), "has focal length 0"),
])  # fmt: skip
def test_bad_intrinsics_refused_naming_file_and_camera(tmp_path, fmt, values, problem):
    model = _model(tmp_path, fmt, _set_camera(**values))
    with pytest.raises(BadInputError) as exc:
        read_model(model)
    message = str(exc.value)
    assert message.startswith(f"{model / f'cameras.{fmt}'}: camera 1") and problem in message
    assert "\n" not in message


def test_negative_side_in_a_text_model_refused(tmp_path):
    # pycolmap reads "-4" into an unsigned width (18446744073709551612); it is shown as the file wrote it.
    model = _model(tmp_path, "txt", lambda rec: None)
    cameras_txt = model / "cameras.txt"
    cameras_txt.write_text(cameras_txt.read_text().replace("PINHOLE 40 30", "PINHOLE -4 30"))
    with pytest.raises(BadInputError, match=r"cameras.txt: camera 1 of image 'a.png' has size -4x30"):
        read_model(model)


# ------------------------------------------------------------------------------------ text image names
def test_text_format_refuses_names_with_whitespace(tmp_path):
    cams = _cameras(names=("my photo.png", "b.png"))
    with pytest.raises(UsageError) as exc:
        write_model(cams, tmp_path / "text", text=True)
    message = str(exc.value)
    assert "'my photo.png'" in message and "'my'" in message and "binary" in message and "\n" not in message
    assert not (tmp_path / "text").exists()  # nothing written, rather than a model naming "my"
    assert read_model(write_model(cams, tmp_path / "bin")).cameras.names == ["b.png", "my photo.png"]
    check_text_names(["a.png", "sub/dir/b.jpg", "ünïcode.png"])
    for name in ("tab\tname.png", "new\nline.png", " lead.png"):
        with pytest.raises(UsageError, match="contains whitespace"):
            check_text_names(["a.png", name])


# -------------------------------------------------------------------------------------------- images
@pytest.fixture
def truncated_folder(data_dir, tmp_path) -> Path:
    """Three fern images, the middle one cut in half (its header and the top of its pixels are intact)."""
    src = sorted((data_dir / "fern" / "images").glob("*.jpg"))[:3]
    folder = tmp_path / "images"
    folder.mkdir()
    for path in src:
        shutil.copy(path, folder / path.name)
    cut = folder / src[1].name
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 2])
    return folder


def test_truncated_jpeg_refused_by_every_loading_path(truncated_folder):
    names = list_images(truncated_folder)  # the header check cannot see the missing half
    cut = truncated_folder / names[1]
    for check in (lambda: load_image(cut), lambda: verify_images(truncated_folder, names),
                  lambda: load_views(truncated_folder, names, 224)):
        with pytest.raises(BadInputError) as exc:
            check()
        assert str(exc.value).startswith(f"{cut}: cannot decode image (image file is truncated")
    assert verify_images(truncated_folder, [names[0], names[2]]) == [(378, 504), (378, 504)]


def test_sfm_refuses_a_truncated_jpeg_before_pycolmap_reads_it(truncated_folder):
    # pycolmap alone extracts SIFT features from the decodable half and registers the image.
    names = list_images(truncated_folder)
    with tempfile.TemporaryDirectory() as tmp, pytest.raises(BadInputError, match="image file is truncated") as exc:
        sfm.extract_features(Path(tmp) / "database.db", truncated_folder, names, sfm.SfMOptions())
    assert str(exc.value).startswith(str(truncated_folder / names[1]))


def test_verify_images_decodes_a_changed_file_again(tmp_path, monkeypatch):
    path = tmp_path / "a.png"
    Image.fromarray(np.zeros((6, 8, 3), np.uint8)).save(path)
    assert verify_images(tmp_path, ["a.png"]) == [(6, 8)]
    decoded = []
    monkeypatch.setattr(images_mod, "_load_pil", lambda p: decoded.append(p) or np.zeros((6, 8, 3), np.float32))
    assert verify_images(tmp_path, ["a.png"]) == [(6, 8)] and decoded == []  # unchanged: not decoded twice
    monkeypatch.undo()
    Image.fromarray(np.zeros((6, 8, 3), np.uint8)).save(path)
    path.write_bytes(path.read_bytes()[:40])  # rewritten, truncated
    with pytest.raises(BadInputError, match="a.png: cannot decode image"):
        verify_images(tmp_path, ["a.png"])


def test_an_image_whose_camera_is_missing_is_named(tmp_path):
    model = _model(tmp_path, "txt-colmap3", lambda rec: None)
    cameras_txt = model / "cameras.txt"
    cameras_txt.write_text(cameras_txt.read_text().replace("\n1 PINHOLE", "\n2 PINHOLE"))
    with pytest.raises(BadInputError) as exc:
        read_model(model)
    assert str(exc.value) == f"{model / 'images.txt'}: image 'a.png' uses camera 1, which cameras.txt does not define"
