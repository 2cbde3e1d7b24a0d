"""Split files (Monodepth2 format) and rig ids.

A split is a folder with ``train_files.txt``, ``val_files.txt`` and ``test_files.txt``. Each KITTI
line is ``<date>/<drive> <frame> <l|r>`` (Monodepth2); each Cityscapes line is ``<city> <name>``.
``resolve_split_dir`` looks for ``<data-path>/splits/NAME`` first, then for the shipped standard
lists (package data ``fumet/data/split_lists/NAME``: ``eigen_zhou``, ``eigen``, ``eigen_benchmark``,
``benchmark``, ``cityscapes_preprocessed``, ``cityscapes``; origins in its README), then takes NAME
as a path.

Rig ids say which frames share one camera height (DESIGN section 6): per sequence (``<date>/<drive>``),
per rig (``<date>``: KITTI recorded every drive of a day with one mounting), or from a mapping file
with lines ``<sequence-or-date> <rig id>`` (the longest matching prefix wins; ``#`` starts a comment).
"""

from __future__ import annotations

import importlib.resources
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

SplitPart = Literal["train", "val", "test"]
RigMode = Literal["sequence", "rig"]


@dataclass(frozen=True)
class FrameRecord:
    """One training frame: its sequence folder (relative to the data path), index, camera side, rig."""

    folder: str
    frame_index: int
    side: str
    rig_id: str

    @property
    def key(self) -> str:
        """Stable text key of the frame, e.g. ``2011_09_26/2011_09_26_drive_0001_sync 42 l``."""
        return f"{self.folder} {self.frame_index} {self.side}"


SHIPPED_SPLITS = (
    "benchmark",
    "cityscapes",
    "cityscapes_preprocessed",
    "eigen",
    "eigen_benchmark",
    "eigen_zhou",
)


def shipped_split_dir(split: str) -> Path:
    """Where the shipped list ``split`` lives in this install (it may not exist for other names)."""
    return Path(str(importlib.resources.files("fumet.data") / "split_lists" / split))


def resolve_split_dir(data_path: Path, split: str) -> Path:
    """Folder holding ``{train,val,test}_files.txt`` for ``split``; raises naming every place tried."""
    candidates = [
        Path(data_path) / "splits" / split,
        shipped_split_dir(split),
        Path(split),
    ]
    for cand in candidates:
        if (cand / "train_files.txt").is_file() or (cand / "test_files.txt").is_file():
            return cand
    tried = ", ".join(str(c) for c in candidates)
    raise FileNotFoundError(f"split {split!r} not found: no train_files.txt/test_files.txt in {tried}")


def read_split_lines(split_dir: Path, part: SplitPart) -> list[list[str]]:
    """Non-empty, non-comment lines of ``<part>_files.txt``, each split on whitespace."""
    path = Path(split_dir) / f"{part}_files.txt"
    if not path.is_file():
        raise FileNotFoundError(f"split file missing: {path}")
    rows = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            rows.append(line.split())
    return rows


def read_rig_map(path: Path) -> dict[str, str]:
    """Read a rig mapping file: lines ``<sequence-or-date> <rig id>``."""
    mapping: dict[str, str] = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2:
            raise ValueError(f"{path}:{n}: expected '<sequence-or-date> <rig id>', got {line!r}")
        mapping[parts[0].rstrip("/")] = parts[1]
    return mapping


def rig_id_for(folder: str, mode: RigMode = "sequence", mapping: Mapping[str, str] | None = None) -> str:
    """Rig id of a sequence folder ``<date>/<drive>`` (or ``<city>``).

    With ``mapping``, the longest key that equals ``folder`` or is a path prefix of it wins;
    a folder no key matches raises ``KeyError``. Without it, ``mode`` decides: ``sequence`` keeps the
    whole folder, ``rig`` its first path component (the KITTI date).
    """
    folder = folder.strip("/")
    if mapping:
        best = None
        for key in mapping:
            if (folder == key or folder.startswith(key + "/")) and (best is None or len(key) > len(best)):
                best = key
        if best is None:
            raise KeyError(f"no rig id for sequence {folder!r} in the rig mapping")
        return mapping[best]
    if mode == "sequence":
        return folder
    if mode == "rig":
        return folder.split("/", 1)[0]
    raise ValueError(f"rig mode must be 'sequence' or 'rig', got {mode!r}")
