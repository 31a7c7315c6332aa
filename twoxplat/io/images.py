"""Image folders: listing, decoding, writing, and the paper's resize-and-crop preprocessing.

Decoding conventions (the same for every stage):

* Pixels are returned as float32 ``[H, W, 3]`` RGB in ``[0, 1]``, in the **stored pixel grid**: the EXIF
  orientation tag is *not* applied, exactly like COLMAP, whose intrinsics refer to the raw grid (a warning says so
  once per process when a non-identity orientation is seen).
* Grayscale is replicated to three channels; palettes are expanded; alpha is composited on a **white** background
  (NeRF convention), taking straight (PNG) or premultiplied (TIFF ``RGBa``/``La``, EXR) alpha into account.
* A file is decoded completely or refused (a truncated JPEG is an error, not a grey bottom half). Every stage
  decodes its inputs with :func:`load_image`: directly, through :func:`load_views`, or through
  :func:`verify_images` where another library reads the pixels (pycolmap in SfM), so a file is accepted or
  refused the same way everywhere.
* 8-bit files are decoded with Pillow, the library the official 2Xplat loader uses, so 8-bit pixels are identical
  to the official pipeline's. Files with more than 8 bits per channel, float files and EXR/HDR are decoded with
  OpenImageIO, because Pillow silently truncates 16-bit RGB(A) PNGs to their high byte.

Preprocessing lives here only: the paper's resize-to-cover and centre crop (REFERENCE §2.5, conformance quirk 14)
in :func:`plan_resize_crop` / :func:`resize_crop`, and the upstream DA3 API's upper-bound resize (REFERENCE §3.3)
in :func:`plan_upper_bound_resize` / :func:`upper_bound_resize`. Both return a :class:`ResizeCrop` plan whose
:meth:`ResizeCrop.invert_K` maps predicted intrinsics back to the stored image.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
import OpenImageIO as oiio
from PIL import Image, UnidentifiedImageError

from twoxplat.console import log, track, warn
from twoxplat.errors import bad_input
from twoxplat.io.atomic import atomic_path

if TYPE_CHECKING:
    from torch import Tensor

    from twoxplat.cameras import Cameras

# torch is imported inside the functions that need it: listing, reading and writing images (all the SfM path needs)
# then costs no torch start-up (~1.5 s per command).

#: Extensions that list_images treats as images (case-insensitive).
IMAGE_EXTENSIONS = frozenset(
    {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp", ".jp2", ".ppm", ".pgm", ".exr", ".hdr"}
)
#: Formats Pillow cannot decode; these always go through OpenImageIO.
_OIIO_ONLY = frozenset({".exr", ".hdr"})
_EXIF_ORIENTATION = 0x0112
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
        oiio.geterror()
        raise bad_input(path, "cannot read the image header (missing or not an image)")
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


# ----------------------------------------------------------------------------------------- preprocessing
@dataclass(frozen=True)
class ResizeCrop:
    """How an image of ``in_height × in_width`` becomes a model input (REFERENCE §2.5, quirk 14).

    Resize to ``resized_height × resized_width`` (Pillow LANCZOS), then keep rows ``top : top + out_height`` and
    columns ``left : left + out_width``.
    """

    in_height: int
    in_width: int
    resized_height: int
    resized_width: int
    top: int
    left: int
    out_height: int
    out_width: int

    def apply_K(self, K: Tensor) -> Tensor:
        """Intrinsics ``[..., 3, 3]`` of the original image -> of the model input (float64, official order)."""
        import torch

        from twoxplat.cameras import scale_intrinsics

        K = scale_intrinsics(
            torch.as_tensor(K, dtype=torch.float64),
            self.resized_width / self.in_width, self.resized_height / self.in_height,
        )
        K[..., 0, 2] -= self.left
        K[..., 1, 2] -= self.top
        return K

    def invert_K(self, K: Tensor) -> Tensor:
        """Intrinsics ``[..., 3, 3]`` of the model input (e.g. predicted) -> of the original image (float64)."""
        import torch

        from twoxplat.cameras import scale_intrinsics

        K = torch.as_tensor(K, dtype=torch.float64).clone()
        K[..., 0, 2] += self.left
        K[..., 1, 2] += self.top
        return scale_intrinsics(K, self.in_width / self.resized_width, self.in_height / self.resized_height)


def plan_resize_crop(
    height: int, width: int, size: int | tuple[int, int], square_crop: bool = True
) -> ResizeCrop:
    """The official resize-to-cover and crop for a ``height × width`` image and target ``size`` (``S`` or ``(h, w)``).

    s = max(h/H, w/W); the resized size is Python-``round`` of H·s and W·s. With ``square_crop`` a centred
    **square** of side min(h, w) is kept, even for a rectangular target (quirk 14); without it nothing is cropped.
    """
    th, tw = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
    scale = max(th / height, tw / width)
    new_h, new_w = round(height * scale), round(width * scale)
    if not square_crop:
        return ResizeCrop(height, width, new_h, new_w, 0, 0, new_h, new_w)
    side = min(th, tw)
    return ResizeCrop(height, width, new_h, new_w, (new_h - side) // 2, (new_w - side) // 2, side, side)


def _as_uint8(image: np.ndarray) -> np.ndarray:
    """uint8 pixels for Pillow. Float images are quantised to 8 bits: the official loader (and so the trained model)
    only ever sees 8-bit images, and for images decoded from 8-bit files this recovers the stored values exactly."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image
    if not np.issubdtype(image.dtype, np.floating):
        raise TypeError(f"resize_crop expects uint8 or float images in [0, 1], got {image.dtype}")
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


