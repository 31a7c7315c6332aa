"""The DA3 geometry expert with random weights: shapes, valid cameras, strategies, determinism, memory estimate."""

from __future__ import annotations

import weakref

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

from twoxplat.cameras import invert_se3
from twoxplat.experts.geometry.da3.model import (
    REF_VIEW_STRATEGIES,
    DA3Net,
    DepthAnything3,
    normalize_extrinsics_like_api,
    select_reference_view,
)
from twoxplat.experts.geometry.da3.cost import estimate_peak_memory, parameter_count
from twoxplat.experts.geometry.da3.normalize import run_da3_and_normalize
from twoxplat.runtime import FORWARD_OVERHEAD_BYTES

H, W = 28, 42  # 2 x 3 patches


def random_images(seed: int, views: int = 4, batch: int = 1) -> torch.Tensor:
    return torch.rand(batch, views, 3, H, W, generator=torch.Generator().manual_seed(seed))


def build(cls, *args, seed: int = 0, **kwargs):
    torch.manual_seed(seed)
    return cls(*args, **kwargs).eval()


def assert_valid_cameras(c2w: torch.Tensor, fxfycxcy: torch.Tensor):
    R = c2w[..., :3, :3]
    assert torch.isfinite(c2w).all() and torch.isfinite(fxfycxcy).all()
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3).expand_as(R), atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(R.shape[:-2]), atol=1e-5, rtol=0)
    assert torch.equal(c2w[..., 3, :], torch.tensor([0.0, 0.0, 0.0, 1.0]).expand_as(c2w[..., 3, :]))
    assert (fxfycxcy[..., :2] > 0).all()


def test_geometry_expert_end_to_end():
    geometry = build(DepthAnything3, "da3-tiny-g")
    images = random_images(1, views=5, batch=2)
    with torch.no_grad():
        pred = geometry(images)
    assert pred["c2w"].shape == (2, 5, 4, 4) and pred["fxfycxcy"].shape == (2, 5, 4)
    assert_valid_cameras(pred["c2w"], pred["fxfycxcy"])
    assert torch.equal(pred["fxfycxcy"][..., 2], torch.full((2, 5), W / 2))
    assert torch.equal(pred["fxfycxcy"][..., 3], torch.full((2, 5), H / 2))
    torch.testing.assert_close(pred["w2c"], invert_se3(pred["c2w"]))
    assert pred["ref_view"].tolist() == [2, 2]  # 2Xplat's "middle"
    assert "depth" not in pred  # pruned like 2Xplat
    assert set(k.split(".")[1] for k in geometry.state_dict()) == {"backbone", "cam_dec"}


def test_full_network_outputs():
    net = build(DA3Net, "da3-tiny-full")
    w2c = invert_se3(torch.eye(4).repeat(1, 3, 1, 1))
    w2c[0, 1, :3, 3] = torch.tensor([1.0, 0.0, 0.0])
    w2c[0, 2, :3, 3] = torch.tensor([0.0, 2.0, 0.5])
    K = torch.tensor([[30.0, 0, 21], [0, 30, 14], [0, 0, 1]]).expand(1, 3, 3, 3)
    images = random_images(2, views=3)
    with torch.no_grad():
        free = net(images)
        posed = net(images, normalize_extrinsics_like_api(w2c), K)
    for pred in (free, posed):
        assert pred["depth"].shape == pred["depth_conf"].shape == (1, 3, H, W)
        assert pred["ray"].shape == (1, 3, 16, 24, 6) and pred["ray_conf"].shape == (1, 3, 16, 24)
        assert (pred["depth"] > 0).all() and (pred["depth_conf"] > 1).all() and (pred["ray_conf"] > 1).all()
        assert_valid_cameras(pred["c2w"], pred["fxfycxcy"])
    assert free["ref_view"] is not None and posed["ref_view"] is None
    assert not torch.allclose(free["pose_encoding"], posed["pose_encoding"])


