"""Dtype flows under autocast, as in the official code (issue 9 §8), on tiny random networks on the CPU.

* MVP: the QK RMSNorm casts its float32 result *and its weight* to the input dtype, so under bf16 autocast q and k
  leave the norm, and enter RoPE / PRoPE, in bf16; without autocast everything stays float32.
* DA3: ``autocast_dtype`` autocasts the backbone on any device, CPU included, while the camera encoder, the
  camera decoder and the DualDPT head run with autocast disabled on float32 inputs (upstream
  ``DepthAnything3Net.forward``), so the camera outputs are float32.
* ``resolve_precision``: the ``--precision`` policy (bf16 only on CUDA for ``auto``).

These need no fixture from ``../shared``: the dtype flow does not depend on the weights.
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

from twoxplat.errors import UsageError
from twoxplat.experts.geometry.da3.model import DA3Net
from twoxplat.experts.appearance.mvp.model import MVP, MVP_TINY, RMSNorm
from twoxplat.runtime import resolve_precision

BF16 = torch.autocast("cpu", dtype=torch.bfloat16)


class DtypeRecorder:
    """Forward hooks that record the output dtypes (and optionally the input dtypes) of chosen modules."""

    def __init__(self, modules: dict[str, nn.Module], inputs: bool = False):
        self.outputs: dict[str, set[torch.dtype]] = {name: set() for name in modules}
        self.inputs: dict[str, set[torch.dtype]] = {name: set() for name in modules}
        self.handles = []
        for name, module in modules.items():
            self.handles.append(module.register_forward_hook(self._output_hook(name)))
            if inputs:
                self.handles.append(module.register_forward_pre_hook(self._input_hook(name)))

    def _output_hook(self, name):
        def hook(_module, _args, out):
            for t in out if isinstance(out, (tuple, list)) else (out,):
                if isinstance(t, torch.Tensor):
                    self.outputs[name].add(t.dtype)
        return hook

    def _input_hook(self, name):
        def hook(_module, args):
            self.inputs[name].update(a.dtype for a in args if isinstance(a, torch.Tensor) and a.is_floating_point())
        return hook

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for h in self.handles:
            h.remove()


# ------------------------------------------------------------------------------------------------------- MVP
@pytest.fixture(scope="module")
def tiny_mvp():
    torch.manual_seed(0)
    return MVP(MVP_TINY).eval()


def _mvp_inputs(views: int = 2):
    h, w = MVP_TINY.image_size
    g = torch.Generator().manual_seed(1)
    images = torch.rand(1, views, 3, h, w, generator=g)
    c2w = torch.eye(4).repeat(1, views, 1, 1)
    c2w[0, :, 0, 3] = torch.linspace(-0.5, 0.5, views)
    fxfycxcy = torch.tensor([[[40.0, 40.0, w / 2, h / 2]]]).repeat(1, views, 1)
    return images, c2w, fxfycxcy


def _qk_norms(model: MVP) -> dict[str, nn.Module]:
    norms = {}
    for stage in ("stage1", "stage2", "stage3"):
        for i, block in enumerate(getattr(model, stage)):
            norms[f"{stage}.{i}.q_norm"] = block.attn.q_norm
            norms[f"{stage}.{i}.k_norm"] = block.attn.k_norm
    return norms


@pytest.mark.parametrize("autocast", [False, True], ids=["fp32", "bf16"])
def test_mvp_qk_leave_the_rms_norm_in_the_autocast_dtype(tiny_mvp, autocast):
    images, c2w, fxfycxcy = _mvp_inputs()
    want = torch.bfloat16 if autocast else torch.float32
    modules = {**_qk_norms(tiny_mvp), "attention2": tiny_mvp.attention2, "attention3": tiny_mvp.attention3}
    with DtypeRecorder(modules, inputs=True) as seen, torch.no_grad():
        out = tiny_mvp(images, c2w, fxfycxcy, autocast_dtype=torch.bfloat16 if autocast else None)
    for name in _qk_norms(tiny_mvp):
        assert seen.outputs[name] == {want}, name
    # q, k (and v) reach RoPE (frame-wise blocks) and PRoPE (group / global blocks) in that dtype
    assert seen.inputs["attention2"] == seen.inputs["attention3"] == {want}
    assert out.raw.dtype == torch.float32 and out.rays_d.dtype == torch.float32


def test_rms_norm_casts_its_weight_to_the_input_dtype():
    norm = RMSNorm(8)
    with torch.no_grad():
        norm.weight.copy_(torch.linspace(0.5, 2.0, 8))
    x = torch.randn(3, 8, generator=torch.Generator().manual_seed(0)).bfloat16()
    got = norm(x)
    assert got.dtype == torch.bfloat16 and norm.weight.dtype == torch.float32
    x32 = x.float()
    normed = (x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + norm.eps)).bfloat16()  # float32 statistics
    assert torch.equal(got, normed * norm.weight.bfloat16())  # a bf16 product, not a float32 one
    assert norm(x32).dtype == torch.float32


# ------------------------------------------------------------------------------------------------------- DA3
@pytest.fixture(scope="module")
def tiny_da3():
    torch.manual_seed(0)
    return DA3Net("da3-tiny-full").eval()


def _da3_images(views: int = 3):
    return torch.randn(1, views, 3, 28, 42, generator=torch.Generator().manual_seed(2))


def _layers(module: nn.Module, prefix: str) -> dict[str, nn.Module]:
    return {f"{prefix}.{name}": m for name, m in module.named_modules() if isinstance(m, (nn.Linear, nn.Conv2d))}


def test_da3_bf16_autocast_on_the_cpu_keeps_the_cameras_and_head_float32(tiny_da3):
    layers = {**_layers(tiny_da3.backbone, "backbone"), **_layers(tiny_da3.cam_dec, "cam_dec"),
              **_layers(tiny_da3.head, "head")}
    with DtypeRecorder(layers) as seen, torch.no_grad():
        out = tiny_da3(_da3_images(), autocast_dtype=torch.bfloat16)
    for name, dtypes in seen.outputs.items():
        if not dtypes:
            continue  # e.g. unused aux levels of the DualDPT head
        want = torch.bfloat16 if name.startswith("backbone.") else torch.float32
        assert dtypes == {want}, name
    assert seen.outputs["backbone.pretrained.patch_embed.proj"] == {torch.bfloat16}
    for key in ("pose_encoding", "c2w", "w2c", "K", "fxfycxcy", "depth", "depth_conf", "ray", "ray_conf"):
        assert out[key].dtype == torch.float32, key


def test_da3_camera_encoder_stays_float32_even_inside_an_outer_autocast(tiny_da3):
    """Pose-conditioned mode: upstream runs ``cam_enc`` with autocast disabled."""
    views = 3
    w2c = torch.eye(4).repeat(1, views, 1, 1)
    w2c[0, :, 0, 3] = torch.tensor([0.0, 0.3, 0.6])
    K = torch.tensor([[30.0, 0, 21], [0, 30, 14], [0, 0, 1]]).repeat(1, views, 1, 1)
    layers = {**_layers(tiny_da3.cam_enc, "cam_enc"), "qkv": tiny_da3.backbone.pretrained.blocks[0].attn.qkv}
    with DtypeRecorder(layers) as seen, torch.no_grad(), BF16:
        out = tiny_da3(_da3_images(views), w2c, K, autocast_dtype=torch.bfloat16)
    assert all(dtypes == {torch.float32} for name, dtypes in seen.outputs.items() if name.startswith("cam_enc."))
    assert seen.outputs["qkv"] == {torch.bfloat16}
    assert out["c2w"].dtype == torch.float32


def test_da3_without_autocast_dtype_runs_float32(tiny_da3):
    with DtypeRecorder(_layers(tiny_da3, "net")) as seen, torch.no_grad():
        tiny_da3(_da3_images())
    assert set().union(*seen.outputs.values()) == {torch.float32}


# ------------------------------------------------------------------------------------------------ the policy
@pytest.mark.parametrize(
    "precision,device,expected",
    [
        ("auto", "cpu", None), ("auto", "cuda", torch.bfloat16), ("auto", "cuda:1", torch.bfloat16),
        ("fp32", "cpu", None), ("fp32", "cuda", None), ("fp32", "cuda:1", None),
        ("bf16", "cpu", torch.bfloat16), ("bf16", "cuda", torch.bfloat16), ("bf16", "cuda:1", torch.bfloat16),
    ],
)
def test_resolve_precision(precision, device, expected):
    assert resolve_precision(precision, torch.device(device)) is expected  # needs no GPU: a pure policy


@pytest.mark.parametrize("precision", ["fp16", "BF16", "", "float32"])
def test_resolve_precision_rejects_other_names(precision):
    with pytest.raises(UsageError, match=rf"--precision {precision}: expected auto, fp32 or bf16"):
        resolve_precision(precision, torch.device("cpu"))
