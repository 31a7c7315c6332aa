"""Camera files users bring, read into and written from :class:`~twoxplat.cameras.Cameras`.

* NeRF/Blender, instant-ngp and nerfstudio ``transforms.json`` (REFERENCE.md §9.4): ``transform_matrix`` is c2w
  with **OpenGL** axes; intrinsics from ``fl_x``/``fl_y``/``cx``/``cy``/``w``/``h`` or ``camera_angle_x`` (and
  ``camera_angle_y``), top level with per-frame overrides; ``file_path`` relative to the JSON's folder, with or
  without the image extension. Lens distortion is refused: 2xplat is pinhole-only.
* LLFF ``poses_bounds.npy``: ``[N, 17]`` rows of a 3x5 ``[c2w | hwf]`` with LLFF axes (down, right, back) and
  near/far depth bounds; row i belongs to the i-th image of the sorted image folder.

COLMAP models themselves are read and written by :mod:`twoxplat.io.colmap`.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any, Sequence

import numpy as np
import OpenImageIO as oiio
import torch

from twoxplat.cameras import (
    Cameras,
    intrinsics_matrix,
    invert_se3,
    llff_to_opencv_c2w,
    opencv_to_llff_c2w,
    opengl_to_opencv_c2w,
)
from twoxplat.console import log, warn
from twoxplat.errors import bad_input
from twoxplat.io.atomic import atomic_path
from twoxplat.io.images import IMAGE_EXTENSIONS, list_images

TRANSFORMS_FILE = "transforms.json"
POSES_BOUNDS_FILE = "poses_bounds.npy"
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "k5", "k6", "p1", "p2")
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y", "camera_model")
# nerfstudio/COLMAP model names that are a plain pinhole once their distortion terms are zero.
_PINHOLE_LIKE = ("PINHOLE", "SIMPLE_PINHOLE", "PERSPECTIVE", "OPENCV", "FULL_OPENCV", "SIMPLE_RADIAL", "RADIAL")


def image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of an image file from its header (nothing is decoded)."""
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        oiio.geterror()
        raise bad_input(path, "cannot read the image header (missing or not an image)")
    spec = inp.spec()
    inp.close()
    return spec.width, spec.height


