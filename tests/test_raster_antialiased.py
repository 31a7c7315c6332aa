"""``rasterize_mode="antialiased"`` (gsplat's name; Mip-Splatting's 2D filter): opacities scaled by
``sqrt(det Σ / det(Σ + eps2d·I))``, so that a small Gaussian covers the same area at every resolution."""

from __future__ import annotations

import pytest
import torch

from twoxplat.render import rasterization
from twoxplat.render.api import antialiasing_compensation
from twoxplat.render.projection import project_gaussians


def _one_gaussian(scale: float, size: int, mode: str, backend: str = "cpu", dtype=torch.float32):
    """Alpha of one white Gaussian of std ``scale`` at depth 2, seen by a ``size``² camera with a 90° field of
    view (so the same picture at every ``size``)."""
    means = torch.tensor([[0.0, 0.0, 2.0]], dtype=dtype)
    quats = torch.tensor([[1.0, 0, 0, 0]], dtype=dtype)
    K = torch.tensor([[[size / 2, 0, size / 2], [0, size / 2, size / 2], [0, 0, 1]]], dtype=dtype)
    _, alpha, meta = rasterization(means, quats, torch.full((1, 3), scale, dtype=dtype), torch.tensor([0.9], dtype=dtype),
                                   torch.ones(1, 3, dtype=dtype), torch.eye(4, dtype=dtype)[None], K, size, size,
                                   rasterize_mode=mode, backend=backend)
    return alpha[0, ..., 0], meta


def test_compensation_is_the_determinant_ratio_of_the_projection():
    torch.manual_seed(0)
    n = 50
    means = torch.randn(n, 3, dtype=torch.float64) * 0.3 + torch.tensor([0, 0, 3.0], dtype=torch.float64)
    quats = torch.randn(n, 4, dtype=torch.float64)
    scales = torch.rand(n, 3, dtype=torch.float64) * 0.05 + 1e-3
    K = torch.tensor([[[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]]], dtype=torch.float64)
    proj = project_gaussians(means, quats, scales, torch.eye(4, dtype=torch.float64)[None], K, 128, 96, eps2d=0.3)
    xx, xy, yy = proj.cov2d.unbind(-1)  # dilated
    det_dilated = xx * yy - xy * xy
    det = (xx - 0.3) * (yy - 0.3) - xy * xy
    torch.testing.assert_close(antialiasing_compensation(proj.conics, 0.3), (det / det_dilated).sqrt())


def test_culled_gaussians_get_no_opacity_and_no_nan():
    conics = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 1.0]]], requires_grad=True)
    comp = antialiasing_compensation(conics, 0.3)
    comp.sum().backward()
    assert comp[0, 0] == 0 and torch.isfinite(conics.grad).all()


def test_a_large_gaussian_is_unchanged_and_a_small_one_keeps_its_area_across_resolutions():
    classic, _ = _one_gaussian(0.5, 64, "classic")
    anti, meta = _one_gaussian(0.5, 64, "antialiased")
    assert float((classic - anti).abs().max()) < 0.01  # std of 8 px: the 0.3 px² dilation hardly matters
    assert meta["opacities"].shape == (1, 1) and float(meta["opacities"][0, 0]) < 0.9
    # A Gaussian of about a pixel: its alpha integrated over the image (in units of the image area) stays the same
    # when the image is rendered at a quarter of the pixels, where classic rasterisation inflates it.
    area = {mode: [float(_one_gaussian(0.004, s, mode)[0].sum()) / s**2 for s in (256, 128)]
            for mode in ("classic", "antialiased")}
    assert area["antialiased"][1] == pytest.approx(area["antialiased"][0], rel=0.1)
    assert area["classic"][1] > 2 * area["classic"][0]


@pytest.mark.parametrize("backend", ["cpu", "reference"])
def test_gradients_reach_scales_and_opacities(backend):
    scales = torch.full((1, 3), 0.01, requires_grad=True)
    means = torch.tensor([[0.0, 0.0, 2.0]])
    K = torch.tensor([[[32.0, 0, 32], [0, 32.0, 32], [0, 0, 1]]])
    opacity = torch.tensor([0.9], requires_grad=True)
    rgb, _, _ = rasterization(means, torch.tensor([[1.0, 0, 0, 0]]), scales, opacity, torch.ones(1, 3),
                              torch.eye(4)[None], K, 64, 64, rasterize_mode="antialiased", backend=backend)
    rgb.sum().backward()
    assert torch.isfinite(scales.grad).all() and scales.grad.abs().sum() > 0 and opacity.grad.abs() > 0


def test_unknown_mode_is_refused():
    with pytest.raises(ValueError, match="rasterize_mode"):
        _one_gaussian(0.1, 16, "mip")


# ------------------------------------------------------------------------------- the mode a splat was fitted in
@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """A classical splat of the tiny example fitted in antialiased mode (a few steps), and its scene."""
    from twoxplat import synthetic
    from twoxplat.pipeline import splat

    root = tmp_path_factory.mktemp("aa")
    synthetic.write_example(synthetic.generate(num_views=4, size=40, seed=0, num_points=200), root / "scene")
    out = root / "aa.ply"
    splat.main(root / "scene" / "images", root / "scene" / "sparse" / "0", out,
               splat.SplatConfig(expert="classical", resolution=40, iterations=3, rasterize_mode="antialiased"))
    return root, out


def test_the_splat_records_its_mode_and_render_follows_it(fitted, tmp_path):
    import json

    from typer.testing import CliRunner

    from twoxplat.cli.main import app
    from twoxplat.io.ply import read_ply
    from twoxplat.render.scene import fitted_mode

    root, ply = fitted
    assert fitted_mode(read_ply(ply)) == "antialiased"
    args = ["render", str(ply), "--poses", str(root / "scene" / "sparse" / "0"), "--json", "--quiet"]
    auto = CliRunner().invoke(app, [*args, "-o", str(tmp_path / "auto")])
    classic = CliRunner().invoke(app, [*args, "-o", str(tmp_path / "classic"), "--rasterize-mode", "classic"])
    assert json.loads(auto.stdout)["rasterize_mode"] == "antialiased"
    assert json.loads(classic.stdout)["rasterize_mode"] == "classic"
    name = sorted(p.name for p in (tmp_path / "auto").glob("*.png"))[0]
    assert (tmp_path / "auto" / name).read_bytes() != (tmp_path / "classic" / name).read_bytes()
    bad = CliRunner().invoke(app, [*args, "-o", str(tmp_path / "bad"), "--rasterize-mode", "mip"])
    assert bad.exit_code == 2 and "--rasterize-mode mip" in bad.output


def test_an_unknown_recorded_mode_is_bad_input(fitted, tmp_path):
    from dataclasses import replace

    from typer.testing import CliRunner

    from twoxplat.cli.main import app
    from twoxplat.io.ply import read_ply, write_ply

    root, ply = fitted
    g = read_ply(ply)
    write_ply(tmp_path / "odd.ply", replace(g, metadata={**g.metadata, "rasterize_mode": "mip"}))
    result = CliRunner().invoke(app, ["render", str(tmp_path / "odd.ply"), "--poses", str(root / "scene" / "sparse" / "0"),
                                      "-o", str(tmp_path / "out")])
    assert result.exit_code == 3 and "odd.ply" in result.output and "'mip'" in result.output
