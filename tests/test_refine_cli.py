"""``2xplat refine`` end to end on a tiny exact scene: EPA (both variants) and Gaussian post-optimisation."""

from __future__ import annotations

import json
import re

import pytest
import torch
from typer.testing import CliRunner

from twoxplat.cameras import Cameras, invert_se3, look_at_c2w, se3_exp
from twoxplat.cli.main import app
from twoxplat.gaussians import Gaussians
from twoxplat.io.colmap import read_cameras, write_model
from twoxplat.io.images import write_image
from twoxplat.io.ply import read_ply, write_ply
from twoxplat.experts.refinement.epa import pose_change
from twoxplat.render.scene import render_gaussians

runner = CliRunner()
F64 = torch.float64


def _refine(*args):
    return runner.invoke(app, ["refine", *map(str, args), "--quiet", "--backend", "cpu", "--device", "cpu"])


@pytest.fixture
def no_lpips_weights(monkeypatch, tmp_path):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "empty_torch_home"))
    monkeypatch.delenv("TWOXPLAT_VGG16_WEIGHTS", raising=False)
    monkeypatch.delenv("TWOXPLAT_LPIPS_WEIGHTS", raising=False)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """scene.ply (context views 00, 02, 03 in its metadata), images = its exact renders (PNG), and a COLMAP model
    whose camera 01 is perturbed by ~4 deg / 0.09 units. Returns (root, true cameras)."""
    root = tmp_path_factory.mktemp("refine")
    g = torch.Generator().manual_seed(0)
    n, views, W, H = 200, 4, 32, 24
    opacity_sh = torch.randn(n, 9, generator=g) * 0.5
    opacity_sh[:, 0] += 5.0
    gaussians = Gaussians(
        means=(torch.rand(n, 3, generator=g) * 2 - 1) * torch.tensor([1.2, 0.9, 1.0]),
        quats=torch.randn(n, 4, generator=g), log_scales=torch.full((n, 3), -2.0) + 0.3 * torch.randn(n, 3, generator=g),
        opacity_logits=torch.full((n,), 2.0), sh=torch.randn(n, 4, 3, generator=g) * 0.6, opacity_sh=opacity_sh,
        metadata={"producer": "test", "context_views": ["00.png", "02.png", "03.png"]},
    )
    ang = torch.linspace(-0.5, 0.5, views, dtype=F64)
    eye = torch.stack([2.6 * torch.sin(ang), torch.full((views,), -0.4, dtype=F64), -2.6 * torch.cos(ang)], -1)
    c2w = look_at_c2w(eye, torch.zeros(views, 3, dtype=F64), torch.tensor([0.0, -1.0, 0.0], dtype=F64))
    K = torch.tensor([[0.55 * W, 0, W / 2], [0, 0.55 * W, H / 2], [0, 0, 1]], dtype=F64).expand(views, 3, 3).clone()
    cameras = Cameras([f"{i:02d}.png" for i in range(views)], invert_se3(c2w), K,
                      torch.full((views,), W), torch.full((views,), H))
    images = render_gaussians(gaussians, cameras, render_mode="RGB", backend="cpu")["rgb"]
    for name, img in zip(cameras.names, images):
        write_image(root / "images" / name, img.clamp(0, 1).numpy())
    write_ply(root / "scene.ply", gaussians)
    w2c = cameras.w2c.clone()
    w2c[1] = se3_exp(torch.tensor([0.06, -0.05, 0.05, 0.05, -0.04, 0.03], dtype=F64)) @ w2c[1]
    write_model(Cameras(cameras.names, w2c, K, cameras.width, cameras.height), root / "sparse" / "0")
    return root, cameras


