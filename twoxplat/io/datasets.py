"""Dataset readers: one per camera-file layout, used by :mod:`twoxplat.io.convert`, the benchmark protocols
(:mod:`twoxplat.pipeline.protocols`) and training (:mod:`twoxplat.training.data`).

* DL3DV ``opencv_cameras.json`` (Long-LRM format): ``frames[]`` in capture order of ``file_path`` (relative to
  the JSON's folder, or to the folder above it), ``fx, fy, cx, cy``, optional ``w, h`` and a 4x4 ``w2c``.
* RE10K pixelSplat ``.torch`` chunks: lists of examples ``{"key", "timestamps", "cameras": [N, 18], "images": [N
  uint8 tensors of JPEG bytes]}``, a camera row ``[fx/W, fy/H, cx/W, cy/H, 0, 0, w2c[:3, :4] row-major]``; an
  ``index.json`` maps scene keys to chunk files.
* nerfstudio / instant-ngp / NeRF ``transforms.json`` (REFERENCE.md §9.4): OpenGL c2w ``transform_matrix``,
  intrinsics from ``fl_x``/``fl_y``/``cx``/``cy``/``w``/``h`` or ``camera_angle_x`` (and ``camera_angle_y``), top
  level with per-frame overrides; ``file_path`` relative to the JSON's folder, with or without the image extension.
* LLFF ``poses_bounds.npy``: ``[N, 17]`` rows of a 3x5 ``[c2w | hwf]`` with LLFF axes (down, right, back) and
  near/far depth bounds; row i belongs to the i-th image of the sorted image folder.

Every reader returns the same conventions: ``w2c`` float64 world-to-camera in **OpenCV** axes (x right, y down,
z forward) and intrinsics in pixels of the **stored** image. Lens distortion is refused: 2xplat is pinhole-only.
A bad file raises :class:`~twoxplat.errors.BadInputError` naming it.
"""

from __future__ import annotations

import io
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any, Sequence

import numpy as np
import torch
from PIL import Image
from torch import Tensor

from twoxplat.cameras import Cameras, intrinsics_matrix, invert_se3, llff_to_opencv_c2w, opengl_to_opencv_c2w
from twoxplat.console import log
from twoxplat.errors import bad_input
from twoxplat.io.images import IMAGE_EXTENSIONS, image_size, list_images

DL3DV_CAMERAS = "opencv_cameras.json"
TRANSFORMS_FILE = "transforms.json"
POSES_BOUNDS_FILE = "poses_bounds.npy"
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "k5", "k6", "p1", "p2")
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y", "camera_model")
# nerfstudio/COLMAP model names that are a plain pinhole once their distortion terms are zero.
_PINHOLE_LIKE = ("PINHOLE", "SIMPLE_PINHOLE", "PERSPECTIVE", "OPENCV", "FULL_OPENCV", "SIMPLE_RADIAL", "RADIAL")


# --------------------------------------------------------------------------------- DL3DV opencv_cameras.json
def opencv_image(scene_dir: Path, file_path: str) -> Path:
    """The image a frame's ``file_path`` names: relative to the scene folder, else to the folder above it (the
    benchmark layout ``<root>/<scene>/opencv_cameras.json`` with root-relative paths)."""
    image = scene_dir / file_path
    return image if image.is_file() else scene_dir.parent / file_path


def read_opencv_cameras(path: Path) -> tuple[str, Cameras]:
    """``(scene name, cameras)`` of a DL3DV ``opencv_cameras.json``, frames in file (capture) order.

    ``names`` are the frames' ``file_path`` as written; ``w2c`` ``[N, 4, 4]`` float64, OpenCV axes; ``K``
    ``[N, 3, 3]`` in pixels of the stored image; ``width``/``height`` from each frame's ``w, h``, else from the
    header of the first frame's image. The name is ``scene_name`` when the file has one, else the folder's name.
    """
    try:
        meta = json.loads(path.read_text())
        frames = meta["frames"]
        names = [str(f["file_path"]) for f in frames]
        w2c = np.array([f["w2c"] for f in frames], dtype=np.float64)
        fxfycxcy = np.array([[f["fx"], f["fy"], f["cx"], f["cy"]] for f in frames], dtype=np.float64)
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise bad_input(path, f"not an opencv_cameras.json ({type(err).__name__}: {err})") from None
    if w2c.shape != (len(names), 4, 4) or not names:
        raise bad_input(path, "every frame needs a 4x4 'w2c'")
    sizes = [(int(f["w"]), int(f["h"])) if "w" in f and "h" in f else None for f in frames]
    if any(s is None for s in sizes):
        first = image_size(opencv_image(path.parent, names[0]))
        sizes = [s or first for s in sizes]
    cameras = Cameras(
        names=names, w2c=torch.from_numpy(w2c), K=intrinsics_matrix(torch.from_numpy(fxfycxcy)),
        width=torch.tensor([s[0] for s in sizes], dtype=torch.int64),
        height=torch.tensor([s[1] for s in sizes], dtype=torch.int64),
    )
    return str(meta.get("scene_name") or path.parent.name), cameras