def resize_crop(
    image: np.ndarray, K: Tensor | None, size: int | tuple[int, int], square_crop: bool = True
) -> tuple[Tensor, Tensor | None, ResizeCrop]:
    """The paper's preprocessing of one image: resize to cover (Pillow LANCZOS), optional centre square crop, /255.

    Args:
        image: ``[H, W, 3]`` RGB, uint8 or float in ``[0, 1]`` (float is quantised to uint8 first, see ``_as_uint8``).
        K: ``[3, 3]`` intrinsics in pixels of ``image``, or None.
        size: target ``S`` or ``(h, w)``.
    Returns:
        ``[3, H', W']`` float32 in ``[0, 1]``; the matching ``[3, 3]`` float64 K (None if ``K`` is None); the plan.
    Bit-exact with the official ``_load_frame_image_and_intrinsics`` for uint8 input.
    """
    pixels = _as_uint8(image)
    if pixels.ndim != 3 or pixels.shape[-1] != 3:
        raise ValueError(f"resize_crop expects [H, W, 3] RGB, got shape {pixels.shape}")
    plan = plan_resize_crop(pixels.shape[0], pixels.shape[1], size, square_crop)
    resized = Image.fromarray(pixels, mode="RGB").resize((plan.resized_width, plan.resized_height), Image.LANCZOS)
    crop = np.asarray(resized)[plan.top : plan.top + plan.out_height, plan.left : plan.left + plan.out_width]
    import torch

    chw = torch.from_numpy(np.ascontiguousarray(crop.transpose(2, 0, 1))).to(torch.float32) / 255.0
    return chw, None if K is None else plan.apply_K(K), plan


def plan_upper_bound_resize(height: int, width: int, long_side: int, multiple: int = 14) -> ResizeCrop:
    """The upstream DA3 ``upper_bound_resize`` geometry for a ``height × width`` image (REFERENCE §3.3).

    The long side is scaled to ``long_side`` (each side Python-``round``-ed), then each side goes to its nearest
    multiple of ``multiple`` (a tie goes up). Nothing is cropped, so the aspect ratio changes by at most half a
    patch per side. 1600×1200 -> 504×378; a 640 px side at ``long_side=640`` -> 644.
    """
    h, w = _long_side_size(height, width, long_side)

    def nearest(x: int) -> int:
        down = x // multiple * multiple
        return max(multiple, down + multiple if x - down >= multiple - (x - down) else down)

    new_h, new_w = nearest(h), nearest(w)
    return ResizeCrop(height, width, new_h, new_w, 0, 0, new_h, new_w)


def _long_side_size(height: int, width: int, long_side: int) -> tuple[int, int]:
    """``(h, w)`` after scaling the long side to ``long_side`` (the first step of the upper-bound resize)."""
    longest = max(height, width)
    if longest == long_side:
        return height, width
    scale = long_side / longest
    return max(1, round(height * scale)), max(1, round(width * scale))