def test_epa_yonosplat_aligns_the_non_context_camera(workspace, tmp_path, no_lpips_weights):
    root, truth = workspace
    out = tmp_path / "aligned"
    result = _refine(root / "scene.ply", "--poses", root / "sparse" / "0", "--images", root / "images", "-o", out,
                     "--epa", "yonosplat", "--iters", "60", "--size", "0")
    assert result.exit_code == 0, result.output
    aligned = read_cameras(out / "sparse" / "0")
    start = read_cameras(root / "sparse" / "0")
    rot, dist = pose_change(truth.w2c, aligned.w2c)
    assert rot[1] < 1.0 and dist[1] < 0.03, (rot, dist)
    torch.testing.assert_close(aligned.w2c[[0, 2, 3]], start.w2c[[0, 2, 3]])  # context views untouched
    record = json.loads((out / "2xplat.json").read_text())["refine"]
    epa = record["epa"]
    assert record["targets"] == ["01.png"]
    assert (epa["variant"], epa["lr"], epa["iterations"], epa["loss_requested"]) == ("yonosplat", 5e-3, 60, "mse+lpips")
    assert epa["loss"] == "mse" and "LPIPS" in epa["lpips_unavailable"]  # no weights here: said, not hidden
    assert epa["frame_views"] == ["00.png", "02.png", "03.png"] and "first context camera" in epa["frame"]
    assert "re-evaluated" in epa["view_dependent_opacity"]
    view = record["per_view"][0]
    assert view["psnr_after"] > view["psnr_before"] + 10
    assert len(record["loss_curve"]) == 61
    assert (out / "renders" / "01.png").is_file() and not (out / "scene.ply").exists()


def test_epa_2xplat_defaults_and_size_crop(workspace, tmp_path):
    """The official settings (lr 1e-4, MSE) at a 16x16 centre crop: the loss goes down, poses move a little."""
    root, truth = workspace
    out = tmp_path / "aligned"
    result = _refine(root / "scene.ply", "--poses", root, "--images", root / "images", "-o", out,
                     "--iters", "5", "--size", "16", "--targets", "01.png,03.png", "--json")
    assert result.exit_code == 0, result.output
    record = json.loads(result.stdout)
    assert (record["epa"]["variant"], record["epa"]["lr"], record["epa"]["loss"]) == ("2xplat", 1e-4, "mse")
    assert record["size"] == 16 and record["targets"] == ["01.png", "03.png"]
    assert record["loss_curve"][-1] < record["loss_curve"][0]
    assert "average context camera" in record["epa"]["frame"]
    world = _refine(root / "scene.ply", "--poses", root, "--images", root / "images", "-o", tmp_path / "world",
                    "--iters", "2", "--size", "0", "--frame", "world", "--no-renders", "--json")
    assert world.exit_code == 0, world.output
    assert json.loads(world.stdout)["epa"]["frame"] == "world" and not (tmp_path / "world" / "renders").exists()


def test_gaussians_mode_keeps_layout_and_metadata(workspace, tmp_path):
    root, truth = workspace
    g = read_ply(root / "scene.ply")
    g.sh[:, 0] += 0.3  # a colour offset the post-optimisation must remove
    write_ply(tmp_path / "off.ply", g)
    write_model(truth, tmp_path / "true")
    out = tmp_path / "post"
    result = _refine(tmp_path / "off.ply", "--poses", tmp_path / "true", "--images", root / "images", "-o", out,
                     "--mode", "gaussians", "--iters", "40", "--size", "0", "--loss", "mse", "--with-poses",
                     "--pose-lr", "1e-5")
    assert result.exit_code == 0, result.output
    refined = read_ply(out / "scene.ply")
    assert refined.metadata["context_views"] == g.metadata["context_views"]
    assert refined.metadata["refine"]["mode"] == "gaussians"
    assert refined.opacity_sh is not None and len(refined) == len(g)
    torch.testing.assert_close(refined.opacity_logits, 0.28209479177387814 * refined.opacity_sh[:, 0])
    record = json.loads((out / "2xplat.json").read_text())["refine"]
    assert record["iterations"] == 40 and "poses (all views)" in record["post_optimisation"]["optimised"]
    curve = record["loss_curve"]
    assert sum(curve[-8:]) < 0.5 * sum(curve[:8])
    assert sorted(p.name for p in (out / "renders").iterdir()) == truth.names


