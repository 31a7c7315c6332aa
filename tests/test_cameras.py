"""Camera conventions: inverses, quaternions, intrinsics, dataset axes and the scene normalisation inverse."""

from __future__ import annotations

import math

import torch

from twoxplat import cameras as cam
from twoxplat.gaussians import Gaussians, transform_gaussians
from twoxplat.sh import eval_sh, rotate_sh, sh_basis


def random_c2w(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    R = cam.quat_wxyz_to_rotmat(torch.randn(n, 4, generator=g, dtype=torch.float64))
    T = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    T[:, :3, :3] = R
    T[:, :3, 3] = torch.randn(n, 3, generator=g, dtype=torch.float64) * 3
    return T


def test_invert_se3_is_the_matrix_inverse_and_centers_match():
    T = random_c2w(6)
    assert torch.allclose(cam.invert_se3(T), torch.linalg.inv(T), atol=1e-12)
    assert torch.allclose(cam.invert_se3(T[:, :3, :]), torch.linalg.inv(T), atol=1e-12)
    assert torch.allclose(cam.camera_centers(cam.invert_se3(T)), T[:, :3, 3], atol=1e-12)


def test_quaternion_round_trips_and_orders():
    R = random_c2w(20)[:, :3, :3]
    q = cam.rotmat_to_quat_wxyz(R)
    assert torch.all(q[:, 0] >= 0)
    assert torch.allclose(q.norm(dim=-1), torch.ones(20, dtype=torch.float64))
    assert torch.allclose(cam.quat_wxyz_to_rotmat(q), R, atol=1e-12)
    assert torch.allclose(cam.quat_xyzw_to_rotmat(cam.wxyz_to_xyzw(q)), R, atol=1e-12)
    assert torch.allclose(cam.xyzw_to_wxyz(cam.wxyz_to_xyzw(q)), q)
    # Scale invariance (the 2/|q|² factor) and a known rotation: 90° about z.
    assert torch.allclose(cam.quat_wxyz_to_rotmat(3 * q), R, atol=1e-12)
    qz = torch.tensor([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)], dtype=torch.float64)
    Rz = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64)
    assert torch.allclose(cam.quat_wxyz_to_rotmat(qz), Rz, atol=1e-12)
    assert torch.allclose(cam.rotation_angle(Rz), torch.tensor(math.pi / 2, dtype=torch.float64))


def test_rotmat_to_quat_handles_all_branches():
    # 180° rotations exercise the x, y and z candidate rows.
    for axis in torch.eye(3, dtype=torch.float64):
        R = 2 * torch.outer(axis, axis) - torch.eye(3, dtype=torch.float64)
        assert torch.allclose(cam.quat_xyzw_to_rotmat(cam.rotmat_to_quat_xyzw(R)), R, atol=1e-12)


def test_intrinsics_helpers():
    f = torch.tensor([100.0, 110.0, 31.5, 24.0], dtype=torch.float64)
    K = cam.intrinsics_matrix(f)
    assert torch.equal(cam.intrinsics_vector(K), f)
    K2 = cam.scale_intrinsics(K, 0.5, 0.25)
    assert torch.allclose(cam.intrinsics_vector(K2), torch.tensor([50.0, 27.5, 15.75, 6.0], dtype=torch.float64))
    Kn = cam.normalize_intrinsics_prope(K, 64, 48)
    assert torch.allclose(Kn, torch.tensor([[100 / 64, 0, 31.5 / 64 - 0.5], [0, 110 / 48, 0.0], [0, 0, 1]],
                                           dtype=torch.float64))


def test_pixel_rays_hit_the_projected_pixel_centers():
    c2w = random_c2w(2, seed=3)
    K = cam.intrinsics_matrix(torch.tensor([[40.0, 42.0, 16.5, 11.0], [30.0, 30.0, 15.0, 12.0]], dtype=torch.float64))
    o, d = cam.pixel_rays(c2w, K, 24, 32)
    assert o.shape == d.shape == (2, 24, 32, 3)
    pts = o + 2.5 * d
    w2c = cam.invert_se3(c2w)
    p_cam = (w2c[:, None, None, :3, :3] @ pts[..., None])[..., 0] + w2c[:, None, None, :3, 3]
    uv = (K[:, None, None] @ (p_cam / p_cam[..., 2:3])[..., None])[..., :2, 0]
    v, u = torch.meshgrid(torch.arange(24.0), torch.arange(32.0), indexing="ij")
    assert torch.allclose(uv[..., 0], u.double() + 0.5, atol=1e-9)
    assert torch.allclose(uv[..., 1], v.double() + 0.5, atol=1e-9)


