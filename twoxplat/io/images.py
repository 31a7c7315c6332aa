"""Image folders: listing, decoding and writing (the preprocessing is :mod:`twoxplat.io.preprocess`).

Decoding conventions (the same for every stage):

* Pixels are returned as float32 ``[H, W, 3]`` RGB in ``[0, 1]``, in the **stored pixel grid**: the EXIF
  orientation tag is *not* applied, exactly like COLMAP, whose intrinsics refer to the raw grid (a warning says so
  once per process when a non-identity orientation is seen).
* Grayscale is replicated to three channels; palettes are expanded; alpha is composited on a **white** background
  (NeRF convention), taking straight (PNG) or premultiplied (TIFF ``RGBa``/``La``, EXR) alpha into account.
* A file is decoded completely or refused (a truncated JPEG is an error, not a grey bottom half). Every stage
  decodes its inputs with :func:`load_image`: directly, through :func:`twoxplat.io.preprocess.load_views`, or through
  :func:`verify_images` where another library reads the pixels (pycolmap in SfM), so a file is accepted or
  refused the same way everywhere.
* 8-bit files are decoded with Pillow, the library the official 2Xplat loader uses, so 8-bit pixels are identical
  to the official pipeline's. Files with more than 8 bits per channel, float files and EXR/HDR are decoded with
  OpenImageIO, because Pillow silently truncates 16-bit RGB(A) PNGs to their high byte.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
import OpenImageIO as oiio
from PIL import Image, UnidentifiedImageError

from twoxplat.console import log, track, warn
from twoxplat.errors import BadInputError, bad_input
from twoxplat.io.atomic import atomic_path

if TYPE_CHECKING:
    from torch import Tensor


# torch is imported inside the functions that need it: listing, reading and writing images (all the SfM path needs)
# then costs no torch start-up (~1.5 s per command).

#: Extensions that list_images treats as images (case-insensitive).
IMAGE_EXTENSIONS = frozenset(
    {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp", ".jp2", ".ppm", ".pgm", ".exr", ".hdr"}
)
#: Formats Pillow cannot decode; these always go through OpenImageIO.
_OIIO_ONLY = frozenset({".exr", ".hdr"})
_EXIF_ORIENTATION = 0x0112
#: EXIF orientations that turn the picture by 90° (width and height swap when it is shown upright).
_TRANSPOSING_ORIENTATIONS = frozenset({5, 6, 7, 8})
_PIL_ERRORS = (OSError, UnidentifiedImageError, SyntaxError, ValueError, Image.DecompressionBombError)
_state = {"orientation_warned": False}
#: ``(height, width)`` of the files :func:`load_image` decoded completely, by :func:`_file_key`.
_decoded: dict[tuple[str, int, int], tuple[int, int]] = {}


# ------------------------------------------------------------------------------------------------- listing
def list_images(folder: str | os.PathLike) -> list[str]:
    """Image names under ``folder`` (recursive), as sorted POSIX paths relative to it (COLMAP ``NAME``).

    Files are kept when their extension is in :data:`IMAGE_EXTENSIONS` and their header decodes; other files are
    skipped and reported in one log line (hidden files and folders are ignored silently). A file that has an image
    extension but does not decode raises :class:`BadInputError` naming it: a corrupt input should not silently
    shrink the view set. Pixel data is fully decoded only by :func:`load_image`.
    """
    folder = Path(folder)
    if not folder.exists():
        raise bad_input(folder, "image folder not found")
    if not folder.is_dir():
        raise bad_input(folder, "expected a folder of images, got a file")
    names, skipped = [], []
    for root, dirs, files in os.walk(folder):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for f in files:
            if f.startswith("."):
                continue
            rel = (Path(root) / f).relative_to(folder).as_posix()
            if Path(f).suffix.lower() in IMAGE_EXTENSIONS:
                _check_decodable(folder / rel)
                names.append(rel)
            else:
                skipped.append(rel)
    if skipped:
        shown = ", ".join(sorted(skipped)[:5]) + (", ..." if len(skipped) > 5 else "")
        log(f"{folder}: skipped {len(skipped)} non-image file(s): {shown}")
    if not names:
        raise bad_input(folder, f"no images found (extensions: {', '.join(sorted(IMAGE_EXTENSIONS))})")
    return sorted(names)


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """``(width, height)`` of an image file from its header (nothing is decoded; the stored pixel grid)."""
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise bad_input(path, f"cannot read the image header ({oiio.geterror().strip() or 'missing or not an image'})")
    spec = inp.spec()
    inp.close()
    return spec.width, spec.height


def _check_decodable(path: Path) -> None:
    if path.suffix.lower() in _OIIO_ONLY:
        inp = oiio.ImageInput.open(str(path))
        if inp is None:
            raise bad_input(path, f"corrupt or unreadable image ({_oiio_error()})")
        inp.close()
        return
    try:
        with Image.open(path) as im:
            im.verify()
    except _PIL_ERRORS as exc:
        raise bad_input(path, f"corrupt or unreadable image ({_one_line(exc)})") from None


# ------------------------------------------------------------------------------------------------ decoding
def load_image(path: str | os.PathLike) -> np.ndarray:
    """Decode one image to float32 ``[H, W, 3]`` RGB in ``[0, 1]`` (conventions in the module docstring).

    Raises :class:`BadInputError` naming the file when it is missing or cannot be decoded completely (a truncated
    file is refused, never padded).
    """
    path = Path(path)
    if not path.is_file():
        raise bad_input(path, "image file not found")
    if path.suffix.lower() in _OIIO_ONLY or _stored_bits_above_8(path):
        pixels = _load_oiio(path)
    else:
        pixels = _load_pil(path)
    _decoded[_file_key(path)] = pixels.shape[:2]
    return pixels


def _load_pil(path: Path) -> np.ndarray:
    try:
        with Image.open(path) as im:
            im.load()
            _note_orientation(path, im.getexif().get(_EXIF_ORIENTATION, 1))
            return _pil_to_rgb(im)
    except _PIL_ERRORS as exc:
        raise bad_input(path, f"cannot decode image ({_one_line(exc)})") from None


def _file_key(path: Path) -> tuple[str, int, int]:
    """Identifies a file's content for :data:`_decoded`: a rewritten file changes its size or mtime."""
    stat = path.stat()
    return str(path.resolve()), stat.st_size, stat.st_mtime_ns


