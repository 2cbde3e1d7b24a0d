"""A small closed-loop HTTP load generator for the LSP service (asyncio + httpx).

``concurrency`` clients each send a request, wait for its answer and send the next, until
``n_requests`` are done or ``duration_s`` has passed. Request bodies are encoded once beforehand so
that the client spends its CPU on HTTP, not on PNG encoding. ``run_v2_load`` drives the Open
Inference Protocol's ``infer`` instead, preparing each request's crops on the client (as the FUMET
v2 client does), so that work is part of every request's time.
"""

from __future__ import annotations

import asyncio
import json
import os
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from fumet.lsp_client import IMAGE_FORMATS, encode_rgba
from lsp.preprocess import Crop, CropSpec, prepare_batch
from service.timing import parse_server_timing

# What one request's ``send`` returns: answered in full, and its Server-Timing stages (ms; {}: none).
Answer = tuple[bool, dict[str, float]]


def encode_multipart_crops(
    crops: list[Crop], image_format: str = "png"
) -> list[tuple[str, tuple[str, bytes, str]]]:
    """Crops as ``image`` parts, one per crop: lossless RGBA whose alpha is the mask, encoded as the FUMET
    client encodes them (``fumet.lsp_client.encode_rgba``; ``png`` or ``webp``)."""
    mime = IMAGE_FORMATS[image_format]
    return [
        ("image", (f"car{i}.{image_format}", encode_rgba(crop, image_format), mime))
        for i, crop in enumerate(crops)
    ]


def build_request(crops: list[Crop], image_format: str = "png") -> tuple[bytes, str]:
    """A ready multipart body and its Content-Type for ``POST /predict_dims``."""
    req = httpx.Request("POST", "http://x/predict_dims", files=encode_multipart_crops(crops, image_format))
    return req.read(), req.headers["content-type"]