def upper_bound_resize(
    image: np.ndarray, K: Tensor | None, long_side: int, multiple: int = 14
) -> tuple[Tensor, Tensor | None, ResizeCrop]:
    """The upstream DA3 API's preprocessing of one image (:func:`plan_upper_bound_resize`), /255.

    Like upstream, two OpenCV resizes: the long side to ``long_side``, then each side to its multiple of
    ``multiple``; each step uses ``INTER_CUBIC`` when it enlarges a side and ``INTER_AREA`` otherwise.

    Args:
        image: ``[H, W, 3]`` RGB, uint8 or float in ``[0, 1]`` (float is quantised to uint8 first).
        K: ``[3, 3]`` intrinsics in pixels of ``image``, or None.
    Returns:
        ``[3, H', W']`` float32 in ``[0, 1]``; the matching ``[3, 3]`` float64 K (None if ``K`` is None); the plan.
    """
    import cv2  # only this preprocessing needs OpenCV

    pixels = _as_uint8(image)
    if pixels.ndim != 3 or pixels.shape[-1] != 3:
        raise ValueError(f"upper_bound_resize expects [H, W, 3] RGB, got shape {pixels.shape}")
    H, W = pixels.shape[:2]
    plan = plan_upper_bound_resize(H, W, long_side, multiple)
    for h, w in (_long_side_size(H, W, long_side), (plan.out_height, plan.out_width)):
        if (h, w) != pixels.shape[:2]:
            enlarge = w > pixels.shape[1] or h > pixels.shape[0]
            pixels = cv2.resize(pixels, (w, h), interpolation=cv2.INTER_CUBIC if enlarge else cv2.INTER_AREA)
    import torch

    chw = torch.from_numpy(np.ascontiguousarray(pixels.transpose(2, 0, 1))).to(torch.float32) / 255.0
    return chw, None if K is None else plan.apply_K(K), plan


@dataclass
class ModelViews:
    """Images prepared for an expert.

    Attributes:
        images: ``[V, 3, H', W']`` float32 RGB in ``[0, 1]`` (``H' = W' = S`` with the square crop).
        K: ``[V, 3, 3]`` float64 intrinsics at ``H' × W'``, or None when no cameras were given.
        plans: per view, the mapping from the original image (use ``plan.invert_K`` for predicted intrinsics).
        names: the image names, in order.
    """

    images: Tensor
    K: Tensor | None
    plans: list[ResizeCrop]
    names: list[str]


def load_views(
    image_dir: str | os.PathLike,
    views: Cameras | Sequence[str],
    size: int | tuple[int, int],
    square_crop: bool = True,
    resize: str = "cover",
) -> ModelViews:
    """Load and preprocess views for an expert: :func:`load_image`, then per view either :func:`resize_crop`
    (``resize="cover"``, the paper's) or :func:`upper_bound_resize` (``resize="upper-bound"``, the upstream DA3
    API's: ``size`` is the long side and ``square_crop`` is not used).

    ``views`` is a :class:`Cameras` (its intrinsics are carried along; each image must have the camera's size,
    since COLMAP intrinsics refer to the stored size) or just a list of image names (no intrinsics).
    """
    import torch

    from twoxplat.cameras import Cameras

    if resize not in ("cover", "upper-bound"):
        raise ValueError(f"resize must be 'cover' or 'upper-bound', got {resize!r}")
    image_dir = Path(image_dir)
    cameras = views if isinstance(views, Cameras) else None
    names = list(cameras.names if cameras is not None else views)
    images, Ks, plans = [], [], []
    for i, name in enumerate(track(names, "loading images", unit="images")):
        pixels = load_image(image_dir / name)
        K = None
        if cameras is not None:
            expected = (int(cameras.height[i]), int(cameras.width[i]))
            if pixels.shape[:2] != expected:
                raise bad_input(
                    image_dir / name,
                    f"image is {pixels.shape[1]}x{pixels.shape[0]} but its camera is {expected[1]}x{expected[0]}",
                )
            K = cameras.K[i]
        if resize == "cover":
            chw, K, plan = resize_crop(pixels, K, size, square_crop)
        else:
            chw, K, plan = upper_bound_resize(pixels, K, int(size))
        images.append(chw)
        Ks.append(K)
        plans.append(plan)
    check_same_size(names, images, channels_first=True)
    return ModelViews(
        images=torch.stack(images), K=torch.stack(Ks) if cameras is not None else None, plans=plans, names=names
    )


# ------------------------------------------------------------------------------------------------- helpers
def _oiio_error(message: str | None = None) -> str:
    """First line of an OpenImageIO error (the global one unless ``message`` is given)."""
    text = (oiio.geterror() if message is None else message).strip()
    return text.splitlines()[0] if text else "unknown OpenImageIO error"


def _one_line(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def working_size(height: int, width: int, resolution: int) -> tuple[int, int]:
    """(h, w) with the long side ``resolution`` (aspect kept, never larger than the input)."""
    s = min(1.0, resolution / max(height, width))
    return max(1, round(height * s)), max(1, round(width * s))
