"""Loss terms of joint training: camera losses, opacity regulariser, VGG-19 perceptual loss and its weight files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from twoxplat.cameras import look_at_c2w
from twoxplat.errors import BadInputError, MissingWeightsError
from twoxplat.sh import sh_basis
from twoxplat.training.losses import (
    ACOS_EPS,
    MATCONVNET_CONVS,
    VGG19_CONVS,
    VGGPerceptualLoss,
    camera_losses,
    load_vgg19_features,
    opacity_regularizer,
    ordered_pairs,
    relative_poses,
)


def _cameras(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    eye = torch.randn(n, 3, generator=g) + torch.tensor([0.0, 0.0, -4.0])
    return look_at_c2w(eye, torch.zeros(n, 3), torch.tensor([0.0, -1.0, 0.0]))[None].float()


def test_pairs_cover_both_directions():
    i, j = ordered_pairs(4)
    assert len(i) == 12 and set(zip(i.tolist(), j.tolist())) == {(a, b) for a in range(4) for b in range(4) if a != b}
    rel = relative_poses(_cameras(3, 0))
    assert rel.shape == (1, 6, 4, 4)


def test_camera_losses_are_invariant_to_a_rigid_change_of_world():
    gt, pred = _cameras(4, 0), _cameras(4, 1)
    fx = torch.full((1, 4, 4), 200.0)
    A = look_at_c2w(torch.tensor([1.0, 2.0, 3.0]), torch.zeros(3), torch.tensor([0.0, 0.0, 1.0])).float()
    base = camera_losses(pred, gt, fx, fx)
    moved = camera_losses(A @ pred, gt, fx, fx)
    for key in ("translation", "rotation"):
        assert torch.allclose(base[key], moved[key], atol=1e-5)
    same = camera_losses(gt, gt, fx, fx * 1.1)
    assert float(same["translation"]) == 0.0
    assert abs(float(same["rotation"]) - float(torch.acos(torch.tensor(1.0 - ACOS_EPS)))) < 2e-5
    assert torch.allclose(same["intrinsics"], ((fx[..., :2] * 0.1 / 224) ** 2).mean())


def test_opacity_regularizer_is_the_mean_opacity_from_random_directions():
    g = torch.Generator().manual_seed(0)
    sh = torch.randn(2, 50, 9, generator=g)
    got = opacity_regularizer(sh, torch.Generator().manual_seed(3))
    dirs = torch.nn.functional.normalize(torch.randn(2, 50, 3, generator=torch.Generator().manual_seed(3)), dim=-1)
    expected = torch.sigmoid((sh_basis(dirs, 2) * sh).sum(-1)).mean()
    assert torch.allclose(got, expected)
    # Degree 0: a constant logit C0·a0 whatever the direction.
    a0 = torch.randn(1, 10, 1, generator=g)
    assert torch.allclose(opacity_regularizer(a0), torch.sigmoid(0.28209479177387814 * a0).mean())


def _random_vgg_state(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    state = {}
    for i, (cin, cout) in VGG19_CONVS.items():
        state[f"features.{i}.weight"] = torch.randn(cout, cin, 3, 3, generator=g) * 0.05
        state[f"features.{i}.bias"] = torch.randn(cout, generator=g) * 0.01
    return state


def test_perceptual_loss_recipe():
    torch.manual_seed(0)
    loss = VGGPerceptualLoss(_random_vgg_state())
    x = torch.rand(2, 3, 32, 32)
    assert float(loss(x, x)) == 0.0
    y = (x + 0.05 * torch.randn_like(x)).clamp(0, 1).requires_grad_()
    value = loss(y, x)
    value.backward()
    assert value > 0 and y.grad.abs().sum() > 0
    assert not any(p.requires_grad for p in loss.parameters())
    loss.train()
    assert not loss.training
    # The pixel term alone: |Δ(255·x)| / 255 when the network is zeroed.
    zero = VGGPerceptualLoss({k: torch.zeros_like(v) for k, v in _random_vgg_state().items()})
    assert torch.allclose(zero(y, x), (y - x).abs().mean(), atol=1e-6)
    pools = [m for m in loss.features if isinstance(m, torch.nn.AvgPool2d)]
    assert len(pools) == 4 and not any(isinstance(m, torch.nn.MaxPool2d) for m in loss.features)


def test_vgg_weights_in_torchvision_layout(tmp_path):
    state = _random_vgg_state(1)
    extras = {"classifier.0.weight": torch.zeros(2, 2), "features.32.weight": torch.zeros(1)}
    plain = tmp_path / "vgg19.pth"
    torch.save({**state, **extras}, plain)
    ema = tmp_path / "ema.pt"
    torch.save({"ema": {f"loss_computer.perceptual_loss_module.vgg.{k}": v for k, v in state.items()}}, ema)
    for path in (plain, ema):
        loaded = load_vgg19_features(path)
        assert set(loaded) == set(state) and all(torch.equal(loaded[k], state[k]) for k in state)
    bad = tmp_path / "other.pth"
    torch.save({"foo": torch.zeros(1)}, bad)
    with pytest.raises(BadInputError):
        load_vgg19_features(bad)
    with pytest.raises(MissingWeightsError, match="--perceptual-weight 0"):
        load_vgg19_features(tmp_path / "missing.pth")


def test_vgg_weights_from_matconvnet_mat(tmp_path):
    scipy_io = pytest.importorskip("scipy.io")
    state = _random_vgg_state(2)
    layers = np.empty(len(MATCONVNET_CONVS) + 1, dtype=object)
    layers[0] = {"name": "relu0", "type": "relu"}
    for k, (i, name) in enumerate(zip(VGG19_CONVS, MATCONVNET_CONVS), start=1):
        w = state[f"features.{i}.weight"].permute(2, 3, 1, 0).numpy()  # MatConvNet: [kh, kw, in, out]
        weights = np.empty(2, dtype=object)
        weights[0], weights[1] = w, state[f"features.{i}.bias"].numpy()[:, None]
        layers[k] = {"name": name, "type": "conv", "weights": weights}
    path = tmp_path / "imagenet-vgg-verydeep-19.mat"
    scipy_io.savemat(path, {"layers": layers})
    loaded = load_vgg19_features(path)
    assert all(torch.allclose(loaded[k], state[k]) for k in state)
