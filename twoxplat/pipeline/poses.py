"""Poses stage: a folder of images -> ``WORKSPACE/sparse/0``, a COLMAP model of every registered image.

Output contract (the same for every backend):

* Cameras at the images' stored (original) resolution, one shared or one per image; image names exactly as listed
  in the folder (relative POSIX paths); binary unless ``text``. PINHOLE, except for the sfm expert's default
  ``camera_model`` SIMPLE_RADIAL (COLMAP's): a model with lens distortion is also written undistorted
  (``undistort``, :mod:`twoxplat.io.undistort`) as ``WORKSPACE/undistorted/{images,sparse/0}``, the PINHOLE
  workspace the other stages (and 3DGS trainers) read.
* Poses are world-to-camera with OpenCV axes (COLMAP ``cam_from_world``). With ``ref_view="first"`` the world
  frame is the first image's camera (its pose is the identity) and the scale is set so that the camera centre
  farthest from it is at distance 1. SfM's own frame and scale are arbitrary, so nothing is lost.
* ``sparse/0`` appears complete or not at all (existing outputs are refused unless ``overwrite``); a
  ``2xplat.json`` sidecar in the workspace records the expert, options, seed, frame convention, counts, timings.
* da3 with ``depth``: ``WORKSPACE/depth/<stem>.exr``, one float32 z-depth map per image at its stored size, in
  the units of the written model (scaled with it).

Experts (:mod:`twoxplat.experts.base`, role ``geometry``): ``sfm`` (classical pycolmap SfM,
:mod:`twoxplat.experts.geometry.sfm.run`) and ``da3`` (the learned geometry expert,
:mod:`twoxplat.experts.geometry.da3.run`, which documents how it feeds images).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Sequence

import numpy as np
import pycolmap

from twoxplat import __version__, console
from twoxplat.errors import MissingWeightsError, UsageError, bad_input
from twoxplat.experts import base
from twoxplat.experts.geometry.da3.run import ENV_DA3_CHECKPOINT, find_checkpoint
from twoxplat.experts.geometry.sfm.reconstruct import (CAMERA_MODELS, CAMERA_MODES, MAPPERS, MATCHERS,
                                                       registered_centers)
from twoxplat.io.atomic import atomic_path, check_writable
from twoxplat.io.colmap import PINHOLE_MODELS, check_text_names, distortion_models
from twoxplat.io.images import image_size, list_images, write_image
from twoxplat.io.layout import DEPTH, MODEL, model_file, output_name
from twoxplat.io import undistort as undistortion
from twoxplat.io.masks import check_masks
from twoxplat.io.video import check_options as check_video_options
from twoxplat.io.video import extract_frames, is_video
from twoxplat.runtime import PRECISIONS, check_device_name

EXPERTS = ("auto", *base.names("geometry"))
REF_VIEWS = ("first", "middle")
SIDECAR = "2xplat.json"
DEPTH_DIR = "depth"


@dataclass
class PosesConfig:
    """Options of ``2xplat poses`` (the CLI flags of the same names)."""

    expert: str = "auto"  #: auto | da3 | sfm (auto: da3 when a checkpoint is found, else sfm)
    checkpoint: str | None = None  #: DA3 checkpoint path or hub id (default: $TWOXPLAT_DA3_CHECKPOINT)
    variant: str | None = None  #: da3: which published file of a hub repository (large | giant ...; None: default)
    camera_mode: str = "auto"  #: auto | single | per-image
    intrinsics: tuple[float, float, float, float] | None = None  #: known fx, fy, cx, cy at the stored size
    #: (da3: they replace the predicted intrinsics after prediction; the poses are predicted without them)
    #: sfm: the COLMAP camera model estimated (None: SIMPLE_RADIAL; PINHOLE with intrinsics); da3: pinhole only
    camera_model: str | None = None
    undistort: bool = True  #: also write WORKSPACE/undistorted when the model has lens distortion
    focal_prior: bool = True  #: use EXIF focal lengths as priors when the images have them
    max_views: int | None = None  #: evenly subsample the sorted images to at most this many
    fps: float | None = None  #: video input: frames kept per second (None: twoxplat.io.video.DEFAULT_FPS)
    max_frames: int = 300  #: video input: at most this many frames
    resolution: int | None = None  #: da3: network input side (long side or square side); sfm: largest SIFT side
    ref_view: str = "first"  #: first | middle: the image whose camera becomes the world frame
    triangulate: bool = False  #: multi-view points3D with tracks from the predicted cameras (sfm: always)
    ba: bool = False  #: bundle-adjust the predicted cameras on SIFT tracks (implies triangulate; sfm: always)
    depth: bool = False  #: da3: write WORKSPACE/depth/<stem>.exr (needs a checkpoint with the DualDPT head)
    matcher: str = "auto"  #: sfm: auto | exhaustive | sequential
    mapper: str = "incremental"  #: sfm: incremental | global (global needs a focal prior)
    vocab_tree: Path | None = None  #: sfm: vocabulary tree enabling loop detection in sequential matching
    #: folder of keep masks, DIR/<image name>.png (:mod:`twoxplat.io.masks`): sfm (and da3's --triangulate / --ba)
    #: extract no SIFT feature from masked pixels (pycolmap's mask_path); the da3 network sees whole images (a
    #: warning says so)
    masks: str | None = None
    text: bool = False  #: write the text format instead of binary
    overwrite: bool = False
    seed: int = 0
    device: str = "auto"
    precision: str = "auto"  #: da3: auto | fp32 | bf16 (autocast; auto: bf16 on CUDA, fp32 elsewhere); sfm ignores it
    backend_log: str = "warning"  #: pycolmap's log level: info | warning | error
    threads: int = 1  #: sfm: pycolmap CPU threads (more is faster, but a seed no longer reproduces the model exactly)


# --------------------------------------------------------------------------------------------- inputs
def select_views(names: Sequence[str], max_views: int | None) -> list[str]:
    """At most ``max_views`` names, evenly spaced over the sorted list (first and last kept)."""
    names = list(names)
    if max_views is None or len(names) <= max_views:
        return names
    idx = np.unique(np.round(np.linspace(0, len(names) - 1, max_views)).astype(int))
    return [names[i] for i in idx]


def _common_size(image_dir: Path, names: Sequence[str]) -> tuple[int, int]:
    sizes = [image_size(image_dir / n) for n in names]
    for name, size in zip(names, sizes):
        if size != sizes[0]:
            raise bad_input(
                image_dir / name,
                f"image size {size[0]}x{size[1]} differs from {names[0]} ({sizes[0][0]}x{sizes[0][1]}); "
                "all images must have the same size",
            )
    return sizes[0]


def _check_intrinsics(intrinsics: Sequence[float], size: tuple[int, int]) -> None:
    fx, fy, cx, cy = intrinsics
    w, h = size
    if fx <= 0 or fy <= 0 or not (0 < cx < w and 0 < cy < h):
        raise UsageError(
            f"--intrinsics {fx:g},{fy:g},{cx:g},{cy:g}: need positive focal lengths and a principal point inside "
            f"the {w}x{h} images (pixels of the stored images)"
        )


#: Where the frames of a video input go, inside the workspace (COLMAP's layout: WS/images beside WS/sparse).
VIDEO_FRAMES_DIR = "images"


def validate(config: PosesConfig) -> None:
    """Refuse bad options (exit 2) and a missing vocabulary tree (exit 3) before any work."""
    for flag, value, allowed in (
        ("expert", config.expert, EXPERTS), ("ref-view", config.ref_view, REF_VIEWS),
        ("camera-mode", config.camera_mode, CAMERA_MODES), ("matcher", config.matcher, MATCHERS),
        ("mapper", config.mapper, MAPPERS), ("precision", config.precision, PRECISIONS),
    ):
        if value not in allowed:
            raise UsageError(f"--{flag} {value}: expected one of {', '.join(allowed)}")
    check_video_options(config.fps, config.max_frames)
    if config.camera_model is not None:
        if config.camera_model not in CAMERA_MODELS:
            raise UsageError(f"--camera-model {config.camera_model}: expected one of {', '.join(CAMERA_MODELS)}")
        if config.intrinsics is not None and config.camera_model not in PINHOLE_MODELS:
            raise UsageError(f"--camera-model {config.camera_model} with --intrinsics: known intrinsics are a "
                             "PINHOLE camera (fx, fy, cx, cy), held fixed")
    if config.max_views is not None and config.max_views < 2:
        raise UsageError(f"--max-views {config.max_views}: need at least 2 views")
    if config.resolution is not None and config.resolution < 16:
        raise UsageError(f"--resolution {config.resolution}: too small")
    check_device_name(config.device)  # resolved (and CUDA looked for) only when da3 runs: sfm needs no torch
    if config.vocab_tree is not None and not Path(config.vocab_tree).is_file():
        raise bad_input(config.vocab_tree, "vocabulary tree file not found")


# --------------------------------------------------------------------------------------------- experts
def choose_expert(config: PosesConfig) -> tuple[str, str | None]:
    """``(expert, checkpoint file or folder)``; announces the choice and its reason in one line unless the
    expert was named and the checkpoint given as a path."""
    if config.expert == "sfm":
        return "sfm", None
    checkpoint, why = find_checkpoint(config.checkpoint, config.variant)
    if config.expert == "da3":
        if checkpoint is None:
            raise MissingWeightsError(
                f"no DA3 checkpoint ({why}): pass --checkpoint PATH|HUB_ID or set ${ENV_DA3_CHECKPOINT} "
                "(or use --expert sfm)"
            )
        if config.checkpoint is None or not Path(config.checkpoint).expanduser().exists():
            console.log(f"expert: da3 (checkpoint {checkpoint}; {why})")
        return "da3", checkpoint
    if checkpoint is None:
        # no option name here: run calls its option --geometry-checkpoint
        console.log(f"expert: sfm (classical pycolmap SfM; {why})")
        return "sfm", None
    console.log(f"expert: da3 (checkpoint {checkpoint}; {why})")
    return "da3", checkpoint


# ------------------------------------------------------------------------------------------- the frame
def anchor_to_view(rec: pycolmap.Reconstruction, ref_name: str, registered: Sequence[str], unit_scale: bool) -> float:
    """Move ``rec`` (cameras and points) into the frame of image ``ref_name``; returns the scale applied.

    Afterwards ``ref_name`` has the identity pose; with ``unit_scale`` the camera centre farthest from it is at
    distance 1 (a similarity transform, so reprojection errors are unchanged).
    """
    ref = rec.find_image_with_name(ref_name)
    pose = ref.cam_from_world()
    scale = 1.0
    if unit_scale:
        centers = registered_centers(rec, registered)
        farthest = float(np.linalg.norm(centers - ref.projection_center(), axis=-1).max())
        scale = 1.0 / farthest if farthest > 0 else 1.0
    rec.transform(pycolmap.Sim3d(scale, pose.rotation, scale * pose.translation))
    return scale


def _reference_view(names: Sequence[str], registered: Sequence[str], ref_view: str) -> str:
    wanted = names[0] if ref_view == "first" else names[len(names) // 2]
    if wanted in registered:
        return wanted
    fallback = registered[0] if ref_view == "first" else registered[len(registered) // 2]
    console.warn(f"reference view {wanted} did not register; the world frame is {fallback}'s camera instead")
    return fallback


# ------------------------------------------------------------------------------------------- outputs
def _write_sidecar(workspace: Path, record: dict) -> Path:
    """Store ``record`` under ``"poses"`` in ``WORKSPACE/2xplat.json``, keeping other stages' entries."""
    path = workspace / SIDECAR
    data: dict = {}
    if path.is_file():
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            console.warn(f"{path}: unreadable sidecar replaced")
        if not isinstance(data, dict):
            data = {}
    data["poses"] = record
    with atomic_path(path, overwrite=True) as tmp:
        tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    return path


