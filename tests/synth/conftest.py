"""Small synthetic data sets rendered once per test session (kept small: the whole area runs in < 2 min)."""

from __future__ import annotations

from pathlib import Path

import pytest

from synth import fumet_synth, lsp_synth

FUMET_ARGS = ["--sequences", "3", "--frames", "12", "--seed", "5", "--width", "320", "--height", "96",
              "--camera-heights", "1.25,1.95", "--kitti-object", "3", "--kitti-width", "621",
              "--kitti-height", "188"]  # fmt: skip
LSP_ARGS = ["--images", "30", "--seed", "11"]


@pytest.fixture(scope="session")
def fumet_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fumet")
    assert fumet_synth.main(["--out", str(out), *FUMET_ARGS]) == 0
    return out


@pytest.fixture(scope="session")
def lsp_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("lsp")
    assert lsp_synth.main(["--out", str(out), *LSP_ARGS]) == 0
    return out


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file under root (relative path -> bytes)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
