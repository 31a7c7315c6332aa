"""Lens undistortion through pycolmap (COLMAP's ``image_undistorter``): distorted COLMAP models in, PINHOLE
workspaces out.

The renderer and both experts assume pinhole cameras. A model whose cameras have distortion (SIMPLE_RADIAL,
RADIAL, OPENCV, FULL_OPENCV, OPENCV_FISHEYE, ...) is turned into an *undistorted workspace*: ``images/`` (the
images resampled by pycolmap as if taken by the pinhole camera) and ``sparse/0`` (PINHOLE cameras, the same poses
and 3D points, undistorted 2D observations) — COLMAP's ``image_undistorter`` output with the model in ``sparse/0``,
the layout 3D Gaussian splatting trainers read. Masks (``--masks``, :mod:`twoxplat.io.masks`) are undistorted with
their images into ``masks/``: a pixel stays kept only where every distorted pixel it is interpolated from is.
The world frame is unchanged: Gaussians made from the undistorted workspace belong to the original model's world
too, but their renders are the undistorted images.

A workspace records what it was made from (``source.json``: the model files and images, by size and modification
time), so a stage run again on the same inputs reuses it instead of resampling every image once more.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pycolmap

from twoxplat import console
from twoxplat.errors import bad_input
from twoxplat.io.atomic import MANIFEST, atomic_path, check_writable
from twoxplat.io.colmap import distortion_models, find_model_dir
from twoxplat.io.images import size_mismatch, verify_images, write_image
from twoxplat.io.layout import UNDISTORTED
from twoxplat.io.masks import check_folder, load_mask, mask_path

SOURCE = "source.json"
#: The undistorted workspace of ``2xplat poses`` and ``2xplat run``, inside their workspace.
WORKSPACE_DIR = "undistorted"


def beside(output: str | Path) -> Path:
    """Where a stage writing ``output`` keeps the undistorted workspace it used: ``scene.ply`` ->
    ``scene_undistorted/``, ``renders/`` -> ``renders_undistorted/``."""
    output = Path(output)
    return output.with_name(f"{output.stem}_undistorted")


def _owned(relative: str) -> bool:
    parts = Path(relative).parts
    return relative == SOURCE or (len(parts) > 0 and parts[0] in ("images", "masks", "sparse"))


def check_output(workspace: str | Path, overwrite: bool, may_reuse: bool = True) -> Path:
    """Check before any work that :func:`undistort` can write ``workspace``; with ``may_reuse`` an existing one
    that :func:`undistort` may find up to date passes too."""
    reusable = may_reuse and (Path(workspace) / SOURCE).is_file()  # undistort decides once the inputs are read
    return check_writable(workspace, overwrite or reusable, is_dir=True, owned=_owned, by=UNDISTORTED)


def _source(model_dir: Path, images: Path | None, names: list[str], masks: Path | None) -> dict:
    def stamp(path: Path) -> list:
        st = path.stat()
        return [os.path.realpath(path), st.st_size, st.st_mtime_ns]

    files = sorted(p for p in model_dir.iterdir() if p.is_file())
    return {"model": [stamp(p) for p in files if p.name != MANIFEST],
            "images": None if images is None else [stamp(images / n) for n in names],
            "masks": None if masks is None else [stamp(mask_path(masks, n)) for n in names]}


def undistort(model: str | Path, images: str | Path | None, workspace: str | Path, overwrite: bool = False,
              masks: str | Path | None = None) -> Path:
    """Write the undistorted workspace of ``model`` into ``workspace`` (atomically); returns it.

    With ``images`` (the folder the model's image names are relative to) every registered image is resampled
    (``pycolmap.undistort_images``, COLMAP's default options: the largest pinhole image without blank borders);
    without, only the model is written (the cameras ``pycolmap.undistort_camera`` gives, the same ones), enough for
    rendering. ``masks`` (with ``images``): the mask folder, undistorted into ``workspace/masks``. An up-to-date
    workspace made from the same files is reused; another existing one is replaced only with ``overwrite``. Raises
    :class:`BadInputError` naming a missing image or a bad mask.
    """
    workspace, images = Path(workspace), None if images is None else Path(images)
    model_dir, rec, names = _registered(model)
    masks = None if masks is None or images is None else check_folder(masks)
    if images is not None:
        _check_found(images, names, model_dir)
    source = _source(model_dir, images, names, masks)
    if _recorded(workspace) == source:
        console.log(f"undistortion: {workspace} is up to date, reused")
        return workspace
    if images is not None:  # pycolmap decodes a truncated JPEG without complaint and stops on a size mismatch
        by_name = {im.name: rec.cameras[im.camera_id] for im in rec.images.values() if im.has_pose}
        for name, (h, w) in zip(names, verify_images(images, names)):
            cam = by_name[name]
            if (w, h) != (cam.width, cam.height):
                raise size_mismatch(images / name, (w, h), (cam.width, cam.height))
    models = ", ".join(distortion_models(model_dir)) or "pinhole"
    with atomic_path(workspace, overwrite=overwrite, is_dir=True, owned=_owned, by=UNDISTORTED) as tmp:
        sparse = tmp / "sparse" / "0"
        if images is None:
            sparse.mkdir(parents=True)
            _undistort_cameras(rec).write_binary(str(sparse))
        else:
            pycolmap.undistort_images(str(tmp / "colmap"), str(model_dir), str(images), image_names=names)
            shutil.move(tmp / "colmap" / "images", tmp / "images")
            shutil.move(tmp / "colmap" / "sparse", sparse)
            shutil.rmtree(tmp / "colmap")  # stereo/ and scripts for COLMAP's patch-match: not ours to keep
            if masks is not None:
                _undistort_masks(rec, masks, tmp / "masks")
        (tmp / SOURCE).write_text(json.dumps(source, indent=1) + "\n")
    what = f"{len(names)} images{' and masks' if masks else ''} and their model" if images else "the cameras"
    console.log(f"undistorted {what} ({models} -> PINHOLE, pycolmap) into {workspace}")
    return workspace


def remove(workspace: str | Path) -> bool:
    """Remove the undistorted workspace ``workspace`` (made by :func:`undistort`; a folder holding anything else is
    refused as by :func:`check_output`); returns whether there was one."""
    workspace = Path(workspace)
    if not (workspace / SOURCE).is_file():
        return False
    check_writable(workspace, True, is_dir=True, owned=_owned, by=UNDISTORTED)
    shutil.rmtree(workspace)
    return True


def _check_found(images: Path, names: list[str], model_dir: Path) -> None:
    for name in names:
        if not (images / name).is_file():
            raise bad_input(images / name, f"image of the model {model_dir} not found (needed to undistort it)")


def _recorded(workspace: Path) -> dict | None:
    """The source record of ``workspace`` (None: none, or unreadable)."""
    try:
        return json.loads((workspace / SOURCE).read_text())
    except (OSError, ValueError):
        return None


def _registered(model: str | Path) -> tuple[Path, pycolmap.Reconstruction, list[str]]:
    """The folder, reconstruction and sorted registered image names of the model at ``model``."""
    model_dir = find_model_dir(model)
    rec = pycolmap.Reconstruction(str(model_dir))
    return model_dir, rec, sorted(im.name for im in rec.images.values() if im.has_pose)


def is_current(model: str | Path, images: str | Path, workspace: str | Path, masks: str | Path | None = None) -> bool:
    """Whether ``workspace`` was undistorted (by :func:`undistort`) from exactly these files, as they are now."""
    images = Path(images)
    model_dir, _, names = _registered(model)
    if not all((images / n).is_file() for n in names):
        return False
    return _recorded(Path(workspace)) == _source(model_dir, images, names, None if masks is None else Path(masks))


def _undistort_masks(rec: pycolmap.Reconstruction, masks: Path, output: Path) -> None:
    """``output/<name>.png`` (0 / 255) for every registered image of ``rec``: its mask resampled as
    ``pycolmap.undistort_images`` resamples the image (bilinear), kept only where fully kept (255)."""
    options = pycolmap.UndistortCameraOptions()
    for im in rec.images.values():
        if not im.has_pose:
            continue
        cam = rec.cameras[im.camera_id]
        keep = load_mask(masks, im.name, (cam.height, cam.width))
        bitmap, _ = pycolmap.undistort_image(options, pycolmap.Bitmap.from_array(keep.astype(np.uint8) * 255), cam)
        write_image(mask_path(output, im.name), (bitmap.to_array() == 255).astype(np.float32))


def _undistort_cameras(rec: pycolmap.Reconstruction) -> pycolmap.Reconstruction:
    """``rec`` (in place) with every camera replaced by its undistorted PINHOLE camera and every 2D observation
    moved to where that camera sees it (what ``pycolmap.undistort_images`` does to the model)."""
    options = pycolmap.UndistortCameraOptions()
    pinholes = {cid: pycolmap.undistort_camera(options, cam) for cid, cam in rec.cameras.items()}
    for im in rec.images.values():  # before the cameras are replaced: rec.cameras hands out references
        cam, pinhole = rec.cameras[im.camera_id], pinholes[im.camera_id]
        for point in im.points2D:
            ray = cam.cam_from_img(point.xy)
            point.xy = pinhole.img_from_cam(np.array([ray[0], ray[1], 1.0]))
    for cid, pinhole in pinholes.items():
        pinhole.camera_id = cid
        rec.cameras[cid] = pinhole
    return rec


def pinhole_inputs(model: str | Path, images: str | Path | None, output: str | Path, enabled: bool,
                   overwrite: bool, masks: str | Path | None = None
                   ) -> tuple[Path, Path | None, Path | None, Path | None]:
    """What a stage writing ``output`` reads: ``(model, images, masks, undistorted workspace or None)``.

    A model with lens distortion is undistorted (``enabled``) into :func:`beside` ``(output)`` and its workspace's
    ``sparse/0``, ``images`` and ``masks`` are returned instead (``images`` None: cameras only); a pinhole model, or
    any with ``enabled`` off (which :func:`twoxplat.io.colmap.read_model` then refuses, naming the camera), is
    returned as given.
    """
    model, images = Path(model), None if images is None else Path(images)
    masks = None if masks is None else Path(masks)
    if not enabled or not distortion_models(model):
        return model, images, masks, None
    workspace = undistort(model, images, check_output(beside(output), overwrite), overwrite, masks)
    if images is None:
        return workspace / "sparse" / "0", None, masks, workspace
    return workspace / "sparse" / "0", workspace / "images", None if masks is None else workspace / "masks", workspace
