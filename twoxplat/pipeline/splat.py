"""Splat stage: images + COLMAP model -> pixel-aligned 3D Gaussians in the model's world frame (INRIA .ply).

Two appearance experts: ``mvp`` (the learned MVP network, needs a checkpoint) and ``classical`` (plane-sweep MVS +
a short optimisation, no weights; :mod:`twoxplat.experts.appearance.classical`). ``auto`` picks mvp when a checkpoint is
found and classical otherwise, and says which in one line.

Each expert's adapter (:mod:`twoxplat.experts.appearance.mvp.run`, :mod:`twoxplat.experts.appearance.classical.run`)
documents how it prepares the images and its default ``--resolution``.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from twoxplat import console
from twoxplat.cameras import Cameras, camera_centers
from twoxplat.errors import MissingWeightsError, ReconstructionError, UsageError, bad_input
from twoxplat.gaussians import Gaussians
from twoxplat.io.atomic import check_writable
from twoxplat.io.colmap import read_model
from twoxplat.io.undistort import pinhole_inputs
from twoxplat.experts import base
from twoxplat.experts.appearance.mvp.run import DEFAULT_MVP_CHECKPOINT, find_checkpoint
from twoxplat.io.images import list_images
from twoxplat.io.preprocess import load_views, working_size
from twoxplat.render import RASTERIZE_MODES
from twoxplat.render.scene import MODE_KEY
from twoxplat.io.ply import write_ply
from twoxplat.runtime import resolve_precision

EXPERTS = ("auto", *base.names("appearance"))
#: The smallest ``--resolution``: one 4·patch tile of the small MVP configurations; 8 px a side of MVS grid at
#: the classical expert's default ``--mvs-scale``.
MIN_RESOLUTION = 16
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
    #: :data:`twoxplat.experts.refinement.optimize.CLASSICAL_STEPS`; the same seed then gives the same .ply bytes.
    iterations: int | None = None
    budget_s: float | None = None  #: classical: optional wall-clock cap of the optimisation, seconds (> 0)
    mvs_scale: float = 0.5  #: classical: MVS resolution relative to the working resolution, in (0, 1]
    precision: str = "auto"  #: mvp: auto | fp32 | bf16 (:func:`twoxplat.runtime.resolve_precision`); classical: unused
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)  #: classical: colour behind the Gaussians when fitting
    rasterize_mode: str = "antialiased"  #: classical: fit in gsplat's classic or antialiased mode (in the .ply)
    #: classical: folder of keep masks, DIR/<image name>.png (:mod:`twoxplat.io.masks`): masked pixels place no
    #: Gaussian and weigh nothing in the fit. mvp: not used (the network sees whole images; a warning says so).
    masks: str | None = None
    #: a model with lens distortion is undistorted (pycolmap) into OUTPUT_undistorted/ and used from there
    undistort: bool = True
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
        checkpoint, why = find_checkpoint(source, config.variant)
    except MissingWeightsError as exc:
        if config.expert == "mvp" or config.checkpoint is not None or config.variant is not None:
            raise
        console.log(f"appearance expert: classical (no MVP checkpoint found: {exc})")
        return "classical", None
    if config.expert == "auto" or not Path(source).expanduser().exists():
        console.log(f"appearance expert: mvp ({checkpoint}; {why})")
    return "mvp", str(checkpoint)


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
        (config.rasterize_mode in RASTERIZE_MODES, "--rasterize-mode", f"expected {' or '.join(RASTERIZE_MODES)}"),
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

    Returns a summary: ``output``, ``expert``, ``gaussians``, ``pruned``, ``context_views``, ``masks`` (the mask
    folder or None), ``seconds`` per stage, the expert's own stats and ``undistorted``: the workspace a model with
    lens distortion was undistorted into (:func:`twoxplat.io.undistort.pinhole_inputs`; the Gaussians are fitted to
    its images, in the same world frame), else None. The .ply header holds the same facts without the timings and
    free memory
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
    expert, checkpoint = resolve_expert(config)  # weights before any undistortion is written
    poses, images, masks, undistorted = pinhole_inputs(poses, images, output, config.undistort, config.overwrite,
                                                       config.masks)
    model = read_model(poses)
    context = select_context_views(model.cameras, config.views, poses)
    check_images_match(images, model.cameras, context, poses)
    if config.masks is not None and expert == "mvp":
        console.warn(f"--masks {config.masks}: not used by the mvp expert (its network sees the whole images); "
                     "the classical expert honours masks")
    cams = model.cameras.select_names(context)
    entry = base.get("appearance", expert)
    resolution = config.resolution or entry.load().DEFAULT_RESOLUTION
    fit = replace(config, masks=None if masks is None else str(masks))  # undistorted with an undistorted model
    result = entry.load().run(images, cams, model.points, entry.options_for(fit), checkpoint, resolution)
    gaussians, stats = result.gaussians, result.stats
    timings.update(result.timings)
    before = len(gaussians)
    gaussians = prune_transparent(gaussians, config.prune_opacity)
    pruned = before - len(gaussians) + stats.get("optimise", {}).get("pruned", 0)
    if not len(gaussians):
        raise ReconstructionError(f"no Gaussian is left: all {pruned} are below --prune-opacity "
                                  f"{config.prune_opacity:g}; nothing written")

    gaussians.metadata = {
        "producer": "2xplat splat", "expert": expert, "context_views": context, "seed": config.seed,
        "frame": "world frame of the input COLMAP model", "options": _options(config, resolution, checkpoint),
        **({"cameras": f"PINHOLE, undistorted: {undistorted.name}/sparse/0"} if undistorted else {}),
        MODE_KEY: stats.get("rasterize_mode", "classic"),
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
        "context_views": context, "resolution": stats["resolution"], "masks": gaussians.metadata["options"]["masks"],
        "seconds": timings, "stats": _jsonable(stats), "undistorted": None if undistorted is None else str(undistorted),
    }


def _options(config: SplatConfig, resolution: int, checkpoint: str | None) -> dict:
    """The options as used: the expert's resolution and the weight file it loaded (a hub id resolved)."""
    options = asdict(config)
    options.pop("overwrite")
    options["resolution"] = resolution
    options["checkpoint"] = checkpoint
    options["masks"] = None if config.masks is None else str(config.masks)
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
