"""Pictures beside eval's JSON: the contact sheet (render | photo | error) and the pose plot."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest
from typer.testing import CliRunner

from twoxplat.cli.main import app
from twoxplat.io.images import load_image, write_image
from twoxplat.io import figures

runner = CliRunner()


@pytest.fixture()
def pairs(tmp_path):
    """Two photos and their renders: one render exact, one with a bright square (an error where it is)."""
    rng = np.random.default_rng(0)
    for name in ("a", "b"):
        photo = rng.uniform(0.2, 0.6, (60, 80, 3)).astype(np.float32)
        render = photo.copy()
        if name == "b":
            render[10:30, 20:40] = 1.0
        write_image(tmp_path / "images" / f"{name}.png", photo)
        write_image(tmp_path / "renders" / f"{name}.png", render)
    return tmp_path


def test_contact_sheet_shows_render_photo_and_error(pairs):
    out = pairs / "m.json"
    result = runner.invoke(app, ["eval", "--renders", str(pairs / "renders"), "--images", str(pairs / "images"),
                                 "-o", str(out), "--no-lpips"])
    assert result.exit_code == 0, result.output
    assert json.loads(out.read_text())["figures"] == {"contact_sheet": "m_contact_sheet.png"}
    sheet = load_image(pairs / "m_contact_sheet.png")
    row = 26 + 60 + 6  # label, panels, gap
    assert sheet.shape == (2 * row, 3 * 80 + 2 * 4, 3)
    top = sheet[26:86], sheet[row + 26:row + 86]  # the panels of a (exact) and b (a square off)
    photo_a = load_image(pairs / "images" / "a.png")
    np.testing.assert_allclose(top[0][:, :80], photo_a, atol=1 / 255)  # the render, unscaled
    np.testing.assert_allclose(top[0][:, 84:164], photo_a, atol=1 / 255)  # the photo
    black = figures.error_heat_map(photo_a[:1, :1], photo_a[:1, :1])[0, 0]
    np.testing.assert_allclose(top[0][:, 168:], np.broadcast_to(black, (60, 80, 3)), atol=1 / 255)
    error_b = top[1][:, 168:]
    inside, outside = error_b[12:28, 22:38], error_b[40:, 50:]
    assert inside.mean() > outside.mean() + 0.3  # hot where the render is wrong, dark elsewhere
    np.testing.assert_allclose(outside, np.broadcast_to(black, outside.shape), atol=1 / 255)


def test_no_figures_and_existing_figures(pairs):
    args = ["eval", "--renders", str(pairs / "renders"), "--images", str(pairs / "images"), "--no-lpips"]
    assert runner.invoke(app, [*args, "-o", str(pairs / "n.json"), "--no-figures"]).exit_code == 0
    assert not (pairs / "n_contact_sheet.png").exists() and "figures" not in json.loads((pairs / "n.json").read_text())
    (pairs / "m_contact_sheet.png").write_text("mine")
    refused = runner.invoke(app, [*args, "-o", str(pairs / "m.json")])
    assert refused.exit_code == 4 and "m_contact_sheet.png" in refused.output
    assert not (pairs / "m.json").exists() and (pairs / "m_contact_sheet.png").read_text() == "mine"


def _colour_pixels(image: np.ndarray, rgb: tuple[int, int, int]) -> np.ndarray:
    return (np.abs(image * 255 - np.array(rgb)) < 30).all(-1)


def _overlap(plot: np.ndarray) -> float:
    """The fraction of red (predicted) pixels of a pose plot within 8 px of a green (reference) one."""
    green, red = _colour_pixels(plot[56:], (40, 160, 40)), _colour_pixels(plot[56:], (210, 40, 40))
    assert green.sum() > 200 and red.sum() > 200
    (ys, xs), (ry, rx) = np.nonzero(green), np.nonzero(red)
    return float((np.hypot(ry[:, None] - ys[None], rx[:, None] - xs[None]).min(axis=1) <= 8).mean())


def test_pose_plot_draws_both_camera_sets_after_alignment(data_dir, tmp_path):
    reference = data_dir / "fox" / "sparse" / "0"
    overlaps = []
    for moved in (False, True):
        rec = pycolmap.Reconstruction(str(reference))
        if moved:  # every other camera 2 units off (the fox cameras span about 7)
            for i, im in enumerate(sorted(rec.images.values(), key=lambda im: im.name)):
                if i % 2 == 0:
                    pose = im.cam_from_world()
                    pose.translation = pose.translation + np.array([2.0, 0.0, 0.0])
                    rec.frames[im.frame_id].rig_from_world = pose
        # another frame: the plot must undo it (aligned, unmoved cameras coincide)
        rec.transform(pycolmap.Sim3d(2.5, pycolmap.Rotation3d(np.array([0.1, 0.2, 0.3, 0.927])), np.array([1.0, 2, 3])))
        pred = tmp_path / f"pred{moved:d}"
        pred.mkdir()
        rec.write_binary(str(pred))
        out = tmp_path / f"p{moved:d}.json"
        result = runner.invoke(app, ["eval", "--poses", str(pred), "--reference", str(reference), "-o", str(out)])
        assert result.exit_code == 0, result.output
        assert json.loads(out.read_text())["figures"] == {"pose_plot": f"p{moved:d}_poses.png"}
        plot = load_image(tmp_path / f"p{moved:d}_poses.png")
        assert plot.shape == (56 + 480, 960, 3)
        overlaps.append(_overlap(plot))
    # rings 6 px around 3 px dots, red arrows over green ones: about 0.7 when aligned, far less when not
    assert overlaps[0] > 0.6 and overlaps[1] < 0.5, overlaps


def test_a_failed_eval_draws_nothing(pairs, data_dir):
    out = pairs / "m.json"
    result = runner.invoke(app, ["eval", "--renders", str(pairs / "renders"), "--images", str(pairs / "images"),
                                 "--poses", str(data_dir / "fox" / "sparse" / "0"),
                                 "--reference", str(data_dir / "lego" / "sparse" / "0"), "-o", str(out), "--no-lpips"])
    assert result.exit_code == 3  # no image name in common: after the image metrics were computed
    assert not out.exists() and not (pairs / "m_contact_sheet.png").exists() and not (pairs / "m_poses.png").exists()
