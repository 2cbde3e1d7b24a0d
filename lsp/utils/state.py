"""Exact-resume state: RNG streams and atomic checkpoint writes."""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch


def capture_rng() -> dict[str, Any]:
    """Python, numpy and torch (CPU and every CUDA device) RNG states of this process."""
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng`."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def atomic_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` to ``<path>.tmp`` then ``os.replace``: a reader never sees a half-written file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_torch_file(
    path: str | Path, what: str, map_location: str | torch.device = "cpu", keys: tuple[str, ...] = ()
) -> dict[str, Any]:
    """``torch.load`` a checkpoint dict, with one-line errors naming ``what`` and the file.

    Raises ``FileNotFoundError`` when ``path`` is missing and ``ValueError`` when it is not a torch
    file (truncated, corrupt, another format) or lacks one of ``keys``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path}: no such file")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # pickle, zip and torch errors alike: not a readable checkpoint
        reason = " ".join(f"{type(exc).__name__}: {exc}".split())[:200]
        raise ValueError(f"{what} {path}: not a readable torch file ({reason})") from None
    if not isinstance(ckpt, dict):
        raise ValueError(f"{what} {path}: holds a {type(ckpt).__name__}, not a checkpoint dict")
    missing = [k for k in keys if k not in ckpt]
    if missing:
        raise ValueError(f"{what} {path}: missing {', '.join(missing)} (keys: {', '.join(map(str, ckpt))})")
    return ckpt


#: Files whose presence means a folder holds a run (checkpoints, the metrics log).
RUN_MARKERS = ("last.pt", "best.pt", "metrics.jsonl")


def resolve_resume(resume: str | bool | None, out: str | Path, name: str = "last.pt") -> Path | None:
    """The checkpoint a ``--resume`` value names: None (a fresh run), ``auto`` (``<out>/<name>``) or a path.

    Both trainers share this meaning. ``True`` is ``auto``. Raises ``FileNotFoundError`` when the
    checkpoint to resume from does not exist: nothing is silently started from scratch.
    """
    if resume is None or resume is False or resume == "":
        return None
    path = Path(out) / name if resume is True or resume == "auto" else Path(resume)
    if not path.is_file():
        raise FileNotFoundError(f"--resume {resume}: no checkpoint {path} to resume from")
    return path


def prepare_run_folder(out: str | Path, resuming: bool, overwrite: bool) -> Path:
    """Create ``out``; refuse to start a fresh run over an existing one unless ``overwrite``.

    A folder holds a run when it has one of :data:`RUN_MARKERS`. With ``overwrite`` those files
    (and ``tb/``) are removed first, so two runs never mix in one ``metrics.jsonl``.
    """
    out = Path(out)
    held = [m for m in RUN_MARKERS if (out / m).exists()]
    if held and not resuming:
        if not overwrite:
            raise FileExistsError(
                f"{out} already holds a run ({', '.join(held)}): pass --resume auto to continue it, "
                "--overwrite to replace it, or another --out"
            )
        for marker in held:
            (out / marker).unlink()
        if (out / "tb").is_dir():
            import shutil

            shutil.rmtree(out / "tb")
    out.mkdir(parents=True, exist_ok=True)
    return out
