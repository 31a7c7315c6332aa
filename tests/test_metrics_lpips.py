"""LPIPS-VGG plumbing with random weights saved in the published layouts (the real weights are not offline)."""

from __future__ import annotations

import pytest
import torch

from twoxplat.errors import BadInputError, MissingWeightsError
from twoxplat.metrics.lpips import HEADS_FILE, TAP_CHANNELS, VGG16_FILE, LPIPSVGG, find_lpips_weights, load_lpips_vgg

# torchvision vgg16 `features` conv indices and channel counts.
_CONVS = [(0, 3, 64), (2, 64, 64), (5, 64, 128), (7, 128, 128), (10, 128, 256), (12, 256, 256), (14, 256, 256),
          (17, 256, 512), (19, 512, 512), (21, 512, 512), (24, 512, 512), (26, 512, 512), (28, 512, 512)]


@pytest.fixture(scope="module")
def weight_dirs(tmp_path_factory):
    """A hub-style checkpoints folder with a random VGG16 file and a folder with random v0.1 heads."""
    g = torch.Generator().manual_seed(0)
    vgg = {}
    for idx, cin, cout in _CONVS:
        vgg[f"features.{idx}.weight"] = torch.randn(cout, cin, 3, 3, generator=g) * (2.0 / (9 * cin)) ** 0.5
        vgg[f"features.{idx}.bias"] = 0.01 * torch.randn(cout, generator=g)
    vgg["classifier.6.bias"] = torch.zeros(1000)  # the real file has the classifier too; it must be ignored
    heads = {f"lin{i}.model.1.weight": torch.rand(1, c, 1, 1, generator=g) for i, c in enumerate(TAP_CHANNELS)}
    root = tmp_path_factory.mktemp("lpips")
    (root / "checkpoints").mkdir()
    (root / "heads").mkdir()
    torch.save(vgg, root / "checkpoints" / VGG16_FILE)
    torch.save(heads, root / "heads" / HEADS_FILE)
    return root / "checkpoints", root / "heads"


@pytest.fixture(scope="module")
def model(weight_dirs):
    return load_lpips_vgg(*weight_dirs)


def _pair(seed: int):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(2, 3, 32, 40, generator=g), torch.rand(2, 3, 32, 40, generator=g)


def test_loads_by_folder_or_file_and_records_the_files(weight_dirs, model):
    vgg_dir, heads_dir = weight_dirs
    assert model.weight_files == (vgg_dir / VGG16_FILE, heads_dir / HEADS_FILE)
    again = load_lpips_vgg(vgg_dir / VGG16_FILE, heads_dir / HEADS_FILE)
    a, b = _pair(1)
    torch.testing.assert_close(again(a, b), model(a, b))


def test_distance_properties(model):
    a, b = _pair(2)
    with torch.no_grad():
        same, ab, ba = model(a, a), model(a, b), model(b, a)
    assert same.shape == (2,) and torch.all(same.abs() < 1e-6)
    torch.testing.assert_close(ab, ba)
    assert torch.all(ab > 1e-3)  # non-negative heads: different images are at a positive distance
    near = (a + 0.01 * torch.randn_like(a)).clamp(0, 1)
    assert torch.all(model(a, near) < ab)


def test_environment_variables_and_torch_home_are_searched(weight_dirs, monkeypatch, tmp_path):
    vgg_dir, heads_dir = weight_dirs
    monkeypatch.setenv("TORCH_HOME", str(vgg_dir.parent / "missing"))
    monkeypatch.setenv("TWOXPLAT_VGG16_WEIGHTS", str(vgg_dir))
    monkeypatch.setenv("TWOXPLAT_LPIPS_WEIGHTS", str(heads_dir / HEADS_FILE))
    assert find_lpips_weights() == (vgg_dir / VGG16_FILE, heads_dir / HEADS_FILE)
    monkeypatch.delenv("TWOXPLAT_VGG16_WEIGHTS")
    hub = tmp_path / "hub" / "checkpoints"
    hub.mkdir(parents=True)
    (hub / VGG16_FILE).symlink_to(vgg_dir / VGG16_FILE)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    assert find_lpips_weights()[0] == hub / VGG16_FILE


def test_missing_weights_raise_with_the_reason(monkeypatch, tmp_path, weight_dirs):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.delenv("TWOXPLAT_VGG16_WEIGHTS", raising=False)
    monkeypatch.delenv("TWOXPLAT_LPIPS_WEIGHTS", raising=False)
    with pytest.raises(MissingWeightsError, match=VGG16_FILE):
        find_lpips_weights(heads=weight_dirs[1])
    with pytest.raises(MissingWeightsError, match=HEADS_FILE):
        find_lpips_weights(vgg16=weight_dirs[0], heads=tmp_path / "nowhere")


def test_wrong_layouts_are_bad_input(tmp_path, weight_dirs):
    bad_vgg = tmp_path / "bad_vgg.pth"
    torch.save({"features.0.weight": torch.zeros(64, 3, 3, 3)}, bad_vgg)
    with pytest.raises(BadInputError, match="not a torchvision VGG16"):
        load_lpips_vgg(bad_vgg, weight_dirs[1])
    bad_heads = tmp_path / "bad_heads.pth"
    torch.save({"lin0.model.1.weight": torch.zeros(1, 64, 1, 1)}, bad_heads)
    with pytest.raises(BadInputError, match="LPIPS v0.1"):
        load_lpips_vgg(weight_dirs[0], bad_heads)
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(BadInputError, match="cannot read"):
        load_lpips_vgg(junk, weight_dirs[1])


def test_state_dict_uses_torchvision_key_names():
    keys = set(LPIPSVGG().net.state_dict())
    assert keys == {f"features.{i}.{p}" for i, _, _ in _CONVS for p in ("weight", "bias")}


def test_eval_reports_lpips_with_the_weights_it_used(weight_dirs, tmp_path):
    import json

    import numpy as np
    from PIL import Image

    from twoxplat.pipeline.evaluate import EvalConfig, main

    rng = np.random.default_rng(0)
    for folder in ("gt", "renders"):
        (tmp_path / folder).mkdir()
    for name in ("a", "b"):
        pixels = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(tmp_path / "gt" / f"{name}.png")
        render = pixels if name == "a" else rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
        Image.fromarray(render).save(tmp_path / "renders" / f"{name}.png")
    config = EvalConfig(vgg_weights=weight_dirs[0], lpips_weights=weight_dirs[1], device="cpu")
    out = tmp_path / "metrics.json"
    main(renders=tmp_path / "renders", images=tmp_path / "gt", output=out, config=config)
    im = json.loads(out.read_text())["images"]
    same, different = (row["lpips"] for row in im["per_image"])
    assert abs(same) < 1e-6 and different > 1e-3
    assert im["summary"]["lpips"]["mean"] == pytest.approx((same + different) / 2)
    assert im["protocol"]["lpips"]["net"] == "vgg" and im["protocol"]["lpips_unavailable"] is None
    assert im["protocol"]["lpips"]["weights"] == [VGG16_FILE, HEADS_FILE]
