"""What every command-line tool of the project shares: one readable log format."""

from __future__ import annotations

import logging

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def configure_logging(level: int | str = logging.INFO, prefix: str = "") -> None:
    """Log to stderr as ``time LEVEL logger: message``; ``prefix`` (e.g. ``[rank 1] ``) goes first."""
    logging.basicConfig(level=level, format=f"%(asctime)s %(levelname)s {prefix}%(name)s: %(message)s")
