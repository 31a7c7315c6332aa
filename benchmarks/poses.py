"""Poses benchmark: ``2xplat poses`` against the same pycolmap calls made bare, and pose accuracy vs the GT.

SfM part (:func:`bench_sfm`): fox (288×512) with 12 and 24 evenly spaced images. For each size, alternating
repeats of

* ``bare``: the pycolmap calls our backend makes (SIFT on CPU with a shared SIMPLE_PINHOLE camera, exhaustive
  matching with seeded verification, seeded incremental mapping, binary write of the largest model), nothing else;
* ``ours``: :func:`twoxplat.pipeline.poses.main` in-process (listing and checking the images, the same SfM,
  re-anchoring, atomic write, sidecar);
* ``cli``: the ``2xplat poses`` command in a fresh process (adds interpreter start-up and imports);

then the AUC@5/10/20 of our model against the GT (both protocols of ``2xplat eval``). Every run records wall
and CPU seconds (all threads; children for the CLI). The overhead is ``ours / bare - 1`` on the medians, on wall
time and on CPU time (the latter barely moves when other jobs share the cores), plus the time our stage spends
outside the three pycolmap calls (``ours_outside_sfm_s``: listing, header checks, re-anchoring, writing).

Learned part (:func:`bench_learned`): the forward pass ``2xplat poses --expert da3`` runs for the 2Xplat geometry
expert (pruned DA3: backbone + camera decoder, fp32, reference view ``middle``, ``torch.inference_mode``) on
V random 224×224 images, for da3-small and da3-large at 4, 12 and 24 views, with random weights: the network is
built on the ``meta`` device (no init cost) and materialised on the CPU with seeded random values. Each row runs
in a fresh process, so one row's allocator caches do not hide the next row's memory. Per row: build time, the
first (cold) forward, the median of ``--learned-repeats`` further (warm) forwards (wall and process CPU seconds,
all threads; CPU time moves less than wall time when other jobs share the cores), and the peak memory of the
forward passes measured as the **peak-RSS delta**: ``/proc/self/status`` VmHWM after the passes minus VmRSS just
before them, the high-water mark reset through ``/proc/self/clear_refs`` (falls back to ``ru_maxrss`` where that
is not writable); the weights are resident before, so this is activations plus temporaries. Next to it: the
stage's own estimate (:func:`twoxplat.experts.geometry.da3.cost.estimate_peak_memory` without the weights), which is what the
memory guard of ``2xplat poses`` compares with the available memory.

    python benchmarks/poses.py                 # both parts: SfM 12 and 24 images, 3 repeats; learned as above
    python benchmarks/poses.py --views 12 --repeats 1
    python benchmarks/poses.py --part learned --presets da3-small --learned-views 4 12
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import resource
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pycolmap

from twoxplat import console
from twoxplat.io.images import list_images
from twoxplat.pipeline.evaluate import evaluate_poses
from twoxplat.pipeline.poses import PosesConfig, main as poses_main, select_views

LEARNED_SIZE = 224  # the 2Xplat geometry expert's square input

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "poses.json"
DEFAULT_DATA = REPO.parent / "shared" / "data"


def bare_sfm(image_dir: Path, names: list[str], out_dir: Path, seed: int = 0) -> pycolmap.Reconstruction:
    """The SfM of ``2xplat poses --expert sfm`` (default options) as plain pycolmap calls."""
    threads = 1  # as `2xplat poses` by default: one thread keeps a seed reproducible
    out_dir.mkdir(parents=True)
    database = out_dir / "database.db"
    pycolmap.set_random_seed(seed)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    pycolmap.extract_features(
        database, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=pycolmap.ImageReaderOptions(camera_model="SIMPLE_PINHOLE"),
        extraction_options=extraction, device=pycolmap.Device.cpu,
    )
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    pycolmap.match_exhaustive(database, matching_options=matching, verification_options=verification,
                              device=pycolmap.Device.cpu)
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.random_seed = seed
    mapping.num_threads = threads
    mapping.min_model_size = 2
    models = pycolmap.incremental_mapping(database, image_dir, out_dir / "models", options=mapping)
    largest = max(models.values(), key=lambda m: m.num_reg_images())
    (out_dir / "sparse").mkdir()
    largest.write_binary(str(out_dir / "sparse"))
    return largest


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _timed(fn) -> tuple[float, float]:
    """``(wall s, CPU s)`` of ``fn()``: CPU of this process (all threads) plus of finished child processes."""
    wall, cpu, children = time.perf_counter(), time.process_time(), _children_cpu()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu + _children_cpu() - children


def bench_sfm(data: Path, views: list[int], repeats: int) -> list[dict]:
    """Bare pycolmap vs our stage vs our CLI on fox, plus AUCs vs the GT (one row per image count)."""
    image_dir = data / "fox" / "images"
    reference = data / "fox" / "sparse" / "0"
    rows = []
    pycolmap.logging.minloglevel = 2
    for n in views:
        names = select_views(list_images(image_dir), n)
        times: dict[str, list[tuple[float, float]]] = {"bare": [], "ours": [], "cli": []}
        outside: list[float] = []
        with tempfile.TemporaryDirectory(prefix="2xplat-bench-") as tmp:
            tmp = Path(tmp)
            for r in range(repeats):
                # Alternate the order so that neither side always runs on a warmer machine.
                order = ("bare", "ours", "cli") if r % 2 == 0 else ("cli", "ours", "bare")
                for kind in order:
                    out = tmp / f"{kind}{r}"
                    if kind == "bare":
                        times[kind].append(_timed(lambda: bare_sfm(image_dir, names, out)))
                    elif kind == "ours":
                        config = PosesConfig(expert="sfm", max_views=n, backend_log="error")
                        times[kind].append(_timed(lambda: poses_main(image_dir, out, config)))
                        stage = json.loads((out / "2xplat.json").read_text())["poses"]["timings"]
                        outside.append(stage["total"] - stage["extract"] - stage["match"] - stage["map"])
                    else:
                        cmd = [sys.executable, "-m", "twoxplat.cli.main", "poses", str(image_dir), "-o", str(out),
                               "--expert", "sfm", "--max-views", str(n), "--quiet"]
                        times[kind].append(_timed(lambda: subprocess.run(cmd, check=True, cwd=REPO)))
            summary = json.loads((tmp / "ours0" / "2xplat.json").read_text())["poses"]
            metrics = evaluate_poses(tmp / "ours0", reference)
        wall = {k: statistics.median(t[0] for t in v) for k, v in times.items()}
        cpu = {k: statistics.median(t[1] for t in v) for k, v in times.items()}
        v1, v2 = metrics["auc_v1_yonosplat"], metrics["auc_v2_vggt"]
        rows.append({
            "scene": "fox", "views": n, "repeats": repeats,
            "runs_wall_cpu_s": {k: [list(t) for t in v] for k, v in times.items()},
            "median_wall_s": wall, "median_cpu_s": cpu,
            "overhead_pct_wall": 100 * (wall["ours"] / wall["bare"] - 1),
            "overhead_pct_cpu": 100 * (cpu["ours"] / cpu["bare"] - 1),
            "cli_overhead_pct_wall": 100 * (wall["cli"] / wall["bare"] - 1),
            "cli_overhead_pct_cpu": 100 * (cpu["cli"] / cpu["bare"] - 1),
            "ours_outside_sfm_s": statistics.median(outside),
            "registered": summary["registered"], "images": summary["images"],
            "mean_reprojection_error_px": summary["mean_reprojection_error_px"],
            "stage_timings_s": summary["timings"],
            "auc_v1": {k: v1[k] for k in ("auc@5", "auc@10", "auc@20")},
            "v1_scene_error_deg": v1["scene_error_deg"],
            "auc_v2": {k: v2[k] for k in ("auc@5", "auc@10", "auc@20")},
            "relative_rotation_error_deg": metrics["relative_rotation_error_deg"],
        })
    return rows


def random_geometry(preset: str, seed: int = 0):
    """A pruned :class:`~twoxplat.experts.geometry.da3.model.DepthAnything3` with seeded random weights, built on ``meta``.

    Matrices and tokens ~ N(0, 0.02²), LayerNorm weights 1, LayerScale 0.1, biases 0: activations stay in a
    normal float range (no denormals that would distort CPU timings)."""
    import torch

    from twoxplat.experts.geometry.da3.model import DepthAnything3

    with torch.device("meta"):
        geometry = DepthAnything3(preset, prune=True, ref_view_strategy="middle")
    geometry.to_empty(device="cpu")
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in geometry.named_parameters():
            if name.endswith("gamma"):
                p.fill_(0.1)
            elif p.ndim == 1:
                p.fill_(1.0) if "norm" in name and name.endswith("weight") else p.zero_()
            else:
                p.normal_(0.0, 0.02, generator=generator)
    return geometry.eval()


def measure_learned(preset: str, views: int, repeats: int, height: int = LEARNED_SIZE, width: int = LEARNED_SIZE
                    ) -> dict:
    """One row of the learned part, in this process (call it in a fresh one): timings, FLOPs, peak-RSS delta and
    the stage's estimates of both (time: :func:`twoxplat.runtime.expected_seconds` before the first pass)."""
    import torch

    from twoxplat.experts.geometry.da3.cost import estimate_flops, estimate_peak_memory, parameter_count
    from twoxplat.runtime import expected_seconds, matmul_rate, peak_rss, reset_peak_rss

    start = time.perf_counter()
    geometry = random_geometry(preset)
    build = time.perf_counter() - start
    images = torch.rand(1, views, 3, height, width, generator=torch.Generator().manual_seed(1))
    flops = estimate_flops(preset, views, height, width)
    cpu_device = torch.device("cpu")
    expected, basis = expected_seconds("da3", flops, cpu_device)
    reset = reset_peak_rss()
    method = "VmHWM - VmRSS (reset via /proc/self/clear_refs)" if reset else "ru_maxrss - VmRSS (fresh process)"
    before = peak_rss()  # just reset: the current RSS
    times, cpu = [], []
    with torch.inference_mode():
        for _ in range(1 + repeats):
            start, start_cpu = time.perf_counter(), time.process_time()
            geometry(images)
            times.append(time.perf_counter() - start)
            cpu.append(time.process_time() - start_cpu)
    peak = peak_rss()
    params = parameter_count(preset)
    estimate = estimate_peak_memory(preset, views, height, width) - 4 * params
    return {
        "preset": preset, "views": views, "height": height, "width": width, "params": params,
        "threads": torch.get_num_threads(), "flops": flops, "matmul_flops_per_s": matmul_rate(cpu_device),
        "expected_forward_s": expected, "expected_basis": basis,
        "build_s": build, "cold_forward_s": times[0],
        "warm_forward_s": statistics.median(times[1:]) if repeats else None,
        "warm_runs_s": times[1:], "cold_forward_cpu_s": cpu[0],
        "warm_forward_cpu_s": statistics.median(cpu[1:]) if repeats else None, "peak_rss_delta_bytes": peak - before, "weights_bytes": 4 * params,
        "estimated_activation_bytes": estimate, "memory_method": method,
    }


