"""Generate the bundled synthetic example scene (exact cameras, analytic renders) in the test-scene layout.

    python examples/make_scene.py OUT_DIR [--views 24] [--size 240] [--supersample 1] [--seed 0] [--overwrite]

writes ``OUT_DIR/images/NNNN.png``, ``OUT_DIR/sparse/0`` (ground-truth COLMAP model, text, with a coloured
surface point cloud), ``OUT_DIR/split.json`` (every 8th view is a test view) and ``OUT_DIR/SOURCE.md``.
The scene itself lives in :mod:`twoxplat.synthetic`; this script only parses arguments.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from twoxplat import console
from twoxplat.cli.common import Debug, Overwrite, Quiet, Seed, execute
from twoxplat.synthetic import DEFAULT_SIZE, DEFAULT_SUPERSAMPLE, make_example

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False,
                  context_settings={"help_option_names": ["-h", "--help"]})


def _make(out_dir: Path, views: int, size: int, supersample: int, scene_seed: int, overwrite: bool) -> None:
    start = time.perf_counter()
    example = make_example(out_dir, num_views=views, size=size, seed=scene_seed, overwrite=overwrite,
                           supersample=supersample)
    W, H = int(example.cameras.width[0]), int(example.cameras.height[0])
    console.log(
        f"wrote {out_dir}: {len(example.cameras)} views at {W}x{H}, {len(example.points)} points, "
        f"{len(example.split['test'])} test views ({time.perf_counter() - start:.1f} s)"
    )


@app.command()
def main(
    out_dir: Annotated[Path, typer.Argument(help="Output folder (must not exist unless --overwrite).")],
    views: Annotated[int, typer.Option("--views", help="Views: an orbit, then a forward-facing path.")] = 24,
    size: Annotated[int, typer.Option("--size", help="Image width in px (4:3 landscape).")] = DEFAULT_SIZE,
    supersample: Annotated[int, typer.Option(
        "--supersample", help="Anti-aliasing: s x s rays per pixel (odd s).")] = DEFAULT_SUPERSAMPLE,
    seed: Seed = 0,
    overwrite: Overwrite = False,
    debug: Debug = False,
    quiet: Quiet = False,
) -> None:
    """Render the synthetic example scene with its ground-truth COLMAP model."""
    # execute() consumes ``seed`` for the global RNGs; the scene gets it explicitly as ``scene_seed``.
    execute(_make, seed=seed, debug=debug, quiet=quiet, out_dir=out_dir, views=views, size=size,
            supersample=supersample, scene_seed=seed, overwrite=overwrite)


if __name__ == "__main__":
    app()
