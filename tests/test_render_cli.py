"""`2xplat render`: a .ply seen from the cameras of a COLMAP model, written as images."""

from __future__ import annotations

import numpy as np
import OpenImageIO as oiio
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from twoxplat.cameras import Cameras, invert_se3, look_at_c2w
from twoxplat.cli.main import app
from twoxplat.gaussians import SH_C0, Gaussians
from twoxplat.io.colmap import write_model
from twoxplat.io.ply import write_ply

runner = CliRunner()


def _scene(tmp_path):
    """Three opaque, coloured Gaussians at known points, and two cameras looking at them."""
    means = torch.tensor([[0.0, 0.0, 0.0], [0.6, 0.0, 0.0], [0.0, 0.5, 0.0]])
    rgb = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    g = Gaussians(
        means=means, quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(3, 1), log_scales=torch.full((3, 3), -2.5),
        opacity_logits=torch.full((3,), 6.0), sh=((rgb - 0.5) / SH_C0)[:, None, :],
    )
    write_ply(tmp_path / "scene.ply", g)
    eye = torch.tensor([[0.2, 0.2, -3.0], [1.5, 0.3, -2.5]], dtype=torch.float64)
    c2w = look_at_c2w(eye, torch.tensor([0.2, 0.2, 0.0], dtype=torch.float64), torch.tensor([0.0, -1.0, 0.0],
                                                                                             dtype=torch.float64))
    K = torch.tensor([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]], dtype=torch.float64).repeat(2, 1, 1)
    cams = Cameras(names=["a.jpg", "sub/b.jpg"], w2c=invert_se3(c2w), K=K, width=torch.tensor([64, 64]),
                   height=torch.tensor([48, 48]))
    write_model(cams, tmp_path / "ws" / "sparse" / "0")
    return g, cams


def _project(cams: Cameras, i: int, p: torch.Tensor) -> tuple[int, int]:
    x = cams.K[i] @ (cams.w2c[i, :3, :3] @ p.double() + cams.w2c[i, :3, 3])
    return int(x[0] / x[2]), int(x[1] / x[2])


def test_render_writes_every_camera_with_depth_and_alpha(tmp_path):
    g, cams = _scene(tmp_path)
    out = tmp_path / "renders"
    result = runner.invoke(app, ["render", str(tmp_path / "scene.ply"), "--poses", str(tmp_path / "ws"),
                                 "-o", str(out), "--depth", "--alpha", "--quiet"])
    assert result.exit_code == 0, result.output
    for i, name in enumerate(["a.png", "sub/b.png"]):
        img = np.asarray(Image.open(out / name))
        assert img.shape == (48, 64, 3)
        # Each Gaussian shows its own colour where it projects; the background stays white.
        for mean, color in zip(g.means, np.eye(3) * 255):
            u, v = _project(cams, i, mean)
            assert np.abs(img[v, u].astype(float) - color).max() < 60, (name, u, v, img[v, u])
        assert (img[0, 0] == 255).all()
        alpha = np.asarray(Image.open(out / "alpha" / name))
        assert alpha.shape == (48, 64) and alpha[0, 0] == 0 and alpha.max() > 200
        depth = oiio.ImageInput.open(str(out / "depth" / name.replace(".png", ".exr")))
        d = depth.read_image("float")
        depth.close()
        u, v = _project(cams, i, g.means[0])
        z = float(cams.w2c[i, 2, :3] @ g.means[0].double() + cams.w2c[i, 2, 3])
        assert d.shape[:2] == (48, 64) and abs(float(d[v, u, 0]) - z) < 0.05 * z


def test_render_subset_refuses_existing_output_and_bad_names(tmp_path):
    _scene(tmp_path)
    args = ["render", str(tmp_path / "scene.ply"), "--poses", str(tmp_path / "ws"), "-o", str(tmp_path / "r")]
    assert runner.invoke(app, args + ["--names", "a.jpg", "-q"]).exit_code == 0
    # The renders and the manifest of what 2xplat wrote there (so --overwrite knows what it may replace).
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == [".2xplat-manifest.json", "a.png"]
    again = runner.invoke(app, args + ["-q"])
    assert again.exit_code == 4 and "--overwrite" in again.output
    assert runner.invoke(app, args + ["--overwrite", "-q"]).exit_code == 0
    assert (tmp_path / "r" / "sub" / "b.png").exists()
    bad = runner.invoke(app, ["render", str(tmp_path / "scene.ply"), "--poses", str(tmp_path / "ws"), "-o",
                              str(tmp_path / "r2"), "--names", "nope.jpg"])
    assert bad.exit_code == 3 and "nope.jpg" in bad.output and not (tmp_path / "r2").exists()


@pytest.mark.parametrize("what", ["ply", "poses", "background"])
def test_render_bad_inputs_are_one_line_errors(tmp_path, what):
    _scene(tmp_path)
    ply, poses, extra = tmp_path / "scene.ply", tmp_path / "ws", []
    if what == "ply":
        ply = tmp_path / "missing.ply"
    elif what == "poses":
        poses = tmp_path / "nowhere"
    else:
        extra = ["--background", "1,1"]
    result = runner.invoke(app, ["render", str(ply), "--poses", str(poses), "-o", str(tmp_path / "r"), *extra])
    assert result.exit_code == (2 if what == "background" else 3)
    assert len([line for line in result.output.splitlines() if line.strip()]) == 1
    assert not (tmp_path / "r").exists()


def test_renders_go_into_the_workspace_given_as_poses(tmp_path):
    """`--poses WS` means WS/sparse/0: WS/renders is beside the model, not inside an input."""
    _scene(tmp_path)
    ply, ws = str(tmp_path / "scene.ply"), tmp_path / "ws"
    assert runner.invoke(app, ["render", ply, "--poses", str(ws), "-o", str(ws / "renders"), "-q"]).exit_code == 0
    inside = runner.invoke(app, ["render", ply, "--poses", str(ws), "-o", str(ws / "sparse" / "0" / "r"), "-q"])
    assert inside.exit_code == 2 and "lies inside the input" in inside.output


def test_a_missing_ply_is_named_before_the_output_is_judged(tmp_path):
    """Inputs first, in the order a user fixes them: a missing .ply, not a refused output folder."""
    _scene(tmp_path)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.txt").write_text("mine")
    result = runner.invoke(app, ["render", str(tmp_path / "nothing.ply"), "--poses", str(tmp_path / "ws"), "-o",
                                 str(tmp_path / "mine"), "--overwrite"])
    assert result.exit_code == 3 and "nothing.ply: PLY file not found" in result.output, result.output
