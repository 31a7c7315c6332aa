"""Poses stage: a folder of images -> ``WORKSPACE/sparse/0``, a COLMAP model of every registered image.

Output contract (the same for every backend):

* PINHOLE cameras at the images' stored (original) resolution, one shared or one per image; image names exactly
  as listed in the folder (relative POSIX paths); binary unless ``text``.
* Poses are world-to-camera with OpenCV axes (COLMAP ``cam_from_world``). With ``ref_view="first"`` the world
  frame is the first image's camera (its pose is the identity) and the scale is set so that the camera centre
  farthest from it is at distance 1. SfM's own frame and scale are arbitrary, so nothing is lost.
* ``sparse/0`` appears complete or not at all (existing outputs are refused unless ``overwrite``); a
  ``2xplat.json`` sidecar in the workspace records the expert, options, seed, frame convention, counts, timings.

Backends: ``sfm`` (:mod:`twoxplat.sfm`, classical pycolmap SfM) and ``da3`` (the learned geometry expert).
"""

from __future__ import annotations

import json
import os
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import OpenImageIO as oiio
import pycolmap

from twoxplat import __version__, console
from twoxplat.errors import MissingWeightsError, NotAvailableError, UsageError, bad_input
from twoxplat.io.atomic import atomic_path, check_writable
from twoxplat.io.images import list_images
from twoxplat.sfm import CAMERA_MODES, MAPPERS, MATCHERS, SfMOptions, camera_centers, reconstruct

EXPERTS = ("auto", "da3", "sfm")
REF_VIEWS = ("first", "middle")
#: Environment variable naming the DA3 checkpoint used when ``--checkpoint`` is not given.
ENV_DA3_CHECKPOINT = "TWOXPLAT_DA3_CHECKPOINT"
SIDECAR = "2xplat.json"
_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


@dataclass
class PosesConfig:
    """Options of ``2xplat poses`` (the CLI flags of the same names)."""

    expert: str = "auto"  #: auto | da3 | sfm (auto: da3 when a checkpoint is found, else sfm)
    checkpoint: str | None = None  #: DA3 checkpoint path or hub id (default: $TWOXPLAT_DA3_CHECKPOINT)
    camera_mode: str = "auto"  #: auto | single | per-image
    intrinsics: tuple[float, float, float, float] | None = None  #: known fx, fy, cx, cy at the stored size
    focal_prior: bool = True  #: use EXIF focal lengths as priors when the images have them
    max_views: int | None = None  #: evenly subsample the sorted images to at most this many
    resolution: int | None = None  #: da3: network input side; sfm: the largest side SIFT works at
    ref_view: str = "first"  #: first | middle: the image whose camera becomes the world frame
    triangulate: bool = False  #: multi-view points3D with tracks from the predicted cameras (sfm: always)
    ba: bool = False  #: bundle-adjust the predicted cameras on SIFT tracks (sfm: always)
    matcher: str = "auto"  #: sfm: auto | exhaustive | sequential
    mapper: str = "incremental"  #: sfm: incremental | global (global needs a focal prior)
    vocab_tree: Path | None = None  #: sfm: vocabulary tree enabling loop detection in sequential matching
    text: bool = False  #: write the text format instead of binary
    overwrite: bool = False
    seed: int = 0
    device: str = "auto"
    backend_log: str = "warning"  #: pycolmap's log level: info | warning | error


@dataclass
class BackendOutput:
    """What a backend hands to :func:`main`.

    Attributes:
        reconstruction: registered images with PINHOLE cameras at the stored image size, names as listed;
            points3D optional (with tracks when triangulated). Any world frame: :func:`main` re-anchors it.
        registered: registered image names, in input order.
        stats: JSON-able facts for the summary (``mean_reprojection_error_px``, ``timings`` in s, ...).
        unit_scale: whether the backend's scale is arbitrary, so :func:`main` may normalise it.
    """

    reconstruction: pycolmap.Reconstruction
    registered: list[str]
    stats: dict = field(default_factory=dict)
    unit_scale: bool = True


# --------------------------------------------------------------------------------------------- inputs
def select_views(names: Sequence[str], max_views: int | None) -> list[str]:
    """At most ``max_views`` names, evenly spaced over the sorted list (first and last kept)."""
    names = list(names)
    if max_views is None or len(names) <= max_views:
        return names
    idx = np.unique(np.round(np.linspace(0, len(names) - 1, max_views)).astype(int))
    return [names[i] for i in idx]


