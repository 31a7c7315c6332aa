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

The learned-backend part (:func:`bench_learned`) is separate; it reports nothing until the DA3 backend is wired.

    python benchmarks/poses.py                 # 12 and 24 images, 3 repeats
    python benchmarks/poses.py --views 12 --repeats 1
"""

from __future__ import annotations

import argparse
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

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "poses.json"
DEFAULT_DATA = REPO.parent / "shared" / "data"


def bare_sfm(image_dir: Path, names: list[str], out_dir: Path, seed: int = 0) -> pycolmap.Reconstruction:
    """The SfM of ``2xplat poses --expert sfm`` (default options) as plain pycolmap calls."""
    threads = os.cpu_count() or 1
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


def bench_learned(data: Path, views: list[int], repeats: int) -> list[dict]:
    """Learned (DA3) backend timings and AUCs: to be added with the DA3 poses backend (no rows until then)."""
    return []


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
    args = parser.parse_args()
    if not (args.data / "fox" / "images").is_dir():
        raise SystemExit(f"{args.data / 'fox' / 'images'}: not found (pass --data)")
    info = {
        "python": platform.python_version(), "pycolmap": pycolmap.__version__, "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg(), "machine": platform.machine(),
        "note": "medians over alternating repeats; 'ours' is the in-process stage, 'cli' a fresh process; "
                "CPU seconds include every thread (and child processes for 'cli')",
    }
    console.set_quiet(True)
    rows = bench_sfm(args.data, args.views, args.repeats)
    learned = bench_learned(args.data, args.views, args.repeats)
    print_table(rows)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"info": info, "sfm": rows, "learned": learned}, indent=2))
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