# ------------------------------------------------------------------------------------------- RE10K chunks
def find_chunk_index(root: Path) -> Path | None:
    """The ``index.json`` (scene key -> chunk file relative to it) of a pixelSplat RE10K folder, or ``None``."""
    for candidate in (root / "index.json", root / "test" / "index.json"):
        if candidate.is_file():
            return candidate
    return None


def read_chunk(path: Path) -> list[dict[str, Any]]:
    """The examples of one pixelSplat ``.torch`` chunk, each checked for ``cameras`` ``[N, 18]`` and N images."""
    try:
        chunk = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling problem means a wrong file
        raise bad_input(path, f"not a pixelSplat RE10K chunk ({type(err).__name__}: {err})") from None
    if not isinstance(chunk, list) or not all(isinstance(e, dict) and {"cameras", "images"} <= set(e) for e in chunk):
        raise bad_input(path, "not a pixelSplat RE10K chunk (expected a list of {'cameras', 'images', ...} dicts)")
    for e, example in enumerate(chunk):
        cams = example["cameras"]
        if len(cams) == 0 or cams.shape[1:] != (18,) or len(example["images"]) != len(cams):
            raise bad_input(path, f"example {e}: cameras must be [N, 18] with one image per row")
    return chunk


def _open_jpeg(data: Tensor) -> Image.Image:
    return Image.open(io.BytesIO(data.numpy().tobytes()))


def chunk_image(data: Tensor) -> np.ndarray:
    """One frame of a chunk (a uint8 tensor of encoded bytes) decoded to ``[H, W, 3]`` uint8 RGB."""
    return np.asarray(_open_jpeg(data).convert("RGB"))


def chunk_image_size(data: Tensor) -> tuple[int, int]:
    """``(width, height)`` of one encoded chunk frame, from its header."""
    return _open_jpeg(data).size


def pixelsplat_cameras(rows: Tensor, sizes: tuple[int, int] | Sequence[tuple[int, int]]) -> tuple[Tensor, Tensor]:
    """pixelSplat camera rows ``[N, 18]`` -> ``(w2c [N, 4, 4], fxfycxcy [N, 4])`` float64, OpenCV axes.

    The de-normalisation: ``fx/W, fy/H, cx/W, cy/H`` are multiplied by ``sizes``, one ``(W, H)`` for all rows or
    ``[N, 2]`` (each row's image), giving pixels of the stored image.
    """
    rows = torch.as_tensor(rows, dtype=torch.float64)
    w2c = torch.eye(4, dtype=torch.float64).repeat(len(rows), 1, 1)
    w2c[:, :3] = rows[:, 6:].reshape(-1, 3, 4)
    return w2c, rows[:, :4] * torch.as_tensor(sizes, dtype=torch.float64).tile(2)


# ---------------------------------------------------------------------------------------- transforms.json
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


def resolve_image(file_path: str, base: Path, images_dir: Path | None) -> Path:
    """The image file a transforms.json ``file_path`` means: ``base / file_path`` (or ``images_dir / its name``),
    as written or with an image extension appended (Blender)."""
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
    the same camera. ``w2c`` ``[N, 4, 4]`` float64 OpenCV (converted from the files' OpenGL c2w), ``K`` in
    pixels. Raises :class:`BadInputError` naming the file and frame on any problem.
    """
    images_dir = None if images_dir is None else Path(images_dir)
    frames: list[_Frame] = []
    for path in map(Path, paths):
        meta = _load_json(path)
        top = {k: v for k, v in meta.items() if k in _INTRINSIC_KEYS or k in _DISTORTION_KEYS}
        for i, frame in enumerate(meta["frames"]):
            if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str):
                raise bad_input(path, f"frame {i}: missing file_path")
            image = resolve_image(frame["file_path"], path.parent, images_dir)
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


# ----------------------------------------------------------------------------------------- poses_bounds.npy
def read_poses_bounds(path: str | os.PathLike, images_dir: str | os.PathLike) -> tuple[Cameras, np.ndarray]:
    """Read LLFF ``poses_bounds.npy``; names come from the sorted image folder ``images_dir``.

    The hwf column describes the images the poses were made for; when the stored images have another size
    (e.g. an ``images_8`` folder), the focal length is scaled to them. The principal point is the image centre.
    Returns the cameras (``w2c`` float64 OpenCV, ``K`` in pixels of the stored images) and the ``[N, 2]``
    near/far bounds.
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
