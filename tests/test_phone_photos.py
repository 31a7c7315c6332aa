"""Phone photos: JPEGs whose EXIF orientation turns them by 90°. One rule for the whole tool, COLMAP's: pixels as
stored. A folder of such photos goes through ``run`` end to end, and a model of the upright pictures (made by a tool
that applies the tag) is refused in one line that says why."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pycolmap
import pytest
from PIL import Image
from typer.testing import CliRunner

from twoxplat.cli.main import app
from twoxplat.io.images import load_image

runner = CliRunner()
VIEWS = 10


@pytest.fixture(scope="module")
def phone_folder(data_dir, tmp_path_factory):
    """Ten fern photos, pixels unchanged, tagged EXIF orientation 6 (a phone held upright)."""
    folder = tmp_path_factory.mktemp("phone") / "images"
    folder.mkdir()
    for src in sorted((data_dir / "fern" / "images").glob("*.jpg"))[:VIEWS]:
        with Image.open(src) as im:
            exif = im.getexif()
            exif[0x0112] = 6
            im.save(folder / src.name, exif=exif.tobytes(), quality=95)
    return folder


def test_rotated_phone_photos_run_end_to_end_in_the_stored_grid(phone_folder, tmp_path):
    ws = tmp_path / "ws"
    result = runner.invoke(app, ["run", str(phone_folder), "-o", str(ws), "--holdout", "5", "--iterations", "5"])
    assert result.exit_code == 0, result.output
    assert "EXIF orientation 6 is ignored" in result.output
    camera = next(iter(pycolmap.Reconstruction(str(ws / "sparse" / "0")).cameras.values()))
    stored = load_image(phone_folder / "IMG_4026.jpg").shape[:2]
    assert (camera.height, camera.width) == stored == (378, 504)
    # SfM's SIMPLE_RADIAL camera is undistorted for the splat: a pinhole camera of about the stored grid (the
    # largest one without blank borders), still landscape, and what the held-out views are rendered at
    pinhole = next(iter(pycolmap.Reconstruction(str(ws / "undistorted" / "sparse" / "0")).cameras.values()))
    assert pinhole.model_name == "PINHOLE" and abs(pinhole.width - 504) <= 8 and abs(pinhole.height - 378) <= 8
    assert load_image(ws / "heldout" / "IMG_4026.png").shape[:2] == (pinhole.height, pinhole.width)
    scores = json.loads((ws / "metrics.json").read_text())["images"]["per_image"]
    assert len(scores) == 2 and all(np.isfinite(s["psnr"]) for s in scores)


def test_a_model_of_the_upright_pictures_is_refused_with_the_reason(phone_folder, data_dir, tmp_path):
    model = tmp_path / "upright"
    rec = pycolmap.Reconstruction(str(data_dir / "fern" / "sparse" / "0"))
    for camera in rec.cameras.values():  # what a tool that applies the tag would have written
        fx, fy, cx, cy = camera.params
        camera.width, camera.height, camera.params = camera.height, camera.width, [fy, fx, cy, cx]
    model.mkdir()
    rec.write_text(str(model))
    out = tmp_path / "scene.ply"
    views = ",".join(sorted(p.name for p in phone_folder.iterdir()))  # the model has all 20 fern views
    result = runner.invoke(app, ["splat", str(phone_folder), "--poses", str(model), "-o", str(out), "--views", views,
                                 "--expert", "classical", "--iterations", "1"])
    assert result.exit_code == 3, result.output
    line = [x for x in result.output.splitlines() if "but its camera is" in x]
    assert len(line) == 1 and "image is 504x378 but its camera is 378x504" in line[0]
    assert "EXIF orientation 6" in line[0] and "mogrify -auto-orient" in line[0]
    assert "Traceback" not in result.output and not out.exists()
    shutil.rmtree(model)
