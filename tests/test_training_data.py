"""Training datasets (DL3DV opencv_cameras.json, RE10K pixelSplat chunks, nerfstudio, COLMAP) and view sampling."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import torch
from PIL import Image

from twoxplat.cameras import invert_se3
from twoxplat.errors import BadInputError, UsageError
from twoxplat.io.images import load_image
from twoxplat.io.preprocess import resize_crop
from twoxplat.training import data as D

SIZE = 32


@pytest.fixture(scope="module")
def fern(data_dir):
    (scene,) = D.find_scenes(data_dir / "fern", "colmap")
    return scene


def test_sample_views_follow_the_frame_window():
    setting = D.ViewSetting(inputs=4, targets=3, batch=1, window=(6, 9))
    for seed in range(20):
        ctx, tgt = D.sample_views(30, setting, torch.Generator().manual_seed(seed))
        lo, hi = min(ctx), max(ctx)
        assert 6 <= hi - lo <= 9 and len(set(ctx)) == 4
        assert ctx == sorted(ctx) or ctx == sorted(ctx, reverse=True)
        gaps = np.diff(sorted(ctx))
        assert gaps.max() - gaps.min() <= 1  # rounded linspace
        assert len(set(tgt)) == 3 and all(lo <= t <= hi for t in tgt)
    # A window longer than the scene is capped; targets may exclude the inputs.
    ctx, tgt = D.sample_views(5, setting, torch.Generator().manual_seed(0), target_has_input=False)
    assert min(ctx) == 0 and max(ctx) == 4 and not set(tgt) & set(ctx)


def test_sampler_is_stateless_and_shares_the_setting_across_ranks(fern):
    settings = D.parse_settings("2,4", "1,2", "2,1", "2-4,4-8")
    a = D.FrameWindowSampler([fern], settings, SIZE, seed=5, rank=0)
    b = D.FrameWindowSampler([fern], settings, SIZE, seed=5, rank=1)
    plans = [a.plan(s) for s in range(8)]
    assert plans == [a.plan(s) for s in range(8)]
    assert {p[0] for p in plans} == set(settings)
    assert all(a.plan(s)[0] == b.plan(s)[0] for s in range(8))
    assert any(a.plan(s)[1] != b.plan(s)[1] for s in range(8))
    with pytest.raises(UsageError):
        D.parse_settings("2,4", "1", "1", "2-4")
    with pytest.raises(UsageError):
        D.FrameWindowSampler([fern], D.parse_settings("40", "1", "1", "2-4"), SIZE)


def test_load_sample_uses_resize_crop(fern, data_dir):
    sample = D.load_sample(fern, [3, 0], [5], SIZE)
    assert sample.images.shape == (3, 3, SIZE, SIZE) and sample.num_context == 2
    pixels = load_image(data_dir / "fern" / "images" / fern.cameras.names[3])
    chw, K, _ = resize_crop(pixels, fern.cameras.K[3], SIZE)
    assert torch.equal(sample.images[0], chw)
    assert torch.allclose(sample.fxfycxcy[0], torch.stack([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]).float())
    assert torch.allclose(sample.c2w[0].double(), invert_se3(fern.cameras.w2c[3]), atol=1e-6)
    batch = D.collate([sample, D.load_sample(fern, [1, 2], [4], SIZE)])
    assert batch.context_images.shape == (2, 2, 3, SIZE, SIZE) and batch.target_c2w.shape == (2, 1, 4, 4)


def _write_dl3dv(fern, root, folder, scale: float = 1.0):
    scene = root / "scene_a"
    (scene / "images").mkdir(parents=True)
    frames = []
    for i, name in enumerate(fern.cameras.names[:6]):
        image = Image.open(folder / name)
        if scale != 1.0:
            image = image.resize((round(image.width * scale), round(image.height * scale)))
        image.save(scene / "images" / f"frame_{i:05d}.png")
        K = fern.cameras.K[i]
        frames.append({"file_path": f"images/frame_{i:05d}.png", "fx": float(K[0, 0]), "fy": float(K[1, 1]),
                       "cx": float(K[0, 2]), "cy": float(K[1, 2]), "w": int(fern.cameras.width[i]),
                       "h": int(fern.cameras.height[i]), "w2c": fern.cameras.w2c[i].tolist()})
    (scene / "opencv_cameras.json").write_text(json.dumps({"scene_name": "scene_a", "frames": frames}))


def test_dl3dv_layout_matches_colmap(fern, data_dir, tmp_path):
    _write_dl3dv(fern, tmp_path, data_dir / "fern" / "images")
    (scene,) = D.find_scenes(tmp_path)
    assert scene.name == "scene_a" and len(scene) == 6
    assert torch.allclose(scene.cameras.w2c, fern.cameras.w2c[:6]) and torch.allclose(scene.cameras.K, fern.cameras.K[:6])
    ours, ref = D.load_sample(scene, [0, 5], [2], SIZE), D.load_sample(fern, [0, 5], [2], SIZE)
    assert torch.equal(ours.images, ref.images) and torch.allclose(ours.fxfycxcy, ref.fxfycxcy)


def test_downscaled_images_rescale_the_camera(fern, data_dir, tmp_path):
    _write_dl3dv(fern, tmp_path, data_dir / "fern" / "images", scale=0.5)
    (scene,) = D.find_scenes(tmp_path, "dl3dv")
    sample = D.load_sample(scene, [0, 1], [2], SIZE)
    ref = D.load_sample(fern, [0, 1], [2], SIZE)
    assert torch.allclose(sample.fxfycxcy, ref.fxfycxcy, rtol=1e-2)


def test_re10k_chunk(fern, data_dir, tmp_path):
    images, rows = [], []
    for i, name in enumerate(fern.cameras.names[:5]):
        buf = io.BytesIO()
        Image.open(data_dir / "fern" / "images" / name).save(buf, format="JPEG", quality=95)
        images.append(torch.frombuffer(bytearray(buf.getvalue()), dtype=torch.uint8))
        K, w, h = fern.cameras.K[i], float(fern.cameras.width[i]), float(fern.cameras.height[i])
        intr = [K[0, 0] / w, K[1, 1] / h, K[0, 2] / w, K[1, 2] / h, 0.0, 0.0]
        rows.append(torch.tensor(intr + fern.cameras.w2c[i, :3].reshape(-1).tolist()))
    example = {"key": "abc", "url": "", "timestamps": torch.arange(5) * 1000, "cameras": torch.stack(rows).float(),
               "images": images}
    torch.save([example], tmp_path / "000000.torch")
    (scene,) = D.find_scenes(tmp_path)
    assert scene.name == "abc" and len(scene) == 5
    assert torch.allclose(scene.cameras.K, fern.cameras.K[:5], rtol=1e-5)
    assert torch.allclose(scene.cameras.w2c, fern.cameras.w2c[:5], atol=1e-5)
    sample = D.load_sample(scene, [0, 4], [1], SIZE)
    ref = D.load_sample(fern, [0, 4], [1], SIZE)
    assert (sample.images - ref.images).abs().mean() < 0.03  # JPEG re-encoding
    (tmp_path / "bad.torch").write_bytes(b"not a chunk")
    with pytest.raises(BadInputError):
        D.find_scenes(tmp_path / "bad.torch", "re10k")


def test_nerfstudio_layout(data_dir):
    (scene,) = D.find_scenes(data_dir / "fox" / "original", "nerfstudio")
    sample = D.load_sample(scene, [0, 10], [5], SIZE)
    assert sample.images.shape == (3, 3, SIZE, SIZE)
    (colmap,) = D.find_scenes(data_dir / "fox", "colmap")
    assert scene.cameras.names == colmap.cameras.names
    assert torch.allclose(scene.cameras.K, colmap.cameras.K, atol=1e-6)


def test_invalid_scenes_are_skipped(fern, data_dir, tmp_path):
    _write_dl3dv(fern, tmp_path, data_dir / "fern" / "images")
    path = tmp_path / "scene_a" / "opencv_cameras.json"
    meta = json.loads(path.read_text())
    meta["frames"][0]["w2c"][0][3] = 5e3
    path.write_text(json.dumps(meta))
    with pytest.raises(BadInputError, match="no scene with valid cameras"):
        D.find_scenes(tmp_path)
