"""What every command-line tool of the project shares: one readable log format."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def configure_logging(level: int | str = logging.INFO, prefix: str = "") -> None:
    """Log to stderr as ``time LEVEL logger: message``; ``prefix`` (e.g. ``[rank 1] ``) goes first."""
    logging.basicConfig(level=level, format=f"%(asctime)s %(levelname)s {prefix}%(name)s: %(message)s")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` with each flag's default, said once.

    argparse's defaults formatter appends ``(default: X)`` to every option; this one leaves out
    what would mislead or repeat: a help text that already states its default, a ``None`` default
    (nothing set), and on/off switches (``store_true``/``store_false``: the flag's presence is the
    value, so ``--no-progress (default: True)`` would read backwards).
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if "%(default)" in text or "(default" in text or action.default in (None, argparse.SUPPRESS):
            return text
        if isinstance(action, argparse._StoreTrueAction | argparse._StoreFalseAction):
            return text
        return super()._get_help_string(action)


def add_run_folder_args(parser: argparse.ArgumentParser) -> None:
    """``--resume [CHECKPOINT|auto]`` and ``--overwrite``, with the meaning both trainers share
    (see :func:`lsp.utils.state.resolve_resume` and :func:`lsp.utils.state.prepare_run_folder`)."""
    parser.add_argument(
        "--resume",
        nargs="?",
        const="auto",
        default=None,
        metavar="CHECKPOINT|auto",
        help="continue exactly from a last.pt/best.pt (auto, or the flag alone: <out>/last.pt)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace a run already in --out")


def tensorboard_writer(folder: Path) -> Any:
    """A ``SummaryWriter`` on ``folder``, or None (with a log line) when tensorboard is missing."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        logging.getLogger(__name__).info(
            "tensorboard is not installed: no event files (pip install tensorboard)"
        )
        return None
    return SummaryWriter(str(folder))
