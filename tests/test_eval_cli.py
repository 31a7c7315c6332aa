"""``2xplat eval`` end to end: image metrics on small generated images, pose metrics on the shared fox model."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from twoxplat.cameras import quat_wxyz_to_rotmat
from twoxplat.cli.main import app
from twoxplat.io.colmap import read_cameras, write_model
from twoxplat.io.images import load_image

runner = CliRunner()


def _eval(*args):
    return runner.invoke(app, ["eval", *map(str, args), "--quiet"])


@pytest.fixture
def no_lpips_weights(monkeypatch, tmp_path):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "empty_torch_home"))
    monkeypatch.delenv("TWOXPLAT_VGG16_WEIGHTS", raising=False)
    monkeypatch.delenv("TWOXPLAT_LPIPS_WEIGHTS", raising=False)


@pytest.fixture
def image_dirs(tmp_path):
    """GT JPEGs a, b, c; renders a.png (noisy), b.png (exact decode of b.jpg), extra.png (no GT)."""
    rng = np.random.default_rng(0)
    gt_dir, render_dir = tmp_path / "gt", tmp_path / "renders"
    gt_dir.mkdir()
    render_dir.mkdir()
    for name in "abc":
        Image.fromarray(rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)).save(gt_dir / f"{name}.jpg", quality=95)
    a = np.round(load_image(gt_dir / "a.jpg") * 255).astype(np.int16)
    noisy = np.clip(a + rng.integers(-20, 21, a.shape), 0, 255).astype(np.uint8)
    Image.fromarray(noisy).save(render_dir / "a.png")
    Image.fromarray(np.round(load_image(gt_dir / "b.jpg") * 255).astype(np.uint8)).save(render_dir / "b.png")
    Image.fromarray(noisy).save(render_dir / "extra.png")
    return render_dir, gt_dir


def test_renders_side_outputs_are_not_renders(image_dirs, tmp_path, no_lpips_weights):
    """`render --alpha --depth` writes alpha/*.png and depth/*.exr beside the renders: not scored, not warned of."""
    renders, gt = image_dirs
    (renders / "extra.png").unlink()
    for sub, name in (("alpha", "a.png"), ("depth", "a.exr")):
        (renders / sub).mkdir()
        shutil.copy(renders / "a.png", renders / sub / name)
    result = runner.invoke(app, ["eval", "--renders", str(renders), "--images", str(gt), "--json"])
    assert result.exit_code == 0, result.output
    assert "no ground-truth" not in result.output  # (the only warning is about LPIPS weights)
    im = json.loads(result.stdout)["images"]
    assert im["count"] == 2 and im["unmatched_renders"] == []


def test_image_metrics_match_by_stem_and_record_the_protocol(image_dirs, tmp_path, no_lpips_weights):
    renders, gt = image_dirs
    out = tmp_path / "metrics.json"
    result = _eval("--renders", renders, "--images", gt, "-o", out)
    assert result.exit_code == 0, result.output
    metrics = json.loads(out.read_text())
    im = metrics["images"]
    assert im["count"] == 2 and [r["name"] for r in im["per_image"]] == ["a.jpg", "b.jpg"]
    assert im["unmatched_renders"] == ["extra.png"] and im["unmatched_ground_truth"] == ["c.jpg"]
    assert im["resolution"] == [[32, 24]]
    pred, ref = load_image(renders / "a.png"), load_image(gt / "a.jpg")
    expected_psnr = -10 * math.log10(float(np.mean((pred.astype(np.float64) - ref) ** 2)))
    row_a, row_b = im["per_image"]
    assert row_a["psnr"] == pytest.approx(expected_psnr, abs=1e-4)
    assert row_b["psnr"] is None and row_b["ssim"] == pytest.approx(1.0)  # identical: infinite PSNR -> null
    assert 0 < row_a["ssim"] < 1
    assert im["summary"]["ssim"]["mean"] == pytest.approx((row_a["ssim"] + 1.0) / 2)
    assert im["summary"]["ssim"]["std"] == pytest.approx(abs(row_a["ssim"] - 1.0) / 2)
    # No weights on disk: LPIPS is null with the reason, never a substitute value.
    assert row_a["lpips"] is None and im["summary"]["lpips"]["mean"] is None
    assert "vgg16-397923af.pth" in im["protocol"]["lpips_unavailable"]
    assert "gaussian_weights=True" in im["protocol"]["ssim"]
    assert {"twoxplat", "torch", "numpy", "pycolmap"} <= set(metrics["versions"])


def _subset(cameras, k):
    return cameras.select(list(range(k)))


def _rot_z(deg: float) -> torch.Tensor:
    a = math.radians(deg)
    R = torch.eye(4, dtype=torch.float64)
    R[:2, :2] = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64)
    return R


def test_a_model_against_itself_is_perfect(data_dir):
    result = runner.invoke(app, ["eval", "--poses", str(data_dir / "fox"), "--reference",
                                 str(data_dir / "fox" / "sparse" / "0"), "--json", "--quiet"])
    assert result.exit_code == 0, result.output
    poses = json.loads(result.stdout)["poses"]
    assert poses["count"] == 67 and poses["auc_v2_vggt"]["pairs"] == 67 * 66 // 2
    for key in ("auc_v1_yonosplat", "auc_v2_vggt"):
        for t in (5, 10, 20):
            assert poses[key][f"auc@{t}"] == pytest.approx(1.0, abs=1e-6)
    assert poses["relative_rotation_error_deg"]["max"] < 1e-4
    assert poses["relative_translation_error_deg"]["max"] < 1e-4
    assert poses["center_error"]["max"] < 1e-9 and poses["center_error"]["alignment"]["scale"] == pytest.approx(1.0)


def test_a_perturbed_copy_gives_the_expected_errors(data_dir, tmp_path):
    ref = _subset(read_cameras(data_dir / "fox"), 8)
    write_model(ref, tmp_path / "ref" / "sparse" / "0")
    # The prediction lives in another world (similarity: scale 2, rotation, shift) and camera 3 is turned 7.5°
    # about its own optical axis: only rotation errors of the views that involve camera 3 appear.
    world = torch.eye(4, dtype=torch.float64)
    world[:3, :3] = quat_wxyz_to_rotmat(torch.tensor([0.9, 0.1, -0.3, 0.2], dtype=torch.float64))
    world[:3, 3] = torch.tensor([1.0, -3.0, 2.0], dtype=torch.float64)
    c2w = world @ ref.c2w
    c2w[:, :3, 3] = (c2w[:, :3, 3] - world[:3, 3]) * 2.0 + world[:3, 3]
    c2w[3] = c2w[3] @ _rot_z(7.5)  # not an integer degree: V2 bins errors by whole degrees
    pred = type(ref)(names=ref.names, w2c=torch.linalg.inv(c2w), K=ref.K, width=ref.width, height=ref.height)
    write_model(pred, tmp_path / "pred" / "sparse" / "0")
    out = tmp_path / "m.json"
    result = _eval("--poses", tmp_path / "pred", "--reference", tmp_path / "ref", "-o", out)
    assert result.exit_code == 0, result.output
    assert "AUC V1 YoNoSplat @5/10/20: 0.8929 / 0.9464 / 0.9732" in result.stdout  # plain lines when piped
    poses = json.loads(out.read_text())["poses"]
    v1, v2 = poses["auc_v1_yonosplat"], poses["auc_v2_vggt"]
    # V1: one of 7 anchored views is 7.5° off -> scene error 7.5/7°; one scene: AUC@T = 1 - e/(2T).
    # The six error-free views are not exactly 0: acos near 1 turns each rounding step of the cosine into ~1e-6°,
    # and how many steps there are depends on the host's kernels (1.0714294 here, 1.0714297 on an AMD EPYC host),
    # hence 1e-5° and not 1e-6°.
    scene_err, tol = 7.5 / 7, 1e-5
    assert v1["scene_error_deg"] == pytest.approx(scene_err, abs=tol)
    for t in (5, 10, 20):
        assert v1[f"auc@{t}"] == pytest.approx(1 - scene_err / (2 * t), abs=tol / (2 * t))
    # V2: 7 of 28 pairs at 7.5° (bin 7), the rest at 0°.
    assert v2["pairs"] == 28
    assert [v2[f"auc@{t}"] for t in (5, 10, 20)] == pytest.approx([0.75, (7 * 0.75 + 3) / 10, (7 * 0.75 + 13) / 20])
    assert poses["relative_rotation_error_deg"]["max"] == pytest.approx(7.5, abs=1e-6)
    # (error-free pairs sit at the 1e-15 clamp of the VGGT formula, 3.6e-6 deg)
    assert poses["relative_rotation_error_deg"]["mean"] == pytest.approx(7.5 * 7 / 28, abs=1e-5)
    # rel_ij = w2c_i inv(w2c_j) expresses the baseline in camera i's axes: only the 4 pairs (3, j > 3) see the
    # turn in their translation direction (by at most the 7.5° rotation).
    trans = poses["relative_translation_error_deg"]
    assert trans["median"] < 1e-4 and 0.1 < trans["max"] <= 7.5 + 1e-6
    per_view = {r["name"]: r for r in poses["per_view"]}
    # V1 per-view errors are float32 (the official recipe): at 7.5° one rounding step of the cosine is ~2.6e-5°
    assert per_view[ref.names[3]]["v1_err_R_deg"] == pytest.approx(7.5, abs=1e-4)
    assert per_view[ref.names[0]]["v1_err_R_deg"] is None  # the anchor
    center = poses["center_error"]
    assert center["max"] < 1e-9 and center["alignment"]["scale"] == pytest.approx(0.5)


def test_bad_inputs_give_one_line_errors_and_write_nothing(data_dir, image_dirs, tmp_path):
    renders, gt = image_dirs
    out = tmp_path / "m.json"
    cases = [
        (["--renders", tmp_path / "missing", "--images", gt], 3, "missing"),
        (["--poses", tmp_path / "missing", "--reference", data_dir / "fox"], 3, "missing"),
        (["--poses", data_dir / "fern", "--reference", data_dir / "fox"], 3, "no image name in common"),
        (["--renders", renders], 2, "go together"),
        ([], 2, "nothing to evaluate"),
    ]
    for args, code, message in cases:
        result = _eval(*args, "-o", out)
        assert result.exit_code == code, (args, result.output)
        lines = result.output.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], result.output
        assert not out.exists()
    other = tmp_path / "other"
    other.mkdir()
    Image.fromarray(np.zeros((24, 32, 3), np.uint8)).save(other / "zzz.png")
    result = _eval("--renders", other, "--images", gt, "-o", out)
    assert result.exit_code == 3 and "no render has the name" in result.output and not out.exists()


def test_an_existing_output_is_kept_without_overwrite(data_dir, tmp_path):
    out = tmp_path / "m.json"
    out.write_text("keep")
    args = ("--poses", data_dir / "fern", "--reference", data_dir / "fern", "-o", out)
    assert _eval(*args).exit_code == 4 and out.read_text() == "keep"
    assert _eval(*args, "--overwrite").exit_code == 0
    assert json.loads(out.read_text())["poses"]["count"] == 20


def test_distorted_prediction_models_are_accepted_for_pose_metrics(data_dir, tmp_path):
    model = tmp_path / "sfm" / "sparse" / "0"
    shutil.copytree(data_dir / "fox" / "sparse" / "0", model)
    lines = (model / "cameras.txt").read_text().splitlines()
    lines = [ln if ln.startswith("#") else "1 SIMPLE_RADIAL 288 512 371.0 144.0 256.0 0.01" for ln in lines]
    (model / "cameras.txt").write_text("\n".join(lines) + "\n")
    result = runner.invoke(app, ["eval", "--poses", str(model), "--reference", str(data_dir / "fox"), "--json", "-q"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["poses"]["auc_v2_vggt"]["auc@5"] == pytest.approx(1.0)
