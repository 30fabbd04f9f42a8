"""What every CLI shares: ``-v/--verbose`` and the logging it sets up."""

from __future__ import annotations

import argparse
import logging


def add_verbose(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="log what the run decides (-v) and every rejected factor (-vv)",
    )


def setup_logging(verbose: int) -> None:
    """Warnings by default; -v: info; -vv: debug (lvo's loggers only)."""
    level = logging.WARNING if verbose <= 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(format="%(levelname)s %(name)s: %(message)s", level=logging.WARNING)
    logging.getLogger("lvo").setLevel(level)
