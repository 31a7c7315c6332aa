"""The DA3 geometry expert's adapter: one forward pass predicts every camera of the ``poses`` stage.

How it feeds images (one preprocessing module, :mod:`twoxplat.io.images`): a checkpoint that carries the DualDPT
head (``head.*``) is an upstream DA3 file and gets the upstream API's upper-bound resize (long side
``resolution``, default 504, each side to a multiple of 14, aspect kept, nothing cropped); a pruned checkpoint
(the 2Xplat geometry expert: backbone + camera decoder) gets the paper's resize-to-cover and centre crop to a
``resolution``² square (default 224). Either way the predicted intrinsics go back to the stored image through
``ResizeCrop.invert_K``, so the crop offset shifts cx, cy. The network runs pruned unless depth is asked for, with
``precision`` (``auto``: bf16 autocast on CUDA as the official code, fp32 elsewhere; ``bf16`` also on the CPU);
its reference view follows the checkpoint's training convention (``middle`` for 2Xplat, ``saddle_balanced``
upstream), and the stage then re-anchors to its ``ref_view``.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pycolmap

from twoxplat import console
from twoxplat.errors import BadInputError, MissingWeightsError, ReconstructionError, UsageError
from twoxplat.experts.base import GeometryResult
from twoxplat.experts.geometry.sfm.reconstruct import SfMOptions, registered_centers
from twoxplat.runtime import available_memory, format_bytes, guard_memory, precision_label, precision_name

if TYPE_CHECKING:
    import torch

    from twoxplat.cameras import Cameras

#: Environment variable naming the DA3 checkpoint used when ``--checkpoint`` is not given.
ENV_DA3_CHECKPOINT = "TWOXPLAT_DA3_CHECKPOINT"
#: Network input side when ``resolution`` is not given (REFERENCE.md §3.3, §3.4).
DA3_UPSTREAM_RESOLUTION = 504  # upstream DA3 files: the API's upper-bound resize of the long side
DA3_TWOXPLAT_RESOLUTION = 224  # the 2Xplat geometry expert: the training square (cover + centre crop)


@dataclass(frozen=True)
class DA3Options:
    """What the da3 expert reads of the ``poses`` options; the stage fills each field from its option of the same
    name (:class:`twoxplat.pipeline.poses.PosesConfig`, where each is documented)."""

    camera_mode: str = "auto"
    intrinsics: tuple[float, float, float, float] | None = None
    resolution: int | None = None  #: network input side; None: DA3_UPSTREAM_RESOLUTION / DA3_TWOXPLAT_RESOLUTION
    triangulate: bool = False
    ba: bool = False
    depth: bool = False
    precision: str = "auto"
    matcher: str = "auto"  # matcher, vocab_tree, threads, backend_log: the SIFT tracks of triangulate / ba
    vocab_tree: Path | None = None
    masks: str | None = None  #: not seen by the network; the SIFT features of triangulate / ba avoid masked pixels
    threads: int = 1
    backend_log: str = "warning"
    seed: int = 0
    device: str = "auto"


def find_checkpoint(spec: str | None, variant: str | None = None) -> tuple[str | None, str]:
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


def check_da3_memory(preset: str, views: int, height: int, width: int, device: "torch.device",
                     with_head: bool, autocast_dtype: "torch.dtype | None" = None) -> dict:
    """Log the peak-memory estimate of one DA3 forward pass and refuse it when it cannot fit.

    The estimate is :func:`twoxplat.experts.geometry.da3.cost.estimate_peak_memory` with fp32 weights and activations in
    ``autocast_dtype`` (None: fp32), plus :data:`twoxplat.runtime.RUNTIME_OVERHEAD_BYTES` for the process peak
    that ``/usr/bin/time`` shows. The weights and the runtime are already resident on the CPU, so there only the
    activations must fit into ``MemAvailable``; on CUDA the weights move too. Raises :class:`OutOfMemoryError`
    (exit 6) naming the estimate, the available memory and the remedies. Returns the numbers (bytes) for the
    sidecar.
    """
    import torch

    from twoxplat.experts.geometry.da3.cost import estimate_peak_memory, parameter_count
    from twoxplat.runtime import RUNTIME_OVERHEAD_BYTES

    act_dtype = autocast_dtype or torch.float32
    params = parameter_count(preset, with_head)
    weights = params * 4
    activations = (estimate_peak_memory(preset, views, height, width, act_dtype, with_head=with_head)
                   - params * act_dtype.itemsize)
    need = activations + (weights if device.type == "cuda" else 0)
    total = weights + activations + RUNTIME_OVERHEAD_BYTES
    precision = precision_label(autocast_dtype)
    available = available_memory(device)
    guard_memory(
        f"da3: {views} views at {width}x{height}", total, f"{format_bytes(weights)} weights + "
        f"{format_bytes(activations)} activations + {format_bytes(RUNTIME_OVERHEAD_BYTES)} runtime, {precision}",
        need, available, device, f"{preset}, {precision}; estimate {format_bytes(total)} in all",
        "use fewer views (--max-views) or a lower --resolution")
    return {"estimate_bytes": total, "weights_bytes": weights, "available_bytes": available}


def _load_geometry(checkpoint: str, depth: bool):
    """``(DepthAnything3 on the CPU, preset name, upstream)``: pruned unless ``depth``; ``upstream`` is whether
    the file carries the DualDPT head (an upstream DA3 file) rather than being the pruned 2Xplat expert."""
    from twoxplat.experts.geometry.da3.load import load_da3
    from twoxplat.experts.geometry.da3.model import PRESETS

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
    from twoxplat.experts.geometry.da3.model import PATCH_SIZE

    if upstream:
        side = resolution or DA3_UPSTREAM_RESOLUTION
        return "upper-bound", side, f"upstream DA3: long side to {side}, sides to multiples of {PATCH_SIZE}"
    side = resolution or DA3_TWOXPLAT_RESOLUTION
    rounded = max(PATCH_SIZE, (side + PATCH_SIZE // 2) // PATCH_SIZE * PATCH_SIZE)
    if rounded != side:
        console.log(f"da3: --resolution {side} -> {rounded} (the network needs multiples of {PATCH_SIZE})")
    return "cover", rounded, f"2Xplat: resize to cover, centre crop to {rounded}x{rounded}"


def _center_spread(centers: np.ndarray) -> float:
    """RMS distance ``[N, 3]`` camera centres have from their mean (a scale that a similarity multiplies)."""
    return float(np.sqrt(((centers - centers.mean(0)) ** 2).sum(-1).mean()))


def _predicted_cameras(pred: dict, plans: list, names: list[str], size: tuple[int, int],
                       config: DA3Options) -> tuple["Cameras", str, str]:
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


def _tracks_for(cameras: "Cameras", image_dir: Path, config: DA3Options, timings: dict
                ) -> tuple[pycolmap.Reconstruction, float | None, float]:
    """Triangulate SIFT tracks for the predicted ``cameras`` and, with ``config.ba``, bundle-adjust them.

    Returns the reconstruction, its mean reprojection error (None without points) and the factor by which BA
    changed the scale of the camera centres (1 without BA), so that depth maps can follow the model.
    """
    from twoxplat.experts.geometry.sfm.reconstruct import bundle_adjust, triangulate

    if config.ba and not config.triangulate:
        console.log("da3: --ba needs tracks: triangulating SIFT matches first")
    start = time.perf_counter()
    options = SfMOptions(matcher=config.matcher, vocab_tree=config.vocab_tree, mask_path=config.masks,
                         seed=config.seed, num_threads=config.threads, log_level=config.backend_log)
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
    before = _center_spread(registered_centers(rec, cameras.names))
    # Intrinsics stay fixed: each image has its own camera here, and per-image focal lengths over a few views
    # trade off against depth (measured on exact cameras: focal +25%, rotations drifting by 5°).
    error = bundle_adjust(rec, refine_poses=True, log_level=config.backend_log)
    timings["bundle_adjust"] = time.perf_counter() - start
    console.log(f"da3: bundle adjustment (poses and points) -> mean reprojection error {error:.3f} px")
    after = _center_spread(registered_centers(rec, cameras.names))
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


def run(
    image_dir: Path, names: list[str], size: tuple[int, int], config: DA3Options, checkpoint: str
) -> GeometryResult:
    """The learned backend: the DA3 geometry expert predicts every camera in one forward pass.

    Steps: load the checkpoint (pruned unless ``config.depth``), preprocess (module docstring), check the memory
    estimate (:func:`check_da3_memory`), predict c2w and pixel intrinsics at the network size and map them to
    the stored ``size`` (:func:`_predicted_cameras`). The reconstruction is
    :func:`twoxplat.io.colmap.build_reconstruction` of those cameras (no points), or with ``triangulate``/``ba``
    :func:`twoxplat.experts.geometry.sfm.reconstruct.triangulate` (SIFT tracks) and then :func:`twoxplat.experts.geometry.sfm.reconstruct.bundle_adjust` (poses and points;
    the intrinsics stay as predicted or given). The world frame is DA3's (its reference view); :func:`main`
    re-anchors it.
    """
    import torch.nn.functional as F

    from twoxplat.experts.checkpoints import resolve_checkpoint, weights_record
    from twoxplat.experts.geometry.da3.cost import estimate_flops
    from twoxplat.io.colmap import build_reconstruction
    from twoxplat.io.preprocess import load_views
    from twoxplat.runtime import resolve_device, resolve_precision, timed_forward

    device = resolve_device(config.device)
    if config.masks is not None:
        console.warn(f"--masks {config.masks}: the da3 network predicts the cameras from the whole images (masks "
                     "only keep the SIFT features of --triangulate / --ba out of masked pixels); use --expert sfm "
                     "for masked poses")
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
    return GeometryResult(rec, list(names), stats, unit_scale=True, depth=depth)