def bench_learned(presets: list[str], views: list[int], repeats: int, sizes: list[tuple[int, int]]) -> list[dict]:
    """Forward time and peak memory of the pruned DA3 geometry expert on the CPU, one fresh process per row."""
    rows = []
    for preset, n, (height, width) in itertools.product(presets, views, sizes):
        cmd = [sys.executable, __file__, "--measure-learned", preset, str(n), str(repeats), str(height), str(width)]
        out = subprocess.run(cmd, check=True, cwd=REPO, capture_output=True, text=True).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
    return rows


def print_learned_table(rows: list[dict]) -> None:
    head = (f"{'preset':>10} {'views':>5} {'size':>8} {'build s':>8} {'cold fwd wall/cpu s':>19} "
            f"{'warm fwd wall/cpu s':>19} {'expected s':>10} {'GFLOP':>7} {'GFLOP/s':>7} {'peak RSS delta':>14} "
            f"{'estimate':>9} {'weights':>8}")
    print(head)
    print("-" * len(head))
    for r in rows:
        warm = "cold" if r["warm_forward_s"] is None else "warm"
        wall, cpu = r[f"{warm}_forward_s"], r[f"{warm}_forward_cpu_s"]
        size = f"{r['width']}x{r['height']}"
        print(f"{r['preset']:>10} {r['views']:>5} {size:>8} {r['build_s']:>8.2f} "
              f"{r['cold_forward_s']:>10.2f}/{r['cold_forward_cpu_s']:<8.2f} {wall:>10.2f}/{cpu:<8.2f} "
              f"{r['expected_forward_s']:>10.2f} {r['flops'] / 1e9:>7.1f} {r['flops'] / wall / 1e9:>7.1f} "
              f"{r['peak_rss_delta_bytes'] / 2**30:>10.2f} GiB "
              f"{r['estimated_activation_bytes'] / 2**30:>5.2f} GiB {r['weights_bytes'] / 2**30:>4.2f} GiB")


