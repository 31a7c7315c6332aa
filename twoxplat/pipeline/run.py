"""The whole chain: images -> poses (sparse/0) -> splat (scene.ply) -> optional refine -> renders, held-out scores.

Workspace ``WS/``: ``sparse/0`` (cameras), ``2xplat.json`` (the poses record), ``scene.ply``, ``renders/`` (every
camera), ``refined/`` (with ``refine``), ``heldout/`` + ``metrics.json`` (with ``holdout``), ``run.json`` (this
summary). Only these names are written; other files in the workspace (e.g. ``WS/images``) are left alone.

A stage is reused when its output exists and ``run.json`` recorded it from the same inputs (the files' names, sizes
and modification times) and options; a stage whose inputs changed is recomputed with ``overwrite`` and refused
(exit 4) without (``overwrite`` recomputes only such stages; up-to-date ones are still reused). A COLMAP model put in ``sparse/0`` by hand is used as given ("provided"), so any stage's poses
can be replaced, e.g. by a COLMAP reconstruction. All options and weights are checked before the first stage.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

from rich.table import Table

from twoxplat import console
from twoxplat.errors import OutputExistsError, UsageError, bad_input
from twoxplat.io.atomic import atomic_path, check_writable
from twoxplat.io.colmap import has_model, read_cameras
from twoxplat.io.images import list_images
from twoxplat.io.layout import model_file
from twoxplat.pipeline import evaluate, poses, refine, render, splat

RECORD = "run.json"


@dataclass
class RunConfig:
    geometry: str = "auto"  #: poses expert: auto | da3 | sfm
    geometry_checkpoint: str | None = None
    appearance: str = "auto"  #: splat expert: auto | mvp | classical
    appearance_checkpoint: str | None = None
    holdout: int = 0  #: every N-th image (0, N, 2N, ...) is held out of the splat and scored (0: use all; N >= 2)
    refine: bool = False  #: align the held-out cameras to their images (EPA) before scoring them
    budget_s: float | None = None  #: classical splat: optional wall-clock cap of the optimisation, seconds
    iterations: int | None = None  #: classical splat: optimisation steps (None: the expert's schedule)
    resolution: int | None = None  #: splat working resolution (None: the appearance expert's default)
    precision: str = "auto"  #: da3 poses and mvp splat: auto | fp32 | bf16 (auto: bf16 on CUDA, fp32 elsewhere)
    seed: int = 0
    device: str = "auto"
    overwrite: bool = False


def held_out(names: list[str], every: int) -> list[str]:
    """LLFF convention: images 0, N, 2N, ... of the sorted list (none when ``every`` is 0)."""
    return names[::every] if every > 0 else []


def fingerprint(*paths: Path) -> list[list]:
    """``[relative path, size, mtime_ns]`` of every file at or below ``paths`` (sorted): what a stage read."""
    out = []
    for path in paths:
        files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
        for f in files:
            st = f.stat()
            out.append([str(f), st.st_size, st.st_mtime_ns])
    return out


def _weights(checkpoint: str | None) -> list[list]:
    """The fingerprint of a local checkpoint file or folder (a hub id resolves to one; none: empty)."""
    return fingerprint(Path(checkpoint)) if checkpoint and Path(checkpoint).exists() else []


def _normalise(value: Any) -> Any:
    """The JSON form (tuples as lists), so a record read back compares equal to a fresh one."""
    return json.loads(json.dumps(value, default=str))


def _read_records(workspace: Path) -> dict[str, dict]:
    try:
        stages = json.loads((workspace / RECORD).read_text())["stages"]
        return {s["stage"]: s for s in stages if isinstance(s, dict) and "inputs" in s}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


class _Stages:
    """Runs or reuses each stage and keeps what ``run.json`` records about it."""

    def __init__(self, workspace: Path, overwrite: bool) -> None:
        self.previous = _read_records(workspace)
        self.overwrite = overwrite
        self.rows: list[dict[str, Any]] = []

    def __call__(self, name: str, outputs: list[Path], exists: bool, inputs: dict, fn: Callable[[], Any],
                 provided: bool = False) -> None:
        inputs = _normalise(inputs)
        row = {"stage": name, "output": str(outputs[0]), "inputs": inputs}
        if exists:
            before = self.previous.get(name)
            result = _normalise(fingerprint(*outputs))
            same_output = before is not None and before.get("result") == result
            if same_output and before["inputs"] == inputs and before.get("status") != "provided":
                console.log(f"{name}: {outputs[0]} is up to date, reused")
                self.rows.append({**row, "result": result, "status": "reused", "seconds": 0.0})
                return
            by_hand = before is None or before.get("status") == "provided" or not same_output
            if provided and by_hand:  # put there by hand (or replaced since): used as given
                console.log(f"{name}: using the model in {outputs[0]} as given")
                self.rows.append({**row, "result": result, "status": "provided", "seconds": 0.0})
                return
            why = ("no record of how it was made" if before is None else
                   _changed(before["inputs"], inputs) if same_output else "changed since it was made")
            if not self.overwrite:
                raise OutputExistsError(f"{outputs[0]}: exists but was not made from the current inputs and "
                                        f"options ({why}); pass --overwrite to recompute it")
            console.log(f"{name}: recomputing {outputs[0]} ({why})")
        start = time.perf_counter()
        fn()
        self.rows.append({**row, "result": _normalise(fingerprint(*outputs)), "status": "computed",
                          "seconds": round(time.perf_counter() - start, 3)})


def _changed(before: dict, now: dict) -> str:
    keys = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))
    return "changed: " + ", ".join(keys) if keys else "changed"


def _check(images: Path, workspace: Path, config: RunConfig) -> tuple[list[str], poses.PosesConfig,
                                                                       splat.SplatConfig]:
    """Everything that can be checked before the first stage: folders, options, experts and their weights."""
    names = list_images(images)
    if os.path.realpath(workspace) == os.path.realpath(images):
        raise UsageError(f"-o {workspace}: the workspace cannot be the image folder itself (use e.g. its parent)")
    if config.holdout == 1 or config.holdout < 0:
        raise UsageError(f"--holdout {config.holdout}: expected 0 (none) or N >= 2 (every N-th image)")
    if config.holdout and len(names) - len(held_out(names, config.holdout)) < 2:
        raise UsageError(f"--holdout {config.holdout}: {len(names)} images leave fewer than 2 for the splat")
    _check_outputs(workspace, names, config)
    common = {"seed": config.seed, "device": config.device, "overwrite": True}
    poses_config = poses.PosesConfig(expert=config.geometry, checkpoint=config.geometry_checkpoint,
                                     precision=config.precision, **common)
    poses.validate(poses_config)
    poses_config.expert, poses_config.checkpoint = poses.choose_expert(poses_config)
    schedule = {k: v for k, v in (("iterations", config.iterations), ("budget_s", config.budget_s)) if v is not None}
    splat_config = splat.SplatConfig(expert=config.appearance, checkpoint=config.appearance_checkpoint,
                                     resolution=config.resolution, precision=config.precision, **schedule, **common)
    splat.validate(splat_config)
    splat_config.expert, splat_config.checkpoint = splat.resolve_expert(splat_config)
    return names, poses_config, splat_config


def _check_outputs(workspace: Path, names: list[str], config: RunConfig) -> None:
    """Every output a stage will write is of the right kind, writable, and holds nothing 2xplat did not write; an
    output made from other inputs is dealt with when its stage comes (reused, refused or recomputed)."""
    model_dir = workspace / "sparse" / "0"
    if not has_model(model_dir):  # a model there is used as given: only an absent one is written
        check_writable(model_dir, True, is_dir=True, owned=model_file)
    check_writable(workspace / "scene.ply", True)
    check_writable(workspace / "renders", True, is_dir=True, owned=render.owned(names))
    if config.holdout:
        check_writable(workspace / "heldout", True, is_dir=True, owned=render.owned(names))
        check_writable(workspace / "metrics.json", True)
        if config.refine:
            check_writable(workspace / "refined", True, is_dir=True, owned=refine.owned)
    check_writable(workspace / RECORD, True)


def main(images: Path, workspace: Path, config: RunConfig | None = None) -> dict[str, Any]:
    """Run every stage on the image folder ``images`` into ``workspace``; returns the summary (also ``run.json``)."""
    config = config or RunConfig()
    images, workspace = Path(images), Path(workspace)
    if not images.is_dir():
        raise bad_input(images, "image folder not found")
    names, poses_config, splat_config = _check(images, workspace, config)
    stages = _Stages(workspace, config.overwrite)
    model_dir, ply = workspace / "sparse" / "0", workspace / "scene.ply"
    options = {"seed": config.seed, "device": config.device}

    stages("poses", [model_dir], has_model(model_dir),
           {"images": fingerprint(*(images / n for n in names)), "weights": _weights(poses_config.checkpoint),
            "options": asdict(poses_config)},
           lambda: poses.main(images, workspace, poses_config), provided=True)
    registered = read_cameras(model_dir).names
    wanted = held_out(names, config.holdout)
    test = [n for n in wanted if n in registered]
    if len(test) < len(wanted):  # an unregistered view has no camera to render it from: it cannot be scored
        lost = [n for n in wanted if n not in registered]
        console.warn(f"{len(lost)} of {len(wanted)} held-out views did not register and are not scored "
                     f"({', '.join(lost[:5])}{', ...' if len(lost) > 5 else ''})"
                     + ("; no held-out score at all" if not test else ""))
    context = [n for n in registered if n not in test]
    if len(context) < 2:
        raise bad_input(model_dir, f"only {len(context)} registered view(s) left for the splat after holding out "
                        f"{len(test)}")
    splat_config.views = ",".join(context)
    stages("splat", [ply], ply.exists(),
           {"model": fingerprint(model_dir), "images": fingerprint(*(images / n for n in context)),
            "weights": _weights(splat_config.checkpoint), "options": asdict(splat_config)},
           lambda: splat.main(images, model_dir, ply, splat_config))

    scored_model = model_dir
    if test and config.refine:
        refined = workspace / "refined"
        stages("refine", [refined], has_model(refined / "sparse" / "0"),
               {"ply": fingerprint(ply), "model": fingerprint(model_dir), "targets": test, "options": options},
               lambda: refine.main(ply, model_dir, images, refined, refine.RefineConfig(
                   targets=test, seed=config.seed, device=config.device, overwrite=True)))
        scored_model = refined / "sparse" / "0"
    renders = workspace / "renders"
    stages("render", [renders], renders.exists(), {"ply": fingerprint(ply), "model": fingerprint(model_dir)},
           lambda: render.main(ply, model_dir, renders, render.RenderConfig(device=config.device, overwrite=True)))

    summary: dict[str, Any] = {"workspace": str(workspace), "images": len(names), "registered": len(registered),
                               "context_views": len(context), "held_out": test}
    if test:
        scored, metrics_path = workspace / "heldout", workspace / "metrics.json"
        stages("eval", [metrics_path, scored], metrics_path.exists() and scored.exists(),
               {"ply": fingerprint(ply), "model": fingerprint(scored_model),
                "images": fingerprint(*(images / n for n in test)), "options": options},
               lambda: (
                   render.main(ply, scored_model, scored, render.RenderConfig(names=test, device=config.device,
                                                                             overwrite=True)),
                   evaluate.main(scored, images, output=metrics_path, config=evaluate.EvalConfig(
                       device=config.device, overwrite=True, seed=config.seed))))
        image_metrics = json.loads(metrics_path.read_text())["images"]["summary"]
        summary["metrics"] = {k: v["mean"] for k, v in image_metrics.items()}
    summary["stages"] = stages.rows
    with atomic_path(workspace / RECORD, overwrite=True) as tmp:
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
    _print_summary(stages.rows, summary)
    return summary


def _print_summary(rows: list[dict[str, Any]], summary: dict[str, Any]) -> None:
    cells = [(r["stage"], r["status"], f"{r['seconds']:.1f}", r["output"]) for r in rows]
    if console.is_interactive() and not console.is_quiet():
        table = Table(title="2xplat run")
        for column in ("stage", "status", "seconds", "output"):
            table.add_column(column)
        for row in cells:
            table.add_row(*row)
        console.err_console.print(table)
    else:
        for row in cells:
            console.log(" | ".join(row))
    if "metrics" in summary:
        m = summary["metrics"]
        console.log(f"held-out views ({len(summary['held_out'])}): "
                    + ", ".join(f"{k} {v:.4f}" if v is not None else f"{k} n/a" for k, v in m.items()))
