"""The repository stands alone: nothing in it reads or names the team's ``../shared`` shelf."""

from __future__ import annotations

import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PATTERNS = ("../shared", '"shared" / "fixtures"', 'parent / "shared"', "shared/fixtures", "shared/DESIGN")


def tracked_text_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout
        names = out.splitlines()
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: walk the tree
        names = [str(p.relative_to(REPO)) for p in REPO.rglob("*") if p.is_file() and ".venv" not in p.parts]
    files = []
    for name in names:
        path = REPO / name
        if path.is_file() and path.suffix not in {".png", ".jpg", ".onnx", ".pt", ".npz", ".npy"}:
            files.append(path)
    return files


def test_no_file_names_the_shared_shelf() -> None:
    offenders = []
    for path in tracked_text_files():
        if path == Path(__file__).resolve():
            continue
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        offenders += [f"{path.relative_to(REPO)}: {p}" for p in PATTERNS if p in text]
    assert not offenders, offenders


def test_the_real_kitti_frame_ships_with_its_licence() -> None:
    root = REPO / "tests" / "data" / "kitti_object"
    assert (root / "training" / "image_2" / "000008.png").is_file()
    assert "CC BY-NC-SA 3.0" in (root / "README.md").read_text()
