"""MVP (Multi-view Pyramid Transformer), the appearance expert of 2Xplat (REFERENCE.md §4).

Given posed input views, MVP predicts one 3D Gaussian per input pixel:

1. ray map per pixel ``[o, d̂, o×d̂, 2·RGB−1]`` (12 channels), patchified ``p×p`` and embedded to ``dims[0]``;
   ``num_registers`` learned register tokens are prepended to every view;
2. three transformer stages of widths ``dims``. Stage 1 attends within each view (no positional encoding).
   Stage 2 alternates frame-wise (2-D RoPE) and group-wise (PRoPE over ``group_size`` consecutive views)
   blocks, stage 3 frame-wise and global (PRoPE over all views) blocks. Between stages a grouped 2×2/stride-2
   conv halves the patch grid and doubles the width, and the registers go through a Linear;
3. a DPT head fuses the register-free tokens of the three stages into ``(H/p)(W/p)`` features per view;
4. LayerNorm + Linear to ``p²·31`` raw channels, unpatchified to one Gaussian per pixel and decoded
   (:mod:`twoxplat.experts.appearance.mvp.decode`).

Module names reproduce the official state_dict keys exactly (conformance manifests ``mvp_dl3dv_lr.json``,
``mvp.json``). All cameras are the *normalised* scene cameras (REFERENCE §2.6); :func:`predict_world_gaussians`
wraps normalisation and the map back to the world frame.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from functools import partial
from typing import Callable

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from twoxplat.cameras import intrinsics_matrix, invert_se3, pixel_rays
from twoxplat.experts.appearance.mvp.decode import DecodedGaussians, GaussianHeadConfig, decode_gaussians, unpatchify
from twoxplat.experts.appearance.mvp.prope import PropeAttention, attend

RAYMAP_CHANNELS = 12


@dataclass(frozen=True)
class MVPConfig:
    """Architecture of an MVP network.

    ``image_size`` ``(H, W)`` is the resolution the PRoPE tables are first built for; other resolutions rebuild
    them on the fly (they hold no weights).
    """

    patch_size: int = 4
    group_size: int = 2
    dims: tuple[int, int, int] = (256, 512, 1024)
    depths: tuple[int, int, int] = (2, 4, 8)
    head_dim: int = 64
    mlp_ratio: int = 4
    num_registers: int = 4
    dpt_features: int = 1024
    image_size: tuple[int, int] = (224, 224)
    gaussians: GaussianHeadConfig = field(default_factory=GaussianHeadConfig)

    def __post_init__(self) -> None:
        d1, d2, d3 = self.dims
        if d2 != 2 * d1 or d3 != 2 * d2:
            raise ValueError(f"MVP widths must double between stages, got {self.dims}")
        if any(d % self.head_dim for d in self.dims) or self.head_dim % 8:
            raise ValueError(f"head_dim {self.head_dim} must divide {self.dims} and be a multiple of 8")

    def grids(self, height: int, width: int) -> list[tuple[int, int]]:
        """Patch grids ``(h, w)`` of stages 1-3 for an ``height × width`` image."""
        p = self.patch_size
        return [(height // (p * s), width // (p * s)) for s in (1, 2, 4)]

    def check_resolution(self, height: int, width: int) -> None:
        """Raise ``ValueError`` unless ``H, W`` are multiples of ``4p`` (two 2× merges of the patch grid)."""
        m = 4 * self.patch_size
        if height % m or width % m:
            raise ValueError(f"MVP needs height and width divisible by {m} (4 × patch size), got {height}×{width}")

    def check_input(self, views: int, height: int, width: int) -> None:
        """Raise ``ValueError`` unless ``H, W`` are multiples of ``4p`` and ``V`` of ``group_size``."""
        self.check_resolution(height, width)
        if views % self.group_size:
            raise ValueError(f"MVP needs a number of views divisible by the group size {self.group_size}, got {views}")


#: The 2Xplat appearance expert and ``mvp_dl3dv_lr.pt``: 224², patch 4, group 2 (239,554,048 parameters).
MVP_2XPLAT = MVPConfig()
#: The original MVP (``mvp.pt``, Gynjn/MVP): 960×544-class, patch 8, group 4 (241,225,216 parameters).
MVP_ORIGINAL = MVPConfig(patch_size=8, group_size=4, image_size=(544, 960))
#: The tiny network of the conformance fixtures (``models/twoxplat_tiny``).
MVP_TINY = MVPConfig(
    dims=(32, 64, 128), depths=(1, 2, 2), head_dim=16, num_registers=2, dpt_features=128, image_size=(32, 48)
)
MVP_PRESETS = {"2xplat": MVP_2XPLAT, "mvp": MVP_ORIGINAL, "tiny": MVP_TINY}


# ------------------------------------------------------------------------------------------------ ray map
def build_raymap(images: Tensor, c2w: Tensor, fxfycxcy: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The 12-channel MVP input and the per-pixel rays.

    Args:
        images: ``[B, V, 3, H, W]`` RGB in ``[0, 1]``.
        c2w: ``[B, V, 4, 4]`` camera-to-world, OpenCV axes.
        fxfycxcy: ``[B, V, 4]`` intrinsics in pixels of the ``H × W`` images.
    Returns:
        raymap ``[B, V, 12, H, W]`` = ``[o, d̂, o×d̂, 2·rgb−1]``, and ray origins / unit directions
        ``[B, V·H·W, 3]`` in (view, row, col) order.
    """
    b, v, _, h, w = images.shape
    origins, dirs = pixel_rays(c2w, intrinsics_matrix(fxfycxcy), h, w)
    moment = torch.cross(origins, dirs, dim=-1)
    rays = torch.cat([origins, dirs, moment], dim=-1).permute(0, 1, 4, 2, 3)
    raymap = torch.cat([rays.to(images.dtype), images * 2.0 - 1.0], dim=2)
    return raymap, origins.reshape(b, v * h * w, 3), dirs.reshape(b, v * h * w, 3)


