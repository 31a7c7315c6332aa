"""Pose metrics on synthetic cameras: AUC integrals, invariances, and the Sim(3) alignment."""

from __future__ import annotations

import math

import pytest
import torch

from twoxplat.cameras import quat_wxyz_to_rotmat
from twoxplat.metrics.pose import (
    aligned_center_errors,
    auc_histogram,
    auc_trapezoid,
    max_pairwise_distance,
    relative_pose_errors,
    umeyama_sim3,
    yonosplat_pose_errors,
)


def _random_rotation(g: torch.Generator) -> torch.Tensor:
    return quat_wxyz_to_rotmat(torch.randn(4, generator=g, dtype=torch.float64))


def _random_c2w(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    c2w = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    for i in range(n):
        c2w[i, :3, :3] = _random_rotation(g)
    c2w[:, :3, 3] = torch.randn(n, 3, generator=g, dtype=torch.float64) * 3
    return c2w


def _similarity(c2w: torch.Tensor, s: float, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The same cameras in a world mapped by x -> s R x + t."""
    out = c2w.clone()
    out[..., :3, :3] = R @ c2w[..., :3, :3]
    out[..., :3, 3] = s * c2w[..., :3, 3] @ R.T + t
    return out


def test_auc_trapezoid_closed_forms():
    # One error e < T: area of the ramp (0,0)-(e,1) plus the flat part, over T.
    assert auc_trapezoid([2.0], (5,)) == pytest.approx([(0.5 * 2 + 3) / 5])
    assert auc_trapezoid([0.0], (5, 10)) == pytest.approx([1.0, 1.0])
    assert auc_trapezoid([7.0], (5,)) == [0.0]
    # Two errors 1 and 3 at T = 4: (0,0) -> (1,1/2) -> (3,1) -> held flat to (4,1).
    area = 0.5 * 1 * 0.5 + 0.5 * (0.5 + 1.0) * 2 + 1.0 * 1
    assert auc_trapezoid([3.0, 1.0], (4,)) == pytest.approx([area / 4])


def test_auc_histogram_closed_forms():
    # Errors 0.5 and 2.5, T = 3: cumulative fractions per bin 1/2, 1/2, 1 -> mean 2/3.
    assert auc_histogram([0.5, 2.5], (3,)) == pytest.approx([2 / 3])
    assert auc_histogram([0.0, 0.1], (5,)) == pytest.approx([1.0])
    assert auc_histogram([45.0], (5, 20)) == [0.0, 0.0]


def test_errors_are_invariant_to_a_similarity_of_the_world():
    gt = _random_c2w(6, seed=1)
    g = torch.Generator().manual_seed(2)
    pred = _similarity(gt, 2.5, _random_rotation(g), torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64))
    v1 = yonosplat_pose_errors(pred, gt, dtype=torch.float64)
    assert v1["err_pose"].shape == (5,) and v1["err_pose"].max() < 1e-5
    v2 = relative_pose_errors(pred, gt)
    assert v2["pair_err"].shape == (15,) and v2["pair_err"].max() < 1e-5


def test_a_rotated_camera_gives_its_rotation_angle():
    gt = _random_c2w(4, seed=3)
    pred = gt.clone()
    angle = 7.0
    a = math.radians(angle)
    Rz = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]], dtype=torch.float64)
    pred[2, :3, :3] = pred[2, :3, :3] @ Rz  # rotate camera 2 about its own axis; its centre stays
    v1 = yonosplat_pose_errors(pred, gt, dtype=torch.float64)
    torch.testing.assert_close(v1["err_R"], torch.tensor([0.0, angle, 0.0], dtype=torch.float64), atol=1e-5, rtol=0)
    assert v1["err_t"].max() < 1e-5
    assert float(v1["scene_err"]) == pytest.approx(angle / 3, abs=1e-5)
    v2 = relative_pose_errors(pred, gt)
    involved = (v2["pair_i"] == 2) | (v2["pair_j"] == 2)
    torch.testing.assert_close(v2["rot_err"][involved], torch.full((3,), angle, dtype=torch.float64), atol=1e-5, rtol=0)
    assert v2["rot_err"][~involved].max() < 1e-5


def test_translation_errors_fold_the_sign():
    gt = _random_c2w(2, seed=4)
    pred = gt.clone()
    # Mirror camera 1's centre through camera 0's centre: the relative translation flips sign.
    pred[1, :3, 3] = 2 * gt[0, :3, 3] - gt[1, :3, 3]
    assert float(yonosplat_pose_errors(pred, gt, dtype=torch.float64)["err_t"][0]) < 1e-5
    assert float(relative_pose_errors(pred, gt)["trans_err"][0]) < 1e-5


def test_umeyama_recovers_a_known_similarity():
    g = torch.Generator().manual_seed(5)
    src = torch.randn(20, 3, generator=g, dtype=torch.float64)
    R = _random_rotation(g)
    t = torch.tensor([0.3, -4.0, 2.0], dtype=torch.float64)
    dst = 0.7 * src @ R.T + t
    s, R_est, t_est = umeyama_sim3(src, dst)
    assert float(s) == pytest.approx(0.7, abs=1e-10)
    torch.testing.assert_close(R_est, R, atol=1e-10, rtol=0)
    torch.testing.assert_close(t_est, t, atol=1e-10, rtol=0)
    assert torch.det(R_est) == pytest.approx(1.0)
    # A reflection of the points is not a rotation: the best proper rotation leaves a residual.
    s, R_ref, _ = umeyama_sim3(src, src * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    assert torch.det(R_ref) == pytest.approx(1.0)


def test_aligned_center_errors_measure_only_the_non_similar_part():
    g = torch.Generator().manual_seed(6)
    ref = torch.randn(8, 3, generator=g, dtype=torch.float64)
    pred = 3.0 * ref @ _random_rotation(g).T + 1.0
    out = aligned_center_errors(pred, ref)
    assert out["errors"].max() < 1e-10
    assert float(out["extent"]) == pytest.approx(float(max_pairwise_distance(ref)))
    bumped = pred.clone()
    bumped[0] += torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)  # 1 reference unit at scale 3
    out = aligned_center_errors(bumped, ref)
    assert 0.3 < float(out["errors"].max()) < 1.0  # least squares spreads the bump over all views
    torch.testing.assert_close(out["errors_rel"], out["errors"] / out["extent"])


def test_degenerate_inputs_raise():
    with pytest.raises(ValueError, match="coincide"):
        umeyama_sim3(torch.zeros(3, 3), torch.randn(3, 3))
    with pytest.raises(ValueError, match="N>=2"):
        umeyama_sim3(torch.zeros(1, 3), torch.zeros(1, 3))
    with pytest.raises(ValueError, match=">= 2 views"):
        yonosplat_pose_errors(torch.eye(4)[None], torch.eye(4)[None])
