"""The LSP client against the real service app (uvicorn on loopback) on a tiny exported ONNX model.

A small ASGI wrapper in front of the real app counts the predict requests and injects faults
(a 503 with Retry-After, or a 422 problem+json) on demand; everything else is the service itself.
"""

from __future__ import annotations

import json
import math
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fumet_scenes import write_world

from fumet.data import KittiRawDataset, resolve_split_dir
from fumet.lsp_client import LocalLSP, LSPClient, LSPRequestError, LSPUnavailableError, collect_car_heights
from service.testing import LiveServer

INPUT_SIZE = 32


class FaultInjector:
    """ASGI middleware: counts POSTs to a predict route; answers the next ``fail_next`` with a fault."""

    def __init__(self, app: Any) -> None:
        self.app = app
        self.predict_posts = 0
        self.fail_next: list[int] = []

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] == "http" and scope["method"] == "POST" and scope["path"].endswith("predict_dims"):
            self.predict_posts += 1
            if self.fail_next:
                status = self.fail_next.pop(0)
                body = json.dumps({"type": "about:blank", "title": "injected", "status": status,
                                   "detail": f"injected {status}"}).encode()  # fmt: skip
                headers = [(b"content-type", b"application/problem+json")]
                if status == 503:
                    headers.append((b"retry-after", b"0"))
                while (await receive()).get("more_body"):
                    pass
                await send({"type": "http.response.start", "status": status, "headers": headers})
                await send({"type": "http.response.body", "body": body})
                return
        await self.app(scope, receive, send)


