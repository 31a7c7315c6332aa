"""Splat-stage benchmark: the classical appearance expert's time and held-out PSNR on fern.

Protocol (LLFF): the scene's ``split.json`` holds out every 8th image (fern: 3 of 20); the other 17 are the context
views. ``2xplat splat --expert classical`` runs at ``--resolution`` (long side; 256 px gives 256×192 on fern) with
each optimisation budget; the written .ply is rendered at the held-out ground-truth cameras at the same working size
(white background) and compared with the images (PSNR of :mod:`twoxplat.metrics.image`). Also reported: MVS, init
and optimisation seconds, optimisation steps, Gaussian count, and the PSNR of the MVS start alone (budget 0).

    python benchmarks/splat.py                               # budgets 60 and 180 s on ../shared/data/fern
    python benchmarks/splat.py --budgets 0 60 --scene PATH    # any scene in the test-scene layout

Budgets are wall seconds of the optimisation only (the clock starts after the first step, which may compile the
CPU kernels); MVS and init come on top and are listed. Other processes on the machine slow the optimisation down
(fewer steps in the same budget), so the load average before and after each run is stored with the results.
Writes ``benchmarks/results/splat.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from twoxplat import console
from twoxplat.errors import NotAvailableError
from twoxplat.io.colmap import read_model
from twoxplat.io.ply import read_ply
from twoxplat.pipeline import splat

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "splat.json"
DEFAULT_SCENE = REPO.parent / "shared" / "data" / "fern"


def classical_run(scene: Path, budget_s: float, resolution: int, seed: int, workdir: Path) -> dict:
    """One classical splat of ``scene``'s train views with ``budget_s`` (0: the MVS start, no optimisation)."""
    split = json.loads((scene / "split.json").read_text())
    config = splat.SplatConfig(
        expert="classical", views=",".join(split["train"]), resolution=resolution, budget_s=budget_s,
        optimise=budget_s > 0, seed=seed, overwrite=True,
    )
    out = workdir / f"budget{budget_s:g}.ply"
    load_before = os.getloadavg()[0]
    start = time.perf_counter()
    summary = splat.main(scene / "images", scene / "sparse" / "0", out, config)
    wall = time.perf_counter() - start
    test = read_model(scene / "sparse" / "0").cameras.select_names(split["test"])
    values = splat.heldout_psnr(read_ply(out), scene / "images", test, resolution)
    seconds = summary["seconds"]
    return {
        "scene": scene.name, "budget_s": budget_s, "resolution": summary["resolution"],
        "psnr_mean": float(np.mean(values)), "psnr_per_view": dict(zip(split["test"], values)),
        "gaussians": summary["gaussians"], "initial_gaussians": summary["stats"]["initial_gaussians"],
        "steps": summary["stats"].get("optimise", {}).get("iterations", 0),
        "mvs_s": seconds["mvs"], "init_s": seconds["init"], "optimise_s": seconds.get("optimise", 0.0),
        "total_s": wall, "matched_fraction": summary["stats"]["matched_fraction"],
        "load_before": load_before, "load_after": os.getloadavg()[0],
    }


def mvp_forward_time(*_args, **_kwargs) -> dict:
    """Forward time of the MVP appearance expert. Added when the MVP network is wired into ``2xplat splat``."""
    raise NotAvailableError("the MVP forward-time benchmark needs the MVP expert in `2xplat splat` (not wired yet)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", type=Path, default=DEFAULT_SCENE)
    parser.add_argument("--budgets", type=float, nargs="+", default=[60.0, 180.0])
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args()
    if not (args.scene / "split.json").is_file():
        raise SystemExit(f"{args.scene}: not a test scene (needs images/, sparse/0 and split.json)")
    console.set_quiet(True)
    info = {
        "python": platform.python_version(), "torch": torch.__version__, "cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(), "machine": platform.machine(),
    }
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for budget in args.budgets:
            rows.append(classical_run(args.scene, budget, args.resolution, args.seed, Path(tmp)))
            r = rows[-1]
            print(f"budget {budget:>5g} s: PSNR {r['psnr_mean']:.2f} dB ({r['steps']} steps, "
                  f"{r['gaussians']} Gaussians, MVS {r['mvs_s']:.1f} s, total {r['total_s']:.1f} s, "
                  f"load {r['load_before']:.1f}->{r['load_after']:.1f})", flush=True)
    header = f"{'scene':<8}{'budget s':>9}{'PSNR dB':>9}{'steps':>7}{'Gaussians':>11}{'MVS s':>7}{'init s':>8}" \
             f"{'opt s':>7}{'total s':>9}{'load':>6}"
    print(header)
    for r in rows:
        print(f"{r['scene']:<8}{r['budget_s']:>9g}{r['psnr_mean']:>9.2f}{r['steps']:>7}{r['gaussians']:>11}"
              f"{r['mvs_s']:>7.1f}{r['init_s']:>8.1f}{r['optimise_s']:>7.1f}{r['total_s']:>9.1f}"
              f"{r['load_before']:>6.1f}")
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps({"info": info, "classical": rows}, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
