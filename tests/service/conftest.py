"""Fixtures of the service tests: a tiny exported LSP, KITTI crops, and real uvicorn servers.

The model is a random-init ConvNeXt V2 atto at 64 px (seeded): its numbers mean nothing, but the
export, the runtime and the service treat it exactly as a trained model.
"""

from __future__ import annotations

import io
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from service.testing import LiveServer

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:  # makes ``service_doubles`` importable
    sys.path.insert(0, _HERE)

REPO = Path(__file__).resolve().parents[2]
KITTI_CANDIDATES = (REPO / "tests" / "data" / "kitti_object",)
INPUT_SIZE = 64


def kitti_root() -> Path:
    """The real KITTI object frame (000008, six cars): $LSP_KITTI_FIXTURE or the known locations."""
    env = os.environ.get("LSP_KITTI_FIXTURE")
    for root in ((Path(env),) if env else ()) + KITTI_CANDIDATES:
        if (root / "training" / "label_2" / "000008.txt").is_file():
            return root
    pytest.fail(f"KITTI fixture frame 000008 not found in {[str(p) for p in KITTI_CANDIDATES]}")


def png_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


@pytest.fixture(scope="session")
def kitti_crops() -> list[tuple[np.ndarray, np.ndarray]]:
    """The six Car crops of KITTI frame 000008, each (RGB uint8, bool box mask)."""
    from lsp.export import crops_from_kitti_frame

    crops = crops_from_kitti_frame(kitti_root())
    assert len(crops) == 6
    return crops


@pytest.fixture(scope="session")
def exported(tmp_path_factory: pytest.TempPathFactory, kitti_crops: list) -> dict[str, Path]:
    """A checkpoint per the lsp-train contract and its lsp-export outputs (fp32 + static int8, its
    variants timed briefly: their speeds mean little here, the gate and the graph do)."""
    import torch

    from lsp.export import export_onnx, random_masked_crops
    from lsp.model import create_model
    from lsp.quantize import synthetic_crops

    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("lsp_model")
    model = create_model("convnextv2_atto", input_size=INPUT_SIZE)
    ckpt = root / "tiny.pt"
    torch.save(
        {
            "model_config": model.config.to_dict(),
            "model": model.state_dict(),
            "config": {"test": True},
            "config_hash": "0123456789ab",
            "epoch": 0,
            "step": 0,
        },
        ckpt,
    )
    result = export_onnx(
        ckpt,
        root / "tiny.onnx",
        int8=True,
        crops=list(kitti_crops) + random_masked_crops(4, seed=1),
        int8_calibration=list(kitti_crops) + synthetic_crops(8, seed=101, size_px=96),
        int8_synthetic_eval=synthetic_crops(8, seed=202, size_px=96),
        int8_seconds=0.3,
    )
    return {"checkpoint": ckpt, "onnx": result.onnx_path, "int8": result.int8_path, "result": result}


@pytest.fixture(scope="session")
def prior(exported: dict) -> object:
    from lsp.runtime import SizePrior

    return SizePrior(exported["onnx"], threads=1)


@pytest.fixture
def serve() -> Iterator[Callable[..., LiveServer]]:
    """``serve(settings, predictor)`` starts an app on loopback; stopped at the test's end."""
    from service.app import create_app

    servers: list[LiveServer] = []

    def start(settings: object, predictor: object | None = None) -> LiveServer:
        server = LiveServer(create_app(settings, predictor)).start()
        servers.append(server)
        return server

    yield start
    for s in servers:
        s.stop()


@pytest.fixture(scope="module")
def server(exported: dict) -> Iterator[LiveServer]:
    """The default service (no token, default limits but max_items 8) on the tiny model."""
    from service.app import create_app
    from service.settings import Settings

    settings = Settings(model_path=exported["onnx"], threads=1, max_items=8, max_wait_ms=2)
    live = LiveServer(create_app(settings)).start()
    yield live
    live.stop()


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "venv: builds a fresh venv with only the serving extra (~1 min)")
