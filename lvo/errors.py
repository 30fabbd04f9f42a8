"""User-facing errors and the one place that turns them into a clean CLI exit.

Every piece of bad input (a malformed file, a missing sequence, a bad flag value) raises
:class:`InputError` naming the file and, where there is one, the line.  The CLIs wrap their
body in :func:`cli_entry`, which prints the message on one line to stderr and exits with
status 2, without a traceback.
"""

from __future__ import annotations

import functools
import math
import sys
from collections.abc import Callable
from pathlib import Path


class InputError(Exception):
    """Bad user input: a message, the file it came from and optionally the line (1-based)."""

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        self.message = message
        self.path = None if path is None else str(path)
        self.line = line
        super().__init__(str(self))

    def __str__(self) -> str:
        where = ""
        if self.path is not None:
            where = self.path if self.line is None else f"{self.path}:{self.line}"
            where += ": "
        return where + self.message


EXIT_BAD_INPUT = 2


def int_in_range(value, lo: int, hi: int, what: str, path: str | Path | None = None, line: int | None = None) -> int:
    """``value`` (an int, or text / a float holding one) as an int in ``[lo, hi]``.

    Anything else (a bool, a fraction, NaN, text that is not a number, a value out of range)
    raises :class:`InputError` naming ``what`` (a flag or a key) and ``path``.
    """
    try:
        if isinstance(value, bool):
            raise ValueError
        number = float(value)
        if not math.isfinite(number) or number != int(number):
            raise ValueError
        result = int(number) if not isinstance(value, int) else value
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{what} must be an integer in [{lo}, {hi}], got {value!r}", path, line) from None
    if not lo <= result <= hi:
        raise InputError(f"{what} must be an integer in [{lo}, {hi}], got {value!r}", path, line)
    return result


def float_in_range(
    value,
    lo: float,
    hi: float,
    what: str,
    path: str | Path | None = None,
    line: int | None = None,
    lo_open: bool = False,
) -> float:
    """``value`` as a finite float in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``); else InputError."""
    interval = f"{'(' if lo_open else '['}{lo}, {hi}]"
    try:
        if isinstance(value, bool):
            raise ValueError
        number = float(value)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{what} must be a number in {interval}, got {value!r}", path, line) from None
    if not (math.isfinite(number) and (lo < number if lo_open else lo <= number) and number <= hi):
        raise InputError(f"{what} must be a number in {interval}, got {value!r}", path, line)
    return number


def cli_entry(fn: Callable[..., int | None]) -> Callable[..., int]:
    """Decorate a CLI ``main``: InputError -> one line on stderr and exit status 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs) -> int:
        try:
            rc = fn(*args, **kwargs)
        except InputError as exc:
            print(f"error: {exc}", file=sys.stderr)
            raise SystemExit(EXIT_BAD_INPUT) from None
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            raise SystemExit(130) from None
        return 0 if rc is None else int(rc)

    return wrapper
