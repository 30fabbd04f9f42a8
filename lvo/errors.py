"""User-facing errors and the one place that turns them into a clean CLI exit.

Every piece of bad input (a malformed file, a missing sequence, a bad flag value) raises
:class:`InputError` naming the file and, where there is one, the line.  The CLIs wrap their
body in :func:`cli_entry`, which prints the message on one line to stderr and exits with
status 2, without a traceback.
"""
from __future__ import annotations

import functools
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


def cli_entry(fn: Callable[..., int | None]) -> Callable[..., int]:
    """Decorate a CLI ``main``: InputError -> one line on stderr and exit status 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs) -> int:
        try:
            rc = fn(*args, **kwargs)
        except InputError as exc:
            print(f"error: {exc}", file=sys.stderr)
            raise SystemExit(EXIT_BAD_INPUT)
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            raise SystemExit(130)
        return 0 if rc is None else int(rc)

    return wrapper
