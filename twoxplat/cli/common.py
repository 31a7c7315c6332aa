"""Options every subcommand shares and the wrapper that turns errors into exit codes.

The CLI only parses arguments: each command builds a small config and calls one ``twoxplat.pipeline`` stage.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import traceback
from pathlib import Path
from typing import Annotated, Any, Callable, Optional

import typer
import typer.core
import typer.rich_utils

from twoxplat import console
from twoxplat.errors import EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_OUT_OF_MEMORY, TwoxplatError, UsageError
from twoxplat.runtime import seed_everything

# Typer's rich help shows "<bool>" after on/off flags, which reads as if they took a value: show none.
_display_type = typer.core.TyperOption.display_type_rich
typer.core.TyperOption.display_type_rich = lambda self, ctx: None if self.is_flag else _display_type(self, ctx)


_rich_format_error = typer.rich_utils.rich_format_error


def _one_line_usage_error(exc) -> None:
    """Typer draws parse errors (a bad option value, a missing argument) in a box; ours are one line."""
    if not exc.format_message().strip():  # no arguments at all: typer shows the help
        return _rich_format_error(exc)
    where = f" (see '{exc.ctx.command_path} -h')" if getattr(exc, "ctx", None) is not None else ""
    typer.echo(f"2xplat: error: {' '.join(exc.format_message().split())}{where}", err=True)


typer.rich_utils.rich_format_error = _one_line_usage_error

Seed = Annotated[int, typer.Option("--seed", help="Random seed; the same seed gives the same outputs on CPU.")]
Overwrite = Annotated[bool, typer.Option("--overwrite", help="Replace existing outputs (otherwise refuse). (default: off)")]
Device = Annotated[str, typer.Option("--device", help="auto | cpu | cuda | cuda:N.")]
Fps = Annotated[Optional[float], typer.Option(
    "--fps", help="Video input: frames kept per second of video (the sharpest of each window).", show_default="3")]
MaxFrames = Annotated[int, typer.Option(
    "--max-frames", help="Video input: at most this many frames (longer windows when the video is long).")]
Undistort = Annotated[bool, typer.Option(
    "--undistort/--no-undistort",
    help="A model with lens distortion (SIMPLE_RADIAL, OPENCV, fisheye...) is undistorted through pycolmap into "
         "OUTPUT_undistorted/ (images/ + PINHOLE sparse/0) and used from there; with --no-undistort it is refused.")]
Debug = Annotated[bool, typer.Option("--debug", help="Show tracebacks on errors. (default: off)")]
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="Only warnings and errors on stderr. (default: off)")]
Json = Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout. (default: off)")]


def precision_option(networks: str, ignored: str = "") -> Any:
    """The ``--precision`` option type of a command: the ``networks`` it sets, then the sentence ``ignored`` saying
    what does not use it (the policy itself is :func:`twoxplat.runtime.resolve_precision`)."""
    return Annotated[str, typer.Option("--precision", help=(
        f"{networks}: auto | fp32 | bf16 (autocast, on the CPU too: faster there than fp32, less exact)."
        + (f" {ignored}" if ignored else "")), show_default="auto: bf16 on CUDA, fp32 on CPU")]
def masks_option(use: str) -> Any:
    """The ``--masks DIR`` option type of a command; ``use`` says what the command does with the masks."""
    return Annotated[Optional[Path], typer.Option("--masks", help=(
        "Folder of masks, one per image: DIR/<image name>.png (COLMAP's convention: IMG_1.jpg -> IMG_1.jpg.png), "
        f"the image's stored size; black = ignored, any other value (white) = kept. {use} A missing, unreadable, "
        "wrongly sized or all-black mask is exit 3."), show_default="none: every pixel counts")]


LpipsWeights = Annotated[Optional[Path], typer.Option(
    "--lpips-weights", help="LPIPS v0.1 VGG heads vgg.pth, file or folder (default: $TWOXPLAT_LPIPS_WEIGHTS, "
    "else an installed lpips package's copy).", show_default=False)]
Vgg16Weights = Annotated[Optional[Path], typer.Option(
    "--vgg-weights", help="torchvision vgg16-397923af.pth, file or folder (default: $TWOXPLAT_VGG16_WEIGHTS, "
    "else $TORCH_HOME/hub/checkpoints).", show_default=False)]


def parse_floats(text: str, count: int, option: str, meaning: str,
                 lo: float = -math.inf, hi: float = math.inf) -> tuple[float, ...]:
    """``"1,0.5,0"`` -> ``(1.0, 0.5, 0.0)``; a :class:`UsageError` naming ``option`` unless ``count`` finite
    numbers in ``[lo, hi]``."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count or not all(math.isfinite(v) and lo <= v <= hi for v in values):
        raise UsageError(f"{option} {text!r}: expected {count} comma-separated numbers ({meaning})")
    return values