def verify_images(folder: str | os.PathLike, names: Sequence[str]) -> list[tuple[int, int]]:
    """``(height, width)`` of every ``folder/name``, each decoded completely by :func:`load_image`.

    The one image check of every stage, so that a file is accepted or refused the same everywhere: headers alone
    (:func:`list_images`) and pycolmap (which decodes a truncated JPEG without complaint) would accept files that
    :func:`load_image` refuses. Raises :class:`BadInputError` naming the first file that does not decode. A file
    already decoded by this process and unchanged since is not decoded again.
    """
    folder = Path(folder)
    sizes = []
    for name in track(names, "checking images", unit="images"):
        path = folder / name
        known = _decoded.get(_file_key(path)) if path.is_file() else None
        sizes.append(known if known is not None else load_image(path).shape[:2])
    return sizes


def _stored_bits_above_8(path: Path) -> bool:
    """True when the file stores more than 8 bits per channel (JPEGs are taken as 8-bit without a probe)."""
    if path.suffix.lower() in (".jpg", ".jpeg"):
        return False
    inp = oiio.ImageInput.open(str(path))
    if inp is None:  # let Pillow report the problem (or decode a format OpenImageIO lacks)
        oiio.geterror()
        return False
    fmt = inp.spec().format
    inp.close()
    return fmt not in (oiio.UINT8, oiio.INT8)


def _pil_to_rgb(im: Image.Image) -> np.ndarray:
    mode = im.mode
    if mode.startswith("I") or mode == "F":  # more than 8 bits: such files take the OpenImageIO route
        raise ValueError(f"unexpected {mode} pixels")
    if mode == "P":
        im = im.convert("RGBA" if "transparency" in im.info else "RGB")
    elif mode == "PA":
        im = im.convert("RGBA")
    elif mode == "1":
        im = im.convert("L")
    elif mode not in ("RGB", "RGBA", "RGBa", "L", "LA", "La"):
        im = im.convert("RGB")  # CMYK, YCbCr, LAB, HSV, ...
    arr = np.asarray(im, dtype=np.float32) / 255.0
    if arr.ndim == 2:
        arr = arr[..., None]
    return _to_rgb(arr, premultiplied=im.mode in ("RGBa", "La"))


def _load_oiio(path: Path) -> np.ndarray:
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise bad_input(path, f"cannot decode image ({_oiio_error()})")
    try:
        spec = inp.spec()
        _note_orientation(path, spec.get_int_attribute("Orientation", 1))
        arr = inp.read_image(0, 0, 0, min(spec.nchannels, 4), oiio.FLOAT)
        if arr is None:
            raise bad_input(path, f"cannot decode image ({_oiio_error(inp.geterror())})")
    finally:
        inp.close()
    arr = np.asarray(arr, dtype=np.float32).reshape(spec.height, spec.width, -1)
    # OpenImageIO returns associated (premultiplied) alpha for every format, PNG included.
    return np.clip(_to_rgb(arr, premultiplied=True), 0.0, 1.0)


def _to_rgb(arr: np.ndarray, premultiplied: bool) -> np.ndarray:
    """``[H, W, C]`` float (C = 1 gray, 2 gray+alpha, 3 RGB, 4 RGBA) -> ``[H, W, 3]`` composited on white."""
    c = arr.shape[-1]
    color, alpha = (arr[..., :1], arr[..., 1:2]) if c == 2 else (arr[..., :3], arr[..., 3:4] if c == 4 else None)
    if alpha is not None:
        color = color + (1.0 - alpha) if premultiplied else color * alpha + (1.0 - alpha)
    if color.shape[-1] == 1:
        color = np.repeat(color, 3, axis=-1)
    return np.ascontiguousarray(color, dtype=np.float32)