def _image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` from the file header (no pixel decoding)."""
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise bad_input(path, f"cannot read the image header ({oiio.geterror().strip() or 'unknown error'})")
    spec = inp.spec()
    inp.close()
    return spec.width, spec.height


def _common_size(image_dir: Path, names: Sequence[str]) -> tuple[int, int]:
    sizes = [_image_size(image_dir / n) for n in names]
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


def _validate(config: PosesConfig) -> None:
    for flag, value, allowed in (
        ("expert", config.expert, EXPERTS), ("ref-view", config.ref_view, REF_VIEWS),
        ("camera-mode", config.camera_mode, CAMERA_MODES), ("matcher", config.matcher, MATCHERS),
        ("mapper", config.mapper, MAPPERS),
    ):
        if value not in allowed:
            raise UsageError(f"--{flag} {value}: expected one of {', '.join(allowed)}")
    if config.max_views is not None and config.max_views < 2:
        raise UsageError(f"--max-views {config.max_views}: need at least 2 views")
    if config.resolution is not None and config.resolution < 16:
        raise UsageError(f"--resolution {config.resolution}: too small")
    if config.vocab_tree is not None and not Path(config.vocab_tree).is_file():
        raise bad_input(config.vocab_tree, "vocabulary tree file not found")


# --------------------------------------------------------------------------------------------- experts
def find_da3_checkpoint(spec: str | None) -> str | None:
    """The DA3 checkpoint to use: ``spec`` or ``$TWOXPLAT_DA3_CHECKPOINT``; None when neither is set.

    An existing file or folder is returned as a path; ``owner/name`` that is not a local path is returned as a
    hub id. Anything else raises :class:`MissingWeightsError`.
    """
    spec = spec or os.environ.get(ENV_DA3_CHECKPOINT) or None
    if spec is None:
        return None
    if Path(spec).expanduser().exists():
        return str(Path(spec).expanduser())
    if _HUB_ID.match(spec):
        return spec
    raise MissingWeightsError(f"{spec}: DA3 checkpoint not found (pass an existing file, folder or hub id)")


def choose_expert(config: PosesConfig) -> tuple[str, str | None]:
    """``(expert, checkpoint)``; announces the choice in one line when ``expert`` is ``auto``."""
    if config.expert == "sfm":
        return "sfm", None
    checkpoint = find_da3_checkpoint(config.checkpoint)
    if config.expert == "da3":
        if checkpoint is None:
            raise MissingWeightsError(
                f"no DA3 checkpoint: pass --checkpoint PATH|HUB_ID or set ${ENV_DA3_CHECKPOINT} (or use --expert sfm)"
            )
        return "da3", checkpoint
    if checkpoint is None:
        console.log(f"expert: sfm (classical pycolmap SfM; no DA3 checkpoint, pass --checkpoint or set "
                    f"${ENV_DA3_CHECKPOINT} for da3)")
        return "sfm", None
    console.log(f"expert: da3 (checkpoint {checkpoint})")
    return "da3", checkpoint


def run_sfm(image_dir: Path, names: list[str], size: tuple[int, int], config: PosesConfig) -> BackendOutput:
    """The classical backend: pycolmap SfM of ``names``, largest model."""
    if config.triangulate or config.ba:
        console.log("sfm: points3D come from SfM tracks and are bundle-adjusted during mapping "
                    "(--triangulate / --ba add nothing)")
    options = SfMOptions(
        camera_mode="single" if config.camera_mode == "auto" else config.camera_mode,
        intrinsics=config.intrinsics, focal_prior=config.focal_prior, matcher=config.matcher,
        vocab_tree=config.vocab_tree, mapper=config.mapper, max_image_size=config.resolution, seed=config.seed,
        log_level=config.backend_log,
    )
    console.log(f"sfm: {len(names)} images of {size[0]}x{size[1]}, {options.mapper} mapping, SIFT on the CPU"
                + (f" (--device {config.device} is not used: pycolmap is a CPU build)"
                   if config.device.startswith("cuda") else ""))
    result = reconstruct(image_dir, names, options)
    t = result.timings
    console.log(f"sfm: features {t['extract']:.1f} s, {result.matcher} matching ({result.num_pairs} verified pairs) "
                f"{t['match']:.1f} s, mapping {t['map']:.1f} s")
    stats = {
        "matcher": result.matcher, "mapper": result.mapper, "verified_pairs": result.num_pairs,
        "models": result.num_models, "camera_mode": options.camera_mode,
        "intrinsics": "given (fixed)" if config.intrinsics else "estimated (principal point at the centre)",
        "mean_reprojection_error_px": result.mean_reprojection_error,
        "mean_track_length": float(result.reconstruction.compute_mean_track_length()),
        "timings": result.timings,
    }
    if result.num_models > 1:
        console.warn(f"sfm: {result.num_models} separate models; kept the largest ({len(result.registered)} images)")
    return BackendOutput(result.reconstruction, result.registered, stats, unit_scale=True)


def run_da3(
    image_dir: Path, names: list[str], size: tuple[int, int], config: PosesConfig, checkpoint: str
) -> BackendOutput:
    """The learned backend (DA3 geometry expert); its wiring into this stage is not there yet.

    Contract for the wiring: predict cameras at ``config.resolution``, map the intrinsics back to the stored
    ``size`` (``ResizeCrop.invert_K``), and return a :class:`BackendOutput` whose reconstruction is
    ``io.colmap.build_reconstruction(cameras, camera_mode=...)``, or ``sfm.triangulate(cameras, image_dir)`` with
    ``config.triangulate``, followed by ``sfm.bundle_adjust(rec, ...)`` with ``config.ba``. :func:`main` then
    re-anchors, writes and records it like the SfM output.
    """
    raise NotAvailableError(
        f"--expert da3 (checkpoint {checkpoint}): the DA3 poses backend is not wired in yet; use --expert sfm"
    )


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
        centers = camera_centers(rec, registered)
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


def main(images: str | Path, workspace: str | Path, config: PosesConfig | None = None) -> dict:
    """Estimate the cameras of the images in ``images`` and write ``workspace/sparse/0``.

    Returns a summary dict: ``model`` (folder), ``expert``, ``images`` (used), ``registered``, ``unregistered``
    (names), ``mean_reprojection_error_px``, ``points3D``, ``reference_view``, ``frame``, ``timings`` (s).
    Raises BadInputError (unusable image folder), UsageError, OutputExistsError, MissingWeightsError,
    NotAvailableError or ReconstructionError; nothing is written then.
    """
    config = config or PosesConfig()
    start = time.perf_counter()
    image_dir, workspace = Path(images), Path(workspace)
    model_dir = workspace / "sparse" / "0"
    _validate(config)
    check_writable(model_dir, config.overwrite)  # fail before minutes of work
    names = list_images(image_dir)
    if len(names) < 2:
        raise bad_input(image_dir, f"found {len(names)} image ({names[0]}); poses need at least 2 images")
    all_names = len(names)
    names = select_views(names, config.max_views)
    if len(names) < all_names:
        console.log(f"--max-views {config.max_views}: using {len(names)} of {all_names} images, evenly spaced")
    size = _common_size(image_dir, names)
    if config.intrinsics is not None:
        _check_intrinsics(config.intrinsics, size)
    expert, checkpoint = choose_expert(config)
    if expert == "sfm":
        out = run_sfm(image_dir, names, size, config)
    else:
        out = run_da3(image_dir, names, size, config, checkpoint)

    rec, registered = out.reconstruction, out.registered
    ref = _reference_view(names, registered, config.ref_view)
    scale = anchor_to_view(rec, ref, registered, out.unit_scale)
    frame = (
        f"w2c OpenCV axes (COLMAP cam_from_world); world = camera of {ref} (identity pose); "
        + ("scale: the camera centre farthest from it is at distance 1" if out.unit_scale else "scale: the expert's")
    )
    write_start = time.perf_counter()
    with atomic_path(model_dir, overwrite=config.overwrite, is_dir=True) as tmp:
        if config.text:
            rec.write_text(str(tmp))
        else:
            rec.write_binary(str(tmp))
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
        "points3D": int(rec.num_points3D()),
        "reference_view": ref,
        "frame": frame,
        "timings": timings,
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