@dataclass
class LoadResult:
    requests: int = 0
    crops: int = 0
    window_crops: int = 0
    window_s: float = 0.0
    failures: int = 0
    elapsed_s: float = 0.0
    latencies_s: list[float] = field(default_factory=list)
    statuses: Counter = field(default_factory=Counter)
    errors: Counter = field(default_factory=Counter)
    # (latency s, Server-Timing stages ms) of each answered request that carried the header
    timed: list[tuple[float, dict[str, float]]] = field(default_factory=list)

    @property
    def crops_per_s(self) -> float:
        """Crops answered per second: within the time window in duration mode (the tail of requests
        still in flight when it closes is not counted), over the whole run otherwise."""
        if self.window_s:
            return self.window_crops / self.window_s
        return self.crops / self.elapsed_s if self.elapsed_s else 0.0

    def latency_ms(self, q: float) -> float:
        return float(np.percentile(self.latencies_s, q) * 1000) if self.latencies_s else float("nan")

    def stage_breakdown(self) -> dict[str, dict[str, float]] | None:
        """Where the answered requests' time went, from their Server-Timing headers (None: no header):
        the mean of each stage over all of them and over the slowest 1 % (at least one request),
        ``outside`` being the client's latency beyond the server's ``total`` (uvicorn, the kernel,
        the client itself). Means, so that each column adds up to its requests' mean latency."""
        if not self.timed:
            return None
        names = list(dict.fromkeys(name for _, stages in self.timed for name in stages))

        def means(rows: list[tuple[float, dict[str, float]]]) -> dict[str, float]:
            out = {name: float(np.mean([st.get(name, 0.0) for _, st in rows])) for name in names}
            out["outside"] = float(np.mean([lat * 1000 - st.get("total", 0.0) for lat, st in rows]))
            out["latency"] = float(np.mean([lat * 1000 for lat, _ in rows]))
            return {k: round(v, 1) for k, v in out.items()}

        ranked = sorted(self.timed, key=lambda row: row[0])
        slowest = ranked[-max(1, len(ranked) // 100) :]
        return {
            "all": means(ranked),
            "slowest_1pct": means(slowest),
            "requests": {"all": len(ranked), "slowest_1pct": len(slowest)},
        }

    def summary(self) -> dict[str, float | int | dict[str, int]]:
        return {
            "requests": self.requests,
            "crops": self.crops,
            "failures": self.failures,
            "elapsed_s": round(self.elapsed_s, 3),
            "crops_per_s": round(self.crops_per_s, 2),
            "requests_per_s": round(self.requests / self.elapsed_s, 2) if self.elapsed_s else 0.0,
            "p50_ms": round(self.latency_ms(50), 1),
            "p99_ms": round(self.latency_ms(99), 1),
            "statuses": {str(k): v for k, v in sorted(self.statuses.items())},
            "errors": dict(self.errors),
            **({"server_timing": breakdown} if (breakdown := self.stage_breakdown()) else {}),
        }


async def _run(
    send: Callable[[httpx.AsyncClient], Awaitable[Answer]],
    crops_per_request: int,
    concurrency: int,
    n_requests: int | None,
    duration_s: float | None,
) -> LoadResult:
    """Closed loop: ``concurrency`` clients each await ``send`` (one request: whether it was answered in
    full, and its Server-Timing stages) again and again, until ``n_requests`` or ``duration_s``."""
    result = LoadResult()
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    issued = 0
    start = time.perf_counter()
    stop_at = start + duration_s if duration_s is not None else float("inf")

    async def client(c: httpx.AsyncClient) -> None:
        nonlocal issued
        while time.perf_counter() < stop_at and (n_requests is None or issued < n_requests):
            issued += 1
            t0 = time.perf_counter()
            stages: dict[str, float] = {}
            try:
                ok, stages = await send(c)
            except _RefusedError as exc:
                result.statuses[exc.status] += 1
                ok = False
            except (httpx.HTTPError, ValueError, KeyError) as exc:
                result.errors[type(exc).__name__] += 1
                ok = False
            else:
                result.statuses[200] += 1  # send raises _RefusedError for any other status
            result.latencies_s.append(time.perf_counter() - t0)
            if ok and stages:
                result.timed.append((result.latencies_s[-1], stages))
            result.requests += 1
            if ok:
                result.crops += crops_per_request
                if time.perf_counter() <= stop_at:
                    result.window_crops += crops_per_request
            else:
                result.failures += 1

    async with httpx.AsyncClient(timeout=120, limits=limits) as c:
        await asyncio.gather(*(client(c) for _ in range(concurrency)))
    result.elapsed_s = time.perf_counter() - start
    result.window_s = duration_s or 0.0
    return result


class _RefusedError(Exception):
    def __init__(self, status: int) -> None:
        super().__init__(f"HTTP {status}")
        self.status = status


def run_load(
    url: str,
    crops: list[Crop],
    *,
    concurrency: int,
    n_requests: int | None = None,
    duration_s: float | None = None,
    token: str | None = None,
    image_format: str = "png",
) -> LoadResult:
    """Closed-loop load: each request carries all ``crops`` (encoded once, as ``image_format``); stops
    at ``n_requests`` or ``duration_s``."""
    if n_requests is None and duration_s is None:
        raise ValueError("give n_requests or duration_s")
    body, ctype = build_request(crops, image_format)
    headers = {"content-type": ctype, **({"authorization": f"Bearer {token}"} if token else {})}

    async def send(c: httpx.AsyncClient) -> Answer:
        resp = await c.post(url + "/predict_dims", content=body, headers=headers)
        if resp.status_code != 200:
            raise _RefusedError(resp.status_code)
        return len(resp.json()["predictions"]) == len(crops), _stages(resp)

    return asyncio.run(_run(send, len(crops), concurrency, n_requests, duration_s))


def run_v2_load(
    url: str,
    crops: list[Crop],
    spec: CropSpec,
    *,
    concurrency: int,
    n_requests: int | None = None,
    duration_s: float | None = None,
    model: str = "lsp",
) -> LoadResult:
    """Closed-loop load on ``POST /v2/models/<model>/infer`` with client-side preprocessing: each
    request prepares its ``crops`` with ``lsp.preprocess`` (in a worker thread, timed with the request)
    and sends the FP32 tensor [n, 3, S, S] as binary data, as ``fumet.lsp_client.V2Client`` does."""
    if n_requests is None and duration_s is None:
        raise ValueError("give n_requests or duration_s")
    n = len(crops)
    out_name = "dims_m"

    async def send(c: httpx.AsyncClient) -> Answer:
        batch = await asyncio.to_thread(prepare_batch, crops, spec)
        raw = batch.astype("<f4", copy=False).tobytes()
        tensor = {"name": "crops", "shape": list(batch.shape), "datatype": "FP32"}
        header = json.dumps(
            {
                "inputs": [{**tensor, "parameters": {"binary_data_size": len(raw)}}],
                "outputs": [{"name": out_name, "parameters": {"binary_data": True}}],
            }
        ).encode()
        headers = {
            "Inference-Header-Content-Length": str(len(header)),
            "content-type": "application/octet-stream",
        }
        resp = await c.post(f"{url}/v2/models/{model}/infer", content=header + raw, headers=headers)
        if resp.status_code != 200:
            raise _RefusedError(resp.status_code)
        split = int(resp.headers["Inference-Header-Content-Length"])
        outputs = json.loads(resp.content[:split])["outputs"]
        return outputs[0]["name"] == out_name and outputs[0]["shape"][0] == n, _stages(resp)

    return asyncio.run(_run(send, n, concurrency, n_requests, duration_s))


def _stages(resp: httpx.Response) -> dict[str, float]:
    """The answer's Server-Timing stages in ms ({} when the service sends none)."""
    value = resp.headers.get("server-timing")
    return parse_server_timing(value) if value else {}


def cpu_seconds(pid: int) -> float:
    """CPU time (user + system, every thread) process ``pid`` has used so far, seconds (Linux /proc)."""
    # The command name (field 2) may hold spaces: the fields after its closing bracket are fixed.
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_mb(pid: int) -> float:
    """Resident set size of process ``pid`` in MiB (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")
