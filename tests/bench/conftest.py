"""Shared fixtures of the benchmark tests: a tiny untrained LSP exported by ``lsp.export``."""

from __future__ import annotations

from pathlib import Path

import pytest

FIXTURE_KITTI = Path(__file__).resolve().parents[1] / "data" / "kitti_object"
TINY_INPUT_PX = 32


def _export_tiny(tmp: Path, dims: tuple[str, ...], name: str) -> Path:
    import torch

    from lsp.export import export_onnx, random_masked_crops
    from lsp.model import create_model

    torch.manual_seed(0)
    model = create_model("convnextv2_atto", dims=dims, input_size=TINY_INPUT_PX, hidden_dim=16)
    ckpt = tmp / f"{name}.pt"
    torch.save(
        {"model_config": model.config.to_dict(), "model": model.state_dict(), "config_hash": "test"}, ckpt
    )
    out = tmp / f"{name}.onnx"
    export_onnx(ckpt, out, crops=random_masked_crops(2, seed=0))
    return out


@pytest.fixture(scope="session")
def tiny_onnx(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained ConvNeXt V2 atto LSP (height, width, length) at 32 px, as ONNX."""
    return _export_tiny(tmp_path_factory.mktemp("lsp"), ("height", "width", "length"), "tiny_lsp")


@pytest.fixture(scope="session")
def tiny_onnx_height(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The height-only variant of ``tiny_onnx``."""
    return _export_tiny(tmp_path_factory.mktemp("lsp_h"), ("height",), "tiny_lsp_height")


@pytest.fixture(scope="session")
def kitti_fixture() -> Path:
    if not FIXTURE_KITTI.is_dir():
        pytest.skip(f"KITTI fixture missing at {FIXTURE_KITTI}")
    return FIXTURE_KITTI
