"""The LSP client against the real service app (uvicorn on loopback) on a tiny exported ONNX model.

A small ASGI wrapper in front of the real app counts the predict requests and injects faults
(a 503 with Retry-After, or a 422 problem+json) on demand; everything else is the service itself.
Another puts two real service apps (two models) behind one port, to play a restart on another model.
The cache tests damage real sqlite files byte by byte.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import socket
import sqlite3
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fumet_scenes import write_world

from fumet.data import KittiRawDataset, resolve_split_dir
from fumet.lsp_client import (
    CACHE_FILE,
    LocalLSP,
    LSPCacheError,
    LSPClient,
    LSPModelChangedError,
    LSPRequestError,
    LSPUnavailableError,
    PredictionCache,
    V2Client,
    collect_car_heights,
    crop_key,
    encode_rgba,
    frame_car_crops,
    make_predictor,
)
from lsp.preprocess import MIN_CROP_PX
from service.testing import LiveServer

INPUT_SIZE = 32
PREDICT_ROUTES = ("predict_dims", "/infer")  # our API's predict route and the v2 protocol's infer
pytestmark = pytest.mark.timeout(120)


class FaultInjector:
    """ASGI middleware: counts POSTs to a predict route; answers the next ``fail_next`` with a fault
    (an entry ``None`` lets that request through to the service)."""

    def __init__(self, app: Any) -> None:
        self.app = app
        self.predict_posts = 0
        self.fail_next: list[int | None] = []

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] == "http" and scope["method"] == "POST" and scope["path"].endswith(PREDICT_ROUTES):
            self.predict_posts += 1
            status = self.fail_next.pop(0) if self.fail_next else None
            if status is not None:
                body = json.dumps({"type": "about:blank", "title": "injected", "status": status,
                                   "detail": f"injected {status}"}).encode()  # fmt: skip
                headers = [(b"content-type", b"application/problem+json")]
                if status in (429, 503):
                    headers.append((b"retry-after", b"0"))
                while (await receive()).get("more_body"):
                    pass
                await send({"type": "http.response.start", "status": status, "headers": headers})
                await send({"type": "http.response.body", "body": body})
                return
        await self.app(scope, receive, send)


def export_tiny_model(root: Path, seed: int) -> Path:
    """A random-init ConvNeXt V2 atto LSP at 32 px, exported by lsp-export (numbers mean nothing)."""
    import torch

    from lsp.export import export_onnx, random_masked_crops
    from lsp.model import create_model

    torch.manual_seed(seed)
    model = create_model("convnextv2_atto", input_size=INPUT_SIZE)
    ckpt = root / f"tiny{seed}.pt"
    torch.save({"model_config": model.config.to_dict(), "model": model.state_dict(), "config": {},
                "config_hash": "000000000000", "epoch": 0, "step": 0}, ckpt)  # fmt: skip
    return export_onnx(ckpt, root / f"tiny{seed}.onnx", crops=random_masked_crops(2)).onnx_path


@pytest.fixture(scope="module")
def onnx_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_tiny_model(tmp_path_factory.mktemp("lsp"), seed=0)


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


@pytest.mark.parametrize("image_format", ["webp", "png"])
@pytest.mark.parametrize("request_format", ["multipart", "json"])
def test_service_and_local_model_agree(
    service: tuple[LiveServer, FaultInjector], onnx_model: Path, request_format: str, image_format: str
) -> None:
    live, _ = service
    items = crops(3, seed=5)
    local = LocalLSP(onnx_model)
    remote = LSPClient(live.url, request_format=request_format, image_format=image_format)
    assert remote.model_version == local.model_version
    np.testing.assert_allclose(remote.predict(items), local.predict(items), rtol=1e-4, atol=1e-4)


def test_webp_and_png_crops_prepare_to_the_same_tensor() -> None:
    """Lossless WebP (the client's default) may recolour fully transparent pixels; the service whitens
    them, so it prepares exactly the tensor it prepares from the PNG."""
    from lsp.preprocess import CropSpec
    from service.decoding import DecodeLimits, RawItem, prepare_items

    items = crops(4, seed=8)
    limits, spec = DecodeLimits(max_pixels=1 << 24, max_request_pixels=1 << 26), CropSpec(input_size=48)
    prepared = {
        fmt: prepare_items(
            [RawItem(encode_rgba(c, fmt), None, str(i)) for i, c in enumerate(items)], spec, limits
        )
        for fmt in ("webp", "png")
    }
    np.testing.assert_array_equal(prepared["webp"], prepared["png"])
    with pytest.raises(ValueError, match="image_format must be one of webp, png, got 'gif'"):
        encode_rgba(items[0], "gif")
    with pytest.raises(ValueError, match="image_format must be one of webp, png, got 'jpeg'"):
        LSPClient("http://127.0.0.1:9", image_format="jpeg")


@pytest.mark.parametrize("status", [503, 429])  # 429: this client had too many requests in flight
def test_retry_after_503(service: tuple[LiveServer, FaultInjector], status: int) -> None:
    live, app = service
    items = crops(3, seed=1)
    client = LSPClient(live.url, batch_size=8, backoff_s=0.01)
    _ = client.model_version
    app.fail_next = [status]
    before = app.predict_posts
    dims = client.predict(items)
    assert app.predict_posts - before == 2  # the refusal, then the retried request
    assert client.stats.retries == 1 and client.stats.status_counts.get(status) == 1
    assert np.isfinite(dims).all()


def test_overload_answers_are_retried_past_the_attempt_limit(
    service: tuple[LiveServer, FaultInjector],
) -> None:
    """503/429 (not served) are retried for ``overload_patience_s``, however many tries; other
    5xx count against ``retries``. A training pass beside a busy service slows down, not fails."""
    live, app = service
    items = crops(3, seed=6)
    client = LSPClient(live.url, batch_size=8, retries=1, backoff_s=0.01)
    _ = client.model_version
    app.fail_next = [503, 429, 503, 503, 503]
    before = app.predict_posts
    dims = client.predict(items)
    assert app.predict_posts - before == 6 and client.stats.retries == 5
    assert np.isfinite(dims).all()
    # Other 5xx: two tries (retries=1), then a one-line error that says how many and how long.
    app.fail_next = [502, 502, 502]
    with pytest.raises(LSPUnavailableError, match=r"failed after 2 tries in [0-9.]+ s: HTTP 502"):
        client.predict(crops(2, seed=7))
    app.fail_next = []
    # An impatient client gives up on overload once its patience is spent.
    impatient = LSPClient(live.url, batch_size=8, retries=0, backoff_s=0.05, overload_patience_s=1.0)
    _ = impatient.model_version
    app.fail_next = [503] * 50
    try:
        with pytest.raises(LSPUnavailableError, match="HTTP 503"):
            impatient.predict(crops(2, seed=8))
    finally:
        app.fail_next = []
    assert 2 <= impatient.stats.status_counts[503] < 50  # stopped by its patience, not the list


def test_adaptive_window_halves_on_overload_and_grows_back() -> None:
    from fumet.lsp_client import _AdaptiveWindow

    window = _AdaptiveWindow(4)
    assert window.allowed == 4
    assert [window.overloaded() for _ in range(4)] == [2, 1, 1, 1]  # halved, never below one
    grown = []
    for _ in range(6):
        window.served()  # + 1/size per answer: 1 -> 2 -> 2.5 -> 2.9 -> 3.24 -> 3.55 -> 3.83
        grown.append(window.allowed)
    assert grown == [2, 2, 2, 3, 3, 3]
    for _ in range(10):
        window.served()
    assert window.size == 4.0  # capped at max_concurrency


def test_requests_in_flight_follow_the_window() -> None:
    """A pass starts no more requests than the window allows, and the window grows as they are served."""
    client = LSPClient("http://127.0.0.1:9", max_concurrency=4)
    client._window.size = 1.0  # as after refusals
    running, at_start = 0, []

    async def work(_: int) -> None:
        nonlocal running
        running += 1
        at_start.append(running)
        await asyncio.sleep(0.02)
        running -= 1

    asyncio.run(client._gather_batches(list(range(12)), work))
    # One alone (window 1), then one as the window reaches 2 while the second still runs, ...
    assert at_start[:3] == [1, 1, 2] and max(at_start) <= 4
    assert client._window.allowed == 4


def test_overload_lowers_concurrency_and_logs_one_summary(
    service: tuple[LiveServer, FaultInjector], caplog: pytest.LogCaptureFixture
) -> None:
    """Refusals (503/429) halve the requests in flight and are logged once per pass, not one
    warning each; other 5xx still warn."""
    live, app = service
    client = LSPClient(live.url, batch_size=2, max_concurrency=4, backoff_s=0.01)
    _ = client.model_version
    app.fail_next = [503, 503]
    with caplog.at_level(logging.DEBUG, logger="fumet.lsp_client"):
        dims = client.predict(crops(16, seed=11))
    assert np.isfinite(dims).all()
    assert client.stats.overload_retries == 2 and client.stats.retries == 2
    assert client.stats.lowest_window == 1 and client._window.allowed >= 2  # grown back while served
    records = [r for r in caplog.records if r.name == "fumet.lsp_client"]
    assert not [r for r in records if r.levelno >= logging.WARNING]
    summary = [r.getMessage() for r in records if r.levelno == logging.INFO and "retried" in r.getMessage()]
    assert len(summary) == 1 and "2 request(s) retried" in summary[0]
    caplog.clear()
    app.fail_next = [502]
    with caplog.at_level(logging.WARNING, logger="fumet.lsp_client"):
        client.predict(crops(2, seed=12))
    assert any("HTTP 502" in r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)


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
    sized = tiny = 0
    for record in ds.records:
        segms, _ = ds.load_masks(record)
        ids, crops = frame_car_crops(np.asarray(ds.load_image(record, 0), np.uint8), segms)
        for car_id, (image, _) in zip(ids, crops, strict=True):
            if min(image.shape[:2]) >= MIN_CROP_PX:  # the service answers: a height
                assert np.isfinite(table[record.key][car_id - 1]), (record.key, car_id)
                sized += 1
            else:  # a car a few pixels tall: never sent (the service would refuse it), no height
                assert np.isnan(table[record.key][car_id - 1]), (record.key, car_id)
                tiny += 1
        present = np.unique(segms[(segms > 0) & (segms < 100)])
        assert np.isnan(np.delete(table[record.key], present - 1)).all()
    assert sized > 0 and tiny > 0 and client.stats.crops_too_small == tiny
    before = app.predict_posts
    second = collect_car_heights(ds, LSPClient(live.url, cache_dir=tmp_path / "cache"), show_progress=False)
    assert app.predict_posts == before
    for key in table:
        np.testing.assert_array_equal(second[key], table[key])


@pytest.mark.parametrize("source", ["url", "v2", "onnx"])
def test_trainer_heights_source(
    service: tuple[LiveServer, FaultInjector], onnx_model: Path, tmp_path: Path, source: str
) -> None:
    import torch

    from fumet.config import TrainConfig
    from fumet.train import DistInfo, load_car_heights, make_dataset

    live, app = service
    root = write_world(tmp_path / "world", sequences=1, frames=6, size=(160, 64))
    cfg = TrainConfig(data_path=str(root), split="synth", out=str(tmp_path / "run"), width=160, height=64,
                      lsp={"url": live.url, "v2": f"v2+{live.url}/lsp"}.get(source, str(onnx_model)),
                      lsp_batch_size=8)  # fmt: skip
    info = DistInfo(0, 1, 0, torch.device("cpu"))
    ds = make_dataset(cfg, "train", None)
    stats = load_car_heights(cfg, ds, info)
    assert stats["cache_misses"] > 0 and stats["model_version"]
    item = ds[0]
    segms, _ = ds.load_masks(ds.records[0])
    ids, crops = frame_car_crops(np.asarray(ds.load_image(ds.records[0], 0), np.uint8), segms)
    sized = [i for i, (image, _) in zip(ids, crops, strict=True) if min(image.shape[:2]) >= MIN_CROP_PX]
    assert sized, "frame 0 needs a car large enough to be sized"
    heights = item["car_heights_m"]
    assert torch.isfinite(heights[torch.tensor(sized) - 1]).all()
    assert int(torch.isfinite(heights).sum()) == len(sized)  # tiny cars get no height
    # The second run (same --out, so the same cache) asks nothing.
    before = app.predict_posts
    again = load_car_heights(cfg, make_dataset(cfg, "train", None), info)
    assert again["cache_misses"] == 0 and again["predict_requests"] == 0 and app.predict_posts == before


# --- the model version of every answer ----------------------------------------------------------


class ModelSwitch:
    """Two real service apps (two models) behind one port, as a service restarted on another model.

    Requests go to ``apps[active]``; once ``switch_after`` predict POSTs have been answered, the
    second app answers everything (``GET /v1/model`` included). The lifespan starts both apps.
    """

    def __init__(self, first: Any, second: Any) -> None:
        self.apps = [first, second]
        self.active = 0
        self.switch_after: int | None = None
        self.predict_posts = 0

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] == "lifespan":
            async with contextlib.AsyncExitStack() as stack:
                await receive()  # lifespan.startup
                for app in self.apps:
                    await stack.enter_async_context(app.router.lifespan_context(app))
                await send({"type": "lifespan.startup.complete"})
                await receive()  # lifespan.shutdown
            await send({"type": "lifespan.shutdown.complete"})
            return
        if scope["type"] == "http" and scope["method"] == "POST" and scope["path"].endswith(PREDICT_ROUTES):
            if self.switch_after is not None and self.predict_posts >= self.switch_after:
                self.active = 1
            self.predict_posts += 1
        await self.apps[self.active](scope, receive, send)


@pytest.fixture()
def two_models(onnx_model: Path, tmp_path: Path) -> Iterator[tuple[LiveServer, ModelSwitch, Path, Path]]:
    from service.app import create_app
    from service.settings import Settings

    other = export_tiny_model(tmp_path, seed=1)
    apps = [
        create_app(Settings(model_path=m, threads=1, max_items=8, max_wait_ms=1)) for m in (onnx_model, other)
    ]
    switch = ModelSwitch(*apps)
    live = LiveServer(switch).start()
    yield live, switch, onnx_model, other
    live.stop()


def test_model_change_mid_pass_stops_and_never_mixes(
    two_models: tuple[LiveServer, ModelSwitch, Path, Path], tmp_path: Path
) -> None:
    live, switch, first_model, second_model = two_models
    first, second = LocalLSP(first_model), LocalLSP(second_model)
    assert first.model_version != second.model_version
    items = crops(8, seed=11)
    keys = [crop_key(c) for c in items]
    client = LSPClient(live.url, batch_size=2, max_concurrency=1, cache_dir=tmp_path / "cache")
    assert client.model_version == first.model_version
    switch.switch_after = 2  # requests 1-2 answered by the first model, then the "restart"
    with pytest.raises(LSPModelChangedError) as info:
        client.predict(items)
    assert (info.value.expected, info.value.got) == (first.model_version, second.model_version)
    assert first.model_version in str(info.value) and second.model_version in str(info.value)
    assert switch.predict_posts == 3  # the fourth batch is never sent
    # Each answer is cached under the version that produced it, and only there.
    cache = PredictionCache(tmp_path / "cache")
    under_first = cache.get_many(first.model_version, keys)
    under_second = cache.get_many(second.model_version, keys)
    assert set(under_first) == set(keys[:4]) and set(under_second) == set(keys[4:6])
    want_first, want_second = first.predict(items), second.predict(items)
    for i, key in enumerate(keys[:4]):
        np.testing.assert_allclose(under_first[key], want_first[i], rtol=1e-4, atol=1e-4)
    for i, key in enumerate(keys[4:6], start=4):
        np.testing.assert_allclose(under_second[key], want_second[i], rtol=1e-4, atol=1e-4)
    # The same client stays on its version: asking again still refuses to mix.
    with pytest.raises(LSPModelChangedError):
        client.predict(items)
    # A new run reads the new version and gets the second model's answers throughout.
    rerun = LSPClient(live.url, batch_size=2, cache_dir=tmp_path / "cache")
    assert rerun.model_version == second.model_version
    np.testing.assert_allclose(rerun.predict(items), want_second, rtol=1e-4, atol=1e-4)
    assert rerun.stats.cache_hits == 2 and rerun.stats.cache_misses == 6


def test_uncached_pass_checks_the_version_too(two_models: tuple[LiveServer, ModelSwitch, Path, Path]) -> None:
    live, switch, _, _ = two_models
    client = LSPClient(live.url, batch_size=2, max_concurrency=1)
    _ = client.model_version
    switch.switch_after = 0
    with pytest.raises(LSPModelChangedError):
        asyncio.run(client.apredict_uncached(crops(2, seed=12)))


# --- a failed pass keeps what it got ------------------------------------------------------------


@pytest.mark.parametrize("fault", ["422", "502-exhausted"])
def test_failed_pass_keeps_answers_and_retry_resumes(
    service: tuple[LiveServer, FaultInjector], onnx_model: Path, tmp_path: Path, fault: str
) -> None:
    live, app = service
    items = crops(8, seed=21)
    client = LSPClient(
        live.url, batch_size=2, max_concurrency=1, retries=2, backoff_s=0.01, cache_dir=tmp_path
    )
    _ = client.model_version
    app.fail_next = [None, None, *([422] if fault == "422" else [502] * 3)]
    before = app.predict_posts
    with pytest.raises(LSPRequestError if fault == "422" else LSPUnavailableError):
        client.predict(items)
    assert app.predict_posts - before == (3 if fault == "422" else 5)  # batch 4 is never sent
    assert not app.fail_next
    # The retry (a new run on the same cache) asks only for the two batches that had no answer.
    retry = LSPClient(live.url, batch_size=2, max_concurrency=1, cache_dir=tmp_path)
    before = app.predict_posts
    dims = retry.predict(items)
    assert app.predict_posts - before == 2
    assert retry.stats.cache_hits == 4 and retry.stats.cache_misses == 4
    np.testing.assert_allclose(dims, LocalLSP(onnx_model).predict(items), rtol=1e-4, atol=1e-4)


# --- a running event loop (a notebook) ----------------------------------------------------------


def test_predict_inside_a_running_event_loop_uses_the_cache(
    service: tuple[LiveServer, FaultInjector], tmp_path: Path
) -> None:
    live, app = service
    items = crops(5, seed=31)
    client = LSPClient(live.url, batch_size=4, cache_dir=tmp_path)

    async def notebook_cell() -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        first = client.predict(items)  # the synchronous call, inside a running loop
        posts = app.predict_posts
        again = client.predict(items)
        awaited = await client.apredict(items)
        return first, again, awaited, app.predict_posts - posts

    before = app.predict_posts
    first, again, awaited, later_posts = asyncio.run(notebook_cell())
    assert app.predict_posts - before == 2 and later_posts == 0
    np.testing.assert_array_equal(again, first)
    np.testing.assert_array_equal(awaited, first)
    assert client.stats.cache_misses == 5 and client.stats.cache_hits == 10


# --- the cache never lies -----------------------------------------------------------------------


def filled_cache(live: LiveServer, cache_dir: Path, n: int = 6) -> tuple[list, np.ndarray, Path]:
    """n crops asked once through a client on ``cache_dir``; returns (crops, dims, the sqlite file)."""
    items = crops(n, seed=41)
    client = LSPClient(live.url, batch_size=8, cache_dir=cache_dir)
    dims = client.predict(items)
    client.cache.close()
    return items, dims, cache_dir / CACHE_FILE


def damage_row(path: Path, version: str, key: str, value: float, how: str) -> None:
    """Damage the cache row of ``key`` in place: a bit of its height, its checksum, or NULLed values."""
    if how == "null":
        with contextlib.closing(sqlite3.connect(path)) as conn:
            conn.execute("UPDATE dims SET height_m = NULL, width_m = NULL WHERE key = ?", (key,))
            conn.commit()
        return
    raw = bytearray(path.read_bytes())
    if how.startswith("value"):
        needle = struct.pack(">d", value)  # sqlite keeps a REAL as a big-endian IEEE double
        pos = raw.find(needle)
        assert pos >= 0 and raw.count(needle) == 1
        if how == "value-bit":
            raw[pos + 1] ^= 0x04  # an exponent-adjacent mantissa bit: the height changes by ~6 %
        else:
            raw[pos : pos + 8] = struct.pack(">d", math.inf)  # a double sqlite would never be given
    else:
        with contextlib.closing(sqlite3.connect(path)) as conn:
            (checksum,) = conn.execute("SELECT checksum FROM dims WHERE key = ?", (key,)).fetchone()
        pos = raw.find(checksum.encode())
        assert pos >= 0
        raw[pos + 5] ^= 0x01
    path.write_bytes(bytes(raw))


@pytest.mark.parametrize("how", ["value-bit", "value-inf", "checksum-bit", "null"])
def test_damaged_row_is_detected_logged_and_recomputed(
    service: tuple[LiveServer, FaultInjector], tmp_path: Path, caplog: pytest.LogCaptureFixture, how: str
) -> None:
    live, app = service
    items, dims, path = filled_cache(live, tmp_path)
    version = LSPClient(live.url).model_version
    damage_row(path, version, crop_key(items[2]), float(dims[2, 0]), how)
    if how == "value-bit":  # the damage is real: the raw row now holds a wrong height
        with contextlib.closing(sqlite3.connect(path)) as conn:
            (height,) = conn.execute(
                "SELECT height_m FROM dims WHERE key = ?", (crop_key(items[2]),)
            ).fetchone()
        assert height != dims[2, 0] and math.isfinite(height)
    client = LSPClient(live.url, batch_size=8, cache_dir=tmp_path)
    before = app.predict_posts
    with caplog.at_level(logging.WARNING, logger="fumet.lsp_client"):
        again = client.predict(items)
    np.testing.assert_array_equal(again, dims)  # the service's answer, not the damaged row
    assert app.predict_posts - before == 1 and client.stats.cache_misses == 1
    assert client.stats.cache_damaged == 1 and client.stats.cache_rebuilds == 0
    assert any(str(path) in r.getMessage() and "damaged" in r.getMessage() for r in caplog.records)
    # The row was rewritten: a third run asks nothing.
    third = LSPClient(live.url, cache_dir=tmp_path)
    before = app.predict_posts
    np.testing.assert_array_equal(third.predict(items), dims)
    assert app.predict_posts == before and third.stats.cache_damaged == 0


@pytest.mark.parametrize("how", ["truncated", "garbage", "garbage-page"])
def test_damaged_file_is_moved_aside_and_rebuilt(
    service: tuple[LiveServer, FaultInjector], tmp_path: Path, caplog: pytest.LogCaptureFixture, how: str
) -> None:
    live, app = service
    items, dims, path = filled_cache(live, tmp_path, n=40)  # several pages
    raw = path.read_bytes()
    assert len(raw) >= 3 * 4096
    rng = np.random.default_rng(5)
    if how == "truncated":
        damaged = raw[: len(raw) // 2 + 123]
    elif how == "garbage":
        damaged = rng.integers(0, 256, len(raw), dtype=np.uint8).tobytes()
    else:
        damaged = raw[:4096] + rng.integers(0, 256, 4096, dtype=np.uint8).tobytes() + raw[8192:]
    path.write_bytes(damaged)
    with caplog.at_level(logging.WARNING, logger="fumet.lsp_client"):
        client = LSPClient(live.url, batch_size=8, cache_dir=tmp_path)
    assert client.stats.cache_rebuilds == 1
    aside = sorted(tmp_path.glob(f"{CACHE_FILE}.corrupt-*"))
    assert len(aside) == 1 and aside[0].read_bytes() == damaged  # kept for a post-mortem
    assert any(str(path) in r.getMessage() and aside[0].name in r.getMessage() for r in caplog.records)
    before = app.predict_posts
    np.testing.assert_array_equal(client.predict(items), dims)
    assert app.predict_posts - before == math.ceil(40 / 8)


def test_file_damaged_during_a_run_is_rebuilt(
    service: tuple[LiveServer, FaultInjector], tmp_path: Path
) -> None:
    live, app = service
    items, dims, path = filled_cache(live, tmp_path, n=40)
    client = LSPClient(live.url, batch_size=8, cache_dir=tmp_path)  # opened while the file was sound
    raw = bytearray(path.read_bytes())
    raw[24:28] = (int.from_bytes(raw[24:28], "big") + 1).to_bytes(4, "big")  # file change counter
    raw[4096:] = bytes(len(raw) - 4096)  # every page after the first zeroed
    path.write_bytes(bytes(raw))
    before = app.predict_posts
    np.testing.assert_array_equal(client.predict(items), dims)
    assert app.predict_posts - before == math.ceil(40 / 8) and client.stats.cache_rebuilds == 1
    assert len(list(tmp_path.glob(f"{CACHE_FILE}.corrupt-*"))) == 1


def test_unrecoverable_cache_is_one_clear_error(tmp_path: Path) -> None:
    (tmp_path / CACHE_FILE).mkdir()  # a folder where the file should be: nothing to move aside safely
    with pytest.raises(LSPCacheError) as info:
        LSPClient("http://127.0.0.1:9", cache_dir=tmp_path)
    message = str(info.value)
    assert str(tmp_path / CACHE_FILE) in message and "\n" not in message
    (tmp_path / "a-file").write_text("not a folder")
    with pytest.raises(LSPCacheError, match=f"a-file/deeper/{CACHE_FILE}"):
        PredictionCache(tmp_path / "a-file" / "deeper")  # its folder cannot be made


def test_old_cache_layout_is_emptied_once(service: tuple[LiveServer, FaultInjector], tmp_path: Path) -> None:
    live, app = service
    items = crops(3, seed=51)
    version = LSPClient(live.url).model_version
    with contextlib.closing(sqlite3.connect(tmp_path / CACHE_FILE)) as conn:  # the layout before checksums
        conn.execute("CREATE TABLE dims (version TEXT NOT NULL, key TEXT NOT NULL, height_m REAL, "
                     "width_m REAL, length_m REAL, PRIMARY KEY (version, key))")  # fmt: skip
        conn.executemany(
            "INSERT INTO dims VALUES (?, ?, 9.0, 9.0, 9.0)", [(version, crop_key(c)) for c in items]
        )
        conn.commit()
    client = LSPClient(live.url, cache_dir=tmp_path)
    before = app.predict_posts
    dims = client.predict(items)
    assert app.predict_posts - before == 1 and not (dims == 9.0).any()


def test_checksum_round_trips_nan_and_floats(tmp_path: Path) -> None:
    cache = PredictionCache(tmp_path)
    values = {"a": np.array([1.6180339887498949, np.nan, 1e-300]), "b": np.array([np.inf, -0.0, 4.0])}
    cache.put_many("v", values)
    cache.close()
    got = PredictionCache(tmp_path).get_many("v", ["a", "b", "c"])
    assert set(got) == {"a", "b"}
    np.testing.assert_array_equal(got["a"], values["a"])
    np.testing.assert_array_equal(got["b"], [np.nan, -0.0, 4.0])  # non-finite is stored as NULL


def test_trainer_reports_an_unusable_cache_in_one_line(
    service: tuple[LiveServer, FaultInjector], tmp_path: Path
) -> None:
    from fumet.train import main

    live, _ = service
    root = write_world(tmp_path / "world", sequences=1, frames=4, size=(160, 64))
    cache = tmp_path / "cache"
    (cache / CACHE_FILE).mkdir(parents=True)
    argv = ["--data-path", str(root), "--split", "synth", "--out", str(tmp_path / "run"), "--width", "160",
            "--height", "64", "--batch-size", "1", "--lsp", live.url, "--lsp-cache", str(cache),
            "--device", "cpu", "--num-workers", "0"]  # fmt: skip
    with pytest.raises(SystemExit) as info:
        main(argv)
    message = str(info.value.code)
    assert message.startswith("fumet-train: LSP cache ") and str(cache / CACHE_FILE) in message
    assert "\n" not in message


def test_retry_after_forms() -> None:
    import email.utils
    import time

    from fumet.lsp_client import _retry_after_s

    assert _retry_after_s("7") == 7.0 and _retry_after_s(None) is None and _retry_after_s("soon") is None
    in_ten = _retry_after_s(email.utils.formatdate(time.time() + 10, usegmt=True))
    assert in_ten is not None and 8.0 <= in_ten <= 10.0
    assert _retry_after_s(email.utils.formatdate(time.time() - 60, usegmt=True)) == 0.0


# --- the Open Inference Protocol client (v2+http://host:port/<model>) ------------------------------


def test_v2_client_matches_local_model_and_caches(
    service: tuple[LiveServer, FaultInjector], onnx_model: Path, tmp_path: Path
) -> None:
    live, app = service
    items = crops(10, seed=21)
    local = LocalLSP(onnx_model)
    client = make_predictor(f"v2+{live.url}/lsp", cache_dir=tmp_path, batch_size=4, max_concurrency=2)
    assert isinstance(client, V2Client) and client.model_name == "lsp" and client.base_url == live.url
    assert client.model_version == local.model_version  # the weights' hash, read from /v2/models/lsp
    before = app.predict_posts
    dims = client.predict(items)
    assert app.predict_posts - before == math.ceil(10 / 4)
    np.testing.assert_allclose(dims, local.predict(items), rtol=1e-5, atol=1e-5)
    assert client.stats.predict_requests == 3 and client.stats.cache_misses == 10
    # A second run on the same cache sends nothing; the /v1 client shares that cache (same keys).
    again = V2Client.from_url(f"v2+{live.url}/lsp", cache_dir=tmp_path)
    before = app.predict_posts
    np.testing.assert_array_equal(again.predict(items), dims)
    assert app.predict_posts == before and again.stats.predict_requests == 0 and again.stats.cache_hits == 10
    v1 = LSPClient(live.url, cache_dir=tmp_path)
    np.testing.assert_array_equal(v1.predict(items), dims)
    assert app.predict_posts == before


def test_v2_client_retries_5xx_and_reports_4xx(service: tuple[LiveServer, FaultInjector]) -> None:
    live, app = service
    client = V2Client(live.url, batch_size=8, backoff_s=0.01)
    _ = client.model_version
    app.fail_next = [503]
    before = app.predict_posts
    assert np.isfinite(client.predict(crops(3, seed=22))).all()
    assert app.predict_posts - before == 2 and client.stats.retries == 1
    greedy = V2Client(live.url, batch_size=9, backoff_s=0.01)  # the service takes 8 per request
    before = app.predict_posts
    with pytest.raises(LSPRequestError, match=r"HTTP 413: 9 crops exceed the limit of 8") as info:
        greedy.predict(crops(9, seed=23))
    assert app.predict_posts - before == 1 and greedy.stats.retries == 0
    assert set(info.value.problem) == {"error"}
    with pytest.raises(LSPRequestError, match=r"HTTP 404: unknown model 'heights'"):
        _ = V2Client(live.url, model_name="heights", retries=0).model_version


def test_v2_client_checks_the_version_of_every_answer(
    two_models: tuple[LiveServer, ModelSwitch, Path, Path], tmp_path: Path
) -> None:
    live, switch, first_model, second_model = two_models
    first, second = LocalLSP(first_model), LocalLSP(second_model)
    client = V2Client(live.url, batch_size=2, max_concurrency=1, cache_dir=tmp_path)
    assert client.model_version == first.model_version
    switch.switch_after = 1
    with pytest.raises(LSPModelChangedError) as info:
        client.predict(crops(6, seed=24))
    assert (info.value.expected, info.value.got) == (first.model_version, second.model_version)
    assert switch.predict_posts == 2


@pytest.mark.parametrize(
    ("url", "message"),
    [
        ("v2+http://127.0.0.1:8000", "must end with the model name"),
        ("v2+http://127.0.0.1:8000/", "must end with the model name"),
        ("v3+http://127.0.0.1:8000/lsp", "--lsp must be"),
    ],
)
def test_v2_url_spellings(url: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        make_predictor(url)
    client = make_predictor("v2+https://lsp.example:8443/prefix/path/lsp-h")
    assert isinstance(client, V2Client)
    assert (client.base_url, client.model_name) == ("https://lsp.example:8443/prefix/path", "lsp-h")
