"""Errors with documented exit codes.

Every stage raises a subclass of :class:`TwoxplatError`; the CLI prints its one-line message to stderr and
exits with its ``exit_code`` (a traceback only with ``--debug``).
"""

from __future__ import annotations

#: Exit codes shared by every subcommand (also listed in ``2xplat --help``).
EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_BAD_INPUT = 3
EXIT_OUTPUT_EXISTS = 4
EXIT_MISSING_WEIGHTS = 5
EXIT_OUT_OF_MEMORY = 6
EXIT_NOT_AVAILABLE = 7
EXIT_RECONSTRUCTION_FAILED = 8

EXIT_CODES_HELP = (
    "Exit codes: 0 ok, 1 internal error, 2 usage error, 3 bad input, 4 output exists (use --overwrite), "
    "5 missing model weights, 6 out of memory, 7 feature not available yet, 8 reconstruction failed "
    "(e.g. too few registered views)."
)


# One small class per exit code: their alike shape is deliberate (the one pair `duplicates` reports here).
class TwoxplatError(Exception):
    """Base class: a user-facing error with a one-line message and an exit code."""

    exit_code = EXIT_INTERNAL


class UsageError(TwoxplatError):
    exit_code = EXIT_USAGE


class BadInputError(TwoxplatError):
    """An input file or folder is missing, unreadable or inconsistent."""

    exit_code = EXIT_BAD_INPUT


class OutputExistsError(TwoxplatError):
    exit_code = EXIT_OUTPUT_EXISTS


class MissingWeightsError(TwoxplatError):
    exit_code = EXIT_MISSING_WEIGHTS


class OutOfMemoryError(TwoxplatError):
    exit_code = EXIT_OUT_OF_MEMORY


class NotAvailableError(TwoxplatError):
    """A documented feature that this version does not implement yet."""

    exit_code = EXIT_NOT_AVAILABLE


class ReconstructionError(TwoxplatError):
    exit_code = EXIT_RECONSTRUCTION_FAILED


def bad_input(path, problem: str) -> BadInputError:
    """Build the standard one-line bad-input error: ``<path>: <problem>``."""
    return BadInputError(f"{path}: {problem}")
