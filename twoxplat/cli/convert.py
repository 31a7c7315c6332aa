"""``2xplat convert``: camera files between COLMAP, transforms.json (NeRF/instant-ngp/nerfstudio) and LLFF; Gaussian
files between .ply, .spz, .splat and .compressed.ply."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from twoxplat.cli.common import Debug, Device, Json, Overwrite, Quiet, Seed, execute, parse_floats, print_json
from twoxplat.errors import UsageError


def _bounds(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    near, far = parse_floats(text, 2, "--bounds", "NEAR,FAR, e.g. 0.5,100")
    if not 0 < near < far:
        raise UsageError(f"--bounds {text!r}: need 0 < NEAR < FAR")
    return near, far


def register(app: typer.Typer) -> None:
    @app.command("convert")
    def convert(
        input: Annotated[Path, typer.Argument(
            help="COLMAP model or workspace, transforms*.json (or a folder of them), poses_bounds.npy; or a Gaussian "
            "file: .ply, .compressed.ply, .spz (versions 1-3), .splat.")],
        output: Annotated[Path, typer.Option(
            "-o", "--output", help="colmap: workspace (writes OUTPUT/sparse/0); transforms: .json file or folder; "
            "llff: .npy file or folder; Gaussians: the file, its format from its extension (.ply, .spz, .splat, "
            ".compressed.ply) unless --to says it.")],
        source: Annotated[str, typer.Option(
            "--from", help="auto | colmap | transforms | llff | ply | spz | splat | compressed-ply (auto: from the "
            "input's contents and name). (default: auto)")] = "auto",
        target: Annotated[str, typer.Option(
            "--to", help="colmap | transforms | llff for cameras (auto: colmap); ply | spz | splat | compressed-ply "
            "for Gaussians (auto: from the output's extension). (default: auto)")] = "auto",
        images: Annotated[Optional[Path], typer.Option(
            "--images", help="Image folder: LLFF names (default INPUT_DIR/images), where transforms images are "
            "looked up, or what written file_path entries point at.")] = None,
        text: Annotated[bool, typer.Option("--text", help="Write the COLMAP text format instead of binary. (default: off)")] = False,
        bounds: Annotated[Optional[str], typer.Option(
            "--bounds", help="NEAR,FAR depth bounds for LLFF output (default: from the model's 3D points).")] = None,
        seed: Seed = 0, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Convert camera files, or Gaussian files for the web. transforms.json is OpenGL c2w (camera_angle_x or
        fl_x/fl_y/cx/cy/w/h; lens distortion is refused, 2xplat is pinhole-only); several transforms_*.json of one
        scene are merged. COLMAP output is PINHOLE at the original resolution with names = image file names.
        Gaussians: SPZ keeps SH up to degree 3, .splat has no SH (base colour only), compressed PLY keeps SH; all
        three quantise (see README) and drop view-dependent opacity, with a warning saying what is dropped.

        Examples:
          2xplat convert scene/transforms.json -o scene_ws
          2xplat convert scene/poses_bounds.npy --images scene/images -o scene_ws --text
          2xplat convert scene_ws --to transforms -o scene_ws/transforms.json
          2xplat convert scene.ply -o scene.spz
          2xplat convert scene.compressed.ply -o scene.ply
        """

        def go() -> dict:
            from twoxplat.pipeline import convert as stage  # lazy: keeps --help fast

            config = stage.ConvertConfig(
                source=source, target=target, images=images, text=text, bounds=_bounds(bounds), overwrite=overwrite,
            )
            return stage.main(input, output, config)

        result = execute(go, seed=seed, debug=debug, quiet=quiet)
        if json_out:
            print_json(result)
