"""COLMAP sparse models (text or binary, COLMAP 3 or 4 layouts) through pycolmap.

Only undistorted pinhole cameras are used directly (PINHOLE, SIMPLE_PINHOLE), because the renderer and both experts
assume a pinhole camera. :func:`read_model` refuses models with lens distortion; the stages undistort them first
(:mod:`twoxplat.io.undistort`) unless told not to.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
import pycolmap
import torch

from twoxplat.cameras import Cameras
from twoxplat.console import warn
from twoxplat.errors import UsageError, bad_input
from twoxplat.io.atomic import atomic_path
from twoxplat.io.layout import MODEL, model_file

pycolmap.logging.minloglevel = 2

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
_MODEL_FILES = ("cameras", "images")
#: A rotation quaternion whose norm differs from 1 by more than this (relative) is reported when normalised.
QUAT_NORM_TOLERANCE = 1e-3
#: Quaternions shorter than this have no direction: refused as zero.
_MIN_QUAT_NORM = 1e-12
#: Image sides are stored unsigned; a negative one in a text file wraps around to a huge value.
_MAX_SIDE = 2**31 - 1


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


def _model_file(model_dir: Path, stem: str) -> Path:
    """The file pycolmap reads ``stem`` from: binary when ``cameras.bin`` exists, else text."""
    return model_dir / f"{stem}.{'bin' if (model_dir / 'cameras.bin').exists() else 'txt'}"


def _pose_file(model_dir: Path) -> Path:
    """The file that holds the poses: ``frames.*`` in the COLMAP 4 layout, ``images.*`` in the COLMAP 3 one."""
    frames = _model_file(model_dir, "frames")
    return frames if frames.exists() else _model_file(model_dir, "images")


def _pinhole_K(cam: pycolmap.Camera, cameras_file: Path, image_name: str) -> np.ndarray:
    name = cam.model.name
    if name not in PINHOLE_MODELS:
        raise bad_input(
            cameras_file,
            f"camera {cam.camera_id} of image {image_name!r} is {name}; only PINHOLE and SIMPLE_PINHOLE cameras are "
            "used directly (2xplat's stages undistort it unless given --no-undistort; or run `colmap "
            "image_undistorter`)",
        )
    _check_intrinsics(cam, cameras_file, image_name)
    return np.asarray(cam.calibration_matrix(), dtype=np.float64)


def _check_intrinsics(cam: pycolmap.Camera, cameras_file: Path, image_name: str) -> None:
    """Refuse a camera that would render garbage: a size or focal length <= 0, a non-finite parameter.

    pycolmap's binary reader accepts all of these, its text reader some of them.
    """
    what = f"camera {cam.camera_id} of image {image_name!r}"
    # Show a wrapped-around negative side as the negative number the file holds.
    w, h = (v - 2**64 if v >= 2**63 else v for v in (cam.width, cam.height))
    if not (0 < w <= _MAX_SIDE and 0 < h <= _MAX_SIDE):
        raise bad_input(cameras_file, f"{what} has size {w}x{h}; width and height must be positive")
    params = np.asarray(cam.params, dtype=np.float64)
    if not np.isfinite(params).all():
        raise bad_input(cameras_file, f"{what} has non-finite parameters {params.tolist()}")
    focal = params[list(cam.focal_length_idxs())]
    if (focal <= 0).any():
        raise bad_input(cameras_file, f"{what} has focal length {', '.join(f'{f:g}' for f in focal)}; "
                        "focal lengths must be positive")


def _open(model_dir: Path) -> pycolmap.Reconstruction:
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as exc:  # pycolmap raises plain RuntimeErrors on malformed files
        explained = _explain_text_failure(model_dir)
        if explained is not None:
            raise explained from None
        raise bad_input(model_dir, f"cannot read the COLMAP model ({str(exc).splitlines()[0] if str(exc) else exc})")


def _text_records(path: Path, stride: int) -> Iterable[list[str]]:
    """Fields of the data lines of a COLMAP text file; ``stride=2`` skips the line after each (images.txt's
    POINTS2D line, which may be empty)."""
    lines = iter(path.read_text(errors="replace").splitlines()) if path.is_file() else iter(())
    for line in lines:
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        yield line.split()
        for _ in range(stride - 1):
            next(lines, None)


def _nonfinite(fields: list[str]) -> bool:
    def bad(token: str) -> bool:
        try:
            return not np.isfinite(float(token))
        except ValueError:
            return False

    return any(bad(t) for t in fields)


def _explain_text_failure(model_dir: Path) -> Exception | None:
    """A precise error for a text model that pycolmap refused because of a NaN/Inf value or an image whose camera
    is missing (its own messages name no image or camera), or None. Poses are looked for where :func:`_pose_file` says they are read from."""
    if (model_dir / "cameras.bin").exists():
        return None
    names = {f[0]: f[9] for f in _text_records(model_dir / "images.txt", 2) if len(f) > 9}
    for stem, stride, span in (("frames", 1, slice(2, 9)), ("images", 2, slice(1, 8))):
        path = model_dir / f"{stem}.txt"
        for fields in _text_records(path, stride):
            if not _nonfinite(fields[span]):
                continue
            if stem == "images":
                who = f"image {fields[9]!r}" if len(fields) > 9 else f"image {fields[0]}"
            else:  # FRAME_ID RIG_ID QW..TZ NUM_DATA_IDS, then SENSOR_TYPE SENSOR_ID DATA_ID triples
                ids = [fields[i + 2] for i in range(10, len(fields) - 2, 3) if fields[i] == "CAMERA"]
                who = ", ".join(f"image {names[i]!r}" for i in ids if i in names) or f"frame {fields[0]}"
            return bad_input(path, f"{who} has a non-finite pose ({' '.join(fields[span])})")
    path = model_dir / "cameras.txt"
    camera_ids = set()
    for fields in _text_records(path, 1):
        if _nonfinite(fields[4:]):
            return bad_input(path, f"camera {fields[0]} has non-finite parameters ({' '.join(fields[4:])})")
        camera_ids.add(fields[0])
    for fields in _text_records(model_dir / "images.txt", 2):
        if len(fields) > 9 and fields[8] not in camera_ids:
            return bad_input(model_dir / "images.txt", f"image {fields[9]!r} uses camera {fields[8]}, which "
                             f"{path.name} does not define")
    return None


def _registered(rec: pycolmap.Reconstruction, model_dir: Path) -> list:
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not images:
        raise bad_input(model_dir, "the COLMAP model has no registered images")
    return images


def _checked_w2c(images: list, model_dir: Path) -> list[np.ndarray]:
    """``[4, 4]`` w2c of each image, its rotation from the unit quaternion.

    Quaternions are normalised: the rotation matrix of a quaternion scaled by 2 is scaled by 4, so a model written
    with unnormalised quaternions would silently shear every camera. A norm off by more than
    :data:`QUAT_NORM_TOLERANCE` is reported in one warning for the whole model; a zero or non-finite quaternion or
    a non-finite translation raises :class:`BadInputError` naming the pose file and the image.
    """
    pose_file = _pose_file(model_dir)
    out, off = [], []
    for im in images:
        pose = im.cam_from_world()
        q, t = np.asarray(pose.rotation.quat, dtype=np.float64), np.asarray(pose.translation, dtype=np.float64)
        qw_first = " ".join(f"{v + 0.0:g}" for v in q[[3, 0, 1, 2]])  # the files' QW QX QY QZ order; no "-0"
        if not (np.isfinite(q).all() and np.isfinite(t).all()):
            raise bad_input(pose_file, f"image {im.name!r} has a non-finite pose (quaternion {qw_first}, "
                            f"translation {' '.join(f'{v:g}' for v in t)})")
        norm = float(np.linalg.norm(q))
        if norm < _MIN_QUAT_NORM:
            raise bad_input(pose_file, f"image {im.name!r} has a zero rotation quaternion ({qw_first})")
        if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
            off.append((im.name, norm))
        T = np.eye(4)
        T[:3, :3] = pycolmap.Rotation3d(q / norm if norm != 1.0 else q).matrix()
        T[:3, 3] = t
        out.append(T)
    if off:
        name, norm = max(off, key=lambda item: abs(item[1] - 1.0))
        warn(f"{pose_file}: normalised the rotation quaternions of {len(off)} of {len(images)} images whose norm "
             f"is not 1 (the farthest: {name!r}, norm {norm:.6g})")
    return out


def read_poses(path: str | Path) -> dict[str, torch.Tensor]:
    """``{image name: [4, 4] float64 w2c}`` of the registered images, for ANY camera model.

    Pose metrics do not need intrinsics, and SfM baselines are usually SIMPLE_RADIAL, so nothing is refused here.
    """
    model_dir = find_model_dir(path)
    images = _registered(_open(model_dir), model_dir)
    return {im.name: torch.from_numpy(T) for im, T in zip(images, _checked_w2c(images, model_dir))}


def distortion_models(path: str | Path) -> list[str]:
    """The camera models with lens distortion used by the registered images of the model at ``path`` (sorted;
    empty when every camera is PINHOLE or SIMPLE_PINHOLE). Raises :class:`BadInputError` as :func:`read_model`
    for an unreadable model or a camera with a size or focal length <= 0 or non-finite parameters."""
    model_dir = find_model_dir(path)
    rec = _open(model_dir)
    models = set()
    for im in _registered(rec, model_dir):
        cam = rec.cameras[im.camera_id]
        _check_intrinsics(cam, _model_file(model_dir, "cameras"), im.name)
        models.add(cam.model.name)
    return sorted(models - set(PINHOLE_MODELS))


def read_model(path: str | Path) -> SparseModel:
    """Read a COLMAP model folder (``.bin`` preferred over ``.txt``) into :class:`SparseModel`.

    Unregistered images are skipped. Raises :class:`BadInputError` on a missing, unreadable or unsupported model,
    and on values that would give a silently wrong result: zero or non-finite poses, sizes or focal lengths <= 0,
    non-finite intrinsics (rotation quaternions that are not unit length are normalised with a warning).
    """
    model_dir = find_model_dir(path)
    rec = _open(model_dir)
    images = _registered(rec, model_dir)
    cameras_file = _model_file(model_dir, "cameras")
    w2c = _checked_w2c(images, model_dir)
    K, width, height, ids = [], [], [], []
    for im in images:
        cam = rec.cameras[im.camera_id]
        K.append(_pinhole_K(cam, cameras_file, im.name))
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


def check_text_names(names: Iterable[str]) -> None:
    """Raise :class:`UsageError` for an image name that COLMAP's text format cannot hold.

    ``images.txt`` separates its fields by whitespace, so ``my photo.jpg`` is read back as ``my``: refuse such
    names before anything is computed rather than write a model that names other files.
    """
    for name in names:
        if any(c.isspace() for c in name):
            first = name.split()[0] if name.split() else ""
            raise UsageError(
                f"image name {name!r} contains whitespace, which COLMAP's text format cannot store (images.txt "
                f"would name it {first!r}); use the binary format (drop --text) or rename the image"
            )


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

    The folder is written atomically: it appears complete or not at all. Returns ``model_dir``. With ``text``, an
    image name with whitespace raises :class:`UsageError` (:func:`check_text_names`).
    """
    if text:
        check_text_names(cameras.names)
    rec = build_reconstruction(cameras, points, colors, camera_mode)
    with atomic_path(model_dir, overwrite=overwrite, is_dir=True, owned=model_file, by=MODEL) as tmp:
        if text:
            rec.write_text(str(tmp))
        else:
            rec.write_binary(str(tmp))
    return Path(model_dir)
