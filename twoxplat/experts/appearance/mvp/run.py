"""The MVP appearance expert's adapter: pixel-aligned Gaussians from one forward pass, for the ``splat`` stage.

The context views get the shared resize-to-cover + centre square crop (:func:`twoxplat.io.preprocess.load_views`,
S×S with S = ``--resolution``, :data:`DEFAULT_RESOLUTION` for the published checkpoints), the cameras are
normalised to the 2Xplat average frame before the network and the Gaussians mapped back by the exact inverse
similarity (:func:`predict_world_gaussians`), so the .ply overlays the input COLMAP model. Gaussians exist only for
the cropped part of each image. MVP needs a view count divisible by its group size: the last view is repeated to
fill its group and the repeats' Gaussians are discarded, so N = V·S² before pruning.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from torch import Tensor

from twoxplat import console
from twoxplat.cameras import Cameras, intrinsics_vector, scene_normalization
from twoxplat.errors import UsageError
from twoxplat.experts.appearance.mvp.load import WEIGHTS_HINT
from twoxplat.experts.appearance.mvp.model import MVP
from twoxplat.experts.base import AppearanceResult, check_gaussian_count
from twoxplat.experts.checkpoints import is_hub_spec, resolve_checkpoint, resolve_hub, weights_record
from twoxplat.experts.hub import APPEARANCE
from twoxplat.gaussians import Gaussians, transform_gaussians
from twoxplat.io.preprocess import load_views
from twoxplat.runtime import (
    available_memory, format_bytes, guard_memory, precision_label, precision_name, resolve_device, resolve_precision,
    timed_forward,
)


#: Where the MVP / 2Xplat weights are published (looked up in the local hub cache only).
DEFAULT_MVP_CHECKPOINT = "HwasikJeong/2Xplat"
#: The MVP weight files of the published repos, in order of preference, when ``--checkpoint`` names a local folder
#: holding several checkpoints (a hub id goes by the table in :mod:`twoxplat.experts.hub`, in the same order).
MVP_FILES = ("2xplat_large_dl3dv_lr.pt", "2xplat_dl3dv_lr.pt", "mvp_dl3dv_lr.pt", "mvp.pt")
#: Default ``--resolution``: the square crop side of the published 224² MVP checkpoints.
DEFAULT_RESOLUTION = 224
#: DPT-head chunk sizes (views at a time) tried, in order, when a whole forward pass does not fit in memory.
DPT_CHUNKS = (None, 8, 4, 2, 1)


def find_checkpoint(source: str, variant: str | None = None) -> tuple[Path, str]:
    """``(weight file, why)`` for ``--checkpoint``: a file as is; in a local folder the first of :data:`MVP_FILES`
    present, else what :func:`resolve_checkpoint` picks; a hub id (``owner/name[:FILENAME]``) in the local cache
    via :func:`twoxplat.experts.checkpoints.resolve_hub` (2Xplat-L first for HwasikJeong/2Xplat). Raises
    MissingWeightsError; UsageError for ``variant`` (the published file of that variant) with a local path."""
    path = Path(source).expanduser()
    if is_hub_spec(source):
        return resolve_hub(str(source), APPEARANCE, hint=WEIGHTS_HINT, variant=variant)
    if variant is not None:
        raise UsageError(f"--variant {variant}: chooses a file of a hub repository, not of the path {source}")
    if path.is_file():
        return path, "the file given"
    for name in MVP_FILES if path.is_dir() else ():
        if (path / name).is_file():
            return path / name, f"the first present of {', '.join(MVP_FILES)} in the folder"
    return resolve_checkpoint(source, hint=WEIGHTS_HINT)[0], "the folder's weight file"


@torch.no_grad()
def predict_world_gaussians(
    model: MVP,
    images: Tensor,
    c2w: Tensor,
    fxfycxcy: Tensor,
    scene_scale: float = 1.0,
    dpt_chunk: int | None = None,
    autocast_dtype: torch.dtype | None = None,
) -> Gaussians:
    """Run MVP on one scene given in world coordinates and return its Gaussians in that world frame.

    The cameras are normalised with the 2Xplat average-frame normalisation (REFERENCE §2.6, computed in float64),
    MVP runs in that frame, and the Gaussians are mapped back with :func:`twoxplat.gaussians.transform_gaussians`.

    Args:
        images: ``[V, 3, H, W]`` RGB in ``[0, 1]``.
        c2w: ``[V, 4, 4]`` world camera-to-world, OpenCV axes.
        fxfycxcy: ``[V, 4]`` intrinsics in pixels of the ``H × W`` images.
        dpt_chunk, autocast_dtype: see :meth:`MVP.forward`.
    Returns:
        ``V·H·W`` float32 Gaussians in (view, row, col) order, on the model's device.
    """
    device = next(model.parameters()).device
    norm = scene_normalization(c2w.double().cpu(), scene_scale)
    c2w_norm = norm.apply(c2w.double().cpu()).float().to(device)
    out = model(
        images[None].float().to(device), c2w_norm[None], fxfycxcy[None].float().to(device),
        dpt_chunk=dpt_chunk, autocast_dtype=autocast_dtype,
    )
    frame = norm.frame.float().to(device)
    gaussians = transform_gaussians(out.gaussians.to_gaussians(0), frame[:3, :3], frame[:3, 3], float(1 / norm.scale))
    return replace(gaussians, metadata={**gaussians.metadata, "producer": "mvp", "views": int(images.shape[0])})


def group_padding(views: int, group_size: int) -> int:
    """How many copies of the last view fill its MVP group (``views + pad`` divisible by ``group_size``)."""
    return -views % group_size


def check_mvp_memory(mvp_config, views: int, size: int, device: "torch.device",
                     autocast: torch.dtype | None = None) -> dict:
    """Log the peak-memory estimate of one MVP forward pass and pick the DPT-head chunking that fits.

    :func:`twoxplat.experts.appearance.mvp.cost.estimate_peak_memory` with fp32 activations, or bf16 ones under ``autocast``
    (:func:`twoxplat.runtime.resolve_precision`), which also caches a bf16 copy of the weights (half their fp32
    size; measured on the CPU: peak RSS 2.35 GiB under autocast vs 2.02 GiB fp32 for 6 views at 224²). The
    weights are already loaded on the CPU, so there only the activations must fit into the available memory; on
    CUDA the weights move too. The whole pass is tried first, then the head on fewer views at a time
    (:data:`DPT_CHUNKS`). Raises :class:`OutOfMemoryError` (exit 6) when even one view at a time does not fit.
    Returns ``dpt_chunk`` (None: no chunking) and the numbers (bytes) for the metadata.
    """
    from twoxplat.experts.appearance.mvp.cost import count_parameters, estimate_peak_memory

    bf16 = autocast is not None
    weights = count_parameters(mvp_config) * 4
    available = available_memory(device)
    precision = precision_label(autocast)
    for chunk in DPT_CHUNKS:
        if chunk is not None and chunk >= views:
            continue
        estimate = estimate_peak_memory(mvp_config, views, size, size, dtype_bytes=2 if bf16 else 4, dpt_chunk=chunk)
        estimate += weights // 2 if bf16 else 0
        need = estimate if device.type == "cuda" else estimate - weights
        if available is None or need <= available:
            break
    chunked = f", DPT head {chunk} view(s) at a time" if chunk else ""
    guard_memory(f"mvp: {views} views at {size}x{size}", estimate, f"{format_bytes(weights)} weights, {precision}{chunked}",
                 need, available, device, f"{precision}, even with the DPT head one view at a time",
                 "use fewer --views or a lower --resolution")
    return {"dpt_chunk": chunk, "estimate_bytes": estimate, "weights_bytes": weights, "available_bytes": available}


@dataclass(frozen=True)
class MVPOptions:
    """What the mvp expert reads of the ``splat`` options; the stage fills each field from its option of the same
    name (:class:`twoxplat.pipeline.splat.SplatConfig`, where each is documented)."""

    vdo: bool = True
    precision: str = "auto"
    max_gaussians: int = 5_000_000
    device: str = "auto"


def run(images: Path, cams: Cameras, points, config: MVPOptions, checkpoint: str, size: int) -> AppearanceResult:
    """MVP Gaussians of the context views ``cams`` (world frame) from ``size``² crops, their stats and the seconds of
    each step (``points``: unused)."""
    from twoxplat.experts.appearance.mvp.cost import estimate_flops
    from twoxplat.experts.appearance.mvp.load import load_mvp

    timings: dict[str, float] = {}
    start = time.perf_counter()

    views = len(cams)
    check_gaussian_count(views * size * size, config.max_gaussians, f"{views} views at {size}x{size} px would give")
    device = resolve_device(config.device)
    model = load_mvp(checkpoint, device="cpu")
    weights = weights_record(resolve_checkpoint(checkpoint, expert="appearance"), model, "mvp")
    mvp_config = model.config
    try:
        mvp_config.check_resolution(size, size)
    except ValueError as err:
        raise UsageError(f"--resolution {size}: {err}") from None
    pad = group_padding(views, mvp_config.group_size)
    if pad:
        console.log(f"mvp: {views} views is not a multiple of the group size {mvp_config.group_size}; view "
                    f"{cams.names[-1]!r} is repeated {pad}x to fill its group and the copies' Gaussians are dropped")
    autocast = resolve_precision(config.precision, device)
    memory = check_mvp_memory(mvp_config, views + pad, size, device, autocast)
    model = model.to(device)
    timings["load_model"] = time.perf_counter() - start

    start = time.perf_counter()
    loaded = load_views(images, cams, size, square_crop=True)
    order = list(range(views)) + [views - 1] * pad
    c2w = cams.c2w[order]
    fxfycxcy = intrinsics_vector(loaded.K[order])
    timings["load_images"] = time.perf_counter() - start
    console.log(f"{views} context views, {size}x{size} centre crops (mvp expert, {device})")

    start = time.perf_counter()
    blocks = [*model.stage1, *model.stage2, *model.stage3]
    chunks = math.ceil(len(order) / (memory["dpt_chunk"] or len(order)))  # the DPT head runs once per view chunk
    flops = estimate_flops(mvp_config, len(order), size, size)
    network = f"mvp {'/'.join(map(str, mvp_config.dims))}/p{mvp_config.patch_size}"  # rates are kept per size
    with timed_forward(network, flops, device, autocast), console.module_progress(
            [*blocks, model.dpt_head], f"mvp: forward pass on {device}, {precision_label(autocast)}",
            total=len(blocks) + chunks):
        gaussians = predict_world_gaussians(model, loaded.images[order], c2w, fxfycxcy,
                                            dpt_chunk=memory["dpt_chunk"], autocast_dtype=autocast)
    gaussians = gaussians.subset(torch.arange(views * size * size, device=gaussians.means.device)).to("cpu")
    if not config.vdo:
        gaussians = replace(gaussians, opacity_sh=None)
    timings["mvp"] = time.perf_counter() - start
    stats = {
        "checkpoint": checkpoint, "patch_size": mvp_config.patch_size, "group_size": mvp_config.group_size,
        "repeated_last_view": pad, "precision": precision_name(autocast), "device": str(device),
        "dpt_chunk": memory.pop("dpt_chunk"), "memory": memory, "flops": flops, "resolution": [size, size],
        "crop": "resize to cover + centre square crop", "weights": weights,
    }
    return AppearanceResult(gaussians, stats, timings)