def print_table(rows: list[dict]) -> None:
    head = (f"{'views':>5} {'bare wall/cpu':>14} {'ours wall/cpu':>14} {'ovh % w/c':>11} {'outside s':>9} "
            f"{'cli wall/cpu':>13} {'cli ovh % w/c':>13} {'reg':>6} {'reproj':>7} {'V1 AUC@5/10/20':>18} "
            f"{'V2 AUC@5/10/20':>18}")
    print(head)
    print("-" * len(head))
    for r in rows:
        v1 = "/".join(f"{r['auc_v1'][k]:.3f}" for k in ("auc@5", "auc@10", "auc@20"))
        v2 = "/".join(f"{r['auc_v2'][k]:.3f}" for k in ("auc@5", "auc@10", "auc@20"))
        w, c = r["median_wall_s"], r["median_cpu_s"]
        print(f"{r['views']:>5} {w['bare']:>7.2f}/{c['bare']:<6.2f} {w['ours']:>7.2f}/{c['ours']:<6.2f} "
              f"{r['overhead_pct_wall']:>5.1f}/{r['overhead_pct_cpu']:<5.1f} {r['ours_outside_sfm_s']:>9.3f} "
              f"{w['cli']:>6.2f}/{c['cli']:<6.2f} {r['cli_overhead_pct_wall']:>6.1f}/{r['cli_overhead_pct_cpu']:<6.1f} "
              f"{r['registered']:>3}/{r['images']:<2} {r['mean_reprojection_error_px']:>7.3f} {v1:>18} {v2:>18}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder with the fox scene")
    parser.add_argument("--views", type=int, nargs="+", default=[12, 24])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--part", choices=("all", "sfm", "learned"), default="all")
    parser.add_argument("--presets", nargs="+", default=["da3-small", "da3-large"])
    parser.add_argument("--learned-views", type=int, nargs="+", default=[4, 12, 24])
    parser.add_argument("--learned-repeats", type=int, default=1, help="warm forwards after the cold one")
    parser.add_argument("--learned-sizes", nargs="+", default=[f"{LEARNED_SIZE}x{LEARNED_SIZE}"],
                        help="network input sizes WxH of the learned part")
    parser.add_argument("--measure-learned", nargs=5, metavar=("PRESET", "VIEWS", "REPEATS", "H", "W"),
                        help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.measure_learned:  # one row of the learned part, in this fresh process
        preset, *numbers = args.measure_learned
        print(json.dumps(measure_learned(preset, *map(int, numbers))))
        return
    if args.part != "learned" and not (args.data / "fox" / "images").is_dir():
        raise SystemExit(f"{args.data / 'fox' / 'images'}: not found (pass --data)")
    info = {
        "python": platform.python_version(), "pycolmap": pycolmap.__version__, "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg(), "machine": platform.machine(),
        "note": "medians over alternating repeats; 'ours' is the in-process stage, 'cli' a fresh process; "
                "CPU seconds include every thread (and child processes for 'cli'). Learned part: random weights, "
                "fp32 CPU forward of the pruned geometry expert, one fresh process per row, peak-RSS delta",
    }
    console.set_quiet(True)
    rows = bench_sfm(args.data, args.views, args.repeats) if args.part != "learned" else []
    sizes = [tuple(int(v) for v in size.split("x"))[::-1] for size in args.learned_sizes]  # WxH -> (H, W)
    learned = bench_learned(args.presets, args.learned_views, args.learned_repeats, sizes) if args.part != "sfm" else []
    if rows:
        print_table(rows)
    if learned:
        print_learned_table(learned)
    info["load_average_after"] = os.getloadavg()
    results = RESULTS if args.part == "all" else RESULTS.with_name(f"poses_{args.part}.json")
    results.parent.mkdir(parents=True, exist_ok=True)
    results.write_text(json.dumps({"info": info, "sfm": rows, "learned": learned}, indent=2))
    print(f"wrote {results}")


if __name__ == "__main__":
    main()
