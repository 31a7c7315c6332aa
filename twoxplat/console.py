"""Output for people: rich progress bars on a terminal, plain log lines otherwise.

Messages go to stderr so that ``--json`` output on stdout stays machine-readable.
"""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager
from typing import Iterable, Iterator, TypeVar

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

T = TypeVar("T")

_state = {"quiet": False}
err_console = Console(stderr=True, highlight=False)


def set_quiet(quiet: bool) -> None:
    _state["quiet"] = quiet


def is_quiet() -> bool:
    return _state["quiet"]


def is_interactive() -> bool:
    return err_console.is_terminal


def log(message: str) -> None:
    """One informational line on stderr (suppressed by ``--quiet``)."""
    if _state["quiet"]:
        return
    if is_interactive():
        err_console.print(message)
    else:
        print(f"[2xplat] {message}", file=sys.stderr, flush=True)


def warn(message: str) -> None:
    """A warning line on stderr (shown even with ``--quiet``)."""
    if is_interactive():
        err_console.print(f"[yellow]warning:[/yellow] {message}")
    else:
        print(f"[2xplat] warning: {message}", file=sys.stderr, flush=True)


def track(items: Iterable[T], description: str, total: int | None = None) -> Iterator[T]:
    """Iterate with a rich progress bar on a terminal, or about ten plain log lines when piped."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    if _state["quiet"]:
        yield from items
        return
    if is_interactive():
        columns = (
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
            TimeElapsedColumn(), TimeRemainingColumn(),
        )
        with Progress(*columns, console=err_console, transient=False) as progress:
            task = progress.add_task(description, total=total)
            for item in items:
                yield item
                progress.advance(task)
        return
    step = max(1, (total or 10) // 10)
    start = time.perf_counter()
    for i, item in enumerate(items, 1):
        yield item
        if i % step == 0 or i == total:
            of = f"/{total}" if total else ""
            log(f"{description}: {i}{of} ({time.perf_counter() - start:.1f} s)")


@contextmanager
def stage(name: str) -> Iterator[dict]:
    """Time a pipeline stage and log its duration; the dict receives ``seconds`` on exit."""
    record: dict = {}
    start = time.perf_counter()
    try:
        yield record
    finally:
        record["seconds"] = time.perf_counter() - start
        log(f"{name}: {record['seconds']:.2f} s")
