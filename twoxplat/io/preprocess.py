"""The paper's image preprocessing, in one place for every stage and expert.

The paper's resize-to-cover and centre crop (REFERENCE §2.5, conformance quirk 14)
in :func:`plan_resize_crop` / :func:`resize_crop`, and the upstream DA3 API's upper-bound resize (REFERENCE §3.3)
in :func:`plan_upper_bound_resize` / :func:`upper_bound_resize`. Both return a :class:`ResizeCrop` plan whose
:meth:`ResizeCrop.invert_K` maps predicted intrinsics back to the stored image.
:func:`load_views` decodes (:func:`twoxplat.io.images.load_image`) and preprocesses a set of views with their
intrinsics; :func:`working_size` is the aspect-keeping size of a long side.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
from PIL import Image

from twoxplat.console import track
from twoxplat.io.images import check_same_size, load_image, size_mismatch

if TYPE_CHECKING:
    from torch import Tensor

    from twoxplat.cameras import Cameras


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
                raise size_mismatch(image_dir / name, (pixels.shape[1], pixels.shape[0]), (expected[1], expected[0]))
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


#: How ``eval --resolution/--downscale`` resizes images (renders and ground truth alike), as the JSON records it.
RESIZE_FILTER = "box (area average: each pixel the coverage-weighted mean of the pixels under it; PIL BOX)"


def resize_area(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """``image`` ``[H, W, C]`` float32 resized to ``height × width`` with :data:`RESIZE_FILTER`, per channel in
    float32 (an integer factor gives the mean of each block, to float32 rounding); the image itself when the size
    is its own."""
    if image.shape[:2] == (height, width):
        return image
    channels = [np.asarray(Image.fromarray(np.ascontiguousarray(image[..., c], dtype=np.float32)).resize(
        (width, height), Image.Resampling.BOX)) for c in range(image.shape[2])]
    return np.stack(channels, axis=-1)


def working_size(height: int, width: int, resolution: int) -> tuple[int, int]:
    """(h, w) with the long side ``resolution`` (aspect kept, never larger than the input)."""
    s = min(1.0, resolution / max(height, width))
    return max(1, round(height * s)), max(1, round(width * s))
