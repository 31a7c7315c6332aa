"""``2xplat eval --protocol`` through its default model factory: the experts are loaded from a 2Xplat-layout
checkpoint file (the tiny TwoExpertModel of the fixtures: MVP and DA3 in one safetensors file)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from twoxplat.cli.main import app
from twoxplat.pipeline.protocols import PROTOCOLS


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, protocols_dir):
    """The first scene of the official RE10K 6-view index in the per-scene opencv_cameras layout."""
    from PIL import Image

    from twoxplat.cameras import invert_se3, look_at_c2w
    import numpy as np
    import torch

    key, item = next(iter(json.loads((protocols_dir / PROTOCOLS["re10k-6v"].index_file).read_text()).items()))
    n = max(item["context"] + item["target"]) + 1
    root = tmp_path_factory.mktemp("re10k")
    (root / key / "images").mkdir(parents=True)
    ang = torch.linspace(-0.5, 0.5, n, dtype=torch.float64)
    eye = torch.stack([2 * torch.sin(ang), torch.zeros(n, dtype=torch.float64), -2 * torch.cos(ang)], -1)
    c2w = look_at_c2w(eye, torch.zeros(n, 3, dtype=torch.float64), torch.tensor([0, -1.0, 0], dtype=torch.float64))
    w2c = invert_se3(c2w)
    rng = np.random.default_rng(0)
    frames = []
    for i in range(n):
        Image.fromarray(rng.integers(0, 256, (18, 32, 3), dtype=np.uint8)).save(root / key / "images" / f"{i}.png")
        frames.append({"file_path": f"images/{i}.png", "fx": 30.0, "fy": 30.0, "cx": 16.0, "cy": 9.0,
                       "w2c": w2c[i].tolist()})
    (root / key / "opencv_cameras.json").write_text(json.dumps({"frames": frames}))
    return root


def test_protocol_loads_both_experts_from_one_checkpoint(conformance_dir, protocols_dir, dataset, tmp_path):
    ckpt = conformance_dir / "models" / "twoxplat_tiny" / "weights.safetensors"
    out = tmp_path / "re10k.json"
    result = CliRunner().invoke(app, [
        "eval", "--protocol", "re10k-6v", "--data-root", str(dataset), "--index", str(protocols_dir),
        "--checkpoint", str(ckpt), "--max-scenes", "1", "--resolution", "112", "--epa-iters", "1", "--no-lpips",
        "--precision", "fp32", "--backend", "cpu", "--device", "cpu", "-o", str(out), "--quiet",
    ])
    assert result.exit_code == 0, result.output
    assert "GT pose + K" in result.stdout and "V1 YoNoSplat" in result.stdout
    metrics = json.loads(out.read_text())
    assert metrics["models"] == {"appearance": str(ckpt), "geometry": str(ckpt)}
    assert metrics["settings"] == ["posed", "pose-free", "pose-free+epa"]
    assert metrics["summary"]["posed"]["images"] == 8 and metrics["summary"]["pose_auc"]["scenes"] == 1
