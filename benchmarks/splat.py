"""Splat-stage benchmark: the classical appearance expert's time and held-out PSNR on fern, and the MVP forward pass.

Protocol (LLFF): the scene's ``split.json`` holds out every 8th image (fern: 3 of 20); the other 17 are the context
views. ``2xplat splat --expert classical`` runs at ``--resolution`` (long side; 256 px gives 256×192 on fern) with
each optimisation step count; the written .ply is rendered at the held-out ground-truth cameras at the same working size
(white background) and compared with the images (PSNR of :mod:`twoxplat.metrics.image`). Also reported: MVS, init
and optimisation seconds, Gaussian count, and the PSNR of the MVS start alone (0 steps).

    python benchmarks/splat.py --part classical                          # 0, 1000 (the default) and 3000 steps
    python benchmarks/splat.py --part classical --steps 0 500 --scene PATH   # any scene in the test-scene layout

Step counts make the PSNR reproducible; the seconds depend on the machine and on other processes on it, so the load
average before and after each run is stored with the results (a first run also compiles the CPU kernels).

MVP part (``--part mvp``): forward time and peak memory of the full-size 2Xplat appearance expert
(:data:`~twoxplat.experts.appearance.mvp.model.MVP_2XPLAT`, random weights built on the meta device and materialised) at
``--mvp-views`` views of 224×224 on the CPU, in fp32 and under bf16 autocast. Each (views, precision) runs in its own
subprocess, so its peak RSS (``ru_maxrss``) is that run's alone; a warm-up pass at 64² comes first and is not timed.
The floor is the network's FLOP count (``FlopCounterMode`` on one forward on fake tensors, so it costs nothing at
any view count; matmuls, convs and attention) divided by the rate of a 2048² matmul measured in the same run. The
memory estimate is :func:`~twoxplat.experts.appearance.mvp.cost.estimate_peak_memory`, plus the bf16 weight copy under autocast.
Default (``--part all``): both parts.

    python benchmarks/splat.py --part mvp --mvp-views 6 12        # add 24 when there is time (minutes in fp32)

Writes ``benchmarks/results/splat.json`` (each part updates its own key).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import twoxplat  # noqa: F401,I001  (first: sets OMP_WAIT_POLICY before torch loads OpenMP)
import numpy as np
import torch

from twoxplat import console
from twoxplat.cameras import look_at_c2w
from twoxplat.experts.appearance.mvp.model import MVP, MVP_2XPLAT, MVPConfig, RMSNorm
from twoxplat.experts.appearance.mvp.cost import count_parameters, estimate_peak_memory
from twoxplat.io.colmap import read_model
from twoxplat.io.ply import read_ply
from twoxplat.pipeline import splat
from twoxplat.runtime import peak_rss, reset_peak_rss

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "splat.json"
DEFAULT_SCENE = REPO.parent / "shared" / "data" / "fern"


def classical_run(scene: Path, steps: int, resolution: int, seed: int, workdir: Path) -> dict:
    """One classical splat of ``scene``'s train views with ``steps`` optimisation steps (0: the MVS start)."""
    split = json.loads((scene / "split.json").read_text())
    config = splat.SplatConfig(
        expert="classical", views=",".join(split["train"]), resolution=resolution, iterations=steps,
        optimise=steps > 0, seed=seed, overwrite=True,
    )
    out = workdir / f"steps{steps}.ply"
    load_before = os.getloadavg()[0]
    start = time.perf_counter()
    summary = splat.main(scene / "images", scene / "sparse" / "0", out, config)
    wall = time.perf_counter() - start
    test = read_model(scene / "sparse" / "0").cameras.select_names(split["test"])
    values = splat.heldout_psnr(read_ply(out), scene / "images", test, resolution)
    seconds = summary["seconds"]
    return {
        "scene": scene.name, "steps": steps, "resolution": summary["resolution"],
        "psnr_mean": float(np.mean(values)), "psnr_per_view": dict(zip(split["test"], values)),
        "gaussians": summary["gaussians"], "initial_gaussians": summary["stats"]["initial_gaussians"],
        "mvs_s": seconds["mvs"], "init_s": seconds["init"], "optimise_s": seconds.get("optimise", 0.0),
        "total_s": wall, "matched_fraction": summary["stats"]["matched_fraction"],
        "load_before": load_before, "load_after": os.getloadavg()[0],
    }


