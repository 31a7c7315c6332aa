"""The SfM geometry expert's adapter: pycolmap structure from motion for the ``poses`` stage."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from twoxplat import console
from twoxplat.experts.base import GeometryResult
from twoxplat.experts.geometry.sfm.reconstruct import SfMOptions, reconstruct


@dataclass(frozen=True)
class SfMExpertOptions:
    """What the sfm expert reads of the ``poses`` options; the stage fills each field from its option of the same
    name (:class:`twoxplat.pipeline.poses.PosesConfig`, where each is documented). ``triangulate``, ``ba`` and
    ``precision`` are read only to say that they change nothing here."""

    camera_mode: str = "auto"
    intrinsics: tuple[float, float, float, float] | None = None
    camera_model: str | None = None  #: None: SIMPLE_RADIAL, or PINHOLE with intrinsics
    focal_prior: bool = True
    resolution: int | None = None  #: largest image side SIFT works at (None: COLMAP's default)
    matcher: str = "auto"
    mapper: str = "incremental"
    vocab_tree: Path | None = None
    masks: str | None = None
    threads: int = 1
    backend_log: str = "warning"
    triangulate: bool = False
    ba: bool = False
    precision: str = "auto"
    seed: int = 0
    device: str = "auto"


def run(image_dir: Path, names: list[str], size: tuple[int, int], config: SfMExpertOptions,
        checkpoint: str | None = None) -> GeometryResult:
    """The classical geometry expert: pycolmap SfM of ``names``, largest model (``checkpoint``: unused)."""
    if config.triangulate or config.ba:
        console.log("sfm: points3D come from SfM tracks and are bundle-adjusted during mapping "
                    "(--triangulate / --ba add nothing)")
    options = SfMOptions(
        camera_mode="single" if config.camera_mode == "auto" else config.camera_mode,
        intrinsics=config.intrinsics, camera_model=config.camera_model or "SIMPLE_RADIAL",
        focal_prior=config.focal_prior, matcher=config.matcher,
        vocab_tree=config.vocab_tree, mapper=config.mapper, max_image_size=config.resolution,
        mask_path=config.masks, seed=config.seed,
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
        "camera_model": "PINHOLE" if config.intrinsics else options.camera_model,
        "intrinsics": "given (fixed)" if config.intrinsics else "estimated (principal point at the centre)",
        "masks": None if config.masks is None else str(config.masks),
        "mean_reprojection_error_px": result.mean_reprojection_error,
        "mean_track_length": float(result.reconstruction.compute_mean_track_length()),
        "timings": result.timings,
    }
    if result.num_models > 1:
        console.warn(f"sfm: {result.num_models} separate models; kept the largest ({len(result.registered)} images)")
    return GeometryResult(result.reconstruction, result.registered, stats, unit_scale=True)
