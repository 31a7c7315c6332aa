"""Splat stage: images + COLMAP model -> pixel-aligned 3D Gaussians in the model's world frame (INRIA .ply).

Two appearance experts: ``mvp`` (the learned MVP network, needs a checkpoint) and ``classical`` (plane-sweep MVS +
a short optimisation, no weights; :mod:`twoxplat.experts.classical`). ``auto`` picks mvp when a checkpoint is
found and classical otherwise, and says which in one line.

MVP path: the context views get the shared resize-to-cover + centre square crop (:func:`load_views`, S×S with
S = ``--resolution``, 224 for the published checkpoints), the cameras are normalised to the 2Xplat average frame
before the network and the Gaussians mapped back by the exact inverse similarity
(:func:`twoxplat.experts.mvp.predict_world_gaussians`), so the .ply overlays the input COLMAP model. Gaussians exist
only for the cropped part of each image. MVP needs a view count divisible by its group size: the last view is
repeated to fill its group and the repeats' Gaussians are discarded, so N = V·S² before pruning.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from twoxplat import console
from twoxplat.cameras import Cameras, camera_centers, intrinsics_vector
from twoxplat.errors import MissingWeightsError, OutOfMemoryError, ReconstructionError, UsageError, bad_input
from twoxplat.experts.checkpoints import is_hub_spec, resolve_checkpoint, resolve_hub, weights_record
from twoxplat.gaussians import Gaussians
from twoxplat.io.atomic import check_writable
from twoxplat.io.colmap import read_model
from twoxplat.io.images import list_images, load_views
from twoxplat.io.ply import write_ply
from twoxplat.pipeline.poses import _gib, available_memory, precision_label
from twoxplat.runtime import precision_name, resolve_device, resolve_precision, timed_forward

EXPERTS = ("auto", "mvp", "classical")
#: Where the MVP / 2Xplat weights are published (looked up in the local hub cache only).
DEFAULT_MVP_CHECKPOINT = "HwasikJeong/2Xplat"
#: The MVP weight files of the published repos, in order of preference, when ``--checkpoint`` names a local folder
#: holding several checkpoints (a hub id goes by the table in :mod:`twoxplat.experts.hub`, in the same order).
MVP_FILES = ("2xplat_large_dl3dv_lr.pt", "2xplat_dl3dv_lr.pt", "mvp_dl3dv_lr.pt", "mvp.pt")
#: Default ``--resolution``: the square crop side of the published 224² MVP checkpoints; the classical long side.
MVP_RESOLUTION, CLASSICAL_RESOLUTION = 224, 256
#: DPT-head chunk sizes (views at a time) tried, in order, when a whole forward pass does not fit in memory.
DPT_CHUNKS = (None, 8, 4, 2, 1)
#: The smallest ``--resolution``: one 4·patch tile of the small MVP configurations; 8 px a side of MVS grid at
#: the classical expert's default ``--mvs-scale``.
MIN_RESOLUTION = 16
#: The smallest side of the classical expert's MVS grid (``--mvs-scale`` × the working size) that it can match on.
MIN_MVS_PX = 4
#: Stats that differ between identical runs (timings, free memory): in the returned summary, not in the .ply.
RUNTIME_STATS = ("seconds", "mvs_seconds", "init_seconds", "memory")


@dataclass
class SplatConfig:
    expert: str = "auto"  #: auto | mvp | classical
    checkpoint: str | None = None  #: MVP checkpoint path or hub id (default: DEFAULT_MVP_CHECKPOINT if cached)
    variant: str | None = None  #: mvp: which published file of a hub repository (large | giant | mvp-224 ...)
    views: str = "all"  #: "all", a count (farthest-point sampling over camera centres) or comma-separated names
    #: mvp: side S of the square network input (multiple of 4·patch); classical: long side of the working images
    #: (never upsampled). None: MVP_RESOLUTION / CLASSICAL_RESOLUTION; at least MIN_RESOLUTION.
    resolution: int | None = None
    prune_opacity: float = 0.005  #: drop Gaussians with a lower opacity before writing, in [0, 1) (0 keeps all)
    vdo: bool = True  #: mvp: keep the view-dependent opacity SH in the .ply (else only the static logit C0·a0)
    max_gaussians: int = 5_000_000  #: refuse to predict / write more Gaussians than this (before pruning), >= 1
    optimise: bool = True  #: classical: run the photometric optimisation
    #: classical: optimisation steps, >= 0 (0: none). None: the expert's fixed schedule,
    #: :data:`twoxplat.optimise.CLASSICAL_STEPS`; the same seed then gives the same .ply bytes.
    iterations: int | None = None
    budget_s: float | None = None  #: classical: optional wall-clock cap of the optimisation, seconds (> 0)
    mvs_scale: float = 0.5  #: classical: MVS resolution relative to the working resolution, in (0, 1]
    precision: str = "auto"  #: mvp: auto | fp32 | bf16 (:func:`twoxplat.runtime.resolve_precision`); classical: unused
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)  #: classical: colour behind the Gaussians when fitting
    seed: int = 0
    device: str = "auto"
    overwrite: bool = False


# ------------------------------------------------------------------------------------------- context views
def farthest_point_sampling(points: torch.Tensor, count: int) -> list[int]:
    """``count`` indices of ``points`` ``[N, 3]``: start at the point nearest the centroid, then repeatedly take the
    point farthest from those chosen (ties -> lowest index). Returned in ascending order."""
    n = len(points)
    if count >= n:
        return list(range(n))
    points = points.double()
    first = int(torch.argmin((points - points.mean(0)).norm(dim=-1)))
    chosen = [first]
    dist = (points - points[first]).norm(dim=-1)
    while len(chosen) < count:
        nxt = int(torch.argmax(dist))
        chosen.append(nxt)
        dist = torch.minimum(dist, (points - points[nxt]).norm(dim=-1))
    return sorted(chosen)


def view_count(spec: str) -> int | None:
    """The N of ``--views N`` (None for ``all`` or names); a :class:`UsageError` below 2, which both experts need
    (MVS matches pairs; MVP attends across views)."""
    spec = spec.strip()
    if not re.fullmatch(r"[+-]?\d+", spec):
        return None
    if int(spec) < 2:
        raise UsageError(f"--views {spec}: need at least 2 context views")
    return int(spec)


def select_context_views(cameras: Cameras, spec: str, poses: Path) -> list[str]:
    """Names of the context views for ``--views``: ``all``, a count N (farthest-point sampling over camera
    centres), or a comma-separated list of image names (each must be in the model)."""
    spec = spec.strip()
    if spec == "all":
        return list(cameras.names)
    count = view_count(spec)
    if count is not None:
        if count > len(cameras):
            raise UsageError(f"--views {spec}: the model has only {len(cameras)} registered images")
        return [cameras.names[i] for i in farthest_point_sampling(camera_centers(cameras.w2c), count)]
    names = [n.strip() for n in spec.split(",") if n.strip()]
    missing = [n for n in names if n not in cameras.names]
    if missing:
        raise bad_input(poses, f"--views names {missing[0]!r} but the model has no registered image of that name"
                        + (f" ({len(missing)} names not found)" if len(missing) > 1 else ""))
    if len(set(names)) < 2:
        raise UsageError(f"--views {spec}: need at least 2 distinct context views")
    return list(dict.fromkeys(names))


def check_images_match(images: Path, cameras: Cameras, context: list[str], poses: Path) -> None:
    """Every context view must exist in the image folder under its COLMAP name."""
    available = set(list_images(images))
    missing = [n for n in context if n not in available]
    if not missing:
        extra = len(available - set(cameras.names))
        if extra:
            console.log(f"{images}: {extra} image(s) are not in the COLMAP model and are ignored")
        return
    if len(missing) == len(context) and not available & set(cameras.names):
        raise bad_input(images, f"no image here matches the names in {poses} (e.g. {context[0]!r}); the images "
                        "must be named exactly as in the model's images.txt/.bin")
    raise bad_input(images, f"image {missing[0]!r} of the COLMAP model is missing from this folder"
                    + (f" ({len(missing)} context views missing)" if len(missing) > 1 else ""))


# ------------------------------------------------------------------------------------------------- experts
def resolve_expert(config: SplatConfig) -> tuple[str, str | None]:
    """(expert, checkpoint path or None). ``auto`` -> mvp when a checkpoint resolves locally, else classical.
    The choice is announced with its reason unless the expert was named and the checkpoint given as a path."""
    if config.expert not in EXPERTS:
        raise UsageError(f"--expert {config.expert}: expected one of {', '.join(EXPERTS)}")
    if config.expert == "classical":
        return "classical", None
    source = config.checkpoint or DEFAULT_MVP_CHECKPOINT
    try:
        checkpoint, why = find_mvp_checkpoint(source, config.variant)
    except MissingWeightsError as exc:
        if config.expert == "mvp" or config.checkpoint is not None or config.variant is not None:
            raise
        console.log(f"appearance expert: classical (no MVP checkpoint found: {exc})")
        return "classical", None
    if config.expert == "auto" or not Path(source).expanduser().exists():
        console.log(f"appearance expert: mvp ({checkpoint}; {why})")
    return "mvp", str(checkpoint)


def find_mvp_checkpoint(source: str, variant: str | None = None) -> tuple[Path, str]:
    """``(weight file, why)`` for ``--checkpoint``: a file as is; in a local folder the first of :data:`MVP_FILES`
    present, else what :func:`resolve_checkpoint` picks; a hub id (``owner/name[:FILENAME]``) in the local cache
    via :func:`twoxplat.experts.checkpoints.resolve_hub` (2Xplat-L first for HwasikJeong/2Xplat). Raises
    MissingWeightsError; UsageError for ``variant`` (the published file of that variant) with a local path."""
    from twoxplat.experts.hub import APPEARANCE
    from twoxplat.experts.mvp import WEIGHTS_HINT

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


def working_size(height: int, width: int, resolution: int) -> tuple[int, int]:
    """(h, w) with the long side ``resolution`` (aspect kept, never larger than the input)."""
    s = min(1.0, resolution / max(height, width))
    return max(1, round(height * s)), max(1, round(width * s))


def prune_transparent(gaussians: Gaussians, min_opacity: float) -> Gaussians:
    """Drop Gaussians whose opacity ``sigmoid(logit)`` is below ``min_opacity``."""
    if min_opacity <= 0:
        return gaussians
    return gaussians.subset(torch.sigmoid(gaussians.opacity_logits) >= min_opacity)


def validate(config: SplatConfig) -> None:
    """Refuse options outside their ranges with a :class:`UsageError` (exit 2) before any work. The CLI checks the
    same ranges at parse time; this keeps the Python API (and ``run``) as strict."""
    checks = (
        (config.resolution is None or config.resolution >= MIN_RESOLUTION, "--resolution",
         f"expected at least {MIN_RESOLUTION} pixels"),
        (0 <= config.prune_opacity < 1, "--prune-opacity", "expected an opacity p with 0 <= p < 1"),
        (config.max_gaussians >= 1, "--max-gaussians", "expected at least 1"),
        (config.iterations is None or config.iterations >= 0, "--iterations", "expected 0 (no optimisation) or more"),
        (config.budget_s is None or config.budget_s > 0, "--budget-s", "expected a number of seconds > 0"),
        (0 < config.mvs_scale <= 1, "--mvs-scale", "expected a value in (0, 1]"),
    )
    for ok, option, expected in checks:
        if not ok:
            value = getattr(config, option[2:].replace("-", "_"))
            raise UsageError(f"{option} {value}: {expected}")
    view_count(config.views)
    resolve_precision(config.precision, "cpu")  # only its check of the name; the device decides later


def heldout_psnr(gaussians: Gaussians, images: Path, cameras: Cameras, resolution: int,
                 background: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> list[float]:
    """PSNR (dB) per camera of ``gaussians`` rendered at ``cameras`` over ``background`` against the images of
    ``images`` under the same names, both at the working size for ``resolution`` (as :func:`main` uses)."""
    from twoxplat.metrics.image import psnr
    from twoxplat.render.scene import render_gaussians

    h, w = working_size(int(cameras.height.max()), int(cameras.width.max()), resolution)
    views = load_views(images, cameras, (h, w), square_crop=False)
    h, w = views.images.shape[-2:]
    work = Cameras(cameras.names, cameras.w2c, views.K, torch.full((len(cameras),), w), torch.full((len(cameras),), h))
    with torch.no_grad():
        rgb = render_gaussians(gaussians, work, background=background, render_mode="RGB")["rgb"]
    return psnr(rgb.permute(0, 3, 1, 2), views.images).tolist()


# ---------------------------------------------------------------------------------------------------- main
def main(images: Path, poses: Path, output: Path, config: SplatConfig | None = None) -> dict:
    """Predict Gaussians for the context views of ``poses`` from ``images`` and write them to ``output`` (.ply).

    Returns a summary: ``output``, ``expert``, ``gaussians``, ``pruned``, ``context_views``, ``seconds`` per stage,
    and the expert's own stats. The .ply header holds the same facts without the timings and free memory
    (:data:`RUNTIME_STATS`), so the same inputs and seed give the same bytes. Nothing is written when anything fails.
    """
    config = config or SplatConfig()
    validate(config)
    images, poses, output = Path(images), Path(poses), Path(output)
    if output.suffix.lower() != ".ply":
        raise UsageError(f"-o {output}: the output must be a .ply file")
    check_writable(output, config.overwrite)
    timings: dict[str, float] = {}
    start = time.perf_counter()
    model = read_model(poses)
    context = select_context_views(model.cameras, config.views, poses)
    check_images_match(images, model.cameras, context, poses)
    expert, checkpoint = resolve_expert(config)
    cams = model.cameras.select_names(context)
    if expert == "mvp":
        resolution = config.resolution or MVP_RESOLUTION
        gaussians, stats = _run_mvp(images, cams, checkpoint, resolution, config, timings, start)
    else:
        resolution = config.resolution or CLASSICAL_RESOLUTION
        h, w = working_size(int(cams.height.max()), int(cams.width.max()), resolution)
        _check_mvs_grid(h, w, config.mvs_scale)
        views = load_views(images, cams, (h, w), square_crop=False)
        h, w = views.images.shape[-2:]
        work = Cameras(cams.names, cams.w2c, views.K, torch.full((len(cams),), w), torch.full((len(cams),), h))
        timings["load"] = time.perf_counter() - start
        console.log(f"{len(context)} context views at {w}x{h} px ({expert} expert)")
        gaussians, stats = _run_classical(views.images, work, model.points, config)
        timings.update({"mvs": stats["mvs_seconds"], "init": stats["init_seconds"]})
        if "optimise" in stats:
            timings["optimise"] = stats["optimise"]["seconds"]
        stats["resolution"] = [int(w), int(h)]
        _check_count(len(gaussians), config.max_gaussians, "the classical expert produced")
    before = len(gaussians)
    gaussians = prune_transparent(gaussians, config.prune_opacity)
    pruned = before - len(gaussians) + stats.get("optimise", {}).get("pruned", 0)
    if not len(gaussians):
        raise ReconstructionError(f"no Gaussian is left: all {pruned} are below --prune-opacity "
                                  f"{config.prune_opacity:g}; nothing written")

    gaussians.metadata = {
        "producer": "2xplat splat", "expert": expert, "context_views": context, "seed": config.seed,
        "frame": "world frame of the input COLMAP model", "options": _options(config, resolution, checkpoint),
        "stats": _jsonable(_reproducible(stats)),
    }
    start = time.perf_counter()
    write_ply(output, gaussians, overwrite=config.overwrite)
    timings["write"] = time.perf_counter() - start
    console.log("splat: " + ", ".join(f"{name} {seconds:.2f} s" for name, seconds in timings.items()))
    console.log(f"wrote {len(gaussians)} Gaussians to {output} ({pruned} pruned below opacity "
                f"{config.prune_opacity:g})")
    return {
        "output": str(output), "expert": expert, "gaussians": len(gaussians), "pruned": pruned,
        "context_views": context, "resolution": stats["resolution"], "seconds": timings, "stats": _jsonable(stats),
    }


def _check_mvs_grid(height: int, width: int, mvs_scale: float) -> None:
    """The MVS grid (``mvs_scale`` × the working size, floored) must hold :data:`MIN_MVS_PX` pixels a side."""
    h, w = math.floor(height * mvs_scale), math.floor(width * mvs_scale)
    if min(h, w) < MIN_MVS_PX:
        raise UsageError(f"--mvs-scale {mvs_scale:g} of {width}x{height} px working images gives a {w}x{h} px MVS "
                         f"grid; it needs at least {MIN_MVS_PX} px a side (raise --mvs-scale or --resolution)")


def _check_count(count: int, max_gaussians: int, what: str) -> None:
    if count > max_gaussians:
        raise UsageError(f"{what} {count:,} Gaussians, more than --max-gaussians {max_gaussians:,}; use fewer "
                         "--views or a lower --resolution, or raise --max-gaussians")


def group_padding(views: int, group_size: int) -> int:
    """How many copies of the last view fill its MVP group (``views + pad`` divisible by ``group_size``)."""
    return -views % group_size


def check_mvp_memory(mvp_config, views: int, size: int, device: torch.device,
                     autocast: torch.dtype | None = None) -> dict:
    """Log the peak-memory estimate of one MVP forward pass and pick the DPT-head chunking that fits.

    :func:`twoxplat.experts.mvp.estimate_peak_memory` with fp32 activations, or bf16 ones under ``autocast``
    (:func:`twoxplat.runtime.resolve_precision`), which also caches a bf16 copy of the weights (half their fp32
    size; measured on the CPU: peak RSS 2.35 GiB under autocast vs 2.02 GiB fp32 for 6 views at 224²). The
    weights are already loaded on the CPU, so there only the activations must fit into the available memory; on
    CUDA the weights move too. The whole pass is tried first, then the head on fewer views at a time
    (:data:`DPT_CHUNKS`). Raises :class:`OutOfMemoryError` (exit 6) when even one view at a time does not fit.
    Returns ``dpt_chunk`` (None: no chunking) and the numbers (bytes) for the metadata.
    """
    from twoxplat.experts.mvp import count_parameters, estimate_peak_memory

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
    console.log(f"mvp: estimated peak memory {_gib(estimate)} ({_gib(weights)} weights, {precision}{chunked}) for "
                f"{views} views at {size}x{size}; {_gib(available) if available is not None else 'unknown'} "
                f"available on {device}")
    if available is not None and need > available:
        raise OutOfMemoryError(
            f"mvp: {views} views at {size}x{size} need about {_gib(need)} more on {device} ({precision}, even with "
            f"the DPT head one view at a time) but only {_gib(available)} is available; use fewer --views or a "
            "lower --resolution"
        )
    return {"dpt_chunk": chunk, "estimate_bytes": estimate, "weights_bytes": weights, "available_bytes": available}


def _run_mvp(images: Path, cams: Cameras, checkpoint: str, size: int, config: SplatConfig, timings: dict,
             start: float) -> tuple[Gaussians, dict]:
    """MVP Gaussians of the context views ``cams`` (world frame), their stats, and the stage timings."""
    from twoxplat.experts.mvp import estimate_flops, load_mvp, predict_world_gaussians

    views = len(cams)
    _check_count(views * size * size, config.max_gaussians, f"{views} views at {size}x{size} px would give")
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
    return gaussians, stats


def _run_classical(images: torch.Tensor, cameras: Cameras, points, config: SplatConfig):
    from twoxplat.experts.classical import ClassicalConfig, classical_gaussians
    from twoxplat.optimise import CLASSICAL

    steps = CLASSICAL.iterations if config.iterations is None else config.iterations
    classical = ClassicalConfig(
        mvs_scale=config.mvs_scale, optimise=config.optimise and steps > 0,
        optimiser=replace(
            CLASSICAL, budget_s=config.budget_s, iterations=steps, prune_opacity=config.prune_opacity,
            background=tuple(config.background),
            device=str(resolve_device(config.device)),
        ),
    )
    pts = torch.from_numpy(points) if points is not None and len(points) else None
    generator = torch.Generator().manual_seed(config.seed)
    return classical_gaussians(images, cameras, pts, classical, generator)


def _options(config: SplatConfig, resolution: int, checkpoint: str | None) -> dict:
    """The options as used: the expert's resolution and the weight file it loaded (a hub id resolved)."""
    options = asdict(config)
    options.pop("overwrite")
    options["resolution"] = resolution
    options["checkpoint"] = checkpoint
    return options


def _reproducible(stats: dict) -> dict:
    """``stats`` without :data:`RUNTIME_STATS`, at any depth."""
    return {k: _reproducible(v) if isinstance(v, dict) else v for k, v in stats.items() if k not in RUNTIME_STATS}


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
