"""Rasteriser benchmark: CPU backend vs the dense oracle (REFERENCE.md §8.2 setting).

50k random Gaussians at 224×224, RGB + expected depth (4 channels), SH degree 1 (the 2Xplat colour degree), 1 and 8
views, forward and forward+backward (loss on colours and alphas), medians (and the best run) over repeats; 200k
Gaussians on the CPU backend; a stage breakdown of one CPU iteration; peak RSS. Prints a table and writes
``benchmarks/results/raster.json``.

    python benchmarks/raster.py                      # full run (the oracle takes several minutes)
    python benchmarks/raster.py --quick              # fewer repeats, no 8-view oracle
    python benchmarks/raster.py --threads 1 --no-reference --output benchmarks/results/raster_1thread.json

Wall times depend heavily on other load on the machine, so CPU time (summed over threads) is reported as well, and
the load average before and after the run is stored in the JSON. The 8-view oracle is timed forward only.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import time
from pathlib import Path

import numba
import twoxplat  # noqa: F401,I001  (first: sets OMP_WAIT_POLICY before torch loads OpenMP)
import torch

from twoxplat.render import rasterization
from twoxplat.render.backends.cpu import project_gaussians_cpu, rasterize_to_pixels, sh_colors_cpu
from twoxplat.render.backends.cpu.bins import bin_tiles
from twoxplat.render.projection import compute_radii, project_gaussians

RESULTS = Path(__file__).resolve().parent / "results" / "raster.json"
SIZE = 224


def make_scene(n: int, views: int, seed: int = 0) -> dict:
    """Random Gaussians in a box 2-6 units in front of a small arc of cameras (about 0.6 px-10 px footprints)."""
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 3, generator=g) * torch.tensor([3.0, 3.0, 4.0]) + torch.tensor([-1.5, -1.5, 2.0])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(torch.rand(n, 3, generator=g) * 2.0 - 5.0)
    opacities = torch.sigmoid(torch.randn(n, generator=g))
    sh = torch.randn(n, 4, 3, generator=g) * 0.3
    viewmats = torch.eye(4).repeat(views, 1, 1)
    for v in range(views):
        a = 0.05 * (v - (views - 1) / 2)
        c, s = torch.cos(torch.tensor(a)), torch.sin(torch.tensor(a))
        viewmats[v, :3, :3] = torch.tensor([[c, 0, -s], [0, 1, 0], [s, 0, c]])
        viewmats[v, 0, 3] = 0.1 * v
    f = 0.9 * SIZE
    Ks = torch.tensor([[f, 0, SIZE / 2], [0, f, SIZE / 2], [0, 0, 1.0]]).repeat(views, 1, 1)
    return dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=sh, viewmats=viewmats, Ks=Ks,
                backgrounds=torch.ones(views, 3))


def run(scene: dict, backend: str, backward: bool) -> tuple[float, float]:
    """(wall seconds, process CPU seconds summed over threads) of one render (+ backward)."""
    inputs = {k: v.clone().requires_grad_(backward) for k, v in scene.items()}
    start, cpu_start = time.perf_counter(), time.process_time()
    with torch.set_grad_enabled(backward):
        colors, alphas, _ = rasterization(
            inputs["means"], inputs["quats"], inputs["scales"], inputs["opacities"], inputs["colors"],
            inputs["viewmats"], inputs["Ks"], SIZE, SIZE, sh_degree=1, backgrounds=inputs["backgrounds"],
            render_mode="RGB+ED", backend=backend,
        )
        if backward:
            (colors.square().mean() + alphas.mean()).backward()
    return time.perf_counter() - start, time.process_time() - cpu_start


def median_time(scene: dict, backend: str, backward: bool, repeats: int,
                warmup: bool = True) -> tuple[float, float, float]:
    """Median wall, median CPU and best (minimum) wall seconds over ``repeats`` runs (after one warm-up run if
    ``warmup``)."""
    if warmup:
        run(scene, backend, backward)  # numba cache load, allocator
    times = [run(scene, backend, backward) for _ in range(repeats)]
    return (statistics.median(t[0] for t in times), statistics.median(t[1] for t in times),
            min(t[0] for t in times))


def breakdown(scene: dict, repeats: int) -> dict:
    """Median wall seconds of each stage of one CPU forward+backward (projection, SH, binning, kernels)."""
    stages: dict[str, list[float]] = {}

    def tick(name: str, t0: float) -> float:
        t1 = time.perf_counter()
        stages.setdefault(name, []).append(t1 - t0)
        return t1

    for _ in range(repeats + 1):
        x = {k: v.clone().requires_grad_() for k, v in scene.items()}
        C = x["viewmats"].shape[0]
        t = time.perf_counter()
        opac = x["opacities"].expand(C, -1)
        proj = project_gaussians_cpu(x["means"], x["quats"], x["scales"], x["viewmats"], x["Ks"], SIZE, SIZE,
                                     opacities=opac)
        rgb = sh_colors_cpu(x["colors"], x["means"], x["viewmats"], 1)
        feats = torch.cat([rgb, proj.depths[..., None]], dim=-1)
        t = tick("projection+SH forward", t)
        colors, alphas = rasterize_to_pixels(proj.means2d, proj.conics, opac, feats, proj.radii, proj.depths, SIZE,
                                             SIZE)
        t = tick("binning+raster forward (numba)", t)
        loss = colors.square().mean() + alphas.mean()
        grads = torch.autograd.grad(loss, [proj.means2d, proj.conics, feats], retain_graph=True)
        t = tick("raster backward (numba)", t)
        torch.autograd.backward([proj.means2d, proj.conics, feats], grads)
        tick("projection+SH backward", t)
    return {k: statistics.median(v[1:]) for k, v in stages.items()}


def scene_stats(scene: dict) -> dict:
    with torch.no_grad():
        s = {k: v[:1] if k in ("viewmats", "Ks", "backgrounds") else v for k, v in scene.items()}
        proj = project_gaussians(s["means"], s["quats"], s["scales"], s["viewmats"], s["Ks"], SIZE, SIZE)
        radii = compute_radii(proj, s["opacities"][None], SIZE, SIZE)
        # intersection counts do not depend on the depth order
        _, offsets, _ = bin_tiles(proj.means2d.float().numpy(), proj.conics.float().numpy(),
                                  s["opacities"][None].float().numpy(), radii.numpy(), SIZE, SIZE)
    return {"visible": int((radii > 0).all(-1).sum()), "tile_intersections": int(offsets[-1])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer repeats, skip the 8-view oracle")
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--threads", type=int, default=None, help="numba and torch threads (default: all cores)")
    parser.add_argument("--no-reference", action="store_true", help="skip the (slow) dense oracle")
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args()
    repeats = 3 if args.quick else args.repeats
    if args.threads:
        numba.set_num_threads(args.threads)
        torch.set_num_threads(args.threads)

    rows = []
    info = {
        "cpu": platform.processor() or platform.machine(), "numba_threads": numba.get_num_threads(),
        "torch_threads": torch.get_num_threads(), "torch": torch.__version__, "numba": numba.__version__,
        "load_avg_start": os.getloadavg(), "image": [SIZE, SIZE], "channels": "RGB+ED (4)", "sh_degree": 1,
    }
    scene50 = make_scene(50_000, 8)
    info["scene_50k_view0"] = scene_stats(scene50)
    one = {k: v[:1] if k in ("viewmats", "Ks", "backgrounds") else v for k, v in scene50.items()}

    def add(name: str, scene: dict, backend: str, views: int, reps: int, backward: bool = True) -> None:
        warm = backend == "cpu"  # the oracle has nothing to warm up and takes minutes per run
        fwd, fwd_cpu, _ = median_time(scene, backend, False, reps, warm)
        fb, fb_cpu, fb_best = median_time(scene, backend, True, reps, warm) if backward else (None, None, None)
        rows.append({"case": name, "backend": backend, "views": views, "repeats": reps, "forward_s": fwd,
                     "forward_backward_s": fb, "fb_per_view_ms": None if fb is None else 1e3 * fb / views,
                     "forward_backward_best_s": fb_best, "forward_cpu_s": fwd_cpu, "forward_backward_cpu_s": fb_cpu})
        fb_text = "skipped" if fb is None else (
            f"{1e3 * fb:9.1f} ms ({1e3 * fb / views:8.1f} ms/view; best {1e3 * fb_best / views:6.1f}), "
            f"CPU time {1e3 * fb_cpu:9.1f} ms")
        print(f"{name:>5} {backend:>9} views={views}  fwd {1e3 * fwd:9.1f} ms (CPU time {1e3 * fwd_cpu:9.1f} ms)  "
              f"fwd+bwd {fb_text}", flush=True)

    add("50k", one, "cpu", 1, repeats)
    add("50k", scene50, "cpu", 8, repeats)
    scene200 = make_scene(200_000, 1, seed=1)
    add("200k", scene200, "cpu", 1, repeats)
    info["breakdown_50k_1view_s"] = breakdown(one, repeats)
    info["peak_rss_mb_cpu_backend"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if not args.no_reference:
        add("50k", one, "reference", 1, 1)
        if not args.quick:  # forward only: fwd+bwd of the oracle takes ~2 min per view on this machine
            add("50k", scene50, "reference", 8, 1, backward=False)
    info["peak_rss_mb_with_reference"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    info["load_avg_end"] = os.getloadavg()

    speedup = {}
    for views in (1, 8):
        c = [r for r in rows if r["case"] == "50k" and r["views"] == views and r["backend"] == "cpu"]
        o = [r for r in rows if r["case"] == "50k" and r["views"] == views and r["backend"] == "reference"]
        if c and o:
            if o[0]["forward_backward_s"] is not None:
                speedup[f"{views}_view_fwd_bwd"] = o[0]["forward_backward_s"] / c[0]["forward_backward_s"]
            speedup[f"{views}_view_fwd"] = o[0]["forward_s"] / c[0]["forward_s"]
    info["speedup_vs_reference"] = speedup
    print("breakdown (50k, 1 view, median s):")
    for k, v in info["breakdown_50k_1view_s"].items():
        print(f"  {k:<34} {1e3 * v:7.1f} ms")
    print(f"speed-up vs oracle: {speedup}")
    print(f"peak RSS: {info['peak_rss_mb_cpu_backend']:.0f} MB (CPU backend runs), "
          f"{info['peak_rss_mb_with_reference']:.0f} MB (after oracle); load {info['load_avg_start']} -> "
          f"{info['load_avg_end']}")
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps({"info": info, "rows": rows}, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
