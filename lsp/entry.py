"""Console-script entry points: a missing extra or a user's mistake ends in one line, not a traceback.

Every installed command (``lsp-train``, ``fumet-train``, ...) starts here. This module imports
nothing heavy, so a command of an extra that is not installed (``fumet-train`` in a serve-only
environment) says which extra to install instead of dying on ``import torch``. A mistake of the
user's (a missing or corrupt file, an unwritable folder, a bad value) prints
``<command>: error: <what was wrong>`` on stderr and exits with status 2; ``--debug`` anywhere on
the command line, or ``LSP_DEBUG=1``, shows the full traceback instead.
"""

from __future__ import annotations

import importlib
import os
import pickle
import sys
import zipfile
from collections.abc import Callable
from dataclasses import dataclass

#: What counts as a user's mistake: files (missing, unreadable, unwritable, corrupt) and values.
USER_ERRORS: tuple[type[BaseException], ...] = (
    OSError,
    ValueError,
    pickle.UnpicklingError,
    EOFError,
    zipfile.BadZipFile,
)
#: Top-level packages of this project (a ModuleNotFoundError of one of them is a bug, not an extra).
OWN_PACKAGES = frozenset({"lsp", "fumet", "service", "synth", "benchmarks"})
DEBUG_ENV = "LSP_DEBUG"


@dataclass(frozen=True)
class Command:
    """One console script: its name, where its ``main(argv)`` lives, and the extra it needs."""

    prog: str
    target: str  # "package.module:function"
    extra: str


COMMANDS = {
    c.prog: c
    for c in (
        Command("lsp-train", "lsp.train:main", "train"),
        Command("lsp-augment-preview", "lsp.augment_preview:main", "train"),
        Command("lsp-export", "lsp.export:main", "train"),
        Command("lsp-bench", "lsp.bench:main", "serve"),
        Command("lsp-serve", "service.main:main", "serve"),
        Command("lsp-synth", "synth.lsp_synth:main", "train"),
        Command("fumet-synth", "synth.fumet_synth:main", "train"),
        Command("fumet-train", "fumet.train:main", "train"),
        Command("fumet-pretrain", "fumet.pretrain:main", "train"),
        Command("fumet-eval", "fumet.evaluate:main", "train"),
        Command("fumet-calibrate", "fumet.calibrate:main", "train"),
        Command("fumet-export-gt", "fumet.evaluate:export_gt_main", "train"),
        Command("fumet-predict", "fumet.predict:main", "train"),
    )
}


def one_line(exc: BaseException) -> str:
    """The exception as one line: its message (or its type), newlines folded."""
    text = str(exc).strip() or type(exc).__name__
    if isinstance(exc, OSError) and exc.filename is not None and str(exc.filename) not in text:
        text = f"{exc.filename}: {text}"
    return " ".join(text.split())


def run(prog: str, argv: list[str] | None = None) -> int:
    """Run the command ``prog`` on ``argv`` (default ``sys.argv[1:]``); returns its exit status."""
    command = COMMANDS[prog]
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args or os.environ.get(DEBUG_ENV, "") not in ("", "0")
    args = [a for a in args if a != "--debug"]
    module_name, func_name = command.target.split(":")
    try:
        main: Callable[[list[str]], int | None] = getattr(importlib.import_module(module_name), func_name)
    except ModuleNotFoundError as exc:
        missing = (exc.name or "").split(".")[0]
        if debug or missing in OWN_PACKAGES:
            raise
        print(
            f"{prog}: needs the '{command.extra}' extra ({missing} is not installed): "
            f"pip install 'lsp-fumet[{command.extra}]'",
            file=sys.stderr,
        )
        return 3
    try:
        status = main(args)
    except USER_ERRORS as exc:
        if debug:
            raise
        hint = f"(--debug or {DEBUG_ENV}=1 for the traceback)"
        print(f"{prog}: error: {one_line(exc)}  {hint}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    return int(status or 0)


def _script(prog: str) -> Callable[[], None]:
    def entry() -> None:
        sys.exit(run(prog))

    entry.__name__ = entry.__qualname__ = prog.replace("-", "_")
    entry.__doc__ = f"Console script ``{prog}``."
    return entry


lsp_train = _script("lsp-train")
lsp_augment_preview = _script("lsp-augment-preview")
lsp_export = _script("lsp-export")
lsp_bench = _script("lsp-bench")
lsp_serve = _script("lsp-serve")
lsp_synth = _script("lsp-synth")
fumet_synth = _script("fumet-synth")
fumet_train = _script("fumet-train")
fumet_pretrain = _script("fumet-pretrain")
fumet_eval = _script("fumet-eval")
fumet_calibrate = _script("fumet-calibrate")
fumet_export_gt = _script("fumet-export-gt")
fumet_predict = _script("fumet-predict")
