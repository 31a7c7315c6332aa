"""Poses stage: a folder of images -> ``WORKSPACE/sparse/0``, a COLMAP model of every registered image.

Output contract (the same for every backend):

* PINHOLE cameras at the images' stored (original) resolution, one shared or one per image; image names exactly
  as listed in the folder (relative POSIX paths); binary unless ``text``.
* Poses are world-to-camera with OpenCV axes (COLMAP ``cam_from_world``). With ``ref_view="first"`` the world
  frame is the first image's camera (its pose is the identity) and the scale is set so that the camera centre
  farthest from it is at distance 1. SfM's own frame and scale are arbitrary, so nothing is lost.
* ``sparse/0`` appears complete or not at all (existing outputs are refused unless ``overwrite``); a
  ``2xplat.json`` sidecar in the workspace records the expert, options, seed, frame convention, counts, timings.
* da3 with ``depth``: ``WORKSPACE/depth/<stem>.exr``, one float32 z-depth map per image at its stored size, in
  the units of the written model (scaled with it).

Backends: ``sfm`` (:mod:`twoxplat.sfm`, classical pycolmap SfM) and ``da3`` (:func:`run_da3`, the learned
geometry expert).

How da3 feeds images (one preprocessing module, :mod:`twoxplat.io.images`): a checkpoint that carries the DualDPT
head (``head.*``) is an upstream DA3 file and gets the upstream API's upper-bound resize (long side
``resolution``, default 504, each side to a multiple of 14, aspect kept, nothing cropped); a pruned checkpoint
(the 2Xplat geometry expert: backbone + camera decoder) gets the paper's resize-to-cover and centre crop to a
``resolution``² square (default 224). Either way the predicted intrinsics go back to the stored image through
``ResizeCrop.invert_K``, so the crop offset shifts cx, cy. The network runs pruned unless depth is asked for, with
``precision`` (``auto``: bf16 autocast on CUDA as the official code, fp32 elsewhere; ``bf16`` also on the CPU, faster
there than fp32); its reference view follows the checkpoint's training convention
(``middle`` for 2Xplat, ``saddle_balanced`` upstream), and :func:`main` then re-anchors to ``ref_view``.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
import OpenImageIO as oiio
import pycolmap

from twoxplat import __version__, console
from twoxplat.errors import (
    BadInputError, MissingWeightsError, OutOfMemoryError, ReconstructionError, UsageError, bad_input,
)
from twoxplat.io.atomic import atomic_path, check_writable
from twoxplat.io.colmap import check_text_names
from twoxplat.io.images import list_images, write_image
from twoxplat.io.layout import DEPTH, MODEL, model_file, output_name
from twoxplat.runtime import PRECISIONS, check_device_name, precision_name
from twoxplat.sfm import CAMERA_MODES, MAPPERS, MATCHERS, SfMOptions, camera_centers, reconstruct

if TYPE_CHECKING:  # torch is imported only when the learned backend runs
    import torch

    from twoxplat.cameras import Cameras

EXPERTS = ("auto", "da3", "sfm")
REF_VIEWS = ("first", "middle")
#: Environment variable naming the DA3 checkpoint used when ``--checkpoint`` is not given.
ENV_DA3_CHECKPOINT = "TWOXPLAT_DA3_CHECKPOINT"
SIDECAR = "2xplat.json"
DEPTH_DIR = "depth"
#: da3 network input side when ``resolution`` is not given (REFERENCE.md §3.3, §3.4).
DA3_UPSTREAM_RESOLUTION = 504  # upstream DA3 files: the API's upper-bound resize of the long side
DA3_TWOXPLAT_RESOLUTION = 224  # the 2Xplat geometry expert: the training square (cover + centre crop)


@dataclass
class PosesConfig:
    """Options of ``2xplat poses`` (the CLI flags of the same names)."""

    expert: str = "auto"  #: auto | da3 | sfm (auto: da3 when a checkpoint is found, else sfm)
    checkpoint: str | None = None  #: DA3 checkpoint path or hub id (default: $TWOXPLAT_DA3_CHECKPOINT)
    variant: str | None = None  #: da3: which published file of a hub repository (large | giant ...; None: default)
    camera_mode: str = "auto"  #: auto | single | per-image
    intrinsics: tuple[float, float, float, float] | None = None  #: known fx, fy, cx, cy at the stored size
    #: (da3: they replace the predicted intrinsics after prediction; the poses are predicted without them)
    focal_prior: bool = True  #: use EXIF focal lengths as priors when the images have them
    max_views: int | None = None  #: evenly subsample the sorted images to at most this many
    resolution: int | None = None  #: da3: network input side (long side or square side); sfm: largest SIFT side
    ref_view: str = "first"  #: first | middle: the image whose camera becomes the world frame
    triangulate: bool = False  #: multi-view points3D with tracks from the predicted cameras (sfm: always)
    ba: bool = False  #: bundle-adjust the predicted cameras on SIFT tracks (implies triangulate; sfm: always)
    depth: bool = False  #: da3: write WORKSPACE/depth/<stem>.exr (needs a checkpoint with the DualDPT head)
    matcher: str = "auto"  #: sfm: auto | exhaustive | sequential
    mapper: str = "incremental"  #: sfm: incremental | global (global needs a focal prior)
    vocab_tree: Path | None = None  #: sfm: vocabulary tree enabling loop detection in sequential matching
    text: bool = False  #: write the text format instead of binary
    overwrite: bool = False
    seed: int = 0
    device: str = "auto"
    precision: str = "auto"  #: da3: auto | fp32 | bf16 (autocast; auto: bf16 on CUDA, fp32 elsewhere); sfm ignores it
    backend_log: str = "warning"  #: pycolmap's log level: info | warning | error
    threads: int = 1  #: sfm: pycolmap CPU threads (more is faster, but a seed no longer reproduces the model exactly)


@dataclass
class BackendOutput:
    """What a backend hands to :func:`main`.

    Attributes:
        reconstruction: registered images with PINHOLE cameras at the stored image size, names as listed;
            points3D optional (with tracks when triangulated). Any world frame: :func:`main` re-anchors it.
        registered: registered image names, in input order.
        stats: JSON-able facts for the summary (``mean_reprojection_error_px``, ``timings`` in s, ...).
        unit_scale: whether the backend's scale is arbitrary, so :func:`main` may normalise it.
        depth: optional ``{name: [H, W] float32}`` z-depth at the stored image size, in the units of
            ``reconstruction``; :func:`main` scales it with the model and writes it.
    """

    reconstruction: pycolmap.Reconstruction
    registered: list[str]
    stats: dict = field(default_factory=dict)
    unit_scale: bool = True
    depth: dict[str, np.ndarray] | None = None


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


def validate(config: PosesConfig) -> None:
    """Refuse bad options (exit 2) and a missing vocabulary tree (exit 3) before any work."""
    for flag, value, allowed in (
        ("expert", config.expert, EXPERTS), ("ref-view", config.ref_view, REF_VIEWS),
        ("camera-mode", config.camera_mode, CAMERA_MODES), ("matcher", config.matcher, MATCHERS),
        ("mapper", config.mapper, MAPPERS), ("precision", config.precision, PRECISIONS),
    ):
        if value not in allowed:
            raise UsageError(f"--{flag} {value}: expected one of {', '.join(allowed)}")
    if config.max_views is not None and config.max_views < 2:
        raise UsageError(f"--max-views {config.max_views}: need at least 2 views")
    if config.resolution is not None and config.resolution < 16:
        raise UsageError(f"--resolution {config.resolution}: too small")
    check_device_name(config.device)  # resolved (and CUDA looked for) only when da3 runs: sfm needs no torch
    if config.vocab_tree is not None and not Path(config.vocab_tree).is_file():
        raise bad_input(config.vocab_tree, "vocabulary tree file not found")


# --------------------------------------------------------------------------------------------- experts
def find_da3_checkpoint(spec: str | None, variant: str | None = None) -> tuple[str | None, str]:
    """``(checkpoint file or folder, why)``: ``spec``, else ``$TWOXPLAT_DA3_CHECKPOINT``, else the geometry expert
    of the 2Xplat repository when its snapshot is in the local hub cache; ``(None, why)`` when none applies.

    An existing file or folder is used as is. A hub id (``owner/name`` or ``owner/name:FILENAME``) resolves in the
    local hub cache to the file the geometry expert loads (:func:`twoxplat.experts.checkpoints.resolve_hub`: the
    2Xplat-L ``.pt`` for ``HwasikJeong/2Xplat``, or the file of ``variant``). Anything else raises
    :class:`MissingWeightsError`; ``variant`` with a local path raises :class:`UsageError`.
    """
    from twoxplat.experts.checkpoints import cached_snapshot, is_hub_spec, resolve_hub
    from twoxplat.experts.hub import DEFAULT_REPO, GEOMETRY

    given = spec or os.environ.get(ENV_DA3_CHECKPOINT) or None
    if given is None:
        if cached_snapshot(DEFAULT_REPO) is None and variant is None:
            return None, f"no DA3 checkpoint given, in ${ENV_DA3_CHECKPOINT} or cached from {DEFAULT_REPO}"
        try:
            path, why = resolve_hub(DEFAULT_REPO, GEOMETRY, variant=variant)
        except MissingWeightsError as err:
            if variant is not None:
                raise
            return None, str(err)
        return str(path), f"found in the local hub cache: {why}"
    origin = "--checkpoint" if spec else f"${ENV_DA3_CHECKPOINT}"
    if is_hub_spec(given):
        path, why = resolve_hub(given, GEOMETRY, variant=variant)
        return str(path), f"{origin} {given}: {why}"
    if variant is not None:
        raise UsageError(f"--variant {variant}: chooses a file of a hub repository, not of the path {given}")
    if Path(given).expanduser().exists():
        return str(Path(given).expanduser()), f"{origin}"
    raise MissingWeightsError(f"{given}: DA3 checkpoint not found (pass an existing file, folder or hub id)")


def choose_expert(config: PosesConfig) -> tuple[str, str | None]:
    """``(expert, checkpoint file or folder)``; announces the choice and its reason in one line unless the
    expert was named and the checkpoint given as a path."""
    if config.expert == "sfm":
        return "sfm", None
    checkpoint, why = find_da3_checkpoint(config.checkpoint, config.variant)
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


def run_sfm(image_dir: Path, names: list[str], size: tuple[int, int], config: PosesConfig) -> BackendOutput:
    """The classical backend: pycolmap SfM of ``names``, largest model."""
    if config.triangulate or config.ba:
        console.log("sfm: points3D come from SfM tracks and are bundle-adjusted during mapping "
                    "(--triangulate / --ba add nothing)")
    options = SfMOptions(
        camera_mode="single" if config.camera_mode == "auto" else config.camera_mode,
        intrinsics=config.intrinsics, focal_prior=config.focal_prior, matcher=config.matcher,
        vocab_tree=config.vocab_tree, mapper=config.mapper, max_image_size=config.resolution, seed=config.seed,
        num_threads=config.threads, log_level=config.backend_log,
    )
    ignored = [f"--device {config.device}"] if config.device.startswith("cuda") else []
    if config.precision != "auto":
        ignored.append(f"--precision {config.precision}")
    console.log(f"sfm: {len(names)} images of {size[0]}x{size[1]}, {options.mapper} mapping, SIFT on the CPU"
                + (f" ({' and '.join(ignored)}: not used, pycolmap is a CPU build with its own precision)"
                   if ignored else ""))
    result = reconstruct(image_dir, names, options)  # each step reports its own progress and time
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


def available_memory(device: "torch.device") -> int | None:
    """Bytes still free for this process on ``device``: ``torch.cuda.mem_get_info`` on CUDA, ``MemAvailable``
    of ``/proc/meminfo`` on a Linux CPU; None when unknown (the memory guard is then skipped)."""
    if device.type == "cuda":
        import torch

        return int(torch.cuda.mem_get_info(device)[0])
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _gib(num_bytes: float) -> str:
    return f"{num_bytes / 2**30:.2f} GiB" if num_bytes >= 2**30 else f"{num_bytes / 2**20:.1f} MiB"


def precision_label(autocast_dtype: "torch.dtype | None") -> str:
    """``fp32`` or ``bf16 autocast``, for log lines."""
    return precision_name(autocast_dtype) + ("" if autocast_dtype is None else " autocast")


def check_da3_memory(preset: str, views: int, height: int, width: int, device: "torch.device",
                     with_head: bool, autocast_dtype: "torch.dtype | None" = None) -> dict:
    """Log the peak-memory estimate of one DA3 forward pass and refuse it when it cannot fit.

    The estimate is :func:`twoxplat.experts.da3.estimate_peak_memory` with fp32 weights and activations in
    ``autocast_dtype`` (None: fp32), plus :data:`twoxplat.runtime.RUNTIME_OVERHEAD_BYTES` for the process peak
    that ``/usr/bin/time`` shows. The weights and the runtime are already resident on the CPU, so there only the
    activations must fit into ``MemAvailable``; on CUDA the weights move too. Raises :class:`OutOfMemoryError`
    (exit 6) naming the estimate, the available memory and the remedies. Returns the numbers (bytes) for the
    sidecar.
    """
    import torch

    from twoxplat.experts.da3 import estimate_peak_memory, parameter_count
    from twoxplat.runtime import RUNTIME_OVERHEAD_BYTES

    act_dtype = autocast_dtype or torch.float32
    params = parameter_count(preset, with_head)
    weights = params * 4
    activations = (estimate_peak_memory(preset, views, height, width, act_dtype, with_head=with_head)
                   - params * act_dtype.itemsize)
    need = activations + (weights if device.type == "cuda" else 0)
    total = weights + activations + RUNTIME_OVERHEAD_BYTES
    available = available_memory(device)
    precision = precision_label(autocast_dtype)
    console.log(f"da3: estimated peak memory {_gib(total)} ({_gib(weights)} weights + {_gib(activations)} "
                f"activations + {_gib(RUNTIME_OVERHEAD_BYTES)} runtime, {precision}) for {views} views at "
                f"{width}x{height}; {_gib(available) if available is not None else 'unknown'} available on {device}")
    if available is not None and need > available:
        raise OutOfMemoryError(
            f"da3: {views} views at {width}x{height} need about {_gib(need)} more on {device} ({preset}, "
            f"{precision}; estimate {_gib(total)} in all) but only {_gib(available)} is available; "
            "use fewer views (--max-views) or a lower --resolution"
        )
    return {"estimate_bytes": total, "weights_bytes": weights, "available_bytes": available}


def _load_geometry(checkpoint: str, depth: bool):
    """``(DepthAnything3 on the CPU, preset name, upstream)``: pruned unless ``depth``; ``upstream`` is whether
    the file carries the DualDPT head (an upstream DA3 file) rather than being the pruned 2Xplat expert."""
    from twoxplat.experts.da3 import PRESETS, load_da3

    try:
        geometry, report = load_da3(checkpoint, prune=not depth)
    except BadInputError as err:
        missing = getattr(err, "report", None)
        missing = missing.missing if missing is not None else []
        if depth and missing and all(k.startswith(("head.", "cam_enc.")) for k in missing):
            raise UsageError(
                f"--depth: {checkpoint} has no DualDPT depth head (a pruned 2Xplat geometry expert: backbone + "
                "camera decoder only); drop --depth, or pass an upstream DA3 checkpoint (model.safetensors with "
                "model.head.*)"
            ) from None
        raise
    upstream = depth or any(k.startswith("head.") for k in report.ignored)
    preset = next(name for name, cfg in PRESETS.items() if cfg == geometry.cfg)
    return geometry, preset, upstream


def _da3_input(upstream: bool, resolution: int | None) -> tuple[str, int, str]:
    """``(resize mode for load_views, side, description)`` of the network input."""
    from twoxplat.experts.da3 import PATCH_SIZE

    if upstream:
        side = resolution or DA3_UPSTREAM_RESOLUTION
        return "upper-bound", side, f"upstream DA3: long side to {side}, sides to multiples of {PATCH_SIZE}"
    side = resolution or DA3_TWOXPLAT_RESOLUTION
    rounded = max(PATCH_SIZE, (side + PATCH_SIZE // 2) // PATCH_SIZE * PATCH_SIZE)
    if rounded != side:
        console.log(f"da3: --resolution {side} -> {rounded} (the network needs multiples of {PATCH_SIZE})")
    return "cover", rounded, f"2Xplat: resize to cover, centre crop to {rounded}x{rounded}"


def _centre_spread(centers: np.ndarray) -> float:
    """RMS distance ``[N, 3]`` camera centres have from their mean (a scale that a similarity multiplies)."""
    return float(np.sqrt(((centers - centers.mean(0)) ** 2).sum(-1).mean()))


def _predicted_cameras(pred: dict, plans: list, names: list[str], size: tuple[int, int],
                       config: PosesConfig) -> tuple["Cameras", str, str]:
    """``(cameras at the stored size, camera mode, how K was obtained)`` from one scene's DA3 outputs.

    w2c = inverse of the predicted c2w (OpenCV axes, DA3's world frame); K goes back through each view's
    preprocessing plan, then is replaced by ``config.intrinsics`` or averaged (``camera_mode="single"``).
    """
    import torch

    from twoxplat.cameras import Cameras, intrinsics_matrix, invert_se3

    n = len(names)
    w2c = invert_se3(pred["c2w"][0].double().cpu())
    K = torch.stack([plan.invert_K(k) for plan, k in zip(plans, pred["K"][0].double().cpu())])
    camera_mode = "per-image" if config.camera_mode == "auto" else config.camera_mode
    if config.intrinsics is not None:
        console.log("da3: --intrinsics replace the predicted intrinsics of every image (the poses are predicted "
                    "without them)")
        K = intrinsics_matrix(torch.tensor(config.intrinsics, dtype=torch.float64)).expand(n, 3, 3).clone()
        camera_mode = "single" if config.camera_mode == "auto" else config.camera_mode
        how = "given (replaced the predicted K after prediction)"
    elif camera_mode == "single":
        K = K.mean(dim=0).expand(n, 3, 3).clone()
        how = "predicted, averaged over the images (principal point at the network input's centre)"
    else:
        how = "predicted per image (principal point at the network input's centre)"
    cameras = Cameras(names=list(names), w2c=w2c, K=K, width=torch.full((n,), size[0]),
                      height=torch.full((n,), size[1]))
    return cameras, camera_mode, how


def _tracks_for(cameras: "Cameras", image_dir: Path, config: PosesConfig, timings: dict
                ) -> tuple[pycolmap.Reconstruction, float | None, float]:
    """Triangulate SIFT tracks for the predicted ``cameras`` and, with ``config.ba``, bundle-adjust them.

    Returns the reconstruction, its mean reprojection error (None without points) and the factor by which BA
    changed the scale of the camera centres (1 without BA), so that depth maps can follow the model.
    """
    from twoxplat.sfm import bundle_adjust, triangulate

    if config.ba and not config.triangulate:
        console.log("da3: --ba needs tracks: triangulating SIFT matches first")
    start = time.perf_counter()
    options = SfMOptions(matcher=config.matcher, vocab_tree=config.vocab_tree, seed=config.seed,
                         num_threads=config.threads, log_level=config.backend_log)
    rec = triangulate(cameras, image_dir, options)
    timings["triangulate"] = time.perf_counter() - start
    if rec.num_points3D() == 0:
        console.warn("da3: no SIFT match could be triangulated with the predicted cameras"
                     + ("; bundle adjustment skipped" if config.ba else ""))
        return rec, None, 1.0
    error = float(rec.compute_mean_reprojection_error())
    console.log(f"da3: triangulated {rec.num_points3D()} points, mean track length "
                f"{rec.compute_mean_track_length():.2f}, mean reprojection error {error:.3f} px")
    if not config.ba:
        return rec, error, 1.0
    start = time.perf_counter()
    before = _centre_spread(camera_centers(rec, cameras.names))
    # Intrinsics stay fixed: each image has its own camera here, and per-image focal lengths over a few views
    # trade off against depth (measured on exact cameras: focal +25%, rotations drifting by 5°).
    error = bundle_adjust(rec, refine_poses=True, log_level=config.backend_log)
    timings["bundle_adjust"] = time.perf_counter() - start
    console.log(f"da3: bundle adjustment (poses and points) -> mean reprojection error {error:.3f} px")
    after = _centre_spread(camera_centers(rec, cameras.names))
    return rec, error, after / before if before > 0 else 1.0


def _forward_with_progress(geometry, images: "torch.Tensor", description: str) -> dict:
    """``geometry(images)`` under ``inference_mode``, with a progress bar over its transformer blocks.

    All views go through one pass (their tokens attend to each other), so the blocks are the only natural unit of
    progress; forward hooks count them without touching the model. The camera decoder, or the DualDPT head when
    present (it runs last), counts as one more step.
    """
    import torch

    net = geometry.model
    counted = [*net.backbone.pretrained.blocks, net.head if net.head is not None else net.cam_dec]
    with console.module_progress(counted, description), torch.inference_mode():
        return geometry(images)


#: Fields of view outside this range (degrees) are not a camera anyone photographs with: a failed prediction.
PLAUSIBLE_FOV_DEG = (5.0, 170.0)


def _check_prediction(cameras) -> None:
    """Make a failed prediction visible: non-finite cameras are a :class:`ReconstructionError` (exit 8), fields of
    view outside :data:`PLAUSIBLE_FOV_DEG` a warning naming how many views and the worst one."""
    import torch

    finite = torch.isfinite(cameras.w2c).flatten(1).all(1) & torch.isfinite(cameras.K).flatten(1).all(1)
    if not bool(finite.all()):
        bad = [n for n, ok in zip(cameras.names, finite.tolist()) if not ok]
        raise ReconstructionError(f"da3 predicted non-finite cameras for {len(bad)} of {len(cameras)} images "
                                  f"(e.g. {bad[0]!r}); the checkpoint may not match its architecture")
    fov = torch.stack([2 * torch.atan(cameras.width / (2 * cameras.K[:, 0, 0])),
                       2 * torch.atan(cameras.height / (2 * cameras.K[:, 1, 1]))], 1).rad2deg()
    lo, hi = PLAUSIBLE_FOV_DEG
    odd = ((fov < lo) | (fov > hi)).any(1)
    if bool(odd.any()):
        i = int((fov - fov.clamp(lo, hi)).abs().amax(1).argmax())
        console.warn(f"da3: implausible field of view for {int(odd.sum())} of {len(cameras)} images (e.g. "
                     f"{cameras.names[i]!r}: {fov[i, 0]:.3g}° x {fov[i, 1]:.3g}°, focal "
                     f"{float(cameras.K[i, 0, 0]):.4g} px); the prediction has probably failed")


def run_da3(
    image_dir: Path, names: list[str], size: tuple[int, int], config: PosesConfig, checkpoint: str
) -> BackendOutput:
    """The learned backend: the DA3 geometry expert predicts every camera in one forward pass.

    Steps: load the checkpoint (pruned unless ``config.depth``), preprocess (module docstring), check the memory
    estimate (:func:`check_da3_memory`), predict c2w and pixel intrinsics at the network size and map them to
    the stored ``size`` (:func:`_predicted_cameras`). The reconstruction is
    :func:`twoxplat.io.colmap.build_reconstruction` of those cameras (no points), or with ``triangulate``/``ba``
    :func:`twoxplat.sfm.triangulate` (SIFT tracks) and then :func:`twoxplat.sfm.bundle_adjust` (poses and points;
    the intrinsics stay as predicted or given). The world frame is DA3's (its reference view); :func:`main`
    re-anchors it.
    """
    import torch.nn.functional as F

    from twoxplat.experts.checkpoints import resolve_checkpoint, weights_record
    from twoxplat.experts.da3 import estimate_flops
    from twoxplat.io.colmap import build_reconstruction
    from twoxplat.io.images import load_views
    from twoxplat.runtime import resolve_device, resolve_precision, timed_forward

    device = resolve_device(config.device)
    timings: dict[str, float] = {}
    start = time.perf_counter()
    geometry, preset, upstream = _load_geometry(checkpoint, config.depth)
    weights = weights_record(resolve_checkpoint(checkpoint, expert="geometry"), geometry, "da3")
    geometry.ref_view_strategy = "saddle_balanced" if upstream else "middle"
    geometry.autocast_dtype = resolve_precision(config.precision, device)
    timings["load"] = time.perf_counter() - start

    start = time.perf_counter()
    resize, side, preprocessing = _da3_input(upstream, config.resolution)
    views = load_views(image_dir, names, side, resize=resize)
    timings["preprocess"] = time.perf_counter() - start
    H, W = views.images.shape[-2:]
    kind = "upstream DA3 file" if upstream else "2Xplat geometry expert (pruned)"
    console.log(f"da3: {preset} ({kind}), {len(names)} images of {size[0]}x{size[1]} -> {W}x{H} ({preprocessing})")
    memory = check_da3_memory(preset, len(names), H, W, device, with_head=config.depth,
                              autocast_dtype=geometry.autocast_dtype)

    start = time.perf_counter()
    geometry.to(device)
    flops = estimate_flops(preset, len(names), H, W, with_head=config.depth,
                           ref_view_strategy=geometry.ref_view_strategy)
    with timed_forward(f"da3 {preset}", flops, device, geometry.autocast_dtype):
        pred = _forward_with_progress(geometry, views.images[None].to(device),
                                      f"da3: forward pass on {device}, {precision_label(geometry.autocast_dtype)}")
    timings["forward"] = time.perf_counter() - start
    cameras, camera_mode, intrinsics = _predicted_cameras(pred, views.plans, names, size, config)
    _check_prediction(cameras)

    error, points, depth_scale = None, "none", 1.0
    if config.triangulate or config.ba:
        rec, error, depth_scale = _tracks_for(cameras, image_dir, config, timings)
        points = "SIFT tracks triangulated with the predicted cameras" + (", bundle-adjusted" if config.ba else "")
    else:
        rec = build_reconstruction(cameras, camera_mode=camera_mode)
    depth = None
    if config.depth:  # z-depth at the stored size, in the units of ``rec``
        maps = F.interpolate(pred["depth"][0, :, None].float().cpu(), size=(size[1], size[0]), mode="bilinear",
                             align_corners=False)[:, 0] * depth_scale
        depth = {name: maps[i].numpy() for i, name in enumerate(names)}

    ref_view = pred["ref_view"]
    stats = {
        "preset": preset, "checkpoint_kind": kind, "preprocessing": preprocessing, "network_size": [W, H],
        "device": str(device), "precision": precision_name(geometry.autocast_dtype),
        "network_reference_view": None if ref_view is None else names[int(ref_view[0])],
        "network_reference_strategy": geometry.ref_view_strategy, "camera_mode": camera_mode,
        "weights": weights, "intrinsics": intrinsics, "points3D": points, "mean_reprojection_error_px": error,
        "memory": memory, "flops": flops,
        "timings": timings,
    }
    return BackendOutput(rec, list(names), stats, unit_scale=True, depth=depth)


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

    Returns a summary dict: ``model`` (folder), ``expert``, ``images`` (used), ``registered``, ``unregistered``
    (names), ``mean_reprojection_error_px``, ``precision`` (da3: ``fp32`` or ``bf16``; sfm: None), ``points3D``,
    ``reference_view``, ``frame``, ``depth`` (the depth folder or None), ``timings`` (s). Raises BadInputError (unusable image folder or checkpoint), UsageError,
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
    if config.intrinsics is not None:
        _check_intrinsics(config.intrinsics, size)
    expert, checkpoint = choose_expert(config)
    if config.depth and expert == "sfm":
        raise UsageError("--depth needs the DA3 expert with its depth head (--expert da3 --checkpoint with an "
                         "upstream DA3 file); classical SfM gives no depth maps")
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
    with atomic_path(model_dir, overwrite=config.overwrite, is_dir=True, owned=model_file, by=MODEL) as tmp:
        if config.text:
            rec.write_text(str(tmp))
        else:
            rec.write_binary(str(tmp))
    if out.depth is not None:
        _write_depth(depth_dir, out.depth, scale, config.overwrite)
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