def test_dataset_axis_conversions_are_involutions():
    c2w = random_c2w(4, seed=5)
    assert torch.allclose(cam.opengl_to_opencv_c2w(cam.opengl_to_opencv_c2w(c2w)), c2w)
    llff = cam.opencv_to_llff_c2w(c2w)
    assert torch.allclose(cam.llff_to_opencv_c2w(llff), c2w)
    # OpenGL looks down -z: the OpenCV forward axis is minus the OpenGL z column.
    assert torch.allclose(cam.opengl_to_opencv_c2w(c2w)[:, :3, 2], -c2w[:, :3, 2])


def test_scene_normalization_properties_and_inverse():
    inputs, targets = random_c2w(5, seed=7), random_c2w(3, seed=8)
    inp, tgt, norm = cam.normalize_scene(inputs, targets)
    assert torch.allclose(inp[:, :3, 3].abs().max(), torch.tensor(1.0, dtype=torch.float64))
    assert torch.allclose(norm.invert(inp), inputs, atol=1e-12)
    assert torch.allclose(norm.invert(tgt), targets, atol=1e-12)
    # Points follow their cameras: a point seen at camera depth z stays in front after normalisation.
    p_world = inputs[:, :3, 3] + 2.0 * inputs[:, :3, 2]
    p_norm = inp[:, :3, 3] + 2.0 * norm.scale * inp[:, :3, 2]
    assert torch.allclose(norm.points_to_world(p_norm[None])[0], p_world, atol=1e-10)


def test_sh_rotation_and_gaussian_similarity_transform():
    g = torch.Generator().manual_seed(0)
    R = cam.quat_wxyz_to_rotmat(torch.randn(4, generator=g, dtype=torch.float64))
    coeffs = torch.randn(7, 16, 3, generator=g, dtype=torch.float64)
    dirs = torch.nn.functional.normalize(torch.randn(7, 3, generator=g, dtype=torch.float64), dim=-1)
    assert torch.allclose(eval_sh(rotate_sh(coeffs, R), dirs @ R.T), eval_sh(coeffs, dirs), atol=1e-10)
    assert sh_basis(dirs, 3).shape == (7, 16)

    n = 7
    gs = Gaussians(
        means=torch.randn(n, 3, generator=g, dtype=torch.float64),
        quats=torch.randn(n, 4, generator=g, dtype=torch.float64),
        log_scales=torch.randn(n, 3, generator=g, dtype=torch.float64),
        opacity_logits=torch.randn(n, generator=g, dtype=torch.float64),
        sh=torch.randn(n, 4, 3, generator=g, dtype=torch.float64),
        opacity_sh=torch.randn(n, 9, generator=g, dtype=torch.float64),
    )
    t = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    out = transform_gaussians(gs, R, t, 2.0)

    def covariance(x: Gaussians) -> torch.Tensor:
        M = cam.quat_wxyz_to_rotmat(x.quats) @ torch.diag_embed(x.log_scales.exp())
        return M @ M.transpose(-1, -2)

    assert torch.allclose(out.means, 2.0 * gs.means @ R.T + t)
    assert torch.allclose(covariance(out), 4.0 * R @ covariance(gs) @ R.T, atol=1e-10)
    # A camera seeing a Gaussian along d before the transform sees it along R d after it: same colour / opacity.
    assert torch.allclose(eval_sh(out.sh, dirs @ R.T), eval_sh(gs.sh, dirs), atol=1e-10)
    assert torch.allclose(eval_sh(out.opacity_sh[..., None], dirs @ R.T), eval_sh(gs.opacity_sh[..., None], dirs),
                          atol=1e-10)