def exif_orientation(path: str | os.PathLike) -> int:
    """The EXIF orientation tag of the image file ``path`` (1 when it has none or cannot be read)."""
    try:
        with Image.open(path) as im:
            return int(im.getexif().get(_EXIF_ORIENTATION, 1))
    except _PIL_ERRORS:
        return 1


def size_mismatch(path: str | os.PathLike, size: tuple[int, int], camera: tuple[int, int], why: str = ""
                  ) -> BadInputError:
    """The one-line error for the image ``path`` of ``size`` (width, height) whose camera is ``camera`` (width,
    height), ``why`` appended; when the camera has the size of the picture turned upright by its EXIF orientation
    (a model made by a tool that applies it), the error says so and what to do."""
    problem = f"image is {size[0]}x{size[1]} but its camera is {camera[0]}x{camera[1]}{why}"
    orientation = exif_orientation(path)
    if tuple(camera) == (size[1], size[0]) and orientation in _TRANSPOSING_ORIENTATIONS:
        problem += (f"; the camera is the picture turned upright by its EXIF orientation {orientation}, but 2xplat "
                    "uses pixels as stored, as COLMAP does: make the model from these files, or save them upright "
                    "first (e.g. mogrify -auto-orient)")
    return bad_input(path, problem)


def _note_orientation(path: Path, orientation: int) -> None:
    if orientation not in (0, 1) and not _state["orientation_warned"]:
        _state["orientation_warned"] = True
        warn(
            f"{path}: EXIF orientation {orientation} is ignored; pixels are used as stored (as COLMAP does), so "
            "the image may look rotated (further images with an orientation tag are not reported)"
        )


def load_images(folder: str | os.PathLike, names: Sequence[str]) -> list[np.ndarray]:
    """Decode ``folder/name`` for every name (with a progress bar); each ``[H_i, W_i, 3]`` float32 in ``[0, 1]``."""
    folder = Path(folder)
    return [load_image(folder / name) for name in track(names, "loading images", unit="images")]


def check_same_size(
    names: Sequence[str], images: Sequence[np.ndarray | Tensor], channels_first: bool = False
) -> tuple[int, int]:
    """Return the common ``(height, width)`` of ``images``; raise :class:`BadInputError` naming two that differ.

    ``images`` are ``[H, W, C]`` (or ``[C, H, W]`` with ``channels_first``), one per name.
    """
    sizes = [tuple(im.shape[1:3]) if channels_first else tuple(im.shape[:2]) for im in images]
    for name, size in zip(names, sizes):
        if size != sizes[0]:
            raise bad_input(
                name,
                f"image size {size[1]}x{size[0]} differs from {names[0]} ({sizes[0][1]}x{sizes[0][0]}); "
                "all images must have the same size here",
            )
    return sizes[0]


# ------------------------------------------------------------------------------------------------- writing
def write_image(path: str | os.PathLike, array: np.ndarray | Tensor, *, overwrite: bool = False) -> Path:
    """Write an image atomically, the format chosen by the extension.

    * ``.png`` / ``.jpg``: 8-bit. ``array`` is ``[H, W, 3]`` RGB, or ``[H, W]`` / ``[H, W, 1]`` single channel
      (e.g. an alpha mask), either uint8 or float in ``[0, 1]`` (clipped, rounded to the nearest level).
    * ``.exr``: float32, any channel count (``[H, W]`` for depth); values are written unchanged.
    """
    path = Path(path)
    arr = array.detach().cpu().numpy() if hasattr(array, "detach") else np.asarray(array)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3:
        raise ValueError(f"write_image expects [H, W] or [H, W, C], got shape {arr.shape}")
    ext = path.suffix.lower()
    if ext == ".exr":
        arr, fmt = np.ascontiguousarray(arr, dtype=np.float32), "float"
    elif ext in (".png", ".jpg", ".jpeg"):
        if arr.shape[-1] not in (1, 3):
            raise ValueError(f"8-bit images are written as RGB or one channel, got {arr.shape[-1]} channels")
        if arr.dtype != np.uint8:
            arr = np.round(np.clip(arr.astype(np.float32), 0.0, 1.0) * 255.0).astype(np.uint8)
        arr, fmt = np.ascontiguousarray(arr), "uint8"
    else:
        raise ValueError(f"{path}: unsupported image extension {ext!r} (use .png, .jpg or .exr)")
    h, w, c = arr.shape
    spec = oiio.ImageSpec(w, h, c, fmt)
    spec.attribute("DateTime", "")  # OpenImageIO stamps EXRs with the time otherwise: same pixels, other bytes
    with atomic_path(path, overwrite=overwrite) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None or not out.open(str(tmp), spec):
            raise OSError(f"{path}: cannot open for writing ({_oiio_error()})")
        ok = out.write_image(arr)
        out.close()
        if not ok:
            raise OSError(f"{path}: write failed ({_oiio_error()})")
    return path


# ------------------------------------------------------------------------------------------------- helpers
def _oiio_error(message: str | None = None) -> str:
    """First line of an OpenImageIO error (the global one unless ``message`` is given)."""
    text = (oiio.geterror() if message is None else message).strip()
    return text.splitlines()[0] if text else "unknown OpenImageIO error"


def _one_line(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
