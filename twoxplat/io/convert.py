"""Conversion between the camera files users bring and :class:`~twoxplat.cameras.Cameras`: the writers.

The readers of nerfstudio/instant-ngp/NeRF ``transforms.json`` (OpenGL c2w) and LLFF ``poses_bounds.npy`` (LLFF
axes, near/far bounds) live in :mod:`twoxplat.io.datasets`; this module writes the same formats back (``transforms.json`` with PINHOLE intrinsics, ``poses_bounds.npy`` with one
focal length and depth bounds from the model's points). COLMAP models are read and written by
:mod:`twoxplat.io.colmap`.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from twoxplat.cameras import Cameras, opencv_to_llff_c2w, opengl_to_opencv_c2w
from twoxplat.console import warn
from twoxplat.io.atomic import atomic_path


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
