"""Pose AUC fixtures: V1 (YoNoSplat) and V2 (VGGT) against conformance/functions/pose_auc_* (README §5, §6.4)."""

from __future__ import annotations

import warnings

import numpy as np
import torch
from safetensors.torch import load_file

from twoxplat.metrics.pose import auc_histogram, auc_trapezoid, relative_pose_errors, yonosplat_pose_errors


def _load(conformance_dir, name):
    folder = conformance_dir / "functions" / name
    return load_file(folder / "inputs.safetensors"), load_file(folder / "outputs.safetensors")


def test_yonosplat_float32_recipe(conformance_dir):
    inputs, expected = _load(conformance_dir, "pose_auc_yonosplat")
    out = yonosplat_pose_errors(inputs["pred_c2w"], inputs["gt_c2w"])
    for ours, theirs in (("pred_anchored", "pred_c2w_anchored"), ("gt_anchored", "gt_c2w_anchored")):
        torch.testing.assert_close(out[ours], expected[theirs], rtol=1e-5, atol=1e-5)
    # The exact float32 recipe reproduces the official bits with the fixture's library versions; other builds
    # may round a dot product differently, so assert the README's tolerances for non-exact implementations.
    for ours, theirs in (("err_t", "err_t_deg"), ("err_R", "err_R_deg"), ("err_pose", "err_pose_deg")):
        assert out[ours].dtype == torch.float32
        assert (out[ours] - expected[theirs]).abs().max() <= 3e-3
    assert (out["scene_err"] - expected["scene_err_deg"]).abs().max() <= 1e-3
    auc = auc_trapezoid(out["scene_err"], (5, 10, 20))
    np.testing.assert_allclose(auc, expected["auc_5_10_20"].numpy(), rtol=0, atol=1e-5)


def test_yonosplat_float32_is_bit_exact_with_the_reference_build(conformance_dir, record_property):
    """Bit-exactness with the fixture's build is reported, not asserted: it depends on the CPU's kernels (an AMD
    EPYC host with the same torch rounds the dot products differently, ~1e-4°). The asserted contract is the
    README §6.4 tolerance of :func:`test_yonosplat_float32_recipe`."""
    inputs, expected = _load(conformance_dir, "pose_auc_yonosplat")
    out = yonosplat_pose_errors(inputs["pred_c2w"], inputs["gt_c2w"])
    assert out["scene_err"].dtype == expected["scene_err_deg"].dtype == torch.float32
    auc = auc_trapezoid(out["scene_err"], (5, 10, 20))
    exact = torch.equal(out["scene_err"], expected["scene_err_deg"]) and auc == expected["auc_5_10_20"].tolist()
    diff = float((out["scene_err"] - expected["scene_err_deg"]).abs().max())
    record_property("yonosplat_float32_bit_exact", exact)
    record_property("yonosplat_float32_max_scene_error_diff_deg", diff)
    if not exact:
        warnings.warn(
            f"pose AUC V1 float32: not bit-exact with the reference build on this host (torch {torch.__version__}; "
            f"max per-scene difference {diff:.3g} deg, within tolerance); the kernels round differently here",
            stacklevel=1,
        )


def test_yonosplat_float64_within_the_readme_tolerances(conformance_dir):
    inputs, expected = _load(conformance_dir, "pose_auc_yonosplat")
    out = yonosplat_pose_errors(inputs["pred_c2w"], inputs["gt_c2w"], dtype=torch.float64)
    assert (out["err_pose"] - expected["err_pose_deg"].double()).abs().max() <= 3e-3
    assert (out["scene_err"] - expected["scene_err_deg"].double()).abs().max() <= 1e-3
    np.testing.assert_allclose(auc_trapezoid(out["scene_err"]), expected["auc_5_10_20"].numpy(), atol=1e-5)


def test_vggt_pairs_errors_and_auc(conformance_dir):
    inputs, expected = _load(conformance_dir, "pose_auc_vggt")
    out = relative_pose_errors(inputs["pred_c2w"], inputs["gt_c2w"])
    assert torch.equal(out["pair_i"], expected["pair_index_i"]) and torch.equal(out["pair_j"], expected["pair_index_j"])
    torch.testing.assert_close(out["rot_err"], expected["rot_err_deg"], rtol=0, atol=1e-9)
    torch.testing.assert_close(out["trans_err"], expected["trans_err_deg"], rtol=0, atol=1e-9)
    auc = auc_histogram(out["pair_err"], (3, 5, 10, 15, 20, 30))
    np.testing.assert_allclose(auc, expected["auc_3_5_10_15_20_30"].numpy(), rtol=0, atol=1e-9)