#: Largest image side any stage accepts: beyond it every expert runs out of memory (and pycolmap's int options end).
MAX_RESOLUTION = 16384


def check_range(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
                hi_open: bool = False) -> Callable[[Any], Any]:
    """A typer ``callback`` refusing numbers outside the range at parse time (exit 2); ``None`` (not given)
    passes. For open bounds, which typer's ``min``/``max`` cannot express; state the range in the option's help."""
    def callback(value):
        if value is None:
            return value
        bad = not math.isfinite(value) if isinstance(value, float) else False
        if lo is not None:
            bad |= value <= lo if lo_open else value < lo
        if hi is not None:
            bad |= value >= hi if hi_open else value > hi
        if bad:
            left = "" if lo is None else f"{lo:g} {'<' if lo_open else '<='} "
            right = "" if hi is None else f" {'<' if hi_open else '<='} {hi:g}"
            raise typer.BadParameter(f"{value:g} is outside {left}x{right}")
        return value

    return callback


def zero_or_at_least(low: int, high: int | None = None) -> Callable[[Any], Any]:
    """A typer ``callback`` for counts where 0 means "off": 0 or ``low``..``high`` (exit 2 otherwise)."""
    def callback(value):
        if value is not None and value != 0 and (value < low or (high is not None and value > high)):
            span = f">= {low}" if high is None else f"in {low}..{high}"
            raise typer.BadParameter(f"{value} is neither 0 (off) nor {span}")
        return value

    return callback


def background_option(value: str) -> tuple[float, float, float]:
    """``--background R,G,B`` with each channel in [0, 1]."""
    return parse_floats(value, 3, "--background", "RGB, each in [0, 1], e.g. 1,1,1", 0.0, 1.0)


def _one_line(exc: BaseException) -> str:
    """An error's message on one line (messages quoting other libraries may span several)."""
    return " ".join(str(exc).split())


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _terminate_like_ctrl_c() -> None:
    """SIGTERM (``kill``, ``timeout``, job schedulers) ends a command as Ctrl-C does: temporaries removed, one line.

    pycolmap's logging library installs a handler that prints a native stack trace of some forty lines instead;
    it is imported here first so that ours replaces it.
    """
    import signal

    import pycolmap  # noqa: F401

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_interrupt)


def execute(fn: Callable[..., Any], *, seed: int, debug: bool, quiet: bool, **kwargs: Any) -> Any:
    """Seed, run ``fn(**kwargs)`` with its messages printed on stderr (:func:`twoxplat.console.output`; ``quiet``:
    warnings only), and map failures to a one-line message and a documented exit code."""
    seed_everything(seed)
    _terminate_like_ctrl_c()
    try:
        with console.output(quiet=quiet):
            return fn(**kwargs)
    except TwoxplatError as exc:
        if debug:
            traceback.print_exc()
        print(f"2xplat: error: {_one_line(exc)}", file=sys.stderr)
        raise typer.Exit(exc.exit_code) from None
    except MemoryError:
        if debug:
            traceback.print_exc()
        print("2xplat: error: out of memory (try fewer views, a lower resolution or --device cuda)", file=sys.stderr)
        raise typer.Exit(EXIT_OUT_OF_MEMORY) from None
    except KeyboardInterrupt:
        print("2xplat: interrupted", file=sys.stderr)
        raise typer.Exit(130) from None
    except OSError as exc:  # the file system failed us mid-way (disk full, read-only, permissions)
        if debug:
            traceback.print_exc()
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"2xplat: error: {where}{exc.strerror or exc} (nothing was written there)", file=sys.stderr)
        raise typer.Exit(EXIT_BAD_INPUT) from None
    except Exception as exc:  # noqa: BLE001 - the last line of defence of a CLI
        if debug:
            traceback.print_exc()
        else:
            print(f"2xplat: internal error: {type(exc).__name__}: {_one_line(exc)} "
                  "(rerun with --debug for a traceback)",
                  file=sys.stderr)
        raise typer.Exit(EXIT_INTERNAL) from None


def print_json(data: Any) -> None:
    """Machine-readable result on stdout."""
    json.dump(data, sys.stdout, indent=2, sort_keys=False, default=str)
    sys.stdout.write("\n")