def _depth_file(relative: str) -> bool:
    return relative.endswith(".exr")


def _check_depth_names(image_dir: Path, names: list[str]) -> None:
    """Depth maps are named by the image's stem: two images of one stem (``a.jpg``, ``a.png``) cannot both have one."""
    files: dict[str, str] = {}
    for name in names:
        other = files.setdefault(output_name(name, ".exr"), name)
        if other != name:
            raise bad_input(image_dir, f"images {other!r} and {name!r} would share the depth map "
                            f"{output_name(name, '.exr')!r} (--depth); rename one")


def _write_depth(depth_dir: Path, depth: dict[str, np.ndarray], scale: float, overwrite: bool) -> None:
    """``depth_dir/<stem>.exr`` for every map (named as ``render --depth`` names its maps), multiplied by ``scale``
    (the model's), written as one folder."""
    with atomic_path(depth_dir, overwrite=overwrite, is_dir=True, owned=_depth_file, by=DEPTH) as tmp:
        for name, z in depth.items():
            path = tmp / output_name(name, ".exr")
            path.parent.mkdir(parents=True, exist_ok=True)
            write_image(path, (z * scale).astype(np.float32))


def main(images: str | Path, workspace: str | Path, config: PosesConfig | None = None) -> dict:
    """Estimate the cameras of the images in ``images`` and write ``workspace/sparse/0``.

    ``images`` may be a video file (:func:`twoxplat.io.video.is_video`): its sharpest frames are written to
    ``workspace/images`` first (:func:`twoxplat.io.video.extract_frames`, ``fps`` and ``max_frames`` of the config;
    a complete folder that stays there if the poses fail, replaced with ``overwrite``) and matched sequentially
    unless ``matcher`` says otherwise; the summary's ``video`` then says what was taken.

    Returns a summary dict: ``model`` (folder), ``expert``, ``images`` (used), ``registered``, ``unregistered``
    (names), ``mean_reprojection_error_px``, ``precision`` (da3: ``fp32`` or ``bf16``; sfm: None), ``points3D``,
    ``reference_view``, ``frame``, ``depth`` (the depth folder or None), ``masks`` (the mask folder or None),
    ``camera_models`` (COLMAP's names), ``undistorted`` (the undistorted workspace of a model with lens distortion,
    or None), ``timings`` (s).
    Raises BadInputError (unusable image folder or checkpoint), UsageError,
    OutputExistsError, MissingWeightsError, NotAvailableError, OutOfMemoryError or ReconstructionError; nothing is
    written then.
    """
    config = config or PosesConfig()
    start = time.perf_counter()
    image_dir, workspace = Path(images), Path(workspace)
    model_dir = workspace / "sparse" / "0"
    validate(config)
    # Fail before minutes of work; only the model (and depth) folders are replaced, never the workspace.
    check_writable(model_dir, config.overwrite, is_dir=True, inputs=[image_dir], owned=model_file, by=MODEL)
    video = None
    if is_video(image_dir):  # frames into WS/images, then photos as usual, matched in order by default
        video, image_dir = image_dir, workspace / VIDEO_FRAMES_DIR
        extracted = extract_frames(video, image_dir, config.fps, config.max_frames, config.overwrite)
        if config.matcher == "auto":
            config = replace(config, matcher="sequential")
    undistorted_dir = workspace / undistortion.WORKSPACE_DIR
    # made anew, or removed, with the model
    undistortion.check_output(undistorted_dir, config.overwrite, may_reuse=False)
    depth_dir = workspace / DEPTH_DIR
    if config.depth:
        check_writable(depth_dir, config.overwrite, is_dir=True, inputs=[image_dir], owned=_depth_file, by=DEPTH)
    names = list_images(image_dir)
    if len(names) < 2:
        raise bad_input(image_dir, f"found {len(names)} image ({names[0]}); poses need at least 2 images")
    all_names = len(names)
    names = select_views(names, config.max_views)
    if config.depth:
        _check_depth_names(image_dir, names)
    if config.text:
        check_text_names(names)
    if len(names) < all_names:
        console.log(f"--max-views {config.max_views}: using {len(names)} of {all_names} images, evenly spaced")
    size = _common_size(image_dir, names)
    if config.masks is not None:
        check_masks(config.masks, image_dir, names)  # pycolmap would silently use an image whose mask is missing
    if config.intrinsics is not None:
        _check_intrinsics(config.intrinsics, size)
    expert, checkpoint = choose_expert(config)
    if expert == "da3" and config.camera_model not in (None, *PINHOLE_MODELS):
        raise UsageError(f"--camera-model {config.camera_model}: the da3 expert predicts pinhole cameras (use "
                         "--expert sfm to estimate lens distortion)")
    if config.depth and expert == "sfm":
        raise UsageError("--depth needs the DA3 expert with its depth head (--expert da3 --checkpoint with an "
                         "upstream DA3 file); classical SfM gives no depth maps")
    entry = base.get("geometry", expert)
    out = entry.load().run(image_dir, names, size, entry.options_for(config), checkpoint)

    rec, registered = out.reconstruction, out.registered
    ref = _reference_view(names, registered, config.ref_view)
    scale = anchor_to_view(rec, ref, registered, out.unit_scale)
    frame = (
        f"w2c OpenCV axes (COLMAP cam_from_world); world = camera of {ref} (identity pose); "
        + ("scale: the camera centre farthest from it is at distance 1" if out.unit_scale else "scale: the expert's")
    )
    write_start = time.perf_counter()
    with atomic_path(model_dir, overwrite=config.overwrite, is_dir=True, owned=model_file, by=MODEL) as tmp:
        if config.text:
            rec.write_text(str(tmp))
        else:
            rec.write_binary(str(tmp))
    if out.depth is not None:
        _write_depth(depth_dir, out.depth, scale, config.overwrite)
    undistorted = None
    if config.undistort and distortion_models(model_dir):
        undistorted = undistortion.undistort(model_dir, image_dir, undistorted_dir, config.overwrite)
    elif undistortion.remove(undistorted_dir):  # made from the model this one replaced
        console.log(f"removed {undistorted_dir}: the undistorted workspace of the model replaced")
    timings = {**out.stats.get("timings", {}), "write": time.perf_counter() - write_start}
    timings["total"] = time.perf_counter() - start
    unregistered = [n for n in names if n not in set(registered)]
    summary = {
        "model": str(model_dir),
        "expert": expert,
        "images": len(names),
        "registered": len(registered),
        "unregistered": unregistered,
        "mean_reprojection_error_px": out.stats.get("mean_reprojection_error_px"),
        "precision": out.stats.get("precision"),  # None: sfm (pycolmap has no precision option)
        "points3D": int(rec.num_points3D()),
        "reference_view": ref,
        "frame": frame,
        "depth": str(depth_dir) if out.depth is not None else None,
        "camera_models": sorted({rec.cameras[rec.find_image_with_name(n).camera_id].model.name for n in registered}),
        "undistorted": None if undistorted is None else str(undistorted),
        "masks": None if config.masks is None else str(config.masks),
        "timings": timings,
        "video": None if video is None else {"file": str(video), "frames": str(image_dir),
                                             **{k: v for k, v in extracted.items() if k != "frames"}},
    }
    options = asdict(config)
    options.pop("overwrite")
    _write_sidecar(workspace, {
        **summary, "checkpoint": checkpoint, "seed": config.seed, "scale_applied": scale, "options": options,
        "backend": {k: v for k, v in out.stats.items() if k != "timings"},
        "versions": {"twoxplat": __version__, "pycolmap": pycolmap.__version__},
    })
    err = summary["mean_reprojection_error_px"]
    console.log(
        f"poses ({expert}): {len(registered)}/{len(names)} images registered"
        + (f", mean reprojection error {err:.3f} px" if err is not None else "")
        + f", {summary['points3D']} points -> {model_dir} ({timings['total']:.1f} s)"
    )
    if unregistered:
        shown = ", ".join(unregistered[:5]) + (", ..." if len(unregistered) > 5 else "")
        console.warn(f"{len(unregistered)} image(s) did not register and are not in the model: {shown}")
    return summary