@pytest.fixture(scope="module")
def onnx_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random-init ConvNeXt V2 atto LSP at 32 px, exported by lsp-export (numbers mean nothing)."""
    import torch

    from lsp.export import export_onnx, random_masked_crops
    from lsp.model import create_model

    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("lsp")
    model = create_model("convnextv2_atto", input_size=INPUT_SIZE)
    ckpt = root / "tiny.pt"
    torch.save({"model_config": model.config.to_dict(), "model": model.state_dict(), "config": {},
                "config_hash": "000000000000", "epoch": 0, "step": 0}, ckpt)  # fmt: skip
    return export_onnx(ckpt, root / "tiny.onnx", crops=random_masked_crops(2)).onnx_path


@pytest.fixture(scope="module")
def service(onnx_model: Path) -> Iterator[tuple[LiveServer, FaultInjector]]:
    from service.app import create_app
    from service.settings import Settings

    app = FaultInjector(create_app(Settings(model_path=onnx_model, threads=1, max_items=8, max_wait_ms=1)))
    live = LiveServer(app).start()
    yield live, app
    live.stop()


def crops(n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        h, w = rng.integers(12, 40, size=2)
        image = rng.integers(0, 255, size=(h, w, 3), dtype=np.uint8)
        mask = np.zeros((h, w), bool)
        mask[2:-2, 3:-3] = True
        out.append((image, mask))
    return out


def test_batches_then_cache_hits(service: tuple[LiveServer, FaultInjector], tmp_path: Path) -> None:
    live, app = service
    items = crops(10)
    client = LSPClient(live.url, batch_size=4, max_concurrency=2, cache_dir=tmp_path)
    before = app.predict_posts
    dims = client.predict(items)
    assert dims.shape == (10, 3) and np.isfinite(dims).all()
    assert app.predict_posts - before == math.ceil(10 / 4)
    assert client.stats.cache_misses == 10 and client.stats.retries == 0
    # A fresh client (a second run) on the same cache asks the service for no prediction.
    again = LSPClient(live.url, batch_size=4, cache_dir=tmp_path)
    before = app.predict_posts
    np.testing.assert_array_equal(again.predict(items), dims)
    assert app.predict_posts == before
    assert again.stats.cache_hits == 10 and again.stats.predict_requests == 0


@pytest.mark.parametrize("request_format", ["multipart", "json"])
def test_service_and_local_model_agree(
    service: tuple[LiveServer, FaultInjector], onnx_model: Path, request_format: str
) -> None:
    live, _ = service
    items = crops(3, seed=5)
    local = LocalLSP(onnx_model)
    remote = LSPClient(live.url, request_format=request_format)
    assert remote.model_version == local.model_version
    np.testing.assert_allclose(remote.predict(items), local.predict(items), rtol=1e-4, atol=1e-4)


def test_retry_after_503(service: tuple[LiveServer, FaultInjector]) -> None:
    live, app = service
    items = crops(3, seed=1)
    client = LSPClient(live.url, batch_size=8, backoff_s=0.01)
    _ = client.model_version
    app.fail_next = [503]
    before = app.predict_posts
    dims = client.predict(items)
    assert app.predict_posts - before == 2  # the 503, then the retried request
    assert client.stats.retries == 1 and client.stats.status_counts.get(503) == 1
    assert np.isfinite(dims).all()


def test_no_retry_after_4xx(service: tuple[LiveServer, FaultInjector]) -> None:
    live, app = service
    client = LSPClient(live.url, batch_size=8, backoff_s=0.01)
    _ = client.model_version
    app.fail_next = [422]
    before = app.predict_posts
    with pytest.raises(LSPRequestError, match=r"422.*injected 422") as info:
        client.predict(crops(2, seed=2))
    assert app.predict_posts - before == 1 and client.stats.retries == 0
    assert info.value.problem["status"] == 422
    # A real 4xx of the service: more crops in one request than it accepts (max_items 8) -> 413.
    greedy = LSPClient(live.url, batch_size=9, backoff_s=0.01)
    before = app.predict_posts
    with pytest.raises(LSPRequestError, match="413"):
        greedy.predict(crops(9, seed=3))
    assert app.predict_posts - before == 1 and greedy.stats.retries == 0


def test_connection_errors_are_retried_then_reported() -> None:
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()  # nothing listens there now
    client = LSPClient(f"http://127.0.0.1:{port}", retries=2, backoff_s=0.01, timeout_s=2)
    with pytest.raises(LSPUnavailableError, match="3 tries"):
        _ = client.model_version
    assert client.stats.requests_sent == 3


def test_collect_car_heights_second_run_asks_nothing(
    service: tuple[LiveServer, FaultInjector], tmp_path: Path
) -> None:
    live, app = service
    root = write_world(tmp_path / "world", sequences=1, frames=6, size=(160, 64))
    ds = KittiRawDataset.from_split(root, resolve_split_dir(root, "synth"), "train", size=(160, 64))
    client = LSPClient(live.url, batch_size=8, cache_dir=tmp_path / "cache")
    table = collect_car_heights(ds, client, show_progress=False)
    assert set(table) == {r.key for r in ds.records}
    for record in ds.records:
        segms, _ = ds.load_masks(record)
        present = np.unique(segms[(segms > 0) & (segms < 100)])
        assert np.isfinite(table[record.key][present - 1]).all()
        assert np.isnan(np.delete(table[record.key], present - 1)).all()
    before = app.predict_posts
    second = collect_car_heights(ds, LSPClient(live.url, cache_dir=tmp_path / "cache"), show_progress=False)
    assert app.predict_posts == before
    for key in table:
        np.testing.assert_array_equal(second[key], table[key])


@pytest.mark.parametrize("source", ["url", "onnx"])
def test_trainer_heights_source(
    service: tuple[LiveServer, FaultInjector], onnx_model: Path, tmp_path: Path, source: str
) -> None:
    import torch

    from fumet.config import TrainConfig
    from fumet.train import DistInfo, load_car_heights, make_dataset

    live, app = service
    root = write_world(tmp_path / "world", sequences=1, frames=6, size=(160, 64))
    cfg = TrainConfig(data_path=str(root), split="synth", out=str(tmp_path / "run"), width=160, height=64,
                      lsp=live.url if source == "url" else str(onnx_model), lsp_batch_size=8)  # fmt: skip
    info = DistInfo(0, 1, 0, torch.device("cpu"))
    ds = make_dataset(cfg, "train", None)
    stats = load_car_heights(cfg, ds, info)
    assert stats["cache_misses"] > 0 and stats["model_version"]
    item = ds[0]
    present = np.unique(item["segms"].numpy()).astype(np.int64)
    present = present[(present > 0) & (present < 100)]
    assert torch.isfinite(item["car_heights_m"][present - 1]).all()
    # The second run (same --out, so the same cache) asks nothing.
    before = app.predict_posts
    again = load_car_heights(cfg, make_dataset(cfg, "train", None), info)
    assert again["cache_misses"] == 0 and again["predict_requests"] == 0 and app.predict_posts == before