# ------------------------------------------------------------------------------------- transformer blocks
class RMSNorm(nn.Module):
    """Per-head RMSNorm over the last axis (QK-norm).

    The statistics are computed in float32; the result is cast back to the input dtype and scaled by the weight
    cast to that dtype too, as the official code does: under bf16 autocast q and k leave the norm (and reach
    RoPE / PRoPE) in bf16, in float32 they stay float32.
    """

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        x32 = x.float()
        x32 = x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + self.eps)
        return x32.to(x.dtype) * self.weight.to(x.dtype)


class Attention(nn.Module):
    """Multi-head self-attention whose token mixing is supplied by the caller (plain, RoPE or PRoPE)."""

    def __init__(self, dim: int, head_dim: int) -> None:
        super().__init__()
        self.heads, self.head_dim = dim // head_dim, head_dim
        self.to_qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.c_proj = nn.Linear(dim, dim, bias=False)
        self.q_norm = RMSNorm(head_dim)
        self.k_norm = RMSNorm(head_dim)

    def forward(self, x: Tensor, mix: Callable[[Tensor, Tensor, Tensor], Tensor]) -> Tensor:
        """``x [B, L, dim]``; ``mix(q, k, v)`` maps ``[B, heads, L, head_dim]`` tensors to the attention output."""
        b, n, d = x.shape
        q, k, v = self.to_qkv(x).reshape(b, n, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        out = mix(self.q_norm(q), self.k_norm(k), v)
        return self.c_proj(out.transpose(1, 2).reshape(b, n, d))


class MLP(nn.Module):
    def __init__(self, dim: int, ratio: int) -> None:
        super().__init__()
        self.c_fc = nn.Linear(dim, ratio * dim, bias=False)
        self.c_proj = nn.Linear(ratio * dim, dim, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.c_proj(F.gelu(self.c_fc(x)))


class Block(nn.Module):
    """Pre-norm transformer block; LayerNorms without bias, eps 1e-5."""

    def __init__(self, dim: int, head_dim: int, mlp_ratio: int) -> None:
        super().__init__()
        self.ln1 = nn.LayerNorm(dim, bias=False)
        self.attn = Attention(dim, head_dim)
        self.ln2 = nn.LayerNorm(dim, bias=False)
        self.mlp = MLP(dim, mlp_ratio)

    def forward(self, x: Tensor, mix: Callable[[Tensor, Tensor, Tensor], Tensor]) -> Tensor:
        x = x + self.attn(self.ln1(x), mix)
        return x + self.mlp(self.ln2(x))


class Patchify(nn.Module):
    """``[B, V, C, H, W] -> [B, V·(H/p)(W/p), p·p·C]``, patch vector ordered ``(ph, pw, c)``."""

    def __init__(self, patch_size: int) -> None:
        super().__init__()
        self.patch_size = patch_size

    def forward(self, x: Tensor) -> Tensor:
        p = self.patch_size
        return rearrange(x, "b v c (hh ph) (ww pw) -> b (v hh ww) (ph pw c)", ph=p, pw=p)


# ------------------------------------------------------------------------------------------------ DPT head
def dpt_position_embedding(channels: int, height: int, width: int, image_height: int, image_width: int) -> Tensor:
    """2-D sin-cos embedding ``[channels, h, w]`` (float32, CPU) of the MVP DPT head (README quirk 16).

    Cell centres of ``[−a/δ, a/δ] × [−1/δ, 1/δ]`` with ``a = W/H`` of the image and ``δ = √(a²+1)``;
    channels ``[sin x·ω | cos x·ω | sin y·ω | cos y·ω]`` with ``ω_k = 100^(−k/(C/4))``, evaluated in float64.
    """
    if channels % 4:
        raise ValueError(f"the DPT position embedding needs channels divisible by 4, got {channels}")
    f64 = dict(dtype=torch.float64, device="cpu")
    aspect = image_width / image_height
    delta = math.sqrt(aspect * aspect + 1.0)
    x = (aspect / delta) * ((2 * torch.arange(width, **f64) + 1) / width - 1)
    y = (1 / delta) * ((2 * torch.arange(height, **f64) + 1) / height - 1)
    omega = 100.0 ** (-torch.arange(channels // 4, **f64) / (channels // 4))
    ex = torch.cat([torch.sin(x[:, None] * omega), torch.cos(x[:, None] * omega)], dim=-1)  # [w, C/2]
    ey = torch.cat([torch.sin(y[:, None] * omega), torch.cos(y[:, None] * omega)], dim=-1)  # [h, C/2]
    emb = torch.cat([ex[None].expand(height, -1, -1), ey[:, None].expand(-1, width, -1)], dim=-1)
    return emb.permute(2, 0, 1).float()


class ResidualConvUnit(nn.Module):
    """``relu(x) + conv2(relu(conv1(relu(x))))``.

    The official unit applies an in-place ReLU to its input, so its skip adds ``relu(x)``, not ``x``
    (README quirk 1). Written out-of-place here, with the same values.
    """

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        x = F.relu(x)
        return x + self.conv2(F.relu(self.conv1(x)))


class FusionBlock(nn.Module):
    """``out_conv(resize(RCU2(x + RCU1(lateral))))``; the coarsest block has no lateral input (no RCU1)."""

    def __init__(self, features: int, lateral: bool) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1)
        if lateral:
            self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x: Tensor, lateral: Tensor | None = None, size: tuple[int, int] | None = None) -> Tensor:
        if lateral is not None:
            x = x + self.resConfUnit1(lateral)
        x = self.resConfUnit2(x)
        if size is not None:
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class DPTHead(nn.Module):
    """Fuses the patch tokens of the three stages into features at the stage-1 grid."""

    def __init__(self, dims: tuple[int, int, int], features: int) -> None:
        super().__init__()
        self.norm1, self.norm2, self.norm3 = (nn.LayerNorm(d) for d in dims)
        self.scratch = nn.Module()
        for i, d in enumerate(dims, start=1):
            setattr(self.scratch, f"layer{i}_rn", nn.Conv2d(d, features, 3, padding=1, bias=False))
        self.scratch.refinenet1 = FusionBlock(features, lateral=True)
        self.scratch.refinenet2 = FusionBlock(features, lateral=True)
        self.scratch.refinenet3 = FusionBlock(features, lateral=False)
        self.scratch.output_conv1 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, tokens: list[Tensor], grids: list[tuple[int, int]], image_size: tuple[int, int]) -> Tensor:
        """``tokens[s]`` ``[N, h_s·w_s, dim_s]`` (N images, no registers) -> ``[N, h_1·w_1, features]``."""
        s = self.scratch
        norms = (self.norm1, self.norm2, self.norm3)
        convs = (s.layer1_rn, s.layer2_rn, s.layer3_rn)
        levels = []
        for t, (h, w), norm, conv in zip(tokens, grids, norms, convs):
            x = rearrange(norm(t), "n (h w) c -> n c h w", h=h, w=w)
            levels.append(conv(x + 0.1 * self._embedding(x.shape[1], h, w, image_size, x)))
        x1, x2, x3 = levels
        f = s.refinenet3(x3, size=x2.shape[-2:])
        f = s.refinenet2(f, x2, size=x1.shape[-2:])
        f = s.refinenet1(f, x1)
        f = s.output_conv1(f)
        f = f + 0.1 * self._embedding(f.shape[1], *grids[0], image_size, f)
        return rearrange(f, "n c h w -> n (h w) c")

    @staticmethod
    def _embedding(channels: int, h: int, w: int, image_size: tuple[int, int], like: Tensor) -> Tensor:
        return dpt_position_embedding(channels, h, w, *image_size).to(like)


# --------------------------------------------------------------------------------------------------- MVP
@dataclass
class MVPOutput:
    """Result of :meth:`MVP.forward` (B scenes, N = V·H·W Gaussians in (view, row, col) order).

    Attributes:
        raw: ``[B, N, 31]`` per-pixel raw channels (float32).
        gaussians: decoded fields in the frame of the given (normalised) cameras.
        rays_o, rays_d: ``[B, N, 3]`` per-pixel ray origins and unit directions.
    """

    raw: Tensor
    gaussians: DecodedGaussians
    rays_o: Tensor
    rays_d: Tensor


class MVP(nn.Module):
    """The MVP appearance expert; its state_dict keys are those of the published checkpoints."""

    def __init__(self, config: MVPConfig = MVP_2XPLAT) -> None:
        super().__init__()
        self.config = c = config
        d1, d2, d3 = c.dims
        p = c.patch_size
        # Registration order follows the official state_dict order.
        self.register_token_init = nn.Parameter(torch.empty(1, 1, c.num_registers, d1))
        if not self.register_token_init.is_meta:  # meta normal_ imports torch._dynamo (seconds) for nothing
            nn.init.normal_(self.register_token_init, std=0.02)
        self.image_tokenizer = nn.Sequential(
            Patchify(p), nn.Linear(RAYMAP_CHANNELS * p * p, d1, bias=False), nn.LayerNorm(d1, bias=False)
        )
        self.gaussian_decoder = nn.Sequential(
            nn.LayerNorm(c.dpt_features, bias=False),
            nn.Linear(c.dpt_features, p * p * c.gaussians.channels, bias=False),
        )
        self.stage1, self.stage2, self.stage3 = (
            nn.ModuleList(Block(d, c.head_dim, c.mlp_ratio) for _ in range(n)) for d, n in zip(c.dims, c.depths)
        )
        self.merge_block1 = nn.Conv2d(d1, d2, 2, stride=2, groups=d1)
        self.resize_block1 = nn.Linear(d1, d2)
        self.merge_block2 = nn.Conv2d(d2, d3, 2, stride=2, groups=d2)
        self.resize_block2 = nn.Linear(d2, d3)
        self.dpt_head = DPTHead(c.dims, c.dpt_features)
        h, w = c.image_size
        (_, _), (h2, w2), (h3, w3) = c.grids(h, w)
        self.attention2 = PropeAttention(c.head_dim, w2, h2, w, h, c.num_registers)
        self.attention3 = PropeAttention(c.head_dim, w3, h3, w, h, c.num_registers)

    def set_resolution(self, height: int, width: int) -> None:
        """Rebuild the PRoPE tables (non-persistent buffers) for ``height × width`` inputs."""
        self.config.check_resolution(height, width)
        _, (h2, w2), (h3, w3) = self.config.grids(height, width)
        self.attention2.set_resolution(w2, h2, width, height)
        self.attention3.set_resolution(w3, h3, width, height)

    def _merge(self, x: Tensor, merge: nn.Conv2d, resize: nn.Linear, grid: tuple[int, int]) -> Tensor:
        """Halve the patch grid of ``x [N, R + h·w, d]`` and double its width (registers via ``resize``)."""
        r = self.config.num_registers
        regs, patches = x[:, :r], x[:, r:]
        patches = merge(rearrange(patches, "n (h w) c -> n c h w", h=grid[0], w=grid[1]))
        return torch.cat([resize(regs), rearrange(patches, "n c h w -> n (h w) c")], dim=1)

    def forward(
        self,
        images: Tensor,
        c2w: Tensor,
        fxfycxcy: Tensor,
        dpt_chunk: int | None = None,
        autocast_dtype: torch.dtype | None = None,
    ) -> MVPOutput:
        """Predict pixel-aligned Gaussians.

        Args:
            images: ``[B, V, 3, H, W]`` RGB in ``[0, 1]``; ``H, W`` multiples of ``4p``, ``V`` of ``group_size``.
            c2w: ``[B, V, 4, 4]`` normalised camera-to-world, OpenCV axes.
            fxfycxcy: ``[B, V, 4]`` intrinsics in pixels of the ``H × W`` images.
            dpt_chunk: run the DPT head and decoder on at most this many views at a time (bounds the memory of
                the head, the largest activations; results agree to float rounding).
            autocast_dtype: e.g. ``torch.bfloat16`` to run the network under autocast (the official inference
                setting, ``use_amp``); the ray map, camera projections and Gaussian decoding stay float32.
                None (default) runs in the dtype of the weights, float32 as in the conformance fixtures.
        """
        c = self.config
        b, v, _, h, w = images.shape
        c.check_input(v, h, w)
        if (self.attention2.image_height, self.attention2.image_width) != (h, w):
            self.set_resolution(h, w)

        raymap, rays_o, rays_d = build_raymap(images, c2w, fxfycxcy)
        w2c, Ks = invert_se3(c2w), intrinsics_matrix(fxfycxcy)
        precision = (
            torch.autocast(images.device.type, dtype=autocast_dtype) if autocast_dtype else contextlib.nullcontext()
        )
        with precision:
            tokens = self._network(raymap, w2c, Ks, dpt_chunk)
        raw = unpatchify(tokens, b, v, h, w, c.patch_size).float()
        gaussians = decode_gaussians(raw, rays_o, rays_d, c.gaussians)
        return MVPOutput(raw=raw, gaussians=gaussians, rays_o=rays_o, rays_d=rays_d)

    def _network(self, raymap: Tensor, w2c: Tensor, Ks: Tensor, dpt_chunk: int | None) -> Tensor:
        """Ray map ``[B, V, 12, H, W]`` and cameras -> decoder tokens ``[B·V, (H/p)(W/p), p²·31]``."""
        c = self.config
        b, v, _, h, w = raymap.shape
        g, r = c.group_size, c.num_registers
        grids = c.grids(h, w)
        x = self.image_tokenizer(raymap).reshape(b * v, grids[0][0] * grids[0][1], c.dims[0])
        x = torch.cat([self.register_token_init.expand(b, v, -1, -1).reshape(b * v, r, -1), x], dim=1)

        for block in self.stage1:
            x = block(x, attend)
        s1 = x[:, r:]
        x = self._merge(x, self.merge_block1, self.resize_block1, grids[0])

        group_cams = (w2c.reshape(b * v // g, g, 4, 4), Ks.reshape(b * v // g, g, 3, 3))
        x = self._run_stage(self.stage2, self.attention2, x, b * v // g, group_cams)
        s2 = x[:, r:]
        x = self._merge(x, self.merge_block2, self.resize_block2, grids[1])

        x = self._run_stage(self.stage3, self.attention3, x, b, (w2c, Ks))
        s3 = x[:, r:]

        tokens = []
        step = dpt_chunk or b * v
        for i in range(0, b * v, step):
            feats = self.dpt_head([s[i : i + step] for s in (s1, s2, s3)], grids, (h, w))
            tokens.append(self.gaussian_decoder(feats))
        return torch.cat(tokens)

    @staticmethod
    def _run_stage(
        blocks: nn.ModuleList, prope: PropeAttention, x: Tensor, sequences: int, cams: tuple[Tensor, Tensor]
    ) -> Tensor:
        """Even blocks attend per view (RoPE), odd blocks over ``sequences`` joined views (PRoPE with ``cams``)."""
        views, length, dim = x.shape
        joint = partial(prope, viewmats=cams[0], Ks=cams[1])
        for i, block in enumerate(blocks):
            if i % 2 == 0:
                x = block(x, prope)
            else:
                x = block(x.reshape(sequences, -1, dim), joint).reshape(views, length, dim)
        return x
