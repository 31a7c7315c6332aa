"""``2xplat convert``: camera files between COLMAP, transforms.json (NeRF/instant-ngp/nerfstudio) and LLFF."""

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
            help="COLMAP model or workspace, transforms*.json (or a folder of them), or poses_bounds.npy.")],
        output: Annotated[Path, typer.Option(
            "-o", "--output", help="colmap: workspace (writes OUTPUT/sparse/0); transforms: .json file or folder; "
            "llff: .npy file or folder.")],
        source: Annotated[str, typer.Option("--from", help="auto | colmap | transforms | llff.")] = "auto",
        target: Annotated[str, typer.Option("--to", help="colmap | transforms | llff.")] = "colmap",
        images: Annotated[Optional[Path], typer.Option(
            "--images", help="Image folder: LLFF names (default INPUT_DIR/images), where transforms images are "
            "looked up, or what written file_path entries point at.")] = None,
        text: Annotated[bool, typer.Option("--text", help="Write the COLMAP text format instead of binary. (default: off)")] = False,
        bounds: Annotated[Optional[str], typer.Option(
            "--bounds", help="NEAR,FAR depth bounds for LLFF output (default: from the model's 3D points).")] = None,
        seed: Seed = 0, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Convert camera files. transforms.json is OpenGL c2w (camera_angle_x or fl_x/fl_y/cx/cy/w/h; lens
        distortion is refused, 2xplat is pinhole-only); several transforms_*.json of one scene are merged.
        COLMAP output is PINHOLE at the original resolution with names = image file names.

        Examples:
          2xplat convert scene/transforms.json -o scene_ws
          2xplat convert scene/poses_bounds.npy --images scene/images -o scene_ws --text
          2xplat convert scene_ws --to transforms -o scene_ws/transforms.json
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
