"""Camera losses of joint training against ``functions/camera_losses`` (relative pose over all ordered pairs,
Huber δ = 0.1, clamped geodesic, focal MSE / 224; conformance/README.md §5, §6.4, quirk 13)."""

from __future__ import annotations

import pytest
from safetensors.torch import load_file

from twoxplat.training.losses import camera_losses

CASES = ("random", "identical", "large_rotation")
NAMES = {"trans_loss": "translation", "rot_loss": "rotation", "intrinsics_loss": "intrinsics", "weighted_total": "total"}


@pytest.fixture(scope="module")
def fixture(conformance_dir):
    folder = conformance_dir / "functions" / "camera_losses"
    return load_file(folder / "inputs.safetensors"), load_file(folder / "outputs.safetensors")


@pytest.mark.parametrize("case", CASES)
def test_camera_losses_match_the_official_code(fixture, case):
    inputs, outputs = fixture
    got = camera_losses(inputs[f"{case}/pred_c2w"], inputs[f"{case}/gt_c2w"],
                        inputs[f"{case}/pred_fxfycxcy"], inputs[f"{case}/gt_fxfycxcy"])
    for name, ours in NAMES.items():
        ref = outputs[f"{case}/{name}"]
        # The identical case sits on the acos clamp: float32 rounding there is ~1e-5 rad (README §6.4).
        atol = 2e-5 if case == "identical" and name in ("rot_loss", "weighted_total") else 1e-5
        assert abs(float(got[ours]) - float(ref)) <= atol + 1e-5 * abs(float(ref)), (case, name, got[ours], ref)


def test_large_rotation_lands_near_pi(fixture):
    inputs, _ = fixture
    got = camera_losses(inputs["large_rotation/pred_c2w"], inputs["large_rotation/gt_c2w"],
                        inputs["large_rotation/pred_fxfycxcy"], inputs["large_rotation/gt_fxfycxcy"])
    assert 2.2 < float(got["rotation"]) < 2.35

