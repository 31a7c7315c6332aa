"""The whole chain: images -> poses (sparse/0) -> splat (scene.ply) -> optional refine -> preview renders.

Every stage writes into the workspace and is skipped when its output is already there (unless ``overwrite``), so
an interrupted run resumes where it stopped and any stage's output can be replaced by hand (e.g. a COLMAP model).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from rich.table import Table

from twoxplat import console
from twoxplat.io.atomic import atomic_path
from twoxplat.io.colmap import has_model, read_cameras
from twoxplat.io.images import list_images
from twoxplat.pipeline import evaluate, poses, refine, render, splat


@dataclass
class RunConfig:
    geometry: str = "auto"  #: poses expert: auto | da3 | sfm
    geometry_checkpoint: str | None = None
    appearance: str = "auto"  #: splat expert: auto | mvp | classical
    appearance_checkpoint: str | None = None
    holdout: int = 0  #: every N-th image (0, N, 2N, ...) is held out of the splat and scored (0: use all)
    refine: bool = False  #: align the held-out cameras to their images (EPA) before scoring them
    budget_s: float = 60.0  #: classical splat: optimisation budget in seconds
    iterations: int | None = None  #: classical splat: step limit (reproducible results); None = until the budget
    resolution: int = 256  #: splat working resolution (long side)
    seed: int = 0
    device: str = "auto"
    overwrite: bool = False


def held_out(names: list[str], every: int) -> list[str]:
    """LLFF convention: images 0, N, 2N, ... of the sorted list (none when ``every`` is 0)."""
    return names[::every] if every > 0 else []


def _stage(name: str, output: Path, exists: bool, overwrite: bool, fn: Callable[[], Any], rows: list) -> Any:
    if exists and not overwrite:
        console.log(f"{name}: {output} exists, skipped (pass --overwrite to redo it)")
        rows.append((name, "skipped", "-", str(output)))
        return None
    start = time.perf_counter()
    result = fn()
    rows.append((name, "ran", f"{time.perf_counter() - start:.1f}", str(output)))
    return result


def main(images: Path, workspace: Path, config: RunConfig | None = None) -> dict[str, Any]:
    """Run every stage on the image folder ``images`` into ``workspace``; returns the summary."""
    config = config or RunConfig()
    images, workspace = Path(images), Path(workspace)
    names = list_images(images)
    rows: list[tuple[str, str, str, str]] = []
    model_dir, ply = workspace / "sparse" / "0", workspace / "scene.ply"
    common = {"seed": config.seed, "device": config.device, "overwrite": True}

    _stage("poses", model_dir, has_model(model_dir), config.overwrite, lambda: poses.main(
        images, workspace, poses.PosesConfig(expert=config.geometry, checkpoint=config.geometry_checkpoint, **common)),
        rows)
    registered = read_cameras(model_dir).names
    test = [n for n in held_out(names, config.holdout) if n in registered]
    context = [n for n in registered if n not in test]
    _stage("splat", ply, ply.exists(), config.overwrite, lambda: splat.main(
        images, model_dir, ply, splat.SplatConfig(
            expert=config.appearance, checkpoint=config.appearance_checkpoint, views=",".join(context),
            resolution=config.resolution, budget_s=config.budget_s, iterations=config.iterations,
            **common)), rows)

    scored_model = model_dir
    if test and config.refine:
        refined = workspace / "refined"
        _stage("refine", refined, has_model(refined / "sparse" / "0"), config.overwrite, lambda: refine.main(
            ply, model_dir, images, refined, refine.RefineConfig(targets=test, seed=config.seed, device=config.device,
                                                                 overwrite=True)), rows)
        scored_model = refined / "sparse" / "0"
    renders = workspace / "renders"
    _stage("render", renders, renders.exists(), config.overwrite, lambda: render.main(
        ply, model_dir, renders, render.RenderConfig(device=config.device, overwrite=True)), rows)

    summary: dict[str, Any] = {"workspace": str(workspace), "images": len(names), "registered": len(registered),
                               "context_views": len(context), "held_out": test}
    if test:
        scored, metrics_path = workspace / "heldout", workspace / "metrics.json"
        _stage("eval", metrics_path, metrics_path.exists(), config.overwrite, lambda: (
            render.main(ply, scored_model, scored, render.RenderConfig(names=test, device=config.device,
                                                                      overwrite=True)),
            evaluate.main(scored, images, output=metrics_path, config=evaluate.EvalConfig(
                device=config.device, overwrite=True, seed=config.seed))), rows)
        image_metrics = json.loads(metrics_path.read_text())["images"]["summary"]
        summary["metrics"] = {k: v["mean"] for k, v in image_metrics.items()}
    summary["stages"] = [dict(zip(("stage", "status", "seconds", "output"), r)) for r in rows]
    with atomic_path(workspace / "run.json", overwrite=True) as tmp:
        tmp.write_text(json.dumps(summary, indent=2))
    _print_summary(rows, summary)
    return summary


def _print_summary(rows: list[tuple[str, str, str, str]], summary: dict[str, Any]) -> None:
    table = Table(title="2xplat run")
    for column in ("stage", "status", "seconds", "output"):
        table.add_column(column)
    for row in rows:
        table.add_row(*row)
    if console.is_interactive():
        console.err_console.print(table)
    else:
        for row in rows:
            console.log(" | ".join(row))
    if "metrics" in summary:
        m = summary["metrics"]
        console.log(f"held-out views ({len(summary['held_out'])}): "
                    + ", ".join(f"{k} {v:.4f}" if v is not None else f"{k} n/a" for k, v in m.items()))
