"""The camera normalisation 2Xplat applies to DA3's predictions before the appearance expert sees them
(REFERENCE.md §2.6): average input frame, L∞ scale of the inputs, targets moved with the inputs."""

from __future__ import annotations

import torch
from torch import Tensor

from twoxplat.cameras import SceneNormalization, scene_normalization
from twoxplat.experts.geometry.da3.model import DepthAnything3


def normalize_predicted_cameras(c2w: Tensor, fxfycxcy: Tensor, num_inputs: int,
                                intrinsics_scale: tuple[float, float] = (1.0, 1.0), detach_scale: bool = False) -> dict:
    """Split predicted cameras into inputs and targets and normalise them with the inputs' frame and scale.

    Args:
        c2w: ``[B, V+T, 4, 4]`` camera-to-world; fxfycxcy: ``[B, V+T, 4]`` pixels at the DA3 resolution.
        num_inputs: V; views ``[0, V)`` are inputs, the rest targets (which never shape the normalisation).
        intrinsics_scale: (sx, sy) applied to (fx, cx) and (fy, cy).
        detach_scale: stop gradients through the scale, as the official training does for predicted cameras.
    Returns:
        ``input_c2w [B, V, 4, 4]``, ``target_c2w [B, T, 4, 4]`` (None when T = 0), ``input_fxfycxcy``,
        ``target_fxfycxcy`` (None when T = 0) and the :class:`~twoxplat.cameras.SceneNormalization`.
    """
    sx, sy = intrinsics_scale
    fxfycxcy = fxfycxcy * torch.tensor([sx, sy, sx, sy], dtype=fxfycxcy.dtype, device=fxfycxcy.device)
    V = num_inputs
    has_targets = c2w.shape[1] > V
    norm = scene_normalization(c2w[:, :V])
    if detach_scale:
        norm = SceneNormalization(frame=norm.frame, scale=norm.scale.detach())
    input_c2w, target_c2w = norm.apply(c2w[:, :V]), norm.apply(c2w[:, V:]) if has_targets else None
    return {
        "input_c2w": input_c2w, "target_c2w": target_c2w,
        "input_fxfycxcy": fxfycxcy[:, :V], "target_fxfycxcy": fxfycxcy[:, V:] if has_targets else None,
        "normalization": norm,
    }


def run_da3_and_normalize(geometry: DepthAnything3, input_images: Tensor, target_images: Tensor | None = None,
                          model_size: tuple[int, int] | None = None) -> dict:
    """2Xplat's ``_run_da3_and_normalize``: DA3 on concat(inputs, targets), then
    :func:`normalize_predicted_cameras`.

    Args:
        input_images: ``[B, V, 3, H, W]`` in [0, 1]; target_images: ``[B, T, 3, H, W]`` or None.
        model_size: (height, width) of the appearance expert's images; the intrinsics are rescaled by
            ``model_size / DA3 size``. The official code reads both sizes from the same tensor (quirk 10), so
            the default (None) keeps the factor at exactly 1.
    Returns:
        the :func:`normalize_predicted_cameras` dict plus the raw ``prediction``.
    """
    images = input_images if target_images is None else torch.cat([input_images, target_images], dim=1)
    pred = geometry(images)
    H, W = images.shape[-2:]
    mh, mw = model_size or (H, W)
    out = normalize_predicted_cameras(pred["c2w"], pred["fxfycxcy"], input_images.shape[1], (mw / W, mh / H))
    out["prediction"] = pred
    return out
