"""Output for people: messages through the standard :mod:`logging` module, rich progress bars on a terminal.

Messages are records of the ``twoxplat`` logger (:data:`logger`): :func:`log` at INFO, :func:`warn` at WARNING.
The library itself installs no handler. The command line does, for the length of a command (:func:`output`): on a
terminal one printing through rich, otherwise plain ``[2xplat] message`` and ``[2xplat] warning: message`` lines;
both on stderr, so that ``--json`` output on stdout stays machine-readable. ``--quiet`` is the level WARNING.

Using the library from Python (``twoxplat.pipeline.*.main(...)``) without the command line, the messages are
ordinary log records: ``logging.basicConfig(level=logging.INFO)`` (or a handler of your own) shows them,
``logging.getLogger("twoxplat").setLevel(logging.WARNING)`` silences all but the warnings (``ERROR``: those too),
pytest's ``caplog`` captures them, and ``with twoxplat.console.output(): ...`` prints them as the command line
does. With no handler configured at all, Python's last-resort handler prints the warnings (the bare message) and
nothing else. Progress follows the same level: bars on a terminal and closing lines otherwise appear only while
the ``twoxplat`` logger is enabled for INFO (the command line without ``--quiet``).
"""

from __future__ import annotations

import logging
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

#: Where every message of the package goes (child loggers ``twoxplat.*`` propagate to it).
logger = logging.getLogger("twoxplat")

#: The open progress display: the name of the last report closed (for :func:`stage`), nesting depth, rich bars.
_state: dict = {"closed": None, "depth": 0, "bars": None}
err_console = Console(stderr=True, highlight=False)


def set_quiet(quiet: bool) -> None:
    """The ``twoxplat`` logger's level: WARNING (``quiet``) or INFO, until set again (:func:`output` sets it for
    a block only)."""
    logger.setLevel(logging.WARNING if quiet else logging.INFO)


def is_quiet() -> bool:
    """Whether informational messages (and with them progress) are off: the logger is not enabled for INFO."""
    return not logger.isEnabledFor(logging.INFO)


def is_interactive() -> bool:
    return err_console.is_terminal


def log(message: str) -> None:
    """One informational line: INFO of the ``twoxplat`` logger (left out with ``--quiet``)."""
    logger.info(message)


def warn(message: str) -> None:
    """A warning line: WARNING of the ``twoxplat`` logger (shown even with ``--quiet``)."""
    logger.warning(message)


class PlainHandler(logging.Handler):
    """``[2xplat] message`` lines on stderr (the one of the moment, e.g. pytest's), ``[2xplat] warning: message``
    from WARNING up: what the command line prints when stderr is not a terminal."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            tag = f"{record.levelname.lower()}: " if record.levelno >= logging.WARNING else ""
            stream = sys.stderr
            stream.write(f"[2xplat] {tag}{self.format(record)}\n")
            stream.flush()
        except Exception:  # noqa: BLE001 - logging's convention: report, never raise
            self.handleError(record)


class TerminalHandler(logging.Handler):
    """Messages printed through rich on :data:`err_console` (above any live progress bars), ``warning:`` in
    yellow: what the command line prints on a terminal."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            message = self.format(record)
            if record.levelno >= logging.ERROR:
                err_console.print(f"[red]{record.levelname.lower()}:[/red] {message}")
            elif record.levelno >= logging.WARNING:
                err_console.print(f"[yellow]warning:[/yellow] {message}")
            else:
                err_console.print(message)
        except Exception:  # noqa: BLE001 - logging's convention: report, never raise
            self.handleError(record)


@contextmanager
def output(quiet: bool = False) -> Iterator[logging.Handler]:
    """Print the messages on stderr as the command line does, inside the block: a :class:`TerminalHandler` on a
    terminal, else a :class:`PlainHandler`, on the ``twoxplat`` logger at level INFO (WARNING if ``quiet``).

    On exit the logger's level and handlers are as before, so nothing outlives the block (no quiet state left for
    the next command or test). A block inside another replaces the outer one's handler meanwhile (no line twice).
    """
    handler = TerminalHandler() if is_interactive() else PlainHandler()
    outer = [h for h in logger.handlers if isinstance(h, (PlainHandler, TerminalHandler))]
    level = logger.level
    for h in outer:
        logger.removeHandler(h)
    logger.addHandler(handler)
    set_quiet(quiet)
    try:
        yield handler
    finally:
        logger.removeHandler(handler)
        for h in outer:
            logger.addHandler(h)
        logger.setLevel(level)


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
    With ``--quiet`` (the ``twoxplat`` logger not enabled for INFO), nothing. A report opened inside another (e.g.
    EPA inside a benchmark's loop over scenes) is one more row of the same display on a terminal, and says nothing
    when piped (the outer one sums up).
    """
    if is_quiet() or (_state["depth"] and not is_interactive()):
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
