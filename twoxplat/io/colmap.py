"""COLMAP sparse models (text or binary, COLMAP 3 or 4 layouts) through pycolmap.

Only undistorted pinhole cameras are used directly (PINHOLE, SIMPLE_PINHOLE). Models with lens distortion are
refused with a hint to undistort first (``colmap image_undistorter`` or ``pycolmap.undistort_images``), because the
renderer and both experts assume a pinhole camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap
import torch

from twoxplat.cameras import Cameras
from twoxplat.errors import bad_input
from twoxplat.io.atomic import atomic_path

pycolmap.logging.minloglevel = 2

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
_MODEL_FILES = ("cameras", "images")


@dataclass
class SparseModel:
    """Cameras of the registered images plus the sparse point cloud (possibly empty).

    Attributes:
        cameras: the registered views, in image-name order.
        points: ``[P, 3]`` float64 world points; ``colors``: ``[P, 3]`` uint8 RGB.
        camera_ids: COLMAP camera id of each view (shared intrinsics have equal ids).
    """

    cameras: Cameras
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.uint8))
    camera_ids: list[int] = field(default_factory=list)


def has_model(path: Path) -> bool:
    return all((path / f"{n}.bin").exists() or (path / f"{n}.txt").exists() for n in _MODEL_FILES)


def find_model_dir(path: str | Path) -> Path:
    """Resolve a model folder: the folder itself, ``<path>/sparse/0``, ``<path>/sparse`` or ``<path>/0``."""
    path = Path(path)
    if not path.exists():
        raise bad_input(path, "no such file or folder (expected a COLMAP model: sparse/0 or a workspace)")
    for candidate in (path, path / "sparse" / "0", path / "sparse", path / "0"):
        if candidate.is_dir() and has_model(candidate):
            return candidate
    raise bad_input(path, "no COLMAP model here (need cameras.{bin,txt} and images.{bin,txt}, or sparse/0/)")


def _pinhole_K(cam: pycolmap.Camera, model_dir: Path, image_name: str) -> np.ndarray:
    name = cam.model.name
    if name not in PINHOLE_MODELS:
        # Name the file pycolmap read the camera from (it prefers .bin over .txt).
        cameras_file = model_dir / ("cameras.bin" if (model_dir / "cameras.bin").exists() else "cameras.txt")
        raise bad_input(
            cameras_file,
            f"camera {cam.camera_id} of image {image_name!r} is {name}; only PINHOLE and SIMPLE_PINHOLE are "
            "supported (undistort first, e.g. `colmap image_undistorter`)",
        )
    return np.asarray(cam.calibration_matrix(), dtype=np.float64)


def _open(model_dir: Path) -> pycolmap.Reconstruction:
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as exc:  # pycolmap raises plain RuntimeErrors on malformed files
        raise bad_input(model_dir, f"cannot read the COLMAP model ({str(exc).splitlines()[0] if str(exc) else exc})")


def _registered(rec: pycolmap.Reconstruction, model_dir: Path) -> list:
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not images:
        raise bad_input(model_dir, "the COLMAP model has no registered images")
    return images


def _w2c(im) -> np.ndarray:
    T = np.eye(4)
    T[:3] = im.cam_from_world().matrix()
    return T


def read_poses(path: str | Path) -> dict[str, torch.Tensor]:
    """``{image name: [4, 4] float64 w2c}`` of the registered images, for ANY camera model.

    Pose metrics do not need intrinsics, and SfM baselines are usually SIMPLE_RADIAL, so nothing is refused here.
    """
    model_dir = find_model_dir(path)
    return {im.name: torch.from_numpy(_w2c(im)) for im in _registered(_open(model_dir), model_dir)}


def read_model(path: str | Path) -> SparseModel:
    """Read a COLMAP model folder (``.bin`` preferred over ``.txt``) into :class:`SparseModel`.

    Unregistered images are skipped. Raises :class:`BadInputError` on a missing, unreadable or unsupported model.
    """
    model_dir = find_model_dir(path)
    rec = _open(model_dir)
    images = _registered(rec, model_dir)
    w2c, K, width, height, ids = [], [], [], [], []
    for im in images:
        cam = rec.cameras[im.camera_id]
        K.append(_pinhole_K(cam, model_dir, im.name))
        w2c.append(_w2c(im))
        width.append(cam.width)
        height.append(cam.height)
        ids.append(im.camera_id)
    cameras = Cameras(
        names=[im.name for im in images],
        w2c=torch.from_numpy(np.stack(w2c)),
        K=torch.from_numpy(np.stack(K)),
        width=torch.tensor(width, dtype=torch.int64),
        height=torch.tensor(height, dtype=torch.int64),
    )
    pts = list(rec.points3D.values())
    points = np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3)
    colors = np.array([p.color for p in pts], dtype=np.uint8).reshape(-1, 3)
    return SparseModel(cameras=cameras, points=points, colors=colors, camera_ids=ids)


def read_cameras(path: str | Path) -> Cameras:
    """Shortcut for ``read_model(path).cameras``."""
    return read_model(path).cameras


def _camera_groups(cameras: Cameras, camera_mode: str) -> list[int]:
    """COLMAP camera id (1-based) for each view: ``per-image``, ``single``, or ``auto`` (share equal intrinsics)."""
    if camera_mode == "per-image":
        return list(range(1, len(cameras) + 1))
    if camera_mode == "single":
        return [1] * len(cameras)
    if camera_mode != "auto":
        raise ValueError(f"camera_mode must be auto, single or per-image, got {camera_mode!r}")
    keys: dict[tuple, int] = {}
    ids = []
    for i in range(len(cameras)):
        key = (int(cameras.width[i]), int(cameras.height[i]), *np.round(cameras.K[i].numpy().ravel(), 9).tolist())
        ids.append(keys.setdefault(key, len(keys) + 1))
    return ids


def build_reconstruction(
    cameras: Cameras,
    points: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    camera_mode: str = "auto",
) -> pycolmap.Reconstruction:
    """A pycolmap Reconstruction with PINHOLE cameras, trivial rigs/frames and track-less points."""
    rec = pycolmap.Reconstruction()
    cam_ids = _camera_groups(cameras, camera_mode)
    for i, cid in enumerate(cam_ids):
        if cid in rec.cameras:
            continue
        K = cameras.K[i].numpy()
        cam = pycolmap.Camera(
            camera_id=cid, model="PINHOLE", width=int(cameras.width[i]), height=int(cameras.height[i]),
            params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
        )
        rec.add_camera_with_trivial_rig(cam)
    for i, name in enumerate(cameras.names):
        pose = pycolmap.Rigid3d(cameras.w2c[i, :3, :].numpy().astype(np.float64))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=cam_ids[i], image_id=i + 1), pose)
    if points is not None and len(points):
        rgb = np.zeros((len(points), 3), np.uint8) if colors is None else np.asarray(colors, np.uint8)
        for xyz, c in zip(np.asarray(points, np.float64), rgb):
            rec.add_point3D(xyz, pycolmap.Track(), c)
    return rec


def write_model(
    cameras: Cameras,
    model_dir: str | Path,
    *,
    text: bool = False,
    points: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    camera_mode: str = "auto",
    overwrite: bool = False,
) -> Path:
    """Write a COLMAP model into ``model_dir`` (typically ``WORKSPACE/sparse/0``), binary unless ``text``.

    The folder is written atomically: it appears complete or not at all. Returns ``model_dir``.
    """
    rec = build_reconstruction(cameras, points, colors, camera_mode)
    with atomic_path(model_dir, overwrite=overwrite, is_dir=True) as tmp:
        if text:
            rec.write_text(str(tmp))
        else:
            rec.write_binary(str(tmp))
    return Path(model_dir)
