"""``2xplat poses``: images -> COLMAP sparse model (geometry expert or classical SfM)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from twoxplat.cli.common import (
    MAX_RESOLUTION, Debug, Device, Fps, Json, MaxFrames, Overwrite, Quiet, Seed, execute, masks_option, parse_floats,
    precision_option, print_json,
)
from twoxplat.experts import base, hub

_EPILOG = (
    "Output: WORKSPACE/sparse/0 with cameras at the images' stored resolution (sfm: --camera-model, SIMPLE_RADIAL "
    "by default; da3: PINHOLE), w2c with OpenCV axes (COLMAP cam_from_world); world = the reference image's camera, "
    "scale: farthest camera centre at distance 1. A model with lens distortion is also written undistorted "
    "(pycolmap, as COLMAP's image_undistorter) to WORKSPACE/undistorted/images + sparse/0 (PINHOLE): pass those to "
    "splat, or to any 3DGS trainer. "
    "WORKSPACE/2xplat.json records the expert, options, seed, frame and timings. "
    "da3: one forward pass of the Depth Anything 3 geometry expert (--precision: by default fp32 on the CPU, bf16 "
    "autocast on CUDA); its peak memory is estimated and printed first, and a run that cannot fit is refused "
    "(exit 6). Upstream DA3 files (with the depth head) get the DA3 API's upper-bound resize, aspect kept; the "
    "pruned 2Xplat expert gets the paper's resize-to-cover and centre crop. Predicted intrinsics are mapped back "
    "to the stored image size.\n\n"
    "Examples:  2xplat poses photos/ -o ws   |   2xplat poses photos/ -o ws --expert da3 --checkpoint "
    "depth-anything/DA3-SMALL --triangulate --ba --depth   |   2xplat poses photos/ -o ws --expert sfm "
    "--intrinsics 1200,1200,960,540 --text\n\n"
    "Supported hub repositories (first file present is used; REPO:FILENAME picks one): " + hub.table() + "\n\n"
    + hub.LICENCE_NOTE
)


def register(app: typer.Typer) -> None:
    @app.command("poses", epilog=_EPILOG)
    def poses(
        images: Annotated[Path, typer.Argument(help="Folder of input images (names sorted = capture order), or a "
                                                     "video file (.mp4, .mov, .avi, .mkv, .webm, .m4v): its sharpest "
                                                     "frames go to WORKSPACE/images and are matched in order.")],
        output: Annotated[Path, typer.Option("-o", "--output", help="Workspace; writes WORKSPACE/sparse/0.")],
        expert: Annotated[str, typer.Option(
            help=base.choices("geometry", "da3 when a checkpoint is found, else sfm; the choice is announced") + ". "
            + base.summaries("geometry"))] = "auto",
        checkpoint: Annotated[Optional[str], typer.Option(
            help="DA3 checkpoint: a file or folder (model.safetensors + config.json, or a 2Xplat .pt), or a hub id "
                 "in the local Hugging Face cache (never downloaded): HwasikJeong/2Xplat gives the 2Xplat-L "
                 "geometry expert (2xplat_large_dl3dv_lr.pt); REPO:FILENAME picks another published file.",
            show_default="$TWOXPLAT_DA3_CHECKPOINT, else HwasikJeong/2Xplat if cached")] = None,
        variant: Annotated[Optional[str], typer.Option(
            help="Which published file of a supported hub repository to load: large | giant (2Xplat-L / -G; DA3 repositories: small | base | large | giant).",
            show_default="the repository's documented default (2Xplat-L)")] = None,
        camera_mode: Annotated[str, typer.Option(
            help="single | per-image | auto (sfm: one shared camera; da3: per-image predictions, one shared camera "
                 "with --intrinsics). da3 single: the predicted intrinsics averaged over the images.")] = "auto",
        intrinsics: Annotated[Optional[str], typer.Option(
            help="Known fx,fy,cx,cy in pixels of the stored images, held fixed. da3: they replace the predicted "
                 "intrinsics after prediction (the poses are still predicted without them).",
            show_default="estimated")] = None,
        camera_model: Annotated[Optional[str], typer.Option(
            help="sfm: the COLMAP camera model to estimate: SIMPLE_PINHOLE | PINHOLE | SIMPLE_RADIAL | RADIAL | "
                 "OPENCV | SIMPLE_RADIAL_FISHEYE | RADIAL_FISHEYE | OPENCV_FISHEYE. da3 predicts pinhole cameras.",
            show_default="SIMPLE_RADIAL, PINHOLE with --intrinsics")] = None,
        undistort: Annotated[bool, typer.Option(
            "--undistort/--no-undistort",
            help="Also write WORKSPACE/undistorted (images + PINHOLE sparse/0) when the model has lens "
                 "distortion.")] = True,
        focal_prior: Annotated[bool, typer.Option(
            help="Use EXIF focal lengths as priors when the images have them.")] = True,
        fps: Fps = None,
        max_frames: MaxFrames = 300,
        max_views: Annotated[Optional[int], typer.Option(
            min=2, help="Use at most this many images, evenly spaced over the sorted names.", show_default="all")] = None,
        resolution: Annotated[Optional[int], typer.Option(
            min=16, max=MAX_RESOLUTION, help="Pixels, 16-16384. da3: network input side (upstream DA3 files: the long "
                 "side, sides rounded to multiples of 14; 2Xplat expert: the square crop side); sfm: largest image "
                 "side SIFT works at.",
            show_default="da3: 504 upstream, 224 2Xplat; sfm: COLMAP's default")] = None,
        ref_view: Annotated[str, typer.Option(
            help="first | middle: the image whose camera is the world frame (da3 re-anchors its prediction).",
        )] = "first",
        triangulate: Annotated[bool, typer.Option(
            "--triangulate", help="Add multi-view points3D (SIFT tracks) for the predicted cameras (sfm: always). (default: off)",
        )] = False,
        ba: Annotated[bool, typer.Option(
            "--ba", help="Bundle-adjust the predicted poses and the points on SIFT tracks (the intrinsics stay as "
                         "predicted or given); implies --triangulate (sfm: always). (default: off)")] = False,
        depth: Annotated[bool, typer.Option(
            "--depth", help="da3: write WORKSPACE/depth/<name>.exr z-depth maps at the stored size, in the model's "
                            "units (needs an upstream DA3 checkpoint with the depth head). (default: off)")] = False,
        matcher: Annotated[str, typer.Option(
            help="sfm: exhaustive | sequential | auto (exhaustive up to 50 images).")] = "auto",
        mapper: Annotated[str, typer.Option(
            help="sfm: incremental | global (GLOMAP; needs a focal prior, else camera centres collapse).",
        )] = "incremental",
        vocab_tree: Annotated[Optional[Path], typer.Option(
            help="sfm: COLMAP vocabulary tree file; enables loop detection in sequential matching.",
            show_default="none: no loop detection")] = None,
        threads: Annotated[int, typer.Option(
            min=1, max=1024, help="sfm: pycolmap CPU threads, 1-1024; more is faster, but the same seed no longer gives "
            "the same model.")] = 1,
        text: Annotated[bool, typer.Option(
            "--text", help="Write the text format instead of binary (image names must not contain whitespace). "
                           "(default: off)")] = False,
        masks: masks_option("sfm: no SIFT feature is extracted from masked pixels (pycolmap's mask_path). da3: the "
                            "network sees whole images (a warning says so); only --triangulate / --ba use them.") = None,
        precision: precision_option("da3", "sfm ignores it.") = "auto",
        seed: Seed = 0, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Estimate every image's camera (pose and intrinsics) and write a COLMAP model."""

        def go() -> dict:
            from twoxplat.pipeline import poses as stage  # lazy: keeps --help fast

            config = stage.PosesConfig(
                expert=expert, checkpoint=checkpoint, variant=variant, camera_mode=camera_mode,
                camera_model=None if camera_model is None else camera_model.upper(), undistort=undistort,
                intrinsics=None if intrinsics is None else parse_floats(
                    intrinsics, 4, "--intrinsics", "fx,fy,cx,cy in pixels"),
                focal_prior=focal_prior, fps=fps, max_frames=max_frames, max_views=max_views, resolution=resolution,
                ref_view=ref_view,
                triangulate=triangulate, ba=ba, depth=depth, matcher=matcher, mapper=mapper, vocab_tree=vocab_tree,
                masks=None if masks is None else str(masks), threads=threads, text=text, overwrite=overwrite, seed=seed, device=device, precision=precision,
                backend_log="info" if debug else "error" if quiet else "warning",
            )
            return stage.main(images, output, config)

        result = execute(go, seed=seed, debug=debug, quiet=quiet)
        if json_out:
            print_json(result)
