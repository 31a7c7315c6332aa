"""Benchmark protocols (``2xplat eval --protocol``): the official index files, both dataset layouts, and a full
run of every setting on tiny datasets built here, with tiny random-weight experts (MVP_TINY + DA3 da3-tiny-l)."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from twoxplat.cameras import invert_se3, look_at_c2w
from twoxplat.cli.main import app
from twoxplat.cli.tables import print_protocol
from twoxplat.errors import BadInputError
from twoxplat.experts.geometry.da3.model import DepthAnything3
from twoxplat.experts.appearance.mvp.model import MVP, MVP_TINY
from twoxplat.io.preprocess import resize_crop
from twoxplat.pipeline import protocols
from twoxplat.pipeline.protocols import PROTOCOLS, Dataset, ProtocolConfig, ProtocolModels, load_index, run_protocol

F64 = torch.float64
W, H = 40, 30  # stored size of the tiny frames (resized to cover 112 and centre-cropped)


def trajectory(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """w2c [n, 4, 4] on an arc looking at the origin and K [3, 3] at W x H."""
    ang = torch.linspace(-0.8, 0.8, n, dtype=F64)
    eye = torch.stack([3 * torch.sin(ang), 0.2 * torch.cos(3 * ang), -3 * torch.cos(ang)], -1)
    c2w = look_at_c2w(eye, torch.zeros(n, 3, dtype=F64), torch.tensor([0.0, -1.0, 0.0], dtype=F64))
    K = torch.tensor([[35.0, 0, W / 2], [0, 35.0, H / 2], [0, 0, 1]], dtype=F64)
    return invert_se3(c2w), K


def frame_images(n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (H // 3 + 1, W // 4 + 4, 3)).astype(np.uint8)
    return [np.ascontiguousarray(np.kron(base, np.ones((3, 4, 1), np.uint8))[:H, i % 4 : i % 4 + W]) for i in range(n)]


def write_opencv_scene(folder, n: int, seed: int) -> None:
    w2c, K = trajectory(n)
    (folder / "images").mkdir(parents=True)
    frames = []
    for i, img in enumerate(frame_images(n, seed)):
        Image.fromarray(img).save(folder / "images" / f"frame_{i:05d}.png")
        frames.append({"file_path": f"images/frame_{i:05d}.png", "fx": 35.0, "fy": 35.0, "cx": W / 2, "cy": H / 2,
                       "w": W, "h": H, "w2c": w2c[i].tolist()})
    (folder / "opencv_cameras.json").write_text(json.dumps({"frames": frames}))


def tiny_models(seed: int = 0) -> ProtocolModels:
    torch.manual_seed(seed)
    geometry = DepthAnything3("da3-tiny-l").eval()
    with torch.no_grad():  # the fixtures' recipe: ReLU'd fov outputs ~1 rad instead of 0 (no degenerate focal)
        geometry.model.cam_dec.fc_fov[0].bias += 1.0
    return ProtocolModels(MVP(MVP_TINY).eval(), geometry, {"appearance": "MVP_TINY random", "geometry": "da3-tiny-l"})


def tiny_config(**kw) -> ProtocolConfig:
    base = dict(max_scenes=2, resolution=112, epa_iterations=2, lpips=False, precision="fp32", backend="cpu",
                device="cpu")
    return ProtocolConfig(**{**base, **kw})


# ---------------------------------------------------------------------------------------------- index files
@pytest.mark.parametrize("name,scenes,context", [("dl3dv-6v", 140, 6), ("dl3dv-12v", 140, 12),
                                                 ("dl3dv-24v", 140, 24), ("re10k-6v", 1600, 6)])
def test_official_index_files(protocols_dir, name, scenes, context):
    index = load_index(protocols_dir, PROTOCOLS[name])  # a folder resolves to the official file name
    assert len(index) == scenes
    assert all(len(v["context"]) == context and len(v["target"]) == 8 for v in index.values())
    if name.startswith("dl3dv"):
        hashes = (protocols_dir / "dl3dv_test_scenes.txt").read_text().split()
        assert set(index) == set(hashes)
    if name == "dl3dv-12v":  # kept as published: targets that are also context frames
        assert sum(bool(set(v["context"]) & set(v["target"])) for v in index.values()) == 87


def test_index_list_form_and_wrong_view_count(tmp_path):
    path = tmp_path / "idx.json"
    path.write_text(json.dumps([{"scene_name": "a", "context": [0, 1, 2, 3, 4, 5], "target": [6]}]))
    assert load_index(path, PROTOCOLS["re10k-6v"]) == {"a": {"context": [0, 1, 2, 3, 4, 5], "target": [6]}}
    with pytest.raises(BadInputError, match="needs 12"):
        load_index(path, PROTOCOLS["dl3dv-12v"])


# ------------------------------------------------------------------------------------------------- layouts
def test_pixelsplat_chunk_layout_matches_the_opencv_layout(tmp_path):
    n = 6
    w2c, K = trajectory(n)
    images = frame_images(n, 3)
    write_opencv_scene(tmp_path / "opencv" / "scene", n, 3)
    cams = torch.zeros(n, 18, dtype=torch.float32)
    cams[:, :4] = torch.tensor([K[0, 0] / W, K[1, 1] / H, K[0, 2] / W, K[1, 2] / H])
    cams[:, 6:] = w2c[:, :3].reshape(n, 12).float()
    encoded = []
    for img in images:
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="PNG")  # lossless, so both layouts give the same pixels
        encoded.append(torch.frombuffer(bytearray(buf.getvalue()), dtype=torch.uint8))
    (tmp_path / "chunks" / "test").mkdir(parents=True)
    torch.save([{"key": "scene", "url": "", "timestamps": torch.arange(n), "cameras": cams, "images": encoded}],
               tmp_path / "chunks" / "test" / "000000.torch")
    (tmp_path / "chunks" / "test" / "index.json").write_text(json.dumps({"scene": "000000.torch"}))

    a = Dataset(tmp_path / "opencv").frames("scene", [4, 1])
    chunks = Dataset(tmp_path / "chunks")
    assert chunks.has("scene") and chunks.layout("scene") == "chunks" and not chunks.has("other")
    assert chunks.order(["scene"]) == ["scene"]
    b = chunks.frames("scene", [4, 1])
    torch.testing.assert_close(b.w2c, a.w2c, atol=1e-6, rtol=0)
    torch.testing.assert_close(b.K, a.K)
    for x, y in zip(a.images, b.images):
        np.testing.assert_array_equal(np.round(x * 255).astype(np.uint8), y)
    # the one preprocessing function: resize to cover 112 + centre crop, intrinsics follow
    img, K112, plan = resize_crop(b.images[0], b.K[0], 112)
    imgs, Ks = protocols.preprocess(b, 112)
    torch.testing.assert_close(imgs[0], img)
    torch.testing.assert_close(Ks[0], K112)
    assert (plan.out_height, plan.out_width) == (112, 112)


# ------------------------------------------------------------------------------------------------ full runs
@pytest.fixture(scope="module")
def dl3dv_root(tmp_path_factory, protocols_dir):
    """The first two scenes of the official 6-view index, 50 frames each, in the DL3DV opencv_cameras layout."""
    root = tmp_path_factory.mktemp("dl3dv")
    index = json.loads((protocols_dir / PROTOCOLS["dl3dv-6v"].index_file).read_text())
    for seed, key in enumerate(list(index)[:2]):
        write_opencv_scene(root / key, 50, seed)
    return root


def test_dl3dv_6v_every_setting_with_tiny_experts(dl3dv_root, protocols_dir, tmp_path, capsys):
    out = tmp_path / "metrics.json"
    result = run_protocol("dl3dv-6v", dl3dv_root, protocols_dir, out, tiny_config(), models=tiny_models())
    assert json.loads(out.read_text())["summary"] == result["summary"]
    assert result["scenes"] == 2 and result["missing_scenes"] == []
    assert result["protocol"]["resolution"] == 112 and result["protocol"]["layout"] == ["opencv"]
    official = load_index(protocols_dir, PROTOCOLS["dl3dv-6v"])
    for row in result["per_scene"]:
        assert row["context"] == official[row["scene"]]["context"]
        assert row["target"] == official[row["scene"]]["target"]
    s = result["summary"]
    for setting in ("posed", "pose-free", "pose-free+epa"):
        assert s[setting]["images"] == 16 and s[setting]["lpips"] is None
        assert 0 < s[setting]["psnr"] < 60 and -1 <= s[setting]["ssim"] <= 1
    assert result["protocol"]["lpips_unavailable"].startswith("disabled")
    assert result["protocol"]["epa"]["variant"] == "2xplat" and result["protocol"]["epa"]["iterations"] == 2
    for row in result["per_scene"]:
        assert row["epa_loss"]["final"] <= row["epa_loss"]["first"] * 1.01  # EPA does not make it worse
    auc = s["pose_auc"]
    assert auc["scenes"] == 2 and "context" in auc["views"]
    assert all(0 <= auc[v][f"auc@{t}"] <= 1 for v in ("v1_yonosplat", "v2_vggt") for t in (5, 10, 20))
    print_protocol(result)
    text = capsys.readouterr().out
    for label in ("GT pose + K", "pose-free", "\u2020", "PSNR", "SSIM", "LPIPS", "@5", "@20", "V1 YoNoSplat"):
        assert label in text


def test_posed_only_without_geometry_and_missing_scenes(dl3dv_root, protocols_dir, tmp_path):
    models = tiny_models()
    models = ProtocolModels(models.appearance, None, {"appearance": "MVP_TINY random"})
    idx = tmp_path / "idx.json"
    official = load_index(protocols_dir, PROTOCOLS["dl3dv-6v"])
    keys = list(official)[:2]
    idx.write_text(json.dumps({"absent": official[keys[0]], keys[1]: official[keys[1]]}))
    result = run_protocol("dl3dv-6v", dl3dv_root, idx, None, tiny_config(), models=models)
    assert result["settings"] == ["posed"] and "pose_auc" not in result["summary"]
    assert result["missing_scenes"] == ["absent"] and result["scenes"] == 1
    with pytest.raises(BadInputError, match="none of the"):
        run_protocol("dl3dv-6v", tmp_path, idx, None, tiny_config(), models=models)
    from twoxplat.errors import UsageError

    with pytest.raises(UsageError, match="--precision fp16: expected auto, fp32 or bf16"):
        run_protocol("dl3dv-6v", dl3dv_root, idx, None, tiny_config(precision="fp16"), models=models)


def test_cli_protocol_wiring(dl3dv_root, protocols_dir, tmp_path):
    runner = CliRunner()
    base = ["eval", "--protocol", "dl3dv-6v", "--data-root", str(dl3dv_root), "--index", str(protocols_dir),
            "--quiet", "--no-lpips"]
    assert runner.invoke(app, base).exit_code == 5  # no --checkpoint: missing weights, said in one line
    assert runner.invoke(app, [*base, "--renders", str(tmp_path)]).exit_code == 2
    assert runner.invoke(app, ["eval", "--protocol", "dl3dv-6v", "--quiet"]).exit_code == 2
    assert runner.invoke(app, [*base, "--settings", "bogus", "--checkpoint", "x"]).exit_code == 2
