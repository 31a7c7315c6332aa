"""What one DA3 forward pass costs: parameters, FLOPs and peak memory, computed without running it."""

from __future__ import annotations

import functools

import torch

from twoxplat.experts.geometry.da3.model import (
    MIN_VIEWS_FOR_REFERENCE, PATCH_SIZE, DA3Net, DualDPT, get_config,
)
from twoxplat.runtime import FORWARD_OVERHEAD_BYTES


@functools.lru_cache(maxsize=None)
def parameter_count(preset: str, with_head: bool = False) -> int:
    """Unique parameters of a preset (shared tensors once), counted on the meta device (no memory)."""
    with torch.device("meta"):
        net = DA3Net(preset, prune=not with_head)
    return sum(p.numel() for p in net.parameters())


def estimate_flops(preset: str, views: int, height: int, width: int, *, with_head: bool = False,
                   ref_view_strategy: str = "middle") -> int:
    """FLOPs of one inference forward pass of one scene, counted as :class:`torch.utils.flop_counter.FlopCounterMode`
    counts them (2 per multiply-add of matmuls, convolutions and attention; elementwise work is free).

    Closed form for the backbone and camera decoder (its RoPE needs real positions, so it cannot run on the meta
    device); the DualDPT head, when ``with_head``, is counted on the meta device, where it allocates nothing.
    """
    cfg = get_config(preset)
    C, S = cfg.embed_dim, views
    hw = (height // PATCH_SIZE) * (width // PATCH_SIZE)
    N = 1 + hw  # tokens of one view
    hidden = int(C * cfg.mlp_ratio)
    ffn = 3 * C * ((int(hidden * 2 / 3) + 7) // 8 * 8) if cfg.ffn == "swiglu" else 2 * C * hidden
    linear = 2 * S * N * (4 * C * C + ffn)
    attention = [4 * (S * N) ** 2 * C if i in cfg.global_blocks else 4 * S * N * N * C for i in range(cfg.depth)]
    flops = 2 * S * hw * 3 * PATCH_SIZE**2 * C + cfg.depth * linear + sum(attention)
    flops += 2 * S * (2 * (2 * C) ** 2 + 2 * C * 9) + 18 * S  # camera decoder, then R^T t of each inverse pose
    if S >= MIN_VIEWS_FOR_REFERENCE and ref_view_strategy.startswith("saddle"):
        flops += 2 * S * S * C  # CLS-token similarities that choose the reference view
    if with_head:
        from torch.utils.flop_counter import FlopCounterMode

        with torch.device("meta"):
            head = DualDPT(2 * C, cfg.head_features, cfg.head_out_channels)
            tokens = [torch.empty(1, S, hw, 2 * C) for _ in cfg.out_layers]
        with FlopCounterMode(display=False) as counter:
            head(tokens, height, width)
        flops += counter.get_total_flops()
    return int(flops)


def estimate_peak_memory(preset: str, views: int, height: int, width: int, dtype: torch.dtype = torch.float32,
                         *, with_head: bool = False) -> int:
    """Rough peak bytes of one inference forward pass of one scene: weights plus the largest live activations plus
    :data:`twoxplat.runtime.FORWARD_OVERHEAD_BYTES` (not the process's runtime: add
    :data:`~twoxplat.runtime.RUNTIME_OVERHEAD_BYTES` for the process peak).

    Assumes a fused attention kernel (PyTorch's CPU flash kernel and CUDA flash / memory-efficient SDPA), so
    no ``[L, L]`` score matrix is materialised. ``dtype`` is the weight and activation dtype. Without
    ``with_head`` this is the pruned geometry expert (backbone + cam_dec) that ``poses`` runs. Activations
    (estimate minus weights) against the peak-RSS delta of the fp32 forward on the CPU [measured,
    ``benchmarks/poses.py --part learned``]: da3-small 4 views 224² 0.08 vs 0.07 GiB, 12 views 504x378 0.66 vs
    0.57; da3-base 4 views 224² 0.12 vs 0.14, 12 views 224² 0.33 vs 0.36, 12 views 504x378 1.20 vs 0.88: within
    a factor 1.4 either way (tested within 1.5 on a tiny and a medium size).
    """
    cfg = get_config(preset)
    item = torch.empty((), dtype=dtype).element_size()
    C, S = cfg.embed_dim, views
    hw = (height // PATCH_SIZE) * (width // PATCH_SIZE)
    T = S * (1 + hw)  # tokens of the scene
    ffn = 4 * ((int(4 * C * 2 / 3) + 7) // 8 * 8) if cfg.ffn == "swiglu" else 8 * C  # fc outputs alive at once
    block = T * max(12 * C, 2 * C + ffn)  # qkv, normed/rotated q and k, attention output; or the FFN
    kept = 2 * T * C + len(cfg.out_layers) * S * hw * 2 * C + 2 * T * 2 * C  # x, local_x, features, one cat
    images = 3 * S * 3 * height * width  # input, normalised copy, patch-embed input view
    act = images + kept + block
    if with_head:
        F_ = cfg.head_features
        fine = 64 * hw  # (8h x 8w) fusion grid
        act = images + kept + S * (height * width * (F_ + 3 * 32 + 2) + fine * (4 * F_ + 2 * 32 + 7))
    return parameter_count(preset, with_head) * item + int(1.25 * act * item) + FORWARD_OVERHEAD_BYTES