def test_deterministic():
    images = random_images(3)
    outs = []
    for _ in range(2):
        with torch.no_grad():
            outs.append(build(DepthAnything3, "da3-tiny-l", seed=7)(images)["pose_encoding"])
    assert torch.equal(outs[0], outs[1])


@pytest.mark.parametrize("strategy", REF_VIEW_STRATEGIES)
def test_reference_strategies(strategy):
    geometry = build(DepthAnything3, "da3-tiny-l", ref_view_strategy=strategy)
    with torch.no_grad():
        pred = geometry(random_images(4, views=5))
        two = geometry(random_images(4, views=2))
    assert 0 <= int(pred["ref_view"]) < 5
    assert two["ref_view"] is None  # fewer than 3 views: no reordering, view 0 gets the reference slot
    assert_valid_cameras(pred["c2w"], pred["fxfycxcy"])


def test_select_reference_view_rules():
    tokens = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.1, 0.0], [0.0, 0.0, 2.0]]])
    assert select_reference_view(tokens, "first").tolist() == [0]
    assert select_reference_view(tokens, "middle").tolist() == [2]
    # views 0 and 2 are the most similar pair: the range strategy picks one of them
    assert select_reference_view(tokens, "saddle_sim_range").item() in (0, 2)
    with pytest.raises(ValueError, match="ref_view_strategy"):
        select_reference_view(tokens, "best")


def test_run_da3_and_normalize():
    geometry = build(DepthAnything3, "da3-tiny-g")
    images = random_images(5, views=5)
    with torch.no_grad():
        out = run_da3_and_normalize(geometry, images[:, :3], images[:, 3:])
        scaled = run_da3_and_normalize(geometry, images[:, :3], images[:, 3:], model_size=(2 * H, 4 * W))
    assert out["input_c2w"].shape == (1, 3, 4, 4) and out["target_c2w"].shape == (1, 2, 4, 4)
    # inputs land in [-1, 1]^3 with one component at +-1; the targets only receive the transform
    t = out["input_c2w"][..., :3, 3]
    torch.testing.assert_close(t.abs().max(), torch.tensor(1.0))
    torch.testing.assert_close(out["normalization"].apply(out["prediction"]["c2w"][:, 3:]), out["target_c2w"])
    assert torch.equal(out["input_fxfycxcy"], out["prediction"]["fxfycxcy"][:, :3])
    factor = torch.tensor([4.0, 2.0, 4.0, 2.0])
    torch.testing.assert_close(scaled["target_fxfycxcy"], out["target_fxfycxcy"] * factor)
    only_inputs = run_da3_and_normalize(geometry, images[:, :3])
    assert only_inputs["target_c2w"] is None and only_inputs["target_fxfycxcy"] is None


def test_api_extrinsics_normalization():
    c2w = torch.eye(4).repeat(1, 4, 1, 1)
    c2w[0, :, :3, 3] = torch.tensor([[1.0, 1, 1], [3, 1, 1], [1, 5, 1], [1, 1, 9]])
    out = normalize_extrinsics_like_api(invert_se3(c2w))
    torch.testing.assert_close(out[0, 0], torch.eye(4))
    dist = invert_se3(out)[0, :, :3, 3].norm(dim=-1)
    torch.testing.assert_close(dist, torch.tensor([0.0, 2.0, 4.0, 8.0]) / 2.0)  # lower median of 0,2,4,8 is 2


def test_input_checks():
    geometry = build(DepthAnything3, "da3-tiny-g")
    with pytest.raises(ValueError, match="multiples of 14"):
        geometry(torch.rand(1, 2, 3, 30, 42))
    with pytest.raises(ValueError, match="camera encoder"):
        geometry.model(torch.rand(1, 2, 3, H, W), torch.eye(4).expand(1, 2, 4, 4), torch.eye(3).expand(1, 2, 3, 3))
    with pytest.raises(ValueError, match="unknown DA3 preset"):
        DA3Net("da3-huge")


