"""Wall time per stage and held-out PSNR of `2xplat run` with the offline (classical) experts.

Runs the whole chain (SfM poses -> classical splat on the non-held-out views -> renders -> held-out scores, every
8th image held out) on real scenes from ``../shared/data`` and prints a table; results go to
``benchmarks/results/run.json``.

    python benchmarks/run.py [--scenes fern lego] [--iterations N] [--budget-s S] [--data ../shared/data]

The splat runs the classical expert's fixed step schedule unless ``--iterations`` sets another; ``--budget-s`` is an
optional wall-clock cap (results then depend on the machine's speed and load).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from twoxplat.pipeline import run

REPO = Path(__file__).resolve().parents[1]


def bench_scene(images: Path, iterations: int | None, budget_s: float | None, seed: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        summary = run.main(images, Path(tmp) / "ws", run.RunConfig(holdout=8, iterations=iterations,
                                                                      budget_s=budget_s, seed=seed))
        summary["total_s"] = time.perf_counter() - start
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", default=["fern", "lego"])
    parser.add_argument("--iterations", type=int, default=None, help="classical splat steps (default: its schedule)")
    parser.add_argument("--budget-s", type=float, default=None, help="optional cap of the splat optimisation, s")
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=REPO / "benchmarks" / "results" / "run.json")
    args = parser.parse_args()

    rows = []
    for scene in args.scenes:
        summary = bench_scene(args.data / scene / "images", args.iterations, args.budget_s, args.seed)
        stages = {s["stage"]: float(s["seconds"]) for s in summary["stages"] if s["status"] == "computed"}
        rows.append({
            "scene": scene, "images": summary["images"], "registered": summary["registered"],
            "held_out_scored": len(summary["held_out"]), "stages_s": stages, "total_s": summary["total_s"],
            "held_out": summary.get("metrics"),
        })

    schedule = f"{args.iterations} steps" if args.iterations is not None else "default schedule"
    cap = f", capped at {args.budget_s:g} s" if args.budget_s else ""
    table = Table(title=f"2xplat run, classical experts, splat {schedule}{cap}")
    for column in ("scene", "registered", "held-out", "poses s", "splat s", "render s", "eval s", "total s", "PSNR",
                   "SSIM"):
        table.add_column(column)
    for r in rows:
        m = r["held_out"] or {}
        table.add_row(
            r["scene"], f"{r['registered']}/{r['images']}", str(r["held_out_scored"]),
            *(f"{r['stages_s'].get(s, float('nan')):.1f}" for s in ("poses", "splat", "render", "eval")),
            f"{r['total_s']:.1f}", f"{m.get('psnr', float('nan')):.2f}", f"{m.get('ssim', float('nan')):.3f}",
        )
    Console().print(table)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    record = {"iterations": args.iterations, "budget_s": args.budget_s, "seed": args.seed, "load_avg": os.getloadavg(), "rows": rows}
    args.output.write_text(json.dumps(record, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
