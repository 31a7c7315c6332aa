"""Per-image masks (``--masks DIR``), in COLMAP's convention, loaded and checked in one place for every stage.

* The mask of image ``NAME`` (a relative POSIX path, as COLMAP names images) is ``DIR/NAME.png``: ``IMG_1.jpg`` ->
  ``IMG_1.jpg.png``, ``sub/a.png`` -> ``sub/a.png.png``.
* It is decoded like every image (:func:`twoxplat.io.images.load_image`: any PNG, grey, palette, RGB(A), 16-bit;
  alpha is composited on white, so a transparent pixel keeps) and read as grey: a pixel is **kept** where any channel
  is above 0 (white = keep) and ignored where it is black (0), the rule of COLMAP's feature extraction, which reads
  the same files for ``poses``.
* It must have its image's stored size (pixels as stored, the EXIF orientation not applied, as for the images).
* Resized with its image (a working resolution, a crop, the MVS grid, a coarse level), a mask is area-averaged
  with the same geometry and a pixel is kept only when every pixel under it is (:func:`kept`): a pixel that mixes
  in masked content is not trusted.

A missing, unreadable or wrongly sized mask, or one that keeps no pixel, is a :class:`BadInputError` naming the file.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from twoxplat.console import track
from twoxplat.errors import bad_input
from twoxplat.io.images import image_size, load_image
from twoxplat.io.preprocess import resize_area

if TYPE_CHECKING:
    from torch import Tensor

    from twoxplat.io.preprocess import ModelViews, ResizeCrop

MASK_SUFFIX = ".png"
#: An area average at or above this counts as fully kept (float rounding of an average of ones).
_FULL = 1.0 - 1e-4
KEEP_RULE = ("DIR/<image name>.png per image (COLMAP's convention); black (0) = ignored, any other value = kept; "
             "resized with its image by area averaging, a pixel kept only when every pixel under it is")


def mask_path(folder: str | os.PathLike, name: str) -> Path:
    """``folder/<name>.png``: the mask of image ``name``."""
    return Path(folder) / (name + MASK_SUFFIX)


def check_folder(folder: str | os.PathLike) -> Path:
    """``folder`` as a Path; :class:`BadInputError` when it is not an existing folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise bad_input(folder, "mask folder not found" if not folder.exists() else "--masks expects a folder")
    return folder


def load_mask(folder: str | os.PathLike, name: str, size: tuple[int, int]) -> np.ndarray:
    """The keep mask ``[H, W]`` bool of image ``name``, whose stored size is ``size`` = ``(height, width)``.

    Raises :class:`BadInputError` naming the mask file when it is missing, does not decode, has another size or
    keeps no pixel.
    """
    path = mask_path(folder, name)
    if not path.is_file():
        raise bad_input(path, f"mask of image {name!r} not found (--masks DIR needs DIR/<image name>{MASK_SUFFIX} "
                        "for every image)")
    pixels = load_image(path)
    if pixels.shape[:2] != tuple(size):
        raise bad_input(path, f"mask is {pixels.shape[1]}x{pixels.shape[0]} but image {name!r} is "
                        f"{size[1]}x{size[0]}; a mask has its image's stored size")
    keep = pixels.max(axis=-1) > 0
    if not keep.any():
        raise bad_input(path, "mask keeps no pixel (all black; white = keep)")
    return keep


def check_masks(folder: str | os.PathLike, image_dir: str | os.PathLike, names: Sequence[str]) -> None:
    """Check the mask of every image ``image_dir/name`` (sizes from the image headers) before a stage that lets
    another library read them (pycolmap) or before the first stage of ``run``. Errors as :func:`load_mask`."""
    folder = check_folder(folder)
    for name in track(names, "checking masks", unit="masks"):
        width, height = image_size(Path(image_dir) / name)
        load_mask(folder, name, (height, width))


def kept(coverage: np.ndarray | Tensor) -> np.ndarray | Tensor:
    """Keep mask (bool) of a mask resized by area averaging, ``coverage`` in ``[0, 1]``: kept where fully kept."""
    return coverage >= _FULL


def fit_mask(mask: np.ndarray, plan: ResizeCrop) -> np.ndarray:
    """A stored-size mask ``[H, W]`` bool on the grid of its image after ``plan`` (resize, then crop)."""
    coverage = resize_area(mask.astype(np.float32)[..., None], plan.resized_width, plan.resized_height)[..., 0]
    return kept(coverage[plan.top : plan.top + plan.out_height, plan.left : plan.left + plan.out_width])


def load_view_masks(folder: str | os.PathLike, views: ModelViews) -> Tensor:
    """The masks ``[V, H', W']`` bool of the images of ``views`` (:func:`twoxplat.io.preprocess.load_views`), each
    following its image's resize and crop."""
    import torch

    folder = check_folder(folder)
    out = [fit_mask(load_mask(folder, name, (plan.in_height, plan.in_width)), plan)
           for name, plan in zip(track(views.names, "loading masks", unit="masks"), views.plans)]
    return torch.from_numpy(np.stack(out))
