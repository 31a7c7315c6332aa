"""What one MVP forward pass costs: parameters, FLOPs and peak memory, computed without running it."""

from __future__ import annotations

import torch

from twoxplat.experts.appearance.mvp.model import MVP, RAYMAP_CHANNELS, DPTHead, MVPConfig
from twoxplat.runtime import RUNTIME_OVERHEAD_BYTES


def count_parameters(config: MVPConfig) -> int:
    """Number of parameters of an MVP network (built on the meta device, so nothing is allocated)."""
    with torch.device("meta"):
        model = MVP(config)
    return sum(p.numel() for p in model.parameters())


def estimate_flops(config: MVPConfig, views: int, height: int, width: int) -> int:
    """FLOPs of one inference forward pass of one scene, counted as :class:`torch.utils.flop_counter.FlopCounterMode`
    counts them (2 per multiply-add of matmuls, convolutions and attention, PRoPE's 4x4 projections included).

    Closed form for the transformer (its PRoPE runs under autocast, which the meta device refuses); the DPT
    head, which does most of the work, is counted on the meta device, where it allocates nothing.
    """
    from torch.utils.flop_counter import FlopCounterMode

    c = config
    c.check_input(views, height, width)
    V, g, r, p = views, c.group_size, c.num_registers, c.patch_size
    grids = c.grids(height, width)
    cells = [gh * gw for gh, gw in grids]
    flops = 18 * V * (height * width + 1)  # rays (K^-1 and R per pixel), w2c (R^T t)
    flops += 2 * V * cells[0] * RAYMAP_CHANNELS * p * p * c.dims[0]  # tokenizer
    for stage, (d, depth, n) in enumerate(zip(c.dims, c.depths, cells)):
        L = r + n  # tokens of one view
        joint = (1, g, V)[stage]  # views that the odd blocks of this stage attend across
        for i in range(depth):
            flops += 2 * V * L * (4 + 2 * c.mlp_ratio) * d * d
            if stage and i % 2:
                # PRoPE: 4x4 projections of q, k, v and the output; the projection matrices of each camera
                flops += 4 * (V // joint) * (joint * L) ** 2 * d + 16 * V * L * d + 274 * V
            else:
                flops += 4 * V * L * L * d
        if stage < 2:  # merge into the next stage: depthwise 2x2 conv on the patches, linear on the registers
            flops += 8 * V * cells[stage + 1] * 2 * d + 2 * V * r * d * 2 * d
    with torch.device("meta"):
        head = DPTHead(c.dims, c.dpt_features)
        tokens = [torch.empty(1, n, d) for n, d in zip(cells, c.dims)]
    with FlopCounterMode(display=False) as counter:
        head(tokens, grids, (height, width))
    flops += V * counter.get_total_flops()
    flops += 2 * V * cells[0] * c.dpt_features * p * p * c.gaussians.channels  # Gaussian decoder
    return int(flops)


def estimate_peak_memory(
    config: MVPConfig, views: int, height: int, width: int, batch: int = 1, dtype_bytes: int = 4,
    dpt_chunk: int | None = None,
) -> int:
    """Rough peak memory in bytes of an inference forward pass (no autograd), float32 weights included.

    ``dtype_bytes`` is the activation size (2 under bf16 autocast). The model: the weights, the widest
    transformer stage (about 12 live token-sized tensors, the MLP hidden counting 4), about 10 live
    stage-1-grid feature maps of the DPT head per view of a chunk, about 100 floats per output pixel (ray map,
    raw channels, rays, decoded fields) and :data:`twoxplat.runtime.RUNTIME_OVERHEAD_BYTES`. Estimate vs peak RSS
    of the 2Xplat expert on the CPU [measured]: 2 views 1.35 vs 1.29 GiB at 112² and 1.61 vs 1.56 GiB at 224²; 4 views at 224²
    1.96 vs 1.70 GiB, and 1.61 vs 1.52 GiB with ``dpt_chunk=1``.
    """
    config.check_input(views, height, width)
    n = batch * views
    r = config.num_registers
    stage = max((gh * gw + r) * d for (gh, gw), d in zip(config.grids(height, width), config.dims))
    (h1, w1), _, _ = config.grids(height, width)
    head_views = min(dpt_chunk or n, n)
    activations = 12 * n * stage + 10 * head_views * h1 * w1 * config.dpt_features
    outputs = 100 * n * height * width
    return count_parameters(config) * 4 + (activations + outputs) * dtype_bytes + RUNTIME_OVERHEAD_BYTES