# ------------------------------------------------------------------------------------------------------ MVP
PRECISIONS = {"fp32": None, "bf16": torch.bfloat16}


def random_mvp(config: MVPConfig = MVP_2XPLAT, device: str = "cpu") -> MVP:
    """An MVP network with random weights: built on the meta device (no init cost), then materialised on
    ``device`` and initialised module by module; the PRoPE tables (non-persistent buffers) are rebuilt."""
    with torch.device("meta"):
        model = MVP(config)
    model = model.to_empty(device=device)
    torch.manual_seed(0)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, RMSNorm):
                module.weight.fill_(1.0)
            elif hasattr(module, "reset_parameters"):
                module.reset_parameters()
        torch.nn.init.normal_(model.register_token_init, std=0.02)
    model.set_resolution(*config.image_size)
    return model.eval()


def ring_inputs(views: int, size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``images [1, V, 3, S, S]``, ``c2w [1, V, 4, 4]`` (cameras on a 120° arc looking at the origin, inside the
    normalised [-1, 1]³) and ``fxfycxcy [1, V, 4]`` (60° field of view)."""
    g = torch.Generator().manual_seed(views)
    angles = torch.linspace(-math.pi / 3, math.pi / 3, views, dtype=torch.float64)
    eyes = torch.stack([torch.sin(angles), torch.zeros_like(angles), -torch.cos(angles)], dim=-1)
    c2w = torch.stack([look_at_c2w(e, torch.zeros(3, dtype=torch.float64),
                                   torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)) for e in eyes])
    f = size / (2 * math.tan(math.radians(30)))
    fxfycxcy = torch.tensor([f, f, size / 2, size / 2]).expand(views, 4)
    images = torch.rand(1, views, 3, size, size, generator=g)
    return images, c2w[None].float(), fxfycxcy[None].float()


def mvp_forward_time(views: int, precision: str = "fp32", size: int = 224, config: MVPConfig = MVP_2XPLAT) -> dict:
    """Seconds and peak RSS of one MVP forward pass of ``views`` random ``size``² views on the CPU.

    Meant to run alone in a process (see :func:`mvp_worker`): ``peak_rss_bytes`` is the process's peak, weights
    included. A 64² warm-up pass (one-time kernel setup) comes first and is not timed.
    """
    model = random_mvp(config)
    rss_model = peak_rss()
    dtype = PRECISIONS[precision]
    with torch.no_grad():
        model(*ring_inputs(config.group_size, 64), autocast_dtype=dtype)
        inputs = ring_inputs(views, size)
        reset_peak_rss()  # import-time transients (e.g. kernel compilation) are not the forward's
        load_before = os.getloadavg()[0]
        start = time.perf_counter()
        out = model(*inputs, autocast_dtype=dtype)
        seconds = time.perf_counter() - start
    return {
        "views": views, "size": size, "precision": precision, "seconds": seconds,
        "peak_rss_bytes": peak_rss(), "rss_after_build_bytes": rss_model,
        "estimate_bytes": estimate_peak_memory(config, views, size, size, dtype_bytes=2 if dtype else 4)
        + (rss_weights_bf16(config) if dtype else 0),
        "finite": bool(torch.isfinite(out.raw).all()), "load_before": load_before, "load_after": os.getloadavg()[0],
    }


def rss_weights_bf16(config: MVPConfig) -> int:
    """The bf16 copy of the weights that autocast caches (counted by the splat stage's memory guard too)."""
    return count_parameters(config) * 2


def mvp_worker(views: int, precision: str, size: int, preset: str = "2xplat") -> dict:
    """:func:`mvp_forward_time` in a fresh Python process, so that its peak RSS is its own; ``preset`` names one of
    :data:`twoxplat.experts.appearance.mvp.model.MVP_PRESETS`."""
    code = ("import json, sys; sys.path.insert(0, sys.argv[1]); import splat; "
            "from twoxplat.experts.appearance.mvp.model import MVP_PRESETS; "
            "print(json.dumps(splat.mvp_forward_time(int(sys.argv[2]), sys.argv[3], int(sys.argv[4]), "
            "MVP_PRESETS[sys.argv[5]])))")
    done = subprocess.run([sys.executable, "-c", code, str(Path(__file__).parent), str(views), precision, str(size),
                           preset], capture_output=True, text=True, check=False)
    if done.returncode:
        raise RuntimeError(f"MVP worker ({views} views, {precision}) failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _sdpa_flops(query_shape, key_shape, value_shape, *_args, out_shape=None, **_kwargs) -> int:
    """FLOPs of the CPU fused attention kernel (not in torch's table): ``q·kᵀ`` and ``softmax·v``."""
    b, h, lq, d = query_shape
    return 4 * b * h * lq * key_shape[-2] * d


def mvp_flops(views: int, size: int = 224, config: MVPConfig = MVP_2XPLAT) -> dict:
    """FLOPs of one MVP forward pass (``FlopCounterMode`` on fake CPU tensors, so nothing is computed), total and
    per top-level module. Counted: matmuls, convolutions and attention (the CPU SDPA kernel via
    :func:`_sdpa_flops`). The shared PRoPE modules ``attention2/3`` run inside the stage-2/3 blocks, so their
    entries in ``per_module`` are also part of ``stage2/3``."""
    from torch._subclasses.fake_tensor import FakeTensorMode
    from torch.utils.flop_counter import FlopCounterMode

    sdpa = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu
    with FakeTensorMode(), torch.no_grad():
        model = MVP(config).eval()
        inputs = ring_inputs(views, size)
        with FlopCounterMode(display=False, custom_mapping={sdpa: _sdpa_flops}) as counter:
            model(*inputs)
    per_module: dict[str, int] = {}  # the shallowest counted modules under each top-level name (e.g. stage1.0)
    depth: dict[str, int] = {}
    for name, ops in counter.get_flop_counts().items():
        parts = name.split(".")
        if len(parts) < 2:
            continue
        top = parts[1]
        if len(parts) < depth.get(top, 99):
            depth[top], per_module[top] = len(parts), 0
        if len(parts) == depth[top]:
            per_module[top] += sum(ops.values())
    return {"views": views, "size": size, "flops": counter.get_total_flops(), "per_module": per_module}


def matmul_rate(dtype: torch.dtype, n: int = 2048, repeats: int = 5) -> float:
    """Best-of-``repeats`` GFLOP/s of an ``n × n`` matmul in ``dtype`` on the CPU."""
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * n**3 / best / 1e9


def mvp_part(view_counts: list[int], precisions: list[str], size: int) -> dict:
    """The MVP rows: measured matmul rates, the FLOP floor per view count, and the timed forward passes."""
    rates = {"fp32": matmul_rate(torch.float32), "bf16": matmul_rate(torch.bfloat16)}
    print(f"matmul 2048²: fp32 {rates['fp32']:.0f} GFLOP/s, bf16 {rates['bf16']:.0f} GFLOP/s", flush=True)
    rows = []
    for views in view_counts:
        flops = mvp_flops(views, size)
        for precision in precisions:
            r = mvp_worker(views, precision, size)
            r.update(flops=flops["flops"], floor_s=flops["flops"] / (rates[precision] * 1e9),
                     flops_per_module=flops["per_module"])
            rows.append(r)
            print(f"mvp {views:>2} views {precision}: {r['seconds']:.1f} s (floor {r['floor_s']:.1f} s), peak RSS "
                  f"{r['peak_rss_bytes'] / 2**30:.2f} GiB (estimate {r['estimate_bytes'] / 2**30:.2f}), load "
                  f"{r['load_before']:.1f}->{r['load_after']:.1f}", flush=True)
            rates[f"{precision}_after_{views}"] = matmul_rate(PRECISIONS[precision] or torch.float32, repeats=3)
    print(f"{'views':>5}{'prec':>6}{'time s':>9}{'floor s':>9}{'TFLOP':>8}{'GFLOP/s':>9}{'peak GiB':>10}"
          f"{'est GiB':>9}{'load':>6}")
    for r in rows:
        print(f"{r['views']:>5}{r['precision']:>6}{r['seconds']:>9.1f}{r['floor_s']:>9.1f}{r['flops'] / 1e12:>8.2f}"
              f"{r['flops'] / r['seconds'] / 1e9:>9.0f}{r['peak_rss_bytes'] / 2**30:>10.2f}"
              f"{r['estimate_bytes'] / 2**30:>9.2f}{r['load_before']:>6.1f}")
    for views in view_counts:
        times = {r["precision"]: r["seconds"] for r in rows if r["views"] == views}
        if len(times) == 2:
            print(f"{views} views: {min(times, key=times.get)} is faster ({times['fp32'] / times['bf16']:.2f}x fp32/bf16)")
    return {"matmul_gflops": rates, "forward": rows}


def classical_part(scene: Path, step_counts: list[int], resolution: int, seed: int) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for steps in step_counts:
            rows.append(classical_run(scene, steps, resolution, seed, Path(tmp)))
            r = rows[-1]
            print(f"{steps:>5} steps: PSNR {r['psnr_mean']:.2f} dB ("
                  f"{r['gaussians']} Gaussians, MVS {r['mvs_s']:.1f} s, total {r['total_s']:.1f} s, "
                  f"load {r['load_before']:.1f}->{r['load_after']:.1f})", flush=True)
    header = f"{'scene':<8}{'steps':>7}{'PSNR dB':>9}{'Gaussians':>11}{'MVS s':>7}{'init s':>8}" \
             f"{'opt s':>7}{'total s':>9}{'load':>6}"
    print(header)
    for r in rows:
        print(f"{r['scene']:<8}{r['steps']:>7}{r['psnr_mean']:>9.2f}{r['gaussians']:>11}"
              f"{r['mvs_s']:>7.1f}{r['init_s']:>8.1f}{r['optimise_s']:>7.1f}{r['total_s']:>9.1f}"
              f"{r['load_before']:>6.1f}")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--part", choices=("classical", "mvp", "all"), default="all")
    parser.add_argument("--scene", type=Path, default=DEFAULT_SCENE)
    parser.add_argument("--steps", type=int, nargs="+", default=[0, 1000, 3000])
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--mvp-views", type=int, nargs="+", default=[6, 12, 24])
    parser.add_argument("--mvp-precisions", nargs="+", choices=tuple(PRECISIONS), default=list(PRECISIONS))
    parser.add_argument("--mvp-size", type=int, default=224)
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.part != "mvp" and not (args.scene / "split.json").is_file():
        raise SystemExit(f"{args.scene}: not a test scene (needs images/, sparse/0 and split.json)")
    console.set_quiet(True)
    results = json.loads(args.output.read_text()) if args.output.is_file() else {}
    results["info"] = {
        "python": platform.python_version(), "torch": torch.__version__, "cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(), "machine": platform.machine(), "load_start": os.getloadavg(),
    }
    if args.part in ("classical", "all"):
        results["classical"] = classical_part(args.scene, args.steps, args.resolution, args.seed)
    if args.part in ("mvp", "all"):
        results["mvp"] = mvp_part(args.mvp_views, args.mvp_precisions, args.mvp_size)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(results, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
