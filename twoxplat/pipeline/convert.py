"""Convert stage: camera files between COLMAP, transforms.json (NeRF/instant-ngp/nerfstudio) and LLFF; Gaussian
files between INRIA .ply and the web formats (SPZ, .splat, compressed PLY; :mod:`twoxplat.io.splat_formats`).

Every conversion goes through :class:`~twoxplat.cameras.Cameras` (w2c, OpenCV axes, pixel K at the original
resolution). COLMAP output is a workspace: ``OUTPUT/sparse/0`` (binary unless ``text``), PINHOLE cameras,
names = image file names.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from twoxplat import console
from twoxplat.errors import BadInputError, UsageError, bad_input
from twoxplat.io import convert as formats
from twoxplat.io import datasets
from twoxplat.io.atomic import check_writable
from twoxplat.io.colmap import SparseModel, find_model_dir, read_model, write_model
from twoxplat.io import splat_formats
from twoxplat.io.layout import MODEL, model_file

FORMATS = ("colmap", "transforms", "llff")
#: A file with one of these endings is a Gaussian scene (``.compressed.ply`` ends in ``.ply``).
GAUSSIAN_SUFFIXES = (".ply", ".spz", ".splat")


@dataclass
class ConvertConfig:
    source: str = "auto"  #: auto | colmap | transforms | llff | ply | spz | splat | compressed-ply
    target: str = "auto"  #: auto (colmap for cameras, the output's extension for Gaussians) or a format of --from
    images: Path | None = None  #: image folder (names for LLFF input, file lookup/paths for transforms)
    text: bool = False  #: COLMAP text format instead of binary
    bounds: tuple[float, float] | None = None  #: near/far for LLFF output (else from the points)
    overwrite: bool = False


def _is_colmap(path: Path) -> bool:
    try:
        find_model_dir(path)
    except BadInputError:
        return False
    return True


def detect_format(path: Path) -> str:
    """``colmap`` | ``transforms`` | ``llff`` from a file's extension or a folder's contents."""
    if not path.exists():
        raise bad_input(path, "no such file or folder")
    if path.is_file():
        if path.suffix.lower() == ".json":
            return "transforms"
        if path.suffix.lower() == ".npy":
            return "llff"
        raise bad_input(path, "unknown camera file (expected transforms*.json, poses_bounds.npy or a COLMAP model)")
    found = [
        name for name, hit in (
            ("colmap", _is_colmap(path)),
            ("transforms", (path / datasets.TRANSFORMS_FILE).is_file() or any(path.glob("transforms_*.json"))),
            ("llff", (path / datasets.POSES_BOUNDS_FILE).is_file()),
        ) if hit
    ]
    if not found:
        raise bad_input(path, "no COLMAP model, transforms*.json or poses_bounds.npy here")
    if len(found) > 1:
        raise UsageError(f"{path}: holds {' and '.join(found)} cameras; say which with --from")
    return found[0]


def _workspace_images(model_dir: Path) -> Path | None:
    """``WORKSPACE/images`` for a model at ``WORKSPACE/sparse/0`` or ``WORKSPACE/sparse``, if it exists."""
    for ws in (model_dir.parent.parent if model_dir.parent.name == "sparse" else None,
               model_dir.parent if model_dir.name == "sparse" else None):
        if ws is not None and (ws / "images").is_dir():
            return ws / "images"
    return None


def _source_files(path: Path, source: str) -> list[Path]:
    """What ``source`` is read from at ``path``: the model folder, the transforms files or the .npy."""
    if source == "colmap":
        return [find_model_dir(path)]
    if source == "transforms":
        return datasets.find_transforms_files(path)
    return [path / datasets.POSES_BOUNDS_FILE if path.is_dir() else path]


def _read(sources: list[Path], source: str, config: ConvertConfig) -> tuple[SparseModel, np.ndarray | None,
                                                                             Path | None]:
    """-> (cameras with any 3D points, LLFF near/far bounds or None, image folder or None)."""
    if source == "colmap":
        model_dir = sources[0]
        return read_model(model_dir), None, config.images or _workspace_images(model_dir)
    if source == "transforms":
        console.log(f"reading {', '.join(f.name for f in sources)}")
        return SparseModel(datasets.read_transforms(sources, config.images)), None, config.images
    npy = sources[0]
    images = config.images or npy.parent / "images"
    if not images.is_dir():
        raise bad_input(images, "image folder not found (LLFF names come from the sorted images; pass --images DIR)")
    cameras, bounds = datasets.read_poses_bounds(npy, images)
    return SparseModel(cameras), bounds, images


def _output_file(output: Path, default_name: str, suffix: str) -> Path:
    return output if output.suffix.lower() == suffix else output / default_name


def is_gaussian_input(input: Path, source: str) -> bool:
    """Whether ``convert`` reads a Gaussian file: a format of :data:`splat_formats.FORMATS`, or a file named so."""
    if source != "auto":
        return source in splat_formats.FORMATS
    return input.suffix.lower() in GAUSSIAN_SUFFIXES and not input.is_dir()


def _gaussian_target(output: Path, target: str) -> str:
    if target == "auto":
        target = splat_formats.format_of_name(output) or ""
        if not target:
            raise UsageError(f"{output}: say the Gaussian format with the output's extension (.ply, .spz, .splat, "
                             ".compressed.ply) or --to ply|spz|splat|compressed-ply")
    if target not in splat_formats.FORMATS:
        raise UsageError(f"--to {target!r}: a Gaussian file converts to one of {', '.join(splat_formats.FORMATS)}")
    return target


def convert_gaussians(input: Path, output: Path, config: ConvertConfig) -> dict[str, Any]:
    """Read the Gaussian file ``input`` and write it to the file ``output`` in the target format.

    Returns ``input``, ``from``, ``to``, ``output``, ``gaussians`` (count written) and ``sh_degree`` (stored)."""
    target = _gaussian_target(output, config.target)
    source = splat_formats.detect_format(input) if config.source == "auto" else config.source
    check_writable(output, config.overwrite, inputs=[input])
    gaussians = splat_formats.read_gaussians(input, source)
    console.log(f"read {len(gaussians)} Gaussians (SH degree {gaussians.sh_degree}, {splat_formats.NAMES[source]}) "
                f"from {input}")
    splat_formats.write_gaussians(output, gaussians, target, overwrite=config.overwrite)
    degree = min(gaussians.sh_degree, splat_formats.MAX_SH_DEGREE[target])
    console.log(f"wrote {splat_formats.NAMES[target]} to {output}")
    return {"input": str(input), "from": source, "to": target, "output": str(output), "gaussians": len(gaussians),
            "sh_degree": degree}


def main(input: Path, output: Path, config: ConvertConfig | None = None) -> dict[str, Any]:
    """Convert the cameras or Gaussians at ``input`` into ``output`` (see the module docstring for the layouts).

    Returns a summary dict (``input``, ``from``, ``to``, ``output``, and ``views`` for cameras or ``gaussians`` and
    ``sh_degree`` for Gaussians). Nothing is written on error.
    """
    config = config or ConvertConfig()
    input, output = Path(input), Path(output)
    if is_gaussian_input(input, config.source):
        return convert_gaussians(input, output, config)
    if config.target == "auto":
        config = replace(config, target="colmap")
    source = detect_format(input) if config.source == "auto" else config.source
    if source not in FORMATS or config.target not in FORMATS:
        raise UsageError(f"--from/--to must be one of {', '.join(FORMATS)} (got {config.source!r}, {config.target!r})")
    if config.images is not None and not config.images.is_dir():
        raise bad_input(config.images, "image folder not found")
    if config.target == "colmap":
        dest = output / "sparse" / "0"
    elif config.target == "transforms":
        dest = _output_file(output, datasets.TRANSFORMS_FILE, ".json")
    else:
        dest = _output_file(output, datasets.POSES_BOUNDS_FILE, ".npy")
    sources = _source_files(input, source)
    colmap = config.target == "colmap"
    check_writable(dest, config.overwrite, is_dir=colmap, inputs=[input, config.images, *sources],
                   owned=model_file if colmap else None, by=MODEL if colmap else None)

    model, bounds, images = _read(sources, source, config)
    cameras, points = model.cameras, model.points if len(model.points) else None
    console.log(f"read {len(cameras)} cameras ({source}) from {input}")
    if config.target == "colmap":
        write_model(cameras, dest, text=config.text, points=points, colors=model.colors, overwrite=config.overwrite)
    elif config.target == "transforms":
        formats.write_transforms(cameras, dest, images, overwrite=config.overwrite)
    else:
        if config.bounds is not None:
            bounds = np.tile(np.asarray(config.bounds, dtype=np.float64), (len(cameras), 1))
        elif bounds is None and points is not None:
            try:
                bounds = formats.depth_bounds(cameras, points)
            except ValueError as exc:
                raise bad_input(input, f"cannot derive near/far bounds: {exc}; pass --bounds NEAR,FAR") from None
        if bounds is None:
            raise bad_input(input, "no 3D points to derive the LLFF near/far bounds from; pass --bounds NEAR,FAR")
        formats.write_poses_bounds(cameras, dest, bounds, overwrite=config.overwrite)
    console.log(f"wrote {len(cameras)} cameras ({config.target}) to {dest}")
    return {"input": str(input), "from": source, "to": config.target, "output": str(dest), "views": len(cameras)}
