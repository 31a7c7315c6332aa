"""The tables the commands print from what a stage returns: rich tables on a terminal, plain text when piped.

The stages (``twoxplat.pipeline``) only return their results; printing them is the command line's business.
``eval`` and ``eval --protocol`` print on stdout (left out with ``--json``); ``run`` prints its stage table on stderr
(through :mod:`twoxplat.console`, so ``--quiet`` leaves it out).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from twoxplat import console


def _table(title: str | None, header: Sequence[str], rows: Sequence[Sequence[str]],
           right: Sequence[bool] | None = None):
    from rich.table import Table

    table = Table(title=title)
    for j, col in enumerate(header):
        table.add_column(col, justify="right" if right and right[j] else "left")
    for row in rows:
        table.add_row(*row)
    return table


def _stdout():
    from rich.console import Console

    return Console(highlight=False)


# ------------------------------------------------------------------------------------------------------- eval
def eval_rows(metrics: dict[str, Any]) -> list[tuple[str, str]]:
    """(metric, value) lines of the summary of ``twoxplat.pipeline.evaluate.main``'s result."""
    def mean_std(stats: dict[str, float | None], digits: int) -> str:
        if stats["mean"] is None:
            return "n/a"
        return f"{stats['mean']:.{digits}f}" + ("" if stats["std"] is None else f" ± {stats['std']:.{digits}f}")

    rows = []
    if "images" in metrics:
        im = metrics["images"]
        psnr = im["summary"]["psnr"]
        rows.append(("images evaluated", str(im["count"])))
        rows.append(("PSNR (dB)", "inf (a render equals its image)" if psnr["mean"] is None else mean_std(psnr, 2)))
        rows.append(("SSIM", mean_std(im["summary"]["ssim"], 4)))
        lpips = im["summary"]["lpips"]
        rows.append(("LPIPS (vgg)", mean_std(lpips, 4) if lpips["mean"] is not None else "n/a (see lpips_unavailable)"))
    if "poses" in metrics:
        p = metrics["poses"]
        rows.append(("views compared", str(p["count"])))
        for key, label in (("auc_v1_yonosplat", "AUC V1 YoNoSplat"), ("auc_v2_vggt", "AUC V2 VGGT")):
            rows.append((f"{label} @5/10/20", " / ".join(f"{p[key][f'auc@{t}']:.4f}" for t in (5, 10, 20))))
        for kind in ("rotation", "translation"):
            err = p[f"relative_{kind}_error_deg"]
            rows.append((f"relative {kind} error (deg), mean / median", f"{err['mean']:.3f} / {err['median']:.3f}"))
        c = p["center_error"]
        if c.get("mean") is not None:
            rel = "" if c["mean_rel"] is None else f" ({c['mean_rel']:.4f} of the extent)"
            rows.append(("centre error after Sim(3), mean", f"{c['mean']:.4g}{rel}"))
    return rows


def print_eval(metrics: dict[str, Any]) -> None:
    """The summary as a rich table on a terminal, plain ``metric: value`` lines otherwise (stdout)."""
    out = _stdout()
    rows = eval_rows(metrics)
    if out.is_terminal:
        out.print(_table("2xplat eval", ("metric", "value"), rows, (False, True)))
    else:
        for name, value in rows:
            print(f"{name}: {value}")


# ------------------------------------------------------------------------------------------- eval --protocol
def protocol_rows(result: dict[str, Any]) -> tuple[list[tuple[str, ...]], list[tuple[str, ...]]]:
    """Rows in the paper's layout: ``(setting, PSNR, SSIM, LPIPS)`` and ``(pose AUC protocol, @5, @10, @20)``."""
    from twoxplat.pipeline.protocols import LABELS

    def fmt(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.3f}"

    s = result["summary"]
    images = [(LABELS[k], fmt(s[k]["psnr"]), fmt(s[k]["ssim"]), fmt(s[k]["lpips"])) for k in result["settings"] if k in s]
    poses = []
    if "pose_auc" in s:
        for key, label in (("v1_yonosplat", "V1 YoNoSplat (paper)"), ("v2_vggt", "V2 VGGT")):
            poses.append((label, *(fmt(s["pose_auc"][key][f"auc@{t}"]) for t in (5, 10, 20))))
    return images, poses


def print_protocol(result: dict[str, Any]) -> None:
    """The tables of ``twoxplat.pipeline.protocols.run_protocol``'s result on stdout (rich on a terminal, aligned
    plain text otherwise)."""
    p = result["protocol"]
    title = f"2xplat eval --protocol {p['name']} ({result['scenes']} scenes, {p['resolution']}px)"
    blocks = zip(protocol_rows(result), (("setting", "PSNR", "SSIM", "LPIPS"), ("pose AUC", "@5", "@10", "@20")))
    out = _stdout()
    for i, (rows, header) in enumerate(blocks):
        if not rows:
            continue
        if out.is_terminal:
            out.print(_table(title if i == 0 else None, header, rows, [j > 0 for j in range(len(header))]))
            continue
        if i == 0:
            print(title)
        for row in (header, *rows):
            print(f"{row[0]:<24} " + " ".join(f"{v:>8}" for v in row[1:]))


# -------------------------------------------------------------------------------------------------------- run
def print_run(result: dict[str, Any]) -> None:
    """The stage table of ``twoxplat.pipeline.run.main``'s result, and the held-out scores, on stderr: a rich
    table on a terminal, ``stage | status | seconds | output`` log lines otherwise; nothing with ``--quiet``."""
    workspace = Path(result["workspace"])
    cells = [(r["stage"], r["status"], f"{r['seconds']:.1f}", str(workspace / r["output"])) for r in result["stages"]]
    if console.is_interactive() and not console.is_quiet():
        console.err_console.print(_table("2xplat run", ("stage", "status", "seconds", "output"), cells))
    else:
        for row in cells:
            console.log(" | ".join(row))
    if "metrics" in result:
        m = result["metrics"]
        console.log(f"held-out views ({len(result['held_out'])}): "
                    + ", ".join(f"{k} {v:.4f}" if v is not None else f"{k} n/a" for k, v in m.items()))
    if "contact_sheet" in result:
        console.log(f"contact sheet (render | photo | error of every held-out view): {result['contact_sheet']}")