# ------------------------------------------------------------------------------------------ transforms.json
def find_transforms_files(path: str | os.PathLike) -> list[Path]:
    """One ``transforms*.json`` file, or a folder's ``transforms.json``, else all its ``transforms_*.json``."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise bad_input(path, "no such file or folder")
    if (path / TRANSFORMS_FILE).is_file():
        return [path / TRANSFORMS_FILE]
    files = sorted(path.glob("transforms_*.json"))
    if not files:
        raise bad_input(path, "no transforms.json or transforms_*.json here")
    return files


def _load_json(path: Path) -> dict[str, Any]:
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise bad_input(path, f"cannot read JSON ({str(exc).splitlines()[0]})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or not meta["frames"]:
        raise bad_input(path, "not a transforms.json (needs a non-empty 'frames' list)")
    return meta


def _resolve_image(file_path: str, base: Path, images_dir: Path | None) -> Path:
    """The image file a ``file_path`` means: as written, or with an image extension appended (Blender)."""
    rel = PurePosixPath(file_path.replace("\\", "/"))
    candidate = (images_dir / rel.name) if images_dir is not None else (base / rel)
    if candidate.is_file():
        return candidate
    for ext in sorted(IMAGE_EXTENSIONS, key=lambda e: (e != ".png", e)):  # Blender's .png first
        for suffix in (ext, ext.upper()):
            with_ext = candidate.with_name(candidate.name + suffix)
            if with_ext.is_file():
                return with_ext
    if candidate.suffix.lower() in IMAGE_EXTENSIONS:
        return candidate  # the name is complete; the image itself may live elsewhere
    where = images_dir if images_dir is not None else candidate.parent
    raise bad_input(candidate, f"no image file for file_path {file_path!r} in {where} (pass --images DIR?)")


def _frame_intrinsics(fields: dict[str, Any], image: Path, source: Path, frame: int) -> tuple[np.ndarray, int, int]:
    """``(fxfycxcy [4], width, height)`` of one frame from its merged top-level + per-frame fields."""
    where = f"frame {frame} ({image.name})"
    model = str(fields.get("camera_model", "PINHOLE")).upper()
    if model not in _PINHOLE_LIKE:
        raise bad_input(source, f"{where}: camera_model {model} is not a pinhole camera; 2xplat is pinhole-only")
    distorted = {k: fields[k] for k in _DISTORTION_KEYS if float(fields.get(k) or 0.0) != 0.0}
    if distorted:
        terms = ", ".join(f"{k}={v}" for k, v in distorted.items())
        raise bad_input(
            source, f"{where}: lens distortion ({terms}); 2xplat is pinhole-only, undistort the images first "
            "(e.g. `colmap image_undistorter`) and set the distortion terms to 0",
        )
    if "w" in fields and "h" in fields:
        width, height = int(fields["w"]), int(fields["h"])
    else:
        width, height = image_size(image)
    if "fl_x" in fields:
        fx = float(fields["fl_x"])
    elif "camera_angle_x" in fields:
        fx = 0.5 * width / math.tan(0.5 * float(fields["camera_angle_x"]))
    else:
        raise bad_input(source, f"{where}: no focal length (needs fl_x or camera_angle_x)")
    if "fl_y" in fields:
        fy = float(fields["fl_y"])
    elif "camera_angle_y" in fields and "fl_x" not in fields:
        fy = 0.5 * height / math.tan(0.5 * float(fields["camera_angle_y"]))
    else:
        fy = fx
    cx = float(fields.get("cx", width / 2))
    cy = float(fields.get("cy", height / 2))
    return np.array([fx, fy, cx, cy]), width, height


def _c2w_opengl(frame: dict[str, Any], source: Path, index: int) -> np.ndarray:
    try:
        M = np.asarray(frame["transform_matrix"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise bad_input(source, f"frame {index}: missing or malformed transform_matrix") from None
    if M.shape == (3, 4):
        M = np.vstack([M, [0.0, 0.0, 0.0, 1.0]])
    if M.shape != (4, 4) or not np.isfinite(M).all():
        raise bad_input(source, f"frame {index}: transform_matrix must be a finite 4x4 (or 3x4) matrix")
    return M


@dataclass
class _Frame:
    image: Path
    c2w_gl: np.ndarray
    fxfycxcy: np.ndarray
    width: int
    height: int
    source: Path


def read_transforms(paths: Sequence[str | os.PathLike], images_dir: str | os.PathLike | None = None) -> Cameras:
    """Read one or several ``transforms*.json`` files of one scene into :class:`Cameras` sorted by name.

    Names are the image paths relative to ``images_dir`` when given (images are then looked up there by file
    name), else relative to the deepest folder holding every image. A name listed in several files must carry
    the same camera. Raises :class:`BadInputError` naming the file and frame on any problem.
    """
    images_dir = None if images_dir is None else Path(images_dir)
    frames: list[_Frame] = []
    for path in map(Path, paths):
        meta = _load_json(path)
        top = {k: v for k, v in meta.items() if k in _INTRINSIC_KEYS or k in _DISTORTION_KEYS}
        for i, frame in enumerate(meta["frames"]):
            if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str):
                raise bad_input(path, f"frame {i}: missing file_path")
            image = _resolve_image(frame["file_path"], path.parent, images_dir)
            fields = {**top, **{k: v for k, v in frame.items() if k in _INTRINSIC_KEYS or k in _DISTORTION_KEYS}}
            fxfycxcy, width, height = _frame_intrinsics(fields, image, path, i)
            frames.append(_Frame(image, _c2w_opengl(frame, path, i), fxfycxcy, width, height, path))
    root = images_dir if images_dir is not None else Path(os.path.commonpath([f.image.parent for f in frames]))
    by_name: dict[str, _Frame] = {}
    for f in frames:
        name = Path(os.path.relpath(f.image, root)).as_posix()
        if name in by_name:
            old = by_name[name]
            same = np.allclose(old.c2w_gl, f.c2w_gl, atol=1e-9) and np.allclose(old.fxfycxcy, f.fxfycxcy)
            if not same:
                raise bad_input(f.source, f"image {name!r} appears again with another camera (also in {old.source})")
            continue
        by_name[name] = f
    names = sorted(by_name)
    c2w = opengl_to_opencv_c2w(torch.from_numpy(np.stack([by_name[n].c2w_gl for n in names])))
    K = intrinsics_matrix(torch.from_numpy(np.stack([by_name[n].fxfycxcy for n in names])))
    return Cameras(
        names=names, w2c=invert_se3(c2w), K=K,
        width=torch.tensor([by_name[n].width for n in names], dtype=torch.int64),
        height=torch.tensor([by_name[n].height for n in names], dtype=torch.int64),
    )


def _shared_intrinsics(cameras: Cameras) -> bool:
    return (
        bool((cameras.K == cameras.K[0]).all()) and bool((cameras.width == cameras.width[0]).all())
        and bool((cameras.height == cameras.height[0]).all())
    )


def _intrinsic_fields(K: torch.Tensor, width: int, height: int) -> dict[str, Any]:
    return {
        "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
        "w": int(width), "h": int(height),
    }


def transforms_dict(cameras: Cameras, file_paths: Sequence[str]) -> dict[str, Any]:
    """A nerfstudio/instant-ngp ``transforms.json`` dict: OpenGL c2w and PINHOLE intrinsics.

    Shared intrinsics go to the top level (plus ``camera_angle_x`` for Blender-style loaders); otherwise each
    frame carries its own ``fl_x, fl_y, cx, cy, w, h``.
    """
    c2w_gl = opengl_to_opencv_c2w(cameras.c2w).numpy()
    shared = _shared_intrinsics(cameras)
    meta: dict[str, Any] = {"camera_model": "PINHOLE"}
    if shared:
        meta.update(_intrinsic_fields(cameras.K[0], int(cameras.width[0]), int(cameras.height[0])))
        meta["camera_angle_x"] = 2.0 * math.atan(0.5 * int(cameras.width[0]) / float(cameras.K[0, 0, 0]))
    frames = []
    for i, file_path in enumerate(file_paths):
        frame: dict[str, Any] = {"file_path": file_path, "transform_matrix": c2w_gl[i].tolist()}
        if not shared:
            frame.update(_intrinsic_fields(cameras.K[i], int(cameras.width[i]), int(cameras.height[i])))
        frames.append(frame)
    meta["frames"] = frames
    return meta


def write_transforms(
    cameras: Cameras, path: str | os.PathLike, images_dir: str | os.PathLike | None = None, overwrite: bool = False
) -> Path:
    """Write ``transforms.json`` atomically; ``file_path`` points at ``images_dir/<name>`` relative to the file.

    Without ``images_dir``, ``file_path`` is ``images/<name>`` (the nerfstudio layout).
    """
    path = Path(path)
    if images_dir is None:
        file_paths = [f"images/{n}" for n in cameras.names]
    else:
        rel = Path(os.path.relpath(Path(images_dir).absolute(), path.parent.absolute()))
        file_paths = [(rel / n).as_posix() for n in cameras.names]
    meta = transforms_dict(cameras, file_paths)
    with atomic_path(path, overwrite=overwrite) as tmp:
        tmp.write_text(json.dumps(meta, indent=2) + "\n")
    return path


# ----------------------------------------------------------------------------------------- poses_bounds.npy
def read_poses_bounds(path: str | os.PathLike, images_dir: str | os.PathLike) -> tuple[Cameras, np.ndarray]:
    """Read LLFF ``poses_bounds.npy``; names come from the sorted image folder ``images_dir``.

    The hwf column describes the images the poses were made for; when the stored images have another size
    (e.g. an ``images_8`` folder), the focal length is scaled to them. The principal point is the image centre.
    Returns the cameras and the ``[N, 2]`` near/far bounds.
    """
    path, images_dir = Path(path), Path(images_dir)
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise bad_input(path, f"cannot read the .npy file ({str(exc).splitlines()[0]})") from None
    if arr.ndim != 2 or arr.shape[1] != 17 or not np.isfinite(arr).all():
        raise bad_input(path, f"expected finite LLFF rows of shape [N, 17], got {list(arr.shape)}")
    names = list_images(images_dir)
    if len(names) != len(arr):
        raise bad_input(path, f"{len(arr)} poses but {len(names)} images in {images_dir}; they must pair up in order")
    poses = arr[:, :15].reshape(-1, 3, 5).astype(np.float64)
    hwf = poses[:, :, 4]
    sizes = np.array([image_size(images_dir / n) for n in names], dtype=np.float64)  # (W, H)
    sx, sy = sizes[:, 0] / hwf[:, 1], sizes[:, 1] / hwf[:, 0]
    if not np.allclose(sx, 1.0) or not np.allclose(sy, 1.0):
        log(f"{path.name}: hwf is {int(hwf[0, 1])}x{int(hwf[0, 0])} but the images are "
            f"{int(sizes[0, 0])}x{int(sizes[0, 1])}; scaling the focal length to the images")
    fxfycxcy = np.stack([hwf[:, 2] * sx, hwf[:, 2] * sy, sizes[:, 0] / 2, sizes[:, 1] / 2], axis=-1)
    c2w = llff_to_opencv_c2w(torch.from_numpy(poses[:, :, :4]))
    cameras = Cameras(
        names=names, w2c=invert_se3(c2w), K=intrinsics_matrix(torch.from_numpy(fxfycxcy)),
        width=torch.from_numpy(sizes[:, 0].astype(np.int64)), height=torch.from_numpy(sizes[:, 1].astype(np.int64)),
    )
    return cameras, arr[:, 15:17].astype(np.float64)


def depth_bounds(cameras: Cameras, points: np.ndarray, percentiles: tuple[float, float] = (0.1, 99.9)) -> np.ndarray:
    """Near/far ``[N, 2]`` per view: percentiles of the camera-z depth of the points ``[P, 3]`` it sees.

    A point counts for a view when it is in front of the camera and projects inside the image (the model's
    points carry no reliable tracks, so visibility is geometric). LLFF uses the 0.1 and 99.9 percentiles.
    Raises :class:`ValueError` naming a view that sees no point.
    """
    pts = torch.from_numpy(np.asarray(points, dtype=np.float64))
    bounds = np.zeros((len(cameras), 2))
    for i, name in enumerate(cameras.names):
        cam = pts @ cameras.w2c[i, :3, :3].T + cameras.w2c[i, :3, 3]
        z = cam[:, 2]
        uv = (cam @ cameras.K[i].T)[:, :2] / z.clamp_min(1e-12)[:, None]
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= cameras.width[i]) & (uv[:, 1] >= 0) & (
            uv[:, 1] <= cameras.height[i])
        if not bool(inside.any()):
            raise ValueError(f"view {name!r} sees none of the {len(pts)} points")
        bounds[i] = np.percentile(z[inside].numpy(), percentiles)
    return bounds


def poses_bounds_array(cameras: Cameras, bounds: np.ndarray) -> np.ndarray:
    """LLFF ``[N, 17]`` rows ``[c2w (down, right, back) | H, W, f]`` + near, far (f = fx; LLFF has one focal).

    LLFF assumes one focal length and a centred principal point; a warning says when the cameras differ.
    """
    K = cameras.K
    if not torch.allclose(K[:, 0, 0], K[:, 1, 1], rtol=1e-6):
        warn("LLFF stores one focal length per image; fx differs from fy, so fy is dropped")
    off = torch.stack([K[:, 0, 2] - cameras.width / 2, K[:, 1, 2] - cameras.height / 2], -1).abs().max()
    if off > 0.01:
        warn(f"LLFF assumes a centred principal point; it is up to {float(off):.2f} px off-centre here")
    llff = opencv_to_llff_c2w(cameras.c2w).numpy()
    hwf = np.stack([cameras.height.numpy(), cameras.width.numpy(), K[:, 0, 0].numpy()], axis=-1).astype(np.float64)
    rows = np.concatenate([llff, hwf[:, :, None]], axis=-1).reshape(len(cameras), 15)
    return np.concatenate([rows, np.asarray(bounds, dtype=np.float64).reshape(-1, 2)], axis=-1)


def write_poses_bounds(cameras: Cameras, path: str | os.PathLike, bounds: np.ndarray, overwrite: bool = False) -> Path:
    """Write ``poses_bounds.npy`` atomically, rows in the cameras' (sorted-name) order."""
    path = Path(path)
    rows = poses_bounds_array(cameras, bounds)
    with atomic_path(path, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, rows)
    return path
