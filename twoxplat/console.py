"""Output for people: rich progress bars on a terminal, plain log lines otherwise.

Messages go to stderr so that ``--json`` output on stdout stays machine-readable.
"""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager
from typing import Iterable, Iterator, TypeVar

from rich.console import Console
from rich.progress import (
    BarColumn, MofNCompleteColumn, Progress, ProgressColumn, Task, TextColumn, TimeElapsedColumn, TimeRemainingColumn,
)
from rich.text import Text

T = TypeVar("T")

_state: dict = {"quiet": False, "closed": None, "depth": 0, "bars": None}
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


class _Rate(ProgressColumn):
    """Items per second, with two significant digits below one a second."""

    def __init__(self, unit: str) -> None:
        super().__init__()
        self.unit = unit

    def render(self, task: Task) -> Text:
        return Text(_rate(task.completed, task.elapsed or 0.0, self.unit), style="progress.data.speed")


def _rate(done: float, seconds: float, unit: str) -> str:
    if not done or seconds <= 0:
        return f"- {unit}/s"
    per_second = done / seconds
    return f"{per_second:.1f} {unit}/s" if per_second >= 1 else f"{per_second:.2g} {unit}/s"


def _fit(text: str, width: int) -> str:
    return text if len(text) <= width else (text[: width - 1] + "…" if width > 1 else "")


#: Without a terminal, long work still says it is alive: at most one line this often (seconds).
HEARTBEAT_S = 60.0


class Advance:
    """``advance(n=1, status="")`` of a :func:`progress` block: ``n`` more items done; ``status`` (e.g. the
    current loss) is shown beside the bar on a terminal and in the closing line otherwise."""

    def __init__(self, description: str, total: int | None, unit: str, update) -> None:
        self.description, self.total, self.unit, self._update = description, total, unit, update
        self.done, self.status, self.start = 0, "", time.perf_counter()
        self._beat = self.start

    def __call__(self, n: int = 1, status: str | None = None) -> None:
        self.done += n
        if status is not None:
            self.status = status
        self._update(self)

    def summary(self) -> str:
        seconds = time.perf_counter() - self.start
        of = f"/{self.total}" if self.total else ""
        tail = f", {self.status}" if self.status else ""
        return (f"{self.description}: {self.done}{of} {self.unit} in {seconds:.1f} s "
                f"({_rate(self.done, seconds, self.unit)}){tail}")


@contextmanager
def progress(description: str, total: int | None = None, unit: str = "items") -> Iterator[Advance]:
    """A progress report for one piece of work; yields an :class:`Advance` to call as items finish.

    On a terminal: a rich bar with the count, rate, elapsed time, ETA and status. Otherwise one log line when the
    work ends (plus a heartbeat line at most every :data:`HEARTBEAT_S` seconds while it runs), never one per item.
    With ``--quiet``, nothing. A report opened inside another (e.g. EPA inside a benchmark's loop over scenes) is one
    more row of the same display on a terminal, and says nothing when piped (the outer one sums up).
    """
    if _state["quiet"] or (_state["depth"] and not is_interactive()):
        yield Advance(description, total, unit, lambda a: None)
        return
    outer = _state["bars"]
    if outer is not None:
        room = err_console.width - len(description) - 60
        task = outer.add_task(description, total=total, status="")
        try:
            yield Advance(description, total, unit,
                          lambda a: outer.update(task, completed=a.done, status=_fit(a.status, room)))
        finally:
            outer.remove_task(task)
        return
    _state["depth"] += 1
    try:
        yield from _outermost(description, total, unit)
    finally:
        _state["depth"] -= 1


def _outermost(description: str, total: int | None, unit: str) -> Iterator[Advance]:
    if is_interactive():
        wide = err_console.width >= 120
        bar = 40 if err_console.width >= 140 else 16 if wide else 10
        times = (TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn()) if wide else (TimeRemainingColumn(),)
        columns = (TextColumn("{task.description}"), BarColumn(bar_width=bar), MofNCompleteColumn(), _Rate(unit),
                   *times, TextColumn("{task.fields[status]}"))
        # The status gets what the other columns leave of the line (count "N/N", rate "12345.6 unit/s", times
        # 7 characters each, one space between columns), shortened, so that no bar wraps on a narrow terminal.
        count = 2 * len(str(total or 0)) + 1
        fixed = len(description) + bar + count + len(unit) + 9 + (18 if wide else 7) + len(columns) - 1
        room = err_console.width - fixed
        with Progress(*columns, console=err_console, transient=False) as bars:
            task = bars.add_task(description, total=total, status="")
            _state["bars"] = bars
            try:
                yield Advance(description, total, unit,
                              lambda a: bars.update(task, completed=a.done, status=_fit(a.status, room)))
            finally:
                _state["bars"] = None
        _state["closed"] = description
        return

    def heartbeat(a: Advance) -> None:
        now = time.perf_counter()
        if now - a._beat >= HEARTBEAT_S and a.done != a.total:
            a._beat = now
            log(a.summary().replace(" in ", " so far, ", 1))

    advance = Advance(description, total, unit, heartbeat)
    yield advance
    log(advance.summary())
    _state["closed"] = description


@contextmanager
def module_progress(modules: Iterable, description: str, total: int | None = None,
                    unit: str = "layers") -> Iterator[Advance]:
    """A :func:`progress` report advanced each time one of the torch ``modules`` finishes a forward pass (forward
    hooks, removed on exit: the model itself is not changed). ``total`` defaults to one call per module."""
    modules = list(modules)
    with progress(description, len(modules) if total is None else total, unit) as advance:
        hooks = [module.register_forward_hook(lambda *_: advance()) for module in modules]
        try:
            yield advance
        finally:
            for hook in hooks:
                hook.remove()


def track(items: Iterable[T], description: str, total: int | None = None, unit: str = "items") -> Iterator[T]:
    """Iterate ``items`` inside a :func:`progress` block, advancing once per item."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with progress(description, total, unit) as advance:
        for item in items:
            yield item
            advance()


@contextmanager
def stage(name: str) -> Iterator[dict]:
    """Time a pipeline stage and log its duration; the dict receives ``seconds`` on exit."""
    record: dict = {}
    start = time.perf_counter()
    _state["closed"] = None
    try:
        yield record
    finally:
        record["seconds"] = time.perf_counter() - start
        if _state["closed"] != name:  # a progress report of the same name has given the time already
            log(f"{name}: {record['seconds']:.2f} s")
