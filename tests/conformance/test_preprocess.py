"""Resize-to-cover + centre square crop against the official loader (functions/preprocess_resize_crop, quirk 14)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from twoxplat.cameras import intrinsics_matrix, intrinsics_vector
from twoxplat.io.images import load_image, write_image
from twoxplat.io.preprocess import resize_crop

CASES = ["landscape_40x30_to_16", "portrait_21x37_to_16", "landscape_40x30_to_16_nocrop", "landscape_40x30_to_h12w20"]


@pytest.fixture(scope="module")
def fixture(conformance_dir):
    root = conformance_dir / "functions" / "preprocess_resize_crop"
    config = json.loads((root / "config.json").read_text())["cases"]
    return config, load_file(root / "inputs.safetensors"), load_file(root / "outputs.safetensors")


def _run(fixture, case, image):
    config, inputs, _ = fixture
    c = config[case]
    K = intrinsics_matrix(torch.from_numpy(inputs[f"{case}/fxfycxcy"]))
    return resize_crop(image, K, (c["target_h"], c["target_w"]), square_crop=c["square_crop"])


@pytest.mark.parametrize("case", CASES)
def test_uint8_bit_exact(fixture, case):
    _, inputs, outputs = fixture
    chw, K, _ = _run(fixture, case, inputs[f"{case}/image_uint8_hwc"])
    expected = outputs[f"{case}/image_chw"]
    assert chw.dtype == torch.float32 and tuple(chw.shape) == expected.shape
    assert np.array_equal(chw.numpy(), expected)
    assert K.dtype == torch.float64
    assert np.array_equal(intrinsics_vector(K).numpy(), outputs[f"{case}/fxfycxcy"])


@pytest.mark.parametrize("case", CASES)
def test_through_png_file_bit_exact(fixture, case, tmp_path):
    """The official loader reads a PNG; load_image -> resize_crop on the same file gives the same numbers."""
    _, inputs, outputs = fixture
    path = write_image(tmp_path / "view.png", inputs[f"{case}/image_uint8_hwc"])
    chw, K, _ = _run(fixture, case, load_image(path))
    assert np.array_equal(chw.numpy(), outputs[f"{case}/image_chw"])
    assert np.array_equal(intrinsics_vector(K).numpy(), outputs[f"{case}/fxfycxcy"])


def test_nocrop_keeps_resized_rectangle(fixture):
    _, inputs, _ = fixture
    chw, _, plan = _run(fixture, "landscape_40x30_to_16_nocrop", inputs["landscape_40x30_to_16_nocrop/image_uint8_hwc"])
    assert tuple(chw.shape) == (3, 16, 21) and (plan.top, plan.left) == (0, 0)


def test_plan_inverts_intrinsics(fixture):
    _, inputs, _ = fixture
    for case in CASES:
        _, K, plan = _run(fixture, case, inputs[f"{case}/image_uint8_hwc"])
        back = intrinsics_vector(plan.invert_K(K)).numpy()
        np.testing.assert_allclose(back, inputs[f"{case}/fxfycxcy"], rtol=1e-12)
