"""``2xplat poses``: images -> COLMAP sparse model (geometry expert or classical SfM)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from twoxplat.cli.common import Debug, Device, Json, Overwrite, Quiet, Seed, execute, print_json
from twoxplat.errors import UsageError

_EPILOG = (
    "Output: WORKSPACE/sparse/0 with PINHOLE cameras at the images' stored resolution, w2c with OpenCV axes "
    "(COLMAP cam_from_world); world = the reference image's camera, scale: farthest camera centre at distance 1. "
    "WORKSPACE/2xplat.json records the expert, options, seed, frame and timings.\n\n"
    "Examples:  2xplat poses photos/ -o ws   |   2xplat poses photos/ -o ws --expert sfm --intrinsics "
    "1200,1200,960,540 --text"
)


def _intrinsics(text: str | None) -> tuple[float, float, float, float] | None:
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4:
        raise UsageError(f"--intrinsics {text!r}: expected four comma-separated numbers fx,fy,cx,cy (pixels)")
    return values  # type: ignore[return-value]


def register(app: typer.Typer) -> None:
    @app.command("poses", epilog=_EPILOG)
    def poses(
        images: Annotated[Path, typer.Argument(help="Folder of input images (names sorted = capture order).")],
        output: Annotated[Path, typer.Option("-o", "--output", help="Workspace; writes WORKSPACE/sparse/0.")],
        expert: Annotated[str, typer.Option(
            help="da3 | sfm | auto (da3 when a checkpoint is found, else sfm; the choice is announced).")] = "auto",
        checkpoint: Annotated[Optional[str], typer.Option(
            help="DA3 checkpoint path or hub id.", show_default="$TWOXPLAT_DA3_CHECKPOINT")] = None,
        camera_mode: Annotated[str, typer.Option(
            help="single | per-image | auto (sfm: one shared camera; da3: per-image predictions).")] = "auto",
        intrinsics: Annotated[Optional[str], typer.Option(
            help="Known fx,fy,cx,cy in pixels of the stored images, held fixed.", show_default="estimated")] = None,
        focal_prior: Annotated[bool, typer.Option(
            help="Use EXIF focal lengths as priors when the images have them.")] = True,
        max_views: Annotated[Optional[int], typer.Option(
            help="Use at most this many images, evenly spaced over the sorted names.", show_default="all")] = None,
        resolution: Annotated[Optional[int], typer.Option(
            help="da3: network input side; sfm: largest image side SIFT works at.",
            show_default="da3: the network's; sfm: COLMAP's default")] = None,
        ref_view: Annotated[str, typer.Option(
            help="first | middle: the image whose camera is the world frame.")] = "first",
        triangulate: Annotated[bool, typer.Option(
            "--triangulate", help="Add multi-view points3D (SIFT tracks) for the predicted cameras (sfm: always).",
        )] = False,
        ba: Annotated[bool, typer.Option(
            "--ba", help="Bundle-adjust the predicted cameras on SIFT tracks (sfm: always).")] = False,
        matcher: Annotated[str, typer.Option(
            help="sfm: exhaustive | sequential | auto (exhaustive up to 50 images).")] = "auto",
        mapper: Annotated[str, typer.Option(
            help="sfm: incremental | global (GLOMAP; needs a focal prior, else camera centres collapse).",
        )] = "incremental",
        vocab_tree: Annotated[Optional[Path], typer.Option(
            help="sfm: COLMAP vocabulary tree file; enables loop detection in sequential matching.",
            show_default="none: no loop detection")] = None,
        text: Annotated[bool, typer.Option("--text", help="Write the text format instead of binary.")] = False,
        seed: Seed = 0, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Estimate every image's camera (pose and intrinsics) and write a COLMAP model."""

        def go() -> dict:
            from twoxplat.pipeline import poses as stage  # lazy: keeps --help fast

            config = stage.PosesConfig(
                expert=expert, checkpoint=checkpoint, camera_mode=camera_mode, intrinsics=_intrinsics(intrinsics),
                focal_prior=focal_prior, max_views=max_views, resolution=resolution, ref_view=ref_view,
                triangulate=triangulate, ba=ba, matcher=matcher, mapper=mapper, vocab_tree=vocab_tree, text=text,
                overwrite=overwrite, seed=seed, device=device,
                backend_log="info" if debug else "error" if quiet else "warning",
            )
            return stage.main(images, output, config)

        result = execute(go, seed=seed, debug=debug, quiet=quiet)
        if json_out:
            print_json(result)
