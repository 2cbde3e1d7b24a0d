"""The standard split lists ship as package data and resolve by name in any install."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from fumet.data.splits import SHIPPED_SPLITS, read_split_lines, resolve_split_dir

ROOT = Path(__file__).resolve().parents[2]

# Line counts of the published lists (Monodepth2 and the official FUMET code).
EXPECTED_LINES = {
    ("eigen_zhou", "train"): 39810,
    ("eigen_zhou", "val"): 4424,
    ("eigen", "test"): 697,
    ("eigen_benchmark", "test"): 652,
    ("benchmark", "test"): 500,
    ("cityscapes_preprocessed", "train"): 69731,
    ("cityscapes_preprocessed", "val"): 7621,
    ("cityscapes", "test"): 1525,  # the last line has no newline
}


@pytest.mark.parametrize(("split", "part"), sorted(EXPECTED_LINES))
def test_shipped_split_resolves_anywhere(split: str, part: str, tmp_path: Path) -> None:
    split_dir = resolve_split_dir(tmp_path / "no-data-here", split)
    rows = read_split_lines(split_dir, part)  # type: ignore[arg-type]
    assert len(rows) == EXPECTED_LINES[(split, part)]
    if split.startswith("eigen"):
        folder, frame, side = rows[0]
        assert folder.count("/") == 1 and frame.isdigit() and side in ("l", "r")


def test_data_path_splits_win_and_a_path_works(tmp_path: Path) -> None:
    own = tmp_path / "data" / "splits" / "eigen_zhou"
    own.mkdir(parents=True)
    (own / "train_files.txt").write_text("2011_09_26/2011_09_26_drive_0001_sync 5 l\n")
    assert resolve_split_dir(tmp_path / "data", "eigen_zhou") == own
    assert resolve_split_dir(tmp_path / "elsewhere", str(own)) == own
    with pytest.raises(FileNotFoundError, match="split 'nope' not found"):
        resolve_split_dir(tmp_path, "nope")


def test_wheel_carries_the_split_lists(tmp_path: Path) -> None:
    """A non-editable install gets the lists: they are in the built wheel."""
    cmd = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation"]
    cmd += ["-w", str(tmp_path)]
    subprocess.run([*cmd, str(ROOT)], check=True, capture_output=True, timeout=300)
    (wheel,) = tmp_path.glob("*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for split in SHIPPED_SPLITS:
        assert any(n.startswith(f"fumet/data/split_lists/{split}/") for n in names), split
    assert "fumet/data/split_lists/README.md" in names
