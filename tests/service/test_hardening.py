"""Cheap attacks must not cost the server dearly (issue 11): each class of abuse against a real uvicorn
server on loopback, every test bounded to seconds.

Admission and cost (decode queue, pixel budgets, early resize, cancellation on disconnect), timeouts
and limits, bounded parsing, bounded metric labels, startup refusals, exotic images, and shutdown.
"""

from __future__ import annotations

import base64
import io
import json
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image
from service_doubles import SlowPrior

import service.decoding as decoding
from lsp.preprocess import CropSpec
from service.decoding import DecodeLimits, RawItem, decode_item
from service.server import uvicorn_options
from service.settings import Settings

PROBLEM = "application/problem+json"
REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(60)


def png(array: np.ndarray, **save: object) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG", **save)
    return buf.getvalue()


def rgba_png(h: int = 40, w: int = 60, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (h, w, 4), dtype=np.uint8)
    image[..., 3] = 0
    image[h // 8 : h - h // 8, w // 8 : w - w // 8, 3] = 255
    return png(image)


def png_header_only(width: int, height: int) -> bytes:
    """A PNG signature + IHDR claiming ``width`` x ``height`` RGBA with almost no pixel data."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 6, 0, 0, 0)
    idat = chunk(b"IDAT", zlib.compress(b"\0" * 64))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + idat + chunk(b"IEND", b"")


def json_body(*images: bytes) -> dict:
    return {"instances": [{"image": base64.b64encode(im).decode()} for im in images]}


def assert_problem(resp: httpx.Response, status: int) -> dict:
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"].startswith(PROBLEM)
    body = resp.json()
    assert body["status"] == status and body["detail"]
    return body


def metric(text: str, name: str, **labels: str) -> float:
    total = 0.0
    for line in text.splitlines():
        head = line.split(" ", 1)[0]
        if head.split("{", 1)[0] == name and all(f'{k}="{v}"' in head for k, v in labels.items()):
            total += float(line.rsplit(" ", 1)[1])
    return total


def settings(exported: dict, **kw: object) -> Settings:
    # One inference worker: these tests reason about one batch on the network while others queue.
    kw.setdefault("inference_workers", 1)
    return Settings(model_path=exported["onnx"], threads=1, max_wait_ms=0, **kw)


def raw_connect(url: str) -> socket.socket:
    host, port = url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=10)
    return sock


def read_all(sock: socket.socket, timeout_s: float) -> bytes:
    """Everything the server sends until it closes the connection (or ``timeout_s``)."""
    sock.settimeout(timeout_s)
    data = b""
    try:
        while chunk := sock.recv(65536):
            data += chunk
    except TimeoutError:
        pass
    return data


# -- 1. admission control and the cost model ---------------------------------------------------------


def test_refused_items_give_their_decode_slot_back(serve, exported) -> None:
    live = serve(settings(exported, decode_queue=1, max_pixels=50 * 50))
    for _ in range(3):  # a slot kept by a refused request would make every later one a 503
        resp = httpx.post(live.url + "/predict_dims", json=json_body(rgba_png(80, 80)), timeout=30)
        assert_problem(resp, 413)
    assert httpx.post(live.url + "/predict_dims", json=json_body(rgba_png()), timeout=30).status_code == 200


def test_full_decode_queue_answers_503_at_once(serve, exported, monkeypatch) -> None:
    real = decoding.decode_opened

    def slow(*args: object) -> object:
        time.sleep(1.5)
        return real(*args)

    monkeypatch.setattr(decoding, "decode_opened", slow)
    live = serve(settings(exported, decode_queue=1, decode_threads=1, retry_after_s=2))
    body = json_body(rgba_png())
    first: dict[str, httpx.Response] = {}
    thread = threading.Thread(
        target=lambda: first.setdefault("r", httpx.post(live.url + "/predict_dims", json=body, timeout=30))
    )
    thread.start()
    time.sleep(0.4)  # the first request is inside the (slow) decode
    t0 = time.perf_counter()
    refused = httpx.post(live.url + "/predict_dims", json=body, timeout=30)
    elapsed = time.perf_counter() - t0
    assert_problem(refused, 503)
    assert refused.headers["retry-after"] == "2" and elapsed < 1.0, elapsed
    thread.join(30)
    assert first["r"].status_code == 200, first["r"].text
    assert live.server.lsp_app.state.decode_gate.admitted == 0
    assert httpx.post(live.url + "/predict_dims", json=body, timeout=30).status_code == 200


def test_request_pixel_budget_is_checked_from_headers(serve, exported) -> None:
    """Three 100x100 header-only images fit the per-item limit but not the request's budget: 413
    before decoding (decoding them would say undecodable_image, 422)."""
    live = serve(settings(exported, max_request_pixels=25_000))
    bombs = [png_header_only(100, 100)] * 3
    body = assert_problem(httpx.post(live.url + "/predict_dims", json=json_body(*bombs), timeout=30), 413)
    assert body["type"].endswith("too-many-pixels") and "25000" in body["detail"]
    resp = httpx.post(live.url + "/predict_dims", json=json_body(*bombs[:2]), timeout=30)
    assert {e["reason"] for e in assert_problem(resp, 422)["errors"]} == {"undecodable_image"}


def test_default_max_pixels_is_sized_from_the_input(server) -> None:
    limit = (8 * 64) ** 2
    with httpx.Client(base_url=server.url, timeout=30) as client:
        assert client.get("/v1/model").json()["max_pixels"] == limit
        resp = client.post("/predict_dims", json=json_body(png_header_only(513, 512)))
        assert [e["reason"] for e in assert_problem(resp, 413)["errors"]] == ["too_many_pixels"]


def test_large_images_are_decoded_small() -> None:
    """A 2048-px JPEG (with a PNG mask) for a 64-px model is decoded at 256 px, not 2048."""
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (2048, 1536, 3), dtype=np.uint8)
    mask = np.zeros((2048, 1536), np.uint8)
    mask[100:1900, 200:1300] = 255
    jpeg = io.BytesIO()
    Image.fromarray(image).save(jpeg, format="JPEG", quality=80)
    limits = DecodeLimits(max_pixels=2048 * 2048, max_request_pixels=10**8)
    rgb, got_mask = decode_item(RawItem(jpeg.getvalue(), png(mask), "0"), limits, CropSpec(input_size=64))
    assert rgb.shape == (256, 192, 3) and got_mask.shape == (256, 192)
    assert abs(got_mask.mean() - (mask > 0).mean()) < 0.01
    small = decode_item(RawItem(rgba_png(300, 400), None, "0"), limits, CropSpec(input_size=64))
    assert small.shape == (300, 400, 4)  # below 8 input sides: decoded as is (parity with SizePrior)


def test_headers_are_checked_without_decoding_a_pixel(monkeypatch) -> None:
    from PIL import ImageFile

    from service.decoding import open_all

    exif = Image.Exif()
    exif[0x0112] = 6
    rotated_png = io.BytesIO()
    Image.new("RGBA", (60, 40)).save(rotated_png, format="PNG", exif=exif.tobytes())
    jpeg = io.BytesIO()
    Image.new("RGB", (60, 40)).save(jpeg, format="JPEG", exif=exif.tobytes())
    items = [RawItem(rgba_png(), None, "a"), RawItem(rotated_png.getvalue(), None, "b")]
    items.append(RawItem(jpeg.getvalue(), png(np.full((60, 40), 255, np.uint8)), "c"))

    def no_decoding(self: object) -> None:
        raise AssertionError("a pixel was decoded while checking headers")

    monkeypatch.setattr(ImageFile.ImageFile, "load", no_decoding)
    opened, errors = open_all(items, DecodeLimits(max_pixels=10**6, max_request_pixels=10**7))
    assert errors == [] and [o.size for o in opened] == [(60, 40), (40, 60), (40, 60)]


def test_png_text_bombs_are_refused_cheaply(serve, exported) -> None:
    """PNGs whose zTXt chunks inflate to 63 MB each (Pillow's default cap is 64 MB per image)."""
    base = rgba_png()
    text = b"k\0\0" + zlib.compress(b"a" * (1024 * 1024 - 1), 9)
    ztxt = struct.pack(">I", len(text)) + b"zTXt" + text + struct.pack(">I", zlib.crc32(b"zTXt" + text))
    bomb = base[:33] + ztxt * 63 + base[33:]  # after the IHDR chunk, before the pixels
    live = serve(settings(exported))
    body = json.dumps(json_body(*[bomb] * 64)).encode()
    t0 = time.perf_counter()
    resp = httpx.post(
        live.url + "/predict_dims", content=body, headers={"content-type": "application/json"}, timeout=30
    )
    elapsed = time.perf_counter() - t0
    errors = assert_problem(resp, 422)["errors"]
    assert len(errors) == 64 and {e["reason"] for e in errors} == {"undecodable_image"}
    assert "MAX_TEXT" in errors[0]["detail"]
    assert elapsed < 1.5, elapsed  # 64 x 63 MB inflated takes seconds


def test_priority_pool_runs_the_cheapest_first() -> None:
    from service.admission import PriorityPool

    pool = PriorityPool(1)
    gate, order = threading.Event(), []
    blocker = pool.submit(0, gate.wait, 10)
    jobs = [pool.submit(cost, order.append, cost) for cost in (5, 1, 3, 1)]
    skipped = pool.submit(2, order.append, "cancelled")
    assert skipped.cancel()
    gate.set()
    for job in [blocker, *jobs]:
        job.result(timeout=10)
    pool.shutdown()
    assert order == [1, 1, 3, 5]


def test_a_request_that_would_wait_too_long_is_refused_before_its_body(serve, exported, prior) -> None:
    live = serve(settings(exported, max_queue_delay_s=0.2, retry_after_s=3), SlowPrior(prior, 0.8))
    body = json_body(rgba_png())
    assert httpx.post(live.url + "/predict_dims", json=body, timeout=30).status_code == 200  # speed known
    threads = [
        threading.Thread(target=httpx.post, args=(live.url + "/predict_dims",), kwargs={"json": body})
        for _ in range(2)
    ]
    for t in threads:  # the first runs on the network, the second waits in the queue
        t.start()
        time.sleep(0.2)
    sock = raw_connect(live.url)
    t0 = time.perf_counter()
    sock.sendall(
        b"POST /predict_dims HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b"Content-Length: 100000\r\n\r\n"
    )  # and no body: the answer must not wait for one
    sock.settimeout(3.0)
    answer = sock.recv(65536)
    elapsed = time.perf_counter() - t0
    while b"}" not in answer:  # the rest of the problem+json, if it came in a second segment
        answer += sock.recv(65536)
    sock.close()
    for t in threads:
        t.join(30)
    head, _, problem = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 503") and b"retry-after: 3" in head.lower(), answer[:300]
    assert json.loads(problem)["title"] and b"s a request may wait" in problem
    assert elapsed < 1.0, elapsed


def test_one_client_cannot_hold_every_slot(serve, exported, prior) -> None:
    """Beyond max_client_requests in flight a client gets 429 + Retry-After after refusal_delay_s;
    another client address is still served, and a refused or failed request gives its slot back."""
    live = serve(
        settings(exported, max_client_requests=2, retry_after_s=2, max_queue_delay_s=30, refusal_delay_s=0.3),
        SlowPrior(prior, 0.6),
    )
    url, body = live.url + "/predict_dims", json_body(rgba_png())
    for _ in range(3):  # each bad request leaves its slot: never 429
        assert_problem(httpx.post(url, json={"instances": []}, timeout=30), 422)
    answers: list[int] = []
    threads = [
        threading.Thread(target=lambda: answers.append(httpx.post(url, json=body, timeout=30).status_code))
        for _ in range(2)
    ]
    for t in threads:  # 127.0.0.1 holds both its slots
        t.start()
    time.sleep(0.3)
    t0 = time.perf_counter()
    third = httpx.post(url, json=body, timeout=30)
    refused_s = time.perf_counter() - t0
    problem = assert_problem(third, 429)
    assert third.headers["retry-after"] == "2" and "max_client_requests" in problem["detail"]
    # held refusal_delay_s x (1 +- the default refusal_jitter 0.3) (the tarpit), then answered
    assert 0.3 * 0.7 <= refused_s < 0.8, refused_s
    with httpx.Client(transport=httpx.HTTPTransport(local_address="127.0.0.2"), timeout=30) as other:
        assert other.post(url, json=body).status_code == 200  # another address: served
    for t in threads:
        t.join(30)
    assert answers == [200, 200]
    scrape = httpx.get(live.url + "/metrics").text
    assert metric(scrape, "lsp_client_limited_total") == 1
    assert metric(scrape, "lsp_http_requests_total", route="/predict_dims", status="429") == 1
    # The Open Inference Protocol route is limited too, and answers in its own error format.
    t = threading.Thread(target=lambda: httpx.post(url, json=body, timeout=30))
    t2 = threading.Thread(target=lambda: httpx.post(url, json=body, timeout=30))
    t.start(), t2.start()
    time.sleep(0.3)
    v2 = httpx.post(live.url + "/v2/models/lsp/infer", json={"inputs": []}, timeout=30)
    t.join(30), t2.join(30)
    assert v2.status_code == 429 and "max_client_requests" in v2.json()["error"]


def test_a_flood_from_one_address_is_refused_429_while_another_is_served(serve, exported, prior) -> None:
    """The abuse benchmark's attacker (closed loops from 127.0.0.2, no back-off) against a small
    per-client limit: it gets its share and fast 429s; the normal client at 127.0.0.1 is never refused."""
    import asyncio

    from benchmarks.abuse import AttackStats, _post_loop
    from benchmarks.http_load import build_request

    live = serve(settings(exported, max_client_requests=2, max_queue_delay_s=30), SlowPrior(prior, 0.05))
    body, ctype = build_request([(np.zeros((40, 60, 3), np.uint8), np.ones((40, 60), bool))])
    stats, stop = AttackStats(), threading.Event()
    attacker = threading.Thread(
        target=asyncio.run, args=(_post_loop(live.url, body, ctype, stop, 6, stats, ("127.0.0.2",)),)
    )
    attacker.start()
    time.sleep(0.5)
    normal = [
        httpx.post(live.url + "/predict_dims", json=json_body(rgba_png()), timeout=30) for _ in range(5)
    ]
    stop.set()
    attacker.join(30)
    summary = stats.summary()
    assert [r.status_code for r in normal] == [200] * 5
    assert set(summary["statuses"]) == {"200", "429"} and summary["refused_latency_ms"]["p99"] < 1000
    assert not summary["errors"]


def small_beside_two_large(url: str, big: dict, settle_s: float) -> dict[str, float]:
    """Seconds to answer two copies of ``big`` sent together and, ``settle_s`` later, one small request."""
    times: dict[str, float] = {}

    def ask(name: str, body: dict) -> None:
        t0 = time.perf_counter()
        assert httpx.post(url + "/predict_dims", json=body, timeout=30).status_code == 200
        times[name] = time.perf_counter() - t0

    threads = [threading.Thread(target=ask, args=(f"big{i}", big)) for i in range(2)]
    for t in threads:
        t.start()
    time.sleep(settle_s)
    ask("small", json_body(rgba_png()))
    for t in threads:
        t.join(30)
    return times


def test_decode_gate_keeps_a_reserve_for_clients_with_nothing_admitted() -> None:
    from service.admission import DecodeGate

    gate = DecodeGate(2)
    assert gate.try_acquire("a") and gate.try_acquire("a") and gate.full
    assert not gate.admits("a") and not gate.try_acquire("a")  # full, and a has requests in
    assert gate.try_acquire("b") and not gate.try_acquire("b")  # b's first request: the reserve
    assert gate.try_acquire("c") and not gate.try_acquire("d")  # the reserve is capacity deep
    gate.release("a")
    gate.release("a")
    assert gate.admitted == 2 and not gate.try_acquire("b")  # b and c: full, b has one in
    assert gate.try_acquire("a")  # a has none in any more


def test_decode_gate_reserve_admits_a_client_up_to_its_fair_share() -> None:
    """Two flooding clients fill a gate of 6; a polite client still gets two requests in (the share
    is 6 / 3 clients), not a third, and the flooders none."""
    from service.admission import DecodeGate

    gate = DecodeGate(6)
    for _ in range(3):
        assert gate.try_acquire("f1") and gate.try_acquire("f2")
    assert gate.full and not gate.admits("f1")
    assert gate.try_acquire("polite") and gate.try_acquire("polite")
    assert not gate.try_acquire("polite") and not gate.try_acquire("f2")
    assert gate.admitted == 8


def test_decode_priority_counts_the_clients_requests_in_flight() -> None:
    """A client's k-th concurrent request costs k times its pixels in the decode pool's order."""
    import asyncio
    import concurrent.futures

    from service.admission import decode_request
    from service.decoding import open_all

    class RecordingPool:
        heavy_priority = 10**6

        def __init__(self) -> None:
            self.priorities: list[float] = []

        def submit(self, priority: float, fn, *args):
            self.priorities.append(priority)
            future: concurrent.futures.Future = concurrent.futures.Future()
            future.set_result(fn(*args))
            return future

    async def never() -> dict:
        await asyncio.sleep(3600)
        return {"type": "http.disconnect"}

    items = [RawItem(rgba_png(40, 60), None, "a"), RawItem(rgba_png(40, 60), None, "b")]
    opened, errors = open_all(items, DecodeLimits(max_pixels=10**6, max_request_pixels=10**7))
    pool = RecordingPool()
    spec = CropSpec(input_size=32)
    for weight in (1, 3):
        out = asyncio.run(decode_request(opened, errors, spec, pool, never, lambda: None, weight=weight))
        assert out.shape == (2, 3, 32, 32)
    assert pool.priorities == [4800.0, 4800.0, 14400.0, 14400.0]  # 2 x 40 x 60 pixels, x1 then x3
    pool.priorities.clear()
    asyncio.run(decode_request(opened, errors, spec, pool, never, lambda: None, weight=3, heavy=True))
    assert pool.priorities == [10**6, 10**6]  # the heavy lane: at least heavy_priority


def test_priority_pool_keeps_a_thread_free_of_heavy_jobs() -> None:
    from service.admission import PriorityPool

    pool = PriorityPool(2, heavy_priority=10)
    gate = threading.Event()
    heavy = [pool.submit(10 + i, gate.wait, 10) for i in range(3)]
    time.sleep(0.2)
    assert pool.heavy_running == 1  # the second thread stays free of heavy jobs
    light = pool.submit(1, lambda: "light")
    assert light.result(timeout=2) == "light"  # answered while every heavy job is still blocked
    assert not any(h.done() for h in heavy)
    gate.set()
    assert all(h.result(timeout=10) for h in heavy)
    pool.shutdown()
    assert pool.heavy_running == 0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread niceness is Linux's")
def test_the_light_thread_runs_light_jobs_only_without_the_niceness() -> None:
    import os

    from service.admission import PriorityPool

    base = os.getpriority(os.PRIO_PROCESS, 0)
    pool = PriorityPool(2, heavy_priority=10, nice=5, light_thread=True)
    try:
        gate = threading.Event()
        held = [pool.submit(10 + i, gate.wait, 10) for i in range(2)]
        time.sleep(0.2)
        assert pool.heavy_running == 1  # one heavy job runs, the other waits: the light thread idles
        # The only free thread is the light one: a light job runs there, at the process's niceness.
        assert pool.submit(1, os.getpriority, os.PRIO_PROCESS, 0).result(timeout=2) == base
        gate.set()
        assert all(h.result(timeout=10) for h in held)
        heavy_threads = {
            pool.submit(10, lambda: threading.current_thread().name).result(timeout=5) for _ in range(6)
        }
        assert heavy_threads == {"lsp-decode-0"}  # never the light thread (lsp-decode-1)
        assert pool.submit(10, os.getpriority, os.PRIO_PROCESS, 0).result(timeout=5) == min(19, base + 5)
    finally:
        pool.shutdown()
    assert Settings().decode_light_thread


def test_a_one_thread_pool_still_runs_heavy_jobs() -> None:
    from service.admission import PriorityPool

    pool = PriorityPool(1, heavy_priority=0)
    assert pool.submit(5, lambda: 5).result(timeout=5) == 5
    pool.shutdown()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread niceness is Linux's")
def test_decode_threads_run_nicer_than_the_rest_when_asked() -> None:
    import os

    from service.admission import PriorityPool
    from service.main import build_parser

    base = os.getpriority(os.PRIO_PROCESS, 0)
    pool, plain = PriorityPool(2, nice=5), PriorityPool(1)
    try:
        niceness = {pool.submit(0, os.getpriority, os.PRIO_PROCESS, 0).result(timeout=5) for _ in range(4)}
        assert niceness == {min(19, base + 5)}
        assert plain.submit(0, os.getpriority, os.PRIO_PROCESS, 0).result(timeout=5) == base
        assert os.getpriority(os.PRIO_PROCESS, 0) == base  # the caller's own is untouched
    finally:
        pool.shutdown()
        plain.shutdown()
    assert Settings.from_env(**vars(build_parser().parse_args(["--decode-nice", "7"]))).decode_nice == 7
    with pytest.raises(ValueError, match="decode_nice"):
        Settings(decode_nice=20)


def test_heavy_requests_leave_a_decode_thread_to_light_ones(serve, exported, monkeypatch) -> None:
    real = decoding.decode_opened

    def slow_when_large(opened: object, *args: object) -> object:
        if opened.pixels >= 200 * 200:  # type: ignore[attr-defined]
            time.sleep(1.5)
        return real(opened, *args)

    monkeypatch.setattr(decoding, "decode_opened", slow_when_large)
    live = serve(settings(exported, decode_threads=2, heavy_request_pixels=150 * 150))
    # one large request decoding, the other waiting for the heavy slot, when the small one comes
    times = small_beside_two_large(live.url, json_body(rgba_png(200, 200)), settle_s=0.3)
    # Without the spare thread both large decodes would hold both threads for 1.5 s.
    assert times["small"] < 1.0 and max(times["big0"], times["big1"]) > 2.5, times


def test_a_client_with_many_requests_in_flight_decodes_in_the_heavy_lane(
    serve, exported, monkeypatch
) -> None:
    """A flood of small crops (small by pixels, many in flight from one address) holds at most all
    decode threads but one, so another client's crop decodes at once; with the rule off
    (``heavy_client_requests`` 0) the same two requests hold both threads and it waits."""
    real = decoding.decode_opened

    def slow_when_large(opened: object, *args: object) -> object:
        if opened.pixels >= 200 * 200:  # type: ignore[attr-defined]
            time.sleep(1.5)
        return real(opened, *args)

    monkeypatch.setattr(decoding, "decode_opened", slow_when_large)
    flood = {"X-Forwarded-For": "10.0.0.1"}
    head = (
        b"POST /predict_dims HTTP/1.1\r\nHost: x\r\nX-Forwarded-For: 10.0.0.1\r\n"
        b"Content-Type: application/json\r\nContent-Length: 1000\r\n\r\n{"
    )

    def small_s(heavy_client_requests: int) -> float:
        live = serve(
            settings(
                exported,
                decode_threads=2,
                heavy_request_pixels=10**6,
                heavy_client_requests=heavy_client_requests,
            )
        )
        # Two of the flood's uploads in flight, never decoding, and one of the other client's (the
        # lane is only for a client beside others: alone, a client keeps every thread).
        stalled = [raw_connect(live.url) for _ in range(3)]
        for sock in stalled[:2]:
            sock.sendall(head)
        stalled[2].sendall(head.replace(b"X-Forwarded-For: 10.0.0.1\r\n", b""))
        time.sleep(0.3)
        big = json_body(rgba_png(200, 200))
        threads = [
            threading.Thread(
                target=httpx.post,
                args=(live.url + "/predict_dims",),
                kwargs={"json": big, "headers": flood, "timeout": 30},
            )
            for _ in range(2)
        ]
        for t in threads:
            t.start()
        time.sleep(0.3)  # both floods' requests (3rd and 4th in flight) decoding or waiting to
        t0 = time.perf_counter()
        assert (
            httpx.post(live.url + "/predict_dims", json=json_body(rgba_png()), timeout=30).status_code == 200
        )
        took = time.perf_counter() - t0
        for t in threads:
            t.join(30)
        for sock in stalled:
            sock.close()
        return took

    assert small_s(3) < 0.8
    assert small_s(0) > 0.8


def test_a_client_alone_keeps_every_decode_thread(serve, exported, monkeypatch) -> None:
    """The heavy lane is for a client beside others: alone, a client's two slow decodes run side by
    side (~1.5 s); with another client's upload in flight the same two take turns (~3 s)."""
    real = decoding.decode_opened

    def slow_when_large(opened: object, *args: object) -> object:
        if opened.pixels >= 200 * 200:  # type: ignore[attr-defined]
            time.sleep(1.5)
        return real(opened, *args)

    monkeypatch.setattr(decoding, "decode_opened", slow_when_large)
    head = (
        b"POST /predict_dims HTTP/1.1\r\nHost: x\r\nX-Forwarded-For: 10.0.0.1\r\n"
        b"Content-Type: application/json\r\nContent-Length: 1000\r\n\r\n{"
    )

    def both_s(other_client: bool) -> float:
        live = serve(
            settings(exported, decode_threads=2, heavy_request_pixels=10**6, heavy_client_requests=2)
        )
        stalled = [raw_connect(live.url) for _ in range(1 + other_client)]
        stalled[0].sendall(head)  # the client's own upload in flight: its next two are its 2nd, 3rd
        if other_client:
            stalled[1].sendall(head.replace(b"X-Forwarded-For: 10.0.0.1\r\n", b""))
        time.sleep(0.3)
        big = json_body(rgba_png(200, 200))
        flood = {"X-Forwarded-For": "10.0.0.1"}
        t0 = time.perf_counter()
        with ThreadPoolExecutor(2) as pool:
            answers = list(
                pool.map(
                    lambda _: httpx.post(live.url + "/predict_dims", json=big, headers=flood, timeout=30),
                    range(2),
                )
            )
        took = time.perf_counter() - t0
        assert [a.status_code for a in answers] == [200, 200]
        for sock in stalled:
            sock.close()
        return took

    assert both_s(other_client=False) < 2.5
    assert both_s(other_client=True) > 2.7


def test_a_small_request_is_not_queued_behind_large_ones(serve, exported, monkeypatch) -> None:
    real = decoding.decode_opened

    def slow(*args: object) -> object:
        time.sleep(0.15)
        return real(*args)

    monkeypatch.setattr(decoding, "decode_opened", slow)
    live = serve(settings(exported, decode_threads=1, max_items=16))
    big = json_body(*[rgba_png(200, 200, seed=i) for i in range(12)])  # 12 x 0.15 s of decoding
    times = small_beside_two_large(live.url, big, settle_s=0.4)  # both large ones queued or decoding
    assert times["small"] < 1.0 < min(times["big0"], times["big1"]), times


def test_client_disconnect_cancels_decoding(serve, exported, monkeypatch) -> None:
    calls: list[int] = []
    real = decoding.decode_opened

    def slow(*args: object) -> object:
        calls.append(1)
        time.sleep(0.25)
        return real(*args)

    monkeypatch.setattr(decoding, "decode_opened", slow)
    live = serve(settings(exported, decode_threads=1, max_items=16))
    payload = json.dumps(json_body(*[rgba_png(seed=i) for i in range(16)])).encode()
    sock = raw_connect(live.url)
    head = "POST /predict_dims HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
    sock.sendall(head.encode() + f"Content-Length: {len(payload)}\r\n\r\n".encode() + payload)
    time.sleep(0.6)
    sock.close()
    deadline = time.monotonic() + 5
    text = ""
    while time.monotonic() < deadline:
        text = httpx.get(live.url + "/metrics", timeout=10).text
        if metric(text, "lsp_client_disconnects_total") >= 1:
            break
        time.sleep(0.1)
    time.sleep(0.5)
    assert metric(text, "lsp_client_disconnects_total") == 1
    assert metric(text, "lsp_http_requests_total", route="/predict_dims", status="499") == 1
    assert 1 <= len(calls) <= 5, len(calls)  # 16 items would take 4 s; it stopped within about one
    assert live.server.lsp_app.state.decode_gate.admitted == 0  # its slot was given back
    assert httpx.post(live.url + "/predict_dims", json=json_body(rgba_png()), timeout=30).status_code == 200


def test_client_gone_mid_body_is_not_a_server_error(serve, exported) -> None:
    live = serve(settings(exported))
    sock = raw_connect(live.url)
    sock.sendall(
        b"POST /predict_dims HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b"Content-Length: 10000\r\n\r\n" + b'{"instances": ['
    )
    time.sleep(0.3)
    sock.close()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        text = httpx.get(live.url + "/metrics", timeout=10).text
        if metric(text, "lsp_http_requests_total", route="/predict_dims"):
            break
        time.sleep(0.1)
    assert metric(text, "lsp_http_requests_total", route="/predict_dims", status="499") == 1
    assert metric(text, "lsp_http_requests_total", status="500") == 0


# -- 2. timeouts and limits --------------------------------------------------------------------------


def test_stalled_body_is_cut_off_with_408(serve, exported) -> None:
    live = serve(settings(exported, body_timeout_s=0.5))
    sock = raw_connect(live.url)
    sock.sendall(
        b"POST /predict_dims HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b"Content-Length: 100000\r\n\r\n" + b'{"instances": [' + b" " * 1000
    )
    t0 = time.perf_counter()
    answer = read_all(sock, timeout_s=5)
    sock.close()
    assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
    assert b"application/problem+json" in answer and b"body-timeout" in answer
    assert time.perf_counter() - t0 < 3  # answered and closed, not held until the client gives up


def test_bodies_held_at_once_are_bounded(serve, exported) -> None:
    live = serve(settings(exported, max_bytes=50_000, max_inflight_bytes=60_000))
    stalled = raw_connect(live.url)
    stalled.sendall(
        b"POST /predict_dims HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b"Content-Length: 50000\r\n\r\n" + b" " * 40_000
    )
    time.sleep(0.3)
    body = json_body(rgba_png(80, 80))  # about 34 kB of JSON: 40 + 34 kB > 60 kB
    t0 = time.perf_counter()
    resp = httpx.post(live.url + "/predict_dims", json=body, timeout=30)
    assert "bodies in memory" in assert_problem(resp, 503)["detail"] and resp.headers["retry-after"] == "1"
    assert time.perf_counter() - t0 < 1.0
    stalled.close()  # its 40 kB are given back when its request ends
    time.sleep(0.3)
    assert httpx.post(live.url + "/predict_dims", json=body, timeout=30).status_code == 200
    assert live.server.lsp_app.state.body_budget.held == 0


@pytest.mark.parametrize("http", ["h11", "httptools"])
def test_silent_connection_is_closed_by_the_header_timeout(http: str, serve, exported) -> None:
    live = serve(settings(exported, header_timeout_s=0.5, http=http))
    idle, partial = raw_connect(live.url), raw_connect(live.url)
    partial.sendall(b"GET /healthz HTTP/1.1\r\nHo")  # a head that never ends (slowloris)
    t0 = time.perf_counter()
    assert read_all(idle, timeout_s=5) == b"" and read_all(partial, timeout_s=5) == b""
    assert time.perf_counter() - t0 < 3
    idle.close()
    partial.close()
    with httpx.Client(base_url=live.url, timeout=10) as client:  # keep-alive requests are unaffected
        for _ in range(3):
            assert client.get("/healthz").status_code == 200
            time.sleep(0.3)


def test_uvicorn_limits_come_from_settings() -> None:
    opts = uvicorn_options(Settings(graceful_timeout_s=0.9, limit_concurrency=7, keep_alive_s=3))
    assert opts["timeout_graceful_shutdown"] == 0.9  # no int truncation
    assert (opts["limit_concurrency"], opts["timeout_keep_alive"]) == (7, 3)
    assert uvicorn_options(Settings(access_log=True))["access_log"] is True
    assert uvicorn_options(Settings())["access_log"] is False


@pytest.mark.parametrize("http", ["h11", "httptools"])
def test_request_heads_over_the_limit_are_400(http: str, serve, exported) -> None:
    live = serve(settings(exported, max_header_bytes=4096, http=http))
    heads = [b"GET /healthz HTTP/1.1\r\nHost: x\r\nx-big: " + b"a" * 8000]  # a head that has not ended
    if http == "httptools":  # h11's limit is on a head still incomplete; ours counts whole heads too
        big = b"x-h: " + b"b" * 3000 + b"\r\nx-i: " + b"c" * 3000 + b"\r\n\r\n"
        heads.append(b"GET /healthz HTTP/1.1\r\nHost: x\r\n" + big)
    for head in heads:
        sock = raw_connect(live.url)
        sock.sendall(head)
        answer = read_all(sock, timeout_s=5)
        sock.close()
        assert answer.startswith(b"HTTP/1.1 400"), answer[:100]
    # A body far above the head limit, sent in one write with its head, is a body: answered.
    body = json.dumps(json_body(rgba_png(64, 64))).encode()
    assert len(body) > 3 * 4096
    sock = raw_connect(live.url)
    sock.sendall(
        b"POST /predict_dims HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        + f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n".encode()
        + body
    )
    answer = read_all(sock, timeout_s=30)
    sock.close()
    assert answer.startswith(b"HTTP/1.1 200"), answer[:200]
    assert httpx.get(live.url + "/healthz", timeout=10).status_code == 200


@pytest.mark.parametrize("http", ["h11", "httptools"])
def test_pipelined_requests_outlive_the_header_timeout(http: str, serve, exported) -> None:
    # The second request's head arrives with the first: the head timer must not cut it off while
    # the first one (slow: a real crop) is answered and the second one runs.
    live = serve(settings(exported, header_timeout_s=0.5, http=http))
    body = json.dumps(json_body(*[rgba_png(64, 64)] * 8)).encode()
    one = (
        b"POST /predict_dims HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        + f"Content-Length: {len(body)}\r\n\r\n".encode()
        + body
    )
    sock = raw_connect(live.url)
    sock.sendall(one + one.replace(b"Host: x", b"Host: x\r\nConnection: close"))
    answer = read_all(sock, timeout_s=30)
    sock.close()
    assert answer.count(b"HTTP/1.1 200") == 2, answer[:300]


def test_malloc_arenas_are_capped_unless_the_user_chose(monkeypatch: pytest.MonkeyPatch) -> None:
    import platform

    from service.server import limit_malloc_arenas

    monkeypatch.delenv("MALLOC_ARENA_MAX", raising=False)
    assert limit_malloc_arenas(0) is False  # 0: glibc's default, untouched
    if sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc":
        assert limit_malloc_arenas(2) is True
    monkeypatch.setenv("MALLOC_ARENA_MAX", "4")
    assert limit_malloc_arenas(2) is False  # the user's setting wins


def test_http_parser_choice() -> None:
    from service.server import http_implementation, http_protocol

    assert http_implementation("auto") == "httptools"  # installed with the serve extra
    assert http_implementation("h11") == "h11"
    assert "HttpTools" in http_protocol(Settings()).__name__
    assert "H11" in http_protocol(Settings(http="h11")).__name__
    with pytest.raises(ValueError, match="http"):
        Settings(http="nghttp2")


def test_help_lists_every_limit_with_its_default() -> None:
    from service.main import build_parser

    text = build_parser().format_help()
    for flag in (
        "--decode-queue",
        "--max-request-pixels",
        "--min-crop-px",
        "--header-timeout-s",
        "--body-timeout-s",
        "--limit-concurrency",
        "--max-header-bytes",
        "--max-inflight-bytes",
        "--keep-alive-s",
        "--graceful-timeout-s",
        "--access-log",
        "--server-timing",
        "--http",
        "--malloc-arenas",
        "--light-turns",
        "--heavy-client-requests",
        "--decode-light-thread",
        "--refusal-jitter",
        "--engine",
        "--engine-precision",
    ):
        assert flag in text, flag
    assert "LSP_BODY_TIMEOUT_S; default: 30.0" in " ".join(text.split())


# -- 3. parsing is bounded; every parse failure is a 400 --------------------------------------------


def test_parse_failures_are_400_problems(server) -> None:
    json_ct = {"content-type": "application/json"}
    with httpx.Client(base_url=server.url, timeout=30) as client:
        deep = b'{"instances": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
        assert (
            "nested too deeply"
            in assert_problem(client.post("/predict_dims", content=deep, headers=json_ct), 400)["detail"]
        )
        huge = b'{"instances": [], "n": ' + b"9" * 5000 + b"}"
        assert_problem(client.post("/predict_dims", content=huge, headers=json_ct), 400)
        assert_problem(client.post("/predict_dims", content=b"\xff\xfe", headers=json_ct), 400)
        mp = {"content-type": "multipart/form-data; boundary=x"}
        ok = rgba_png()
        part = b'--x\r\nContent-Disposition: form-data; name="image"; filename="a.png"\r\n\r\n' + ok + b"\r\n"
        assert client.post("/predict_dims", content=part + b"--x--\r\n", headers=mp).status_code == 200
        body = assert_problem(client.post("/predict_dims", content=part, headers=mp), 400)  # unterminated
        assert "closing boundary" in body["detail"]
        no_boundary = {"content-type": "multipart/form-data"}
        assert_problem(client.post("/predict_dims", content=part + b"--x--\r\n", headers=no_boundary), 400)


def test_many_multipart_parts_are_refused_without_blocking(server) -> None:
    empty = b'--x\r\nContent-Disposition: form-data; name="f"\r\n\r\n\r\n'
    body = empty * 100_000 + b"--x--\r\n"  # 5 MB of empty parts
    mp = {"content-type": "multipart/form-data; boundary=x"}
    latencies: list[float] = []
    stop = threading.Event()

    def probe() -> None:
        with httpx.Client(base_url=server.url, timeout=10) as client:
            while not stop.is_set():
                t0 = time.perf_counter()
                client.get("/healthz")
                latencies.append(time.perf_counter() - t0)
                time.sleep(0.02)

    thread = threading.Thread(target=probe)
    thread.start()
    deadline = time.monotonic() + 10  # the probe is answering before the parts go in
    while not latencies and time.monotonic() < deadline:
        time.sleep(0.01)
    try:
        t0 = time.perf_counter()
        resp = httpx.post(server.url + "/predict_dims", content=body, headers=mp, timeout=30)
        elapsed = time.perf_counter() - t0
    finally:
        stop.set()
        thread.join(10)
    assert "Too many fields" in assert_problem(resp, 400)["detail"]
    assert elapsed < 2.0, elapsed
    assert latencies and max(latencies) < 1.0, max(latencies)


def test_multipart_ids_are_capped_like_json_ids(server) -> None:
    files = [("image", ("a.png", rgba_png(), "image/png"))]
    with httpx.Client(base_url=server.url, timeout=30) as client:
        resp = client.post("/predict_dims", files=files, data={"id": "car-7"})
        assert resp.json()["predictions"][0]["id"] == "car-7"
        body = assert_problem(client.post("/predict_dims", files=files, data={"id": "x" * 257}), 422)
        assert "257" not in body["detail"][:0] and "at most 256" in body["detail"]
        resp = client.post("/predict_dims", files=files, data={"id": "x" * 100_000})  # over the field cap
        assert resp.status_code in (400, 422) and resp.headers["content-type"].startswith(PROBLEM)
        assert "x" * 300 not in resp.text  # never echoed back
        big = {"instances": [{"image": base64.b64encode(rgba_png()).decode(), "id": "x" * 257}]}
        assert_problem(client.post("/predict_dims", json=big), 422)


# -- 4. metric labels, empty tokens, model metadata, warm-up ----------------------------------------


@pytest.mark.parametrize("http", ["h11", "httptools"])
def test_invented_methods_share_one_metric_label(http: str, serve, exported) -> None:
    live = serve(settings(exported, http=http))
    with httpx.Client(base_url=live.url, timeout=30) as client:
        statuses = {client.request(f"INVENTED{i}", "/predict_dims").status_code for i in range(5)}
        text = client.get("/metrics").text
    assert "INVENTED" not in text
    resp = httpx.get(live.url + "/healthz/", headers={"host": "evil.example"}, timeout=10)
    assert resp.status_code == 404 and "location" not in resp.headers  # no redirect built from Host
    if http == "h11":  # h11 hands any token as a method to the app: one "other" label
        assert statuses == {405} and metric(text, "lsp_http_requests_total", method="other") >= 5
    else:  # llhttp knows the registered methods only: the parser answers 400, the app never sees it
        assert statuses == {400} and 'method="other"' not in text
    assert httpx.head(live.url + "/healthz", timeout=10).status_code == 200


@pytest.mark.parametrize("how", ["env", "flag", "blank"])
def test_empty_token_is_refused(how: str, exported) -> None:
    from service.main import main

    with pytest.raises(ValueError, match=r"LSP_TOKEN.*empty"):
        if how == "env":
            Settings.from_env({"LSP_TOKEN": ""})
        else:
            Settings.from_env({}, token="" if how == "flag" else "   ")
    with pytest.raises(SystemExit) as exc:
        main(["--model", str(exported["onnx"]), "--token", ""])
    message = str(exc.value.code)
    assert message.startswith("lsp-serve: ") and "token" in message and "\n" not in message


def with_metadata(src: Path, dst: Path, **changes: object) -> Path:
    import onnx

    model = onnx.load(str(src))
    for prop in model.metadata_props:
        if prop.key in changes:
            prop.value = json.dumps(changes[prop.key])
    onnx.save(model, str(dst))
    return dst


@pytest.mark.parametrize(
    "change",
    [
        {"dims": ["width", "height", "length"]},
        {"dims": ["height", "weight", "length"]},
        {"dims": ["height", "width"]},
        {"input_size": 96},
    ],
    ids=["reordered", "unknown", "count", "input_size"],
)
def test_metadata_that_disagrees_with_the_graph_is_refused(change: dict, exported, tmp_path) -> None:
    from lsp.runtime import SizePrior
    from service.main import main

    bad = with_metadata(exported["onnx"], tmp_path / "bad.onnx", **change)
    with pytest.raises(ValueError, match=r"dims|input"):
        SizePrior(bad, threads=1)
    with pytest.raises(SystemExit) as exc:  # caught at load, before the warm-up could catch it
        main(["--model", str(bad), "--no-warmup", "--port", "0"])
    assert str(exc.value.code).startswith("lsp-serve: cannot load model") and "\n" not in str(exc.value.code)


class WrongShapePrior:
    """A predictor answering one column too few: the warm-up must refuse it."""

    def __init__(self, inner: object) -> None:
        self.inner = inner
        self.name, self.version, self.dims = inner.name, inner.version, inner.dims
        self.spec, self.providers = inner.spec, inner.providers

    def describe(self) -> dict:
        return self.inner.describe()

    def predict_prepared(self, batch: np.ndarray) -> np.ndarray:
        return self.inner.predict_prepared(batch)[:, :2]


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_ready_only_after_a_real_warm_up(prior) -> None:
    from service.app import create_app
    from service.testing import LiveServer

    live = LiveServer(create_app(Settings(max_wait_ms=0), WrongShapePrior(prior)))
    with pytest.raises(RuntimeError, match="did not start"):
        live.start(timeout_s=20)
    live.stop()


# -- 5. exotic images, EXIF, smallest crop ----------------------------------------------------------

LIMITS = DecodeLimits(max_pixels=10**7, max_request_pixels=10**8, min_crop_px=8)
SPEC = CropSpec(input_size=64)


def test_sixteen_bit_greyscale_is_scaled_not_clipped() -> None:
    grey16 = np.full((40, 60), 32768, np.uint16)
    grey16[:, :30] = 8192
    mask = np.zeros((40, 60), np.uint8)
    mask[5:35, 5:55] = 255
    image = Image.fromarray(grey16)
    assert image.mode == "I;16"
    rgb, got_mask = decode_item(RawItem(png(grey16), png(mask), "0"), LIMITS, SPEC)
    assert rgb.dtype == np.uint8 and rgb.shape == (40, 60, 3)
    assert int(rgb[0, 45, 0]) == 128 and int(rgb[0, 10, 0]) == 32  # 32768 / 257, 8192 / 257: not 255
    assert got_mask.sum() == 30 * 50
    mask16 = (mask > 0).astype(np.uint16)  # a 16-bit 0/1 mask stays 0/1
    _, got = decode_item(RawItem(png(grey16), png(mask16), "0"), LIMITS, SPEC)
    assert got.sum() == 30 * 50


def test_unsupported_pixel_modes_are_refused_with_415(monkeypatch) -> None:
    real_open = Image.open

    def as_float(*args: object, **kw: object) -> Image.Image:  # no allowed format can carry mode F
        return real_open(*args, **kw).convert("F")

    monkeypatch.setattr(decoding.Image, "open", as_float)
    with pytest.raises(decoding.ItemRefusedError) as exc:
        decode_item(RawItem(rgba_png(), None, "0"), LIMITS, SPEC)
    assert (exc.value.status, exc.value.reason) == (415, "unsupported_mode")


def test_exif_orientation_is_applied() -> None:
    """A JPEG stored 60x40 with orientation 6 (rotate 90 cw) is a 40x60 image; its mask is 40x60."""
    stored = np.zeros((40, 60, 3), np.uint8)
    stored[:, :30] = 250  # left half bright as stored: the top half once rotated 90 degrees clockwise
    exif = Image.Exif()
    exif[0x0112] = 6
    buf = io.BytesIO()
    Image.fromarray(stored).save(buf, format="JPEG", exif=exif.tobytes(), quality=95)
    mask = np.full((60, 40), 255, np.uint8)
    rgb, _ = decode_item(RawItem(buf.getvalue(), png(mask), "0"), LIMITS, SPEC)
    assert rgb.shape == (60, 40, 3)
    assert rgb[:25].mean() > 200 and rgb[35:].mean() < 50
    with pytest.raises(decoding.ItemRefusedError, match=r"mask is"):
        decode_item(RawItem(buf.getvalue(), png(mask.T.copy()), "0"), LIMITS, SPEC)


def test_tiny_crops_are_refused(server) -> None:
    with httpx.Client(base_url=server.url, timeout=30) as client:
        for h, w in ((1, 1), (7, 60)):
            resp = client.post("/predict_dims", json=json_body(rgba_png(h, w)))
            assert [e["reason"] for e in assert_problem(resp, 422)["errors"]] == ["crop_too_small"]
        assert client.post("/predict_dims", json=json_body(rgba_png(8, 8))).status_code == 200


# -- 6. graceful shutdown and startup errors --------------------------------------------------------


def test_shutdown_cuts_off_with_503_after_a_fractional_grace_applied_once(prior) -> None:
    from service.app import create_app
    from service.testing import LiveServer

    app = create_app(Settings(max_wait_ms=0, warmup=False, graceful_timeout_s=0.8), SlowPrior(prior, 4.0))
    live = LiveServer(app).start()
    result: dict[str, httpx.Response] = {}
    asker = threading.Thread(
        target=lambda: result.setdefault(
            "r", httpx.post(live.url + "/predict_dims", json=json_body(rgba_png()), timeout=30)
        )
    )
    asker.start()
    stalled = raw_connect(live.url)  # a client stuck in its body must not hold shutdown up
    stalled.sendall(
        b"POST /predict_dims HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b"Content-Length: 5000\r\n\r\n{"
    )
    time.sleep(0.5)  # the first request is inside the slow predictor
    t0 = time.perf_counter()
    live.stop()
    stopped = time.perf_counter() - t0
    asker.join(10)
    cut = assert_problem(result["r"], 503)
    assert cut["type"].endswith("shutting-down") and result["r"].headers["retry-after"] == "1"
    assert read_all(stalled, timeout_s=5).startswith(b"HTTP/1.1 503")
    stalled.close()
    assert 0.7 < stopped < 2.0, stopped  # 0.8 s once: not 0 (int truncation), not 1.6 (twice), not 4


def test_a_stalled_upload_does_not_hold_shutdown(exported) -> None:
    from service.app import create_app
    from service.testing import LiveServer

    live = LiveServer(create_app(settings(exported, graceful_timeout_s=10))).start()
    stalled = raw_connect(live.url)
    stalled.sendall(
        b"POST /predict_dims HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b"Content-Length: 5000\r\n\r\n{"
    )
    time.sleep(0.3)
    t0 = time.perf_counter()
    live.stop()
    assert time.perf_counter() - t0 < 2.0  # not the 10 s grace, not the 30 s body timeout
    answer = read_all(stalled, timeout_s=5)
    stalled.close()
    assert answer.startswith(b"HTTP/1.1 503") and b"shutting-down" in answer, answer[:300]


def run_serve(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    import os

    full_env = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "service.main", *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=full_env,
        cwd=REPO,
    )


def test_keep_alive_answers_are_not_held_by_nagle(server) -> None:
    """The listener is made with ``IPPROTO_TCP`` so that asyncio turns Nagle's algorithm off on every
    connection: with it on, each keep-alive answer's body (uvicorn's second write) waited ~40 ms for
    the client's delayed ACK."""
    from service.main import bind

    with bind("127.0.0.1", 0) as listener:
        assert listener.proto == socket.IPPROTO_TCP
    host, port = server.url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as conn:
        stream = conn.makefile("rb")
        times_ms = []
        for _ in range(12):
            t0 = time.perf_counter()
            conn.sendall(f"GET /healthz HTTP/1.1\r\nHost: {host}\r\n\r\n".encode())
            length = 0
            while (line := stream.readline()) not in (b"\r\n", b""):
                if line.lower().startswith(b"content-length:"):
                    length = int(line.split(b":")[1])
            assert len(stream.read(length)) == length
            times_ms.append((time.perf_counter() - t0) * 1000)
    # ~0.5 ms each here, 44 ms with Nagle on: the median of the keep-alive ones (after the first)
    assert sorted(times_ms[1:])[len(times_ms) // 2] < 20, times_ms


def test_startup_errors_are_one_line(tmp_path, exported) -> None:
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"\x08\x07garbage" * 100)
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    port = str(busy.getsockname()[1])
    try:
        cases = {
            "missing": run_serve("--model", str(tmp_path / "nope.onnx"), "--port", "0"),
            "corrupt": run_serve("--model", str(corrupt), "--port", "0"),
            "log-level": run_serve("--model", str(exported["onnx"]), "--log-level", "loud"),
            # The port is checked before the model is opened: a missing model is not even noticed.
            "port": run_serve("--model", str(tmp_path / "nope.onnx"), "--port", port),
        }
    finally:
        busy.close()
    for name, proc in cases.items():
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 1 and len(lines) == 1, (name, proc.stderr)
        assert lines[0].startswith("lsp-serve: ") and "Traceback" not in proc.stderr, (name, proc.stderr)
    assert "nope.onnx" in cases["missing"].stderr and "corrupt.onnx" in cases["corrupt"].stderr
    assert "LSP_LOG_LEVEL" in cases["log-level"].stderr
    assert f":{port}" in cases["port"].stderr and "startup complete" not in cases["port"].stderr


def test_refusal_holds_are_drawn_around_the_delay(monkeypatch) -> None:
    """``hold_refusal``: a fixed hold without jitter, none at delay 0, and with jitter holds drawn
    over ``delay x (1 +- jitter)`` (spread, mean kept), so a flood refused together does not come back
    together."""
    import asyncio

    from service import admission

    slept: list[float] = []

    async def fake_sleep(seconds: float) -> None:
        slept.append(seconds)

    monkeypatch.setattr(admission.asyncio, "sleep", fake_sleep)

    async def holds(delay_s: float, jitter: float, n: int) -> list[float]:
        slept.clear()
        for _ in range(n):
            await admission.hold_refusal(delay_s, jitter)
        return list(slept)

    assert asyncio.run(holds(0.5, 0.0, 5)) == [0.5] * 5
    assert asyncio.run(holds(0.0, 0.3, 5)) == []
    drawn = np.array(asyncio.run(holds(0.5, 0.3, 2000)))
    assert drawn.min() >= 0.35 and drawn.max() <= 0.65
    assert drawn.std() > 0.07 and abs(drawn.mean() - 0.5) < 0.01  # uniform: std 0.3 x 0.5 / sqrt(3)
    assert Settings().refusal_jitter == 0.3
    with pytest.raises(ValueError, match="refusal_jitter"):
        Settings(refusal_jitter=1.0)


def test_the_door_refuses_before_the_app_and_frees_the_clients_slot() -> None:
    """``ClientLimitMiddleware``'s door: a refusal is a 503 problem+json with Retry-After that never
    reaches the app, counted, held ``refusal_delay_s`` (not when shutting down), slot given back."""
    import asyncio

    from starlette.routing import Route

    from service.admission import ClientLimiter, ClientLimitMiddleware
    from service.batcher import SHUTTING_DOWN

    route = Route("/predict_dims", endpoint=lambda request: None, methods=["POST"], name="predict_dims")
    reached, busy, reasons = [], [], ["the queue is full", SHUTTING_DOWN, None]

    async def app(scope, receive, send) -> None:
        reached.append(scope["path"])
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"{}"})

    limiter = ClientLimiter(per_client=1)
    middleware = ClientLimitMiddleware(
        app,
        limiter,
        [route],
        on_refused=lambda: None,
        retry_after_s=7,
        refusal_delay_s=0.3,
        door=lambda r, client: reasons.pop(0),
        on_busy=lambda: busy.append(1),
    )

    async def call() -> tuple[int, dict[bytes, bytes], bytes, float]:
        scope = {"type": "http", "method": "POST", "path": "/predict_dims", "client": ("10.0.0.1", 5),
                 "headers": [], "query_string": b"", "root_path": ""}  # fmt: skip
        sent: list[dict] = []

        async def receive() -> dict:
            return {"type": "http.request", "body": b"", "more_body": False}

        async def send(message: dict) -> None:
            sent.append(message)

        t0 = time.perf_counter()
        await middleware(scope, receive, send)
        took = time.perf_counter() - t0
        start = next(m for m in sent if m["type"] == "http.response.start")
        body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
        return start["status"], dict(start["headers"]), body, took

    status, headers, body, took = asyncio.run(call())
    assert status == 503 and headers[b"retry-after"] == b"7" and took >= 0.3
    assert json.loads(body)["detail"] == "the queue is full" and reached == [] and busy == [1]
    assert limiter.in_flight("10.0.0.1") == 0  # the slot is free again: the next call is not a 429
    status, _, body, took = asyncio.run(call())
    assert status == 503 and took < 0.2 and json.loads(body)["detail"] == SHUTTING_DOWN  # no tarpit
    status, _, _, _ = asyncio.run(call())
    assert status == 200 and reached == ["/predict_dims"] and busy == [1, 1]