def test_errors(workspace, tmp_path):
    root, _ = workspace
    args = [root / "scene.ply", "--poses", root, "--images", root / "images"]
    assert _refine(*args, "-o", tmp_path / "a", "--targets", "nope.png").exit_code == 3
    assert _refine(*args, "-o", tmp_path / "a", "--mode", "bogus").exit_code == 2
    assert _refine(*args, "-o", tmp_path / "a", "--epa", "bogus").exit_code == 2
    (tmp_path / "exists").mkdir()
    (tmp_path / "exists" / "thesis.txt").write_text("not ours")
    for extra in ([], ["--overwrite"]):  # a folder holding files 2xplat did not write is never replaced
        refused = _refine(*args, "-o", tmp_path / "exists", *extra)
        assert refused.exit_code == 4 and "thesis.txt" in refused.output, refused.output
    assert (tmp_path / "exists" / "thesis.txt").read_text() == "not ours"


@pytest.mark.parametrize("foreign", ["renders/thesis.txt", "sparse/0/project.ini", "renders/02.png", "notes.md"])
def test_overwrite_refuses_a_folder_holding_files_refine_does_not_write(workspace, tmp_path, foreign):
    """Issue 9 §1: `refine -o Y --overwrite` deleted Y/renders/thesis.txt and Y/sparse/0/project.ini. A render of a
    view this call does not optimise (02.png, targets 01.png) is not refine's either."""
    root, _ = workspace
    out = tmp_path / "Y"
    (out / foreign).parent.mkdir(parents=True)
    (out / foreign).write_text("important\n")
    refused = _refine(root / "scene.ply", "--poses", root / "sparse" / "0", "--images", root / "images", "-o", out,
                      "--overwrite", "--iters", "1", "--size", "0", "--targets", "01.png")
    assert refused.exit_code == 4 and repr(foreign) in refused.output, refused.output
    assert (out / foreign).read_text() == "important\n"


def test_overwrite_replaces_a_refine_output_without_a_manifest(workspace, tmp_path):
    """A folder an older version wrote (no manifest) holding only the names refine writes is replaced."""
    root, _ = workspace
    out = tmp_path / "Y"
    args = [root / "scene.ply", "--poses", root / "sparse" / "0", "--images", root / "images", "-o", out,
            "--iters", "1", "--size", "0", "--targets", "01.png,03.png", "--mode", "gaussians"]

    def files():
        return sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())

    assert _refine(*args).exit_code == 0
    first = files()
    assert {"2xplat.json", "scene.ply", "renders/01.png", "renders/03.png", "sparse/0/cameras.bin"} < set(first)
    (out / ".2xplat-manifest.json").unlink()
    again = _refine(*args, "--overwrite")
    assert again.exit_code == 0, again.output
    assert files() == first


def test_help_says_what_overwrite_replaces():
    text = re.sub(r"[│\s]+", " ", runner.invoke(app, ["refine", "--help"], env={"COLUMNS": "120"}).output)
    assert "replaced only when it holds nothing but those files (renders of the views it refines)" in text
    assert "any other file is refused (exit 4)" in text


def test_precision_autocasts_the_perceptual_network(tmp_path):
    """refine --precision bf16: the LPIPS network runs under bf16 autocast (on the CPU too), the loss stays
    float32; a bad name is exit 2."""
    from twoxplat.pipeline.refine import Autocast

    seen = []
    net = torch.nn.Linear(4, 1)
    net.register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    out = Autocast(net, "cpu", torch.bfloat16)(torch.ones(2, 4))
    assert seen == [torch.bfloat16] and out.dtype == torch.float32
    result = runner.invoke(app, ["refine", "a.ply", "--poses", str(tmp_path), "--images", str(tmp_path),
                                 "-o", str(tmp_path / "o"), "--precision", "fp16"])
    assert result.exit_code == 2 and "--precision fp16: expected auto, fp32 or bf16" in result.output, result.output