def test_prune_matches_pruned_construction():
    full = build(DA3Net, "da3-tiny-l")
    assert full.prune().state_dict().keys() == DA3Net("da3-tiny-l", prune=True).state_dict().keys()


def test_bf16_autocast_is_honoured_on_the_cpu():
    """autocast_dtype=bf16 really runs the backbone in bf16 on the CPU (the per-layer dtypes are checked in
    conformance/test_dtype_flows.py): float32 outputs at bf16 distance from the float32 run, valid cameras."""
    geometry = build(DepthAnything3, "da3-tiny-full", prune=False)
    images = random_images(6)
    with torch.no_grad():
        reference = geometry(images)
        geometry.autocast_dtype = torch.bfloat16
        low = geometry(images)
        geometry.autocast_dtype = None
        again = geometry(images)
    for key in ("pose_encoding", "c2w", "w2c", "fxfycxcy", "K", "depth", "ray"):
        assert low[key].dtype == torch.float32, key
    assert all(t.dtype == torch.float32 for t in low["features"].cam_tokens + low["features"].patch_tokens)
    diff = (low["pose_encoding"] - reference["pose_encoding"]).abs().max()
    assert 0 < diff < 0.05 * reference["pose_encoding"].abs().max()  # it ran in bf16, not silently in fp32
    assert_valid_cameras(low["c2w"], low["fxfycxcy"])
    assert torch.equal(again["pose_encoding"], reference["pose_encoding"])  # the float32 default is unchanged


# ----------------------------------------------------------------------------------------- memory
class LiveTensorBytes(TorchDispatchMode):
    """Peak bytes of tensor storages created while active (storages of ``existing`` are not counted)."""

    def __init__(self, *existing: torch.Tensor):
        super().__init__()
        self.live = self.peak = 0
        self.seen = {t.untyped_storage().data_ptr() for t in existing}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in tree_flatten(out)[0]:
            if isinstance(t, torch.Tensor):
                storage = t.untyped_storage()
                key, size = storage.data_ptr(), storage.nbytes()
                if size and key not in self.seen:
                    self.seen.add(key)
                    self.live += size
                    self.peak = max(self.peak, self.live)
                    weakref.finalize(storage, self._free, key, size)
        return out

    def _free(self, key: int, size: int) -> None:
        self.seen.discard(key)
        self.live -= size


@pytest.mark.parametrize(
    "preset,with_head,views,size", [("da3-tiny-g", False, 8, 112), ("da3-tiny-full", True, 4, 112)]
)
def test_peak_memory_estimate(preset, with_head, views, size):
    net = build(DA3Net, preset, prune=not with_head)
    images = torch.rand(1, views, 3, size, size)
    with torch.no_grad(), LiveTensorBytes(images, *net.parameters()) as tracker:
        del net(images)["features"]
    # The estimate also holds the per-pass allocations that are no tensors (thread pools, allocator arenas).
    measured = tracker.peak + images.nbytes + 4 * parameter_count(preset, with_head) + FORWARD_OVERHEAD_BYTES
    estimate = estimate_peak_memory(preset, views, size, size, torch.float32, with_head=with_head)
    assert 0.8 <= estimate / measured <= 3.0


def test_peak_memory_estimate_scaling():
    small = estimate_peak_memory("da3-large", 6, 224, 224, torch.float32)
    assert estimate_peak_memory("da3-large", 12, 224, 224, torch.float32) > small
    assert estimate_peak_memory("da3-large", 6, 448, 448, torch.float32) > small
    assert estimate_peak_memory("da3-large", 6, 224, 224, torch.bfloat16) < small
    weights = 4 * parameter_count("da3-large")
    assert weights < small < weights + 2**30  # 6 views at 224^2 need well under 1 GiB of activations
