"""The abuse section of ``benchmarks.load_test`` (``--abuse``): cheap attacks while a normal client runs.

Each attack runs in its own thread (its own event loop) for ``seconds`` while a normal closed-loop
client measures its latency; the same client first runs alone for the baseline. The attacks:

- decode amplification: requests of one-colour RGBA PNGs (tiny to send, large to decode), each as
  large as the service's per-item limit allows and as many per request as its pixel budget allows;
- slow clients: connections that send half a body and stall, and connections that send nothing;
- overload: far more concurrent clients than the service can serve (its answer should be a fast 503).

Targets (issue 11): the normal client's p99 under any attack at most 3x its p99 alone; overload
answered 503 in under 1 s; RSS under any attack below 2x the idle RSS after warm-up.
"""

from __future__ import annotations

import asyncio
import io
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any

import httpx
import numpy as np
from PIL import Image

from benchmarks.common import md_table
from benchmarks.http_load import build_request, rss_mb, run_load
from lsp.preprocess import Crop

P99_FACTOR = 3.0
RSS_FACTOR = 2.0
OVERLOAD_503_S = 1.0


def one_colour_png(side: int) -> bytes:
    """A ``side`` x ``side`` RGBA PNG of one colour: a few kB on the wire, side² x 4 bytes decoded."""
    buf = io.BytesIO()
    Image.new("RGBA", (side, side), (90, 90, 90, 255)).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


@dataclass
class AttackStats:
    """What the attacker saw: answers by status, and latencies by status."""

    statuses: Counter = field(default_factory=Counter)
    latencies_s: dict[int, list[float]] = field(default_factory=dict)
    errors: Counter = field(default_factory=Counter)

    def record(self, status: int, seconds: float) -> None:
        self.statuses[status] += 1
        self.latencies_s.setdefault(status, []).append(seconds)

    def summary(self) -> dict[str, Any]:
        def q(values: list[float], p: float) -> float:
            return round(float(np.percentile(values, p)) * 1000, 1)

        return {
            "statuses": {str(k): v for k, v in sorted(self.statuses.items())},
            "errors": dict(self.errors),
            "latency_ms_by_status": {
                str(k): {"p50": q(v, 50), "p99": q(v, 99), "max": q(v, 100)}
                for k, v in sorted(self.latencies_s.items())
            },
        }


async def _post_loop(
    url: str, body: bytes, ctype: str, stop: threading.Event, clients: int, stats: AttackStats
) -> None:
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)

    async def one(c: httpx.AsyncClient) -> None:
        while not stop.is_set():
            t0 = time.perf_counter()
            try:
                resp = await c.post(url + "/predict_dims", content=body, headers={"content-type": ctype})
                stats.record(resp.status_code, time.perf_counter() - t0)
            except httpx.HTTPError as exc:
                stats.errors[type(exc).__name__] += 1
                await asyncio.sleep(0.05)

    async with httpx.AsyncClient(timeout=60, limits=limits) as c:
        await asyncio.gather(*(one(c) for _ in range(clients)))


@dataclass(frozen=True)
class Attack:
    """An attack: what it does (for the report) and the coroutine that does it until ``stop`` is set."""

    detail: str
    run: Callable[[str, threading.Event, AttackStats], Coroutine[Any, Any, None]]


def decode_amplification(model: dict[str, Any], clients: int = 4) -> Attack:
    """Requests of the largest one-colour images the limits allow, as many as the budget allows."""
    side = math.isqrt(int(model["max_pixels"]))
    per_request = max(1, min(int(model["max_items"]), int(model["max_request_pixels"]) // (side * side)))
    png = one_colour_png(side)
    req = httpx.Request(
        "POST", "http://x/", files=[("image", (f"{i}.png", png, "image/png")) for i in range(per_request)]
    )
    body, ctype = req.read(), req.headers["content-type"]

    async def attack(url: str, stop: threading.Event, stats: AttackStats) -> None:
        await _post_loop(url, body, ctype, stop, clients, stats)

    return Attack(
        f"{clients} clients, {per_request} x {side}x{side} one-colour PNGs ({len(body)} B) per request",
        attack,
    )


def slow_clients(stalled: int = 20, idle: int = 50) -> Attack:
    """``stalled`` connections send a header and half a 1 MB body then stop; ``idle`` send nothing.
    Each reconnects when the server closes it (as an attacker would)."""

    async def hold(url: str, stop: threading.Event, stats: AttackStats, send: bytes) -> None:
        host, port = url.removeprefix("http://").split(":")
        while not stop.is_set():
            t0 = time.perf_counter()
            try:
                reader, writer = await asyncio.open_connection(host, int(port))
            except OSError as exc:
                stats.errors[type(exc).__name__] += 1
                await asyncio.sleep(0.1)
                continue
            writer.write(send)
            try:
                while not stop.is_set():
                    try:
                        data = await asyncio.wait_for(reader.read(65536), 0.2)
                    except asyncio.TimeoutError:
                        continue
                    if not data:  # the server closed the connection
                        stats.record(0, time.perf_counter() - t0)
                        break
                    if data.startswith(b"HTTP/1.1 "):
                        stats.record(int(data[9:12]), time.perf_counter() - t0)
            finally:
                writer.close()

    half_body = (
        b"POST /predict_dims HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b"Content-Length: 1048576\r\n\r\n" + b'{"instances": [' + b" " * 524_288
    )

    async def attack(url: str, stop: threading.Event, stats: AttackStats) -> None:
        tasks = [hold(url, stop, stats, half_body) for _ in range(stalled)]
        tasks += [hold(url, stop, stats, b"") for _ in range(idle)]
        await asyncio.gather(*tasks)

    return Attack(
        f"{stalled} half-body uploads that stall, {idle} silent connections (status 0: closed)", attack
    )


def overload(crops: list[Crop], clients: int = 200) -> Attack:
    """``clients`` closed-loop clients sending valid requests, far beyond what the service can serve."""
    body, ctype = build_request(crops)

    async def attack(url: str, stop: threading.Event, stats: AttackStats) -> None:
        await _post_loop(url, body, ctype, stop, clients, stats)

    return Attack(f"{clients} concurrent clients, {len(crops)} crop(s) per request", attack)


def _in_thread(attack: Attack, url: str, stop: threading.Event, stats: AttackStats) -> threading.Thread:
    thread = threading.Thread(target=lambda: asyncio.run(attack.run(url, stop, stats)), daemon=True)
    thread.start()
    return thread


def _sample_rss(pid: int, stop: threading.Event, samples: list[float]) -> threading.Thread:
    def run() -> None:
        while not stop.wait(0.25):
            samples.append(rss_mb(pid))

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def run_abuse(
    url: str, pid: int, crops: list[Crop], *, seconds: float, concurrency: int, warmup_s: float = 2.0
) -> dict[str, Any]:
    """Baseline, then each attack with the normal client beside it; returns the figures and checks."""
    model = httpx.get(url + "/v1/model", timeout=30).json()
    run_load(url, crops, concurrency=concurrency, duration_s=warmup_s)
    idle_rss = rss_mb(pid)
    baseline = run_load(url, crops, concurrency=concurrency, duration_s=seconds).summary()
    attacks = {
        "decode amplification": decode_amplification(model),
        "slow clients": slow_clients(),
        "overload": overload(crops),
    }
    phases: dict[str, Any] = {}
    for name, attack in attacks.items():
        stop, stats, samples = threading.Event(), AttackStats(), [rss_mb(pid)]
        threads = [_in_thread(attack, url, stop, stats), _sample_rss(pid, stop, samples)]
        time.sleep(0.5)  # let the attack reach its steady state
        normal = run_load(url, crops, concurrency=concurrency, duration_s=seconds).summary()
        stop.set()
        for t in threads:
            t.join(30)
        phases[name] = {
            "attack": attack.detail,
            "normal_client": normal,
            "attacker": stats.summary(),
            "rss_peak_mb": round(max(samples), 1),
        }
        time.sleep(1.0)  # let the service settle before the next attack
    return {
        "model": {
            k: model[k] for k in ("name", "input_size", "max_pixels", "max_request_pixels", "max_items")
        },
        "seconds_per_phase": seconds,
        "normal_concurrency": concurrency,
        "idle_rss_mb": round(idle_rss, 1),
        "baseline": baseline,
        "attacks": phases,
        "checks": _checks(baseline, phases, idle_rss),
    }


def _checks(baseline: dict[str, Any], phases: dict[str, Any], idle_rss: float) -> dict[str, Any]:
    checks: dict[str, Any] = {}
    for name, phase in phases.items():
        p99 = phase["normal_client"]["p99_ms"]
        checks[f"{name}: normal p99 <= {P99_FACTOR:g}x baseline"] = p99 <= P99_FACTOR * baseline["p99_ms"]
        checks[f"{name}: RSS < {RSS_FACTOR:g}x idle"] = phase["rss_peak_mb"] < RSS_FACTOR * idle_rss
    refused = phases.get("overload", {}).get("attacker", {}).get("latency_ms_by_status", {}).get("503")
    checks[f"overload: 503 p99 < {OVERLOAD_503_S:g} s"] = (
        bool(refused) and refused["p99"] < OVERLOAD_503_S * 1000
    )
    return checks


def abuse_markdown(data: dict[str, Any], machine: str) -> str:
    """The abuse report as markdown."""
    base = data["baseline"]
    rows = [["no attack", "–", base["p50_ms"], base["p99_ms"], base["statuses"], "–", data["idle_rss_mb"]]]
    for name, phase in data["attacks"].items():
        n = phase["normal_client"]
        rows.append(
            [
                name,
                phase["attacker"]["statuses"],
                n["p50_ms"],
                n["p99_ms"],
                n["statuses"],
                "",
                phase["rss_peak_mb"],
            ]
        )
        refused = phase["attacker"]["latency_ms_by_status"].get("503")
        rows[-1][5] = f"{refused['p50']:.0f} / {refused['p99']:.0f}" if refused else "–"
    details = [f"- {name}: {phase['attack']}" for name, phase in data["attacks"].items()]
    checks = [f"- {'PASS' if ok else 'FAIL'}: {name}" for name, ok in data["checks"].items()]
    m = data["model"]
    return "\n".join(
        [
            "# LSP service under abuse",
            "",
            f"{m['name']} at {m['input_size']} px; {machine}; `lsp-serve` subprocess on loopback with "
            f"default limits (max_pixels {m['max_pixels']}, max_request_pixels {m['max_request_pixels']}). "
            f"A normal client ({data['normal_concurrency']} closed-loop connection(s)) runs "
            f"{data['seconds_per_phase']:g} s alone, then the same beside each attack. Attacker, client and "
            "server share the machine's cores: on a loaded machine these timings say little.",
            "",
            *details,
            "",
            md_table(
                [
                    "phase",
                    "attacker statuses",
                    "normal p50 ms",
                    "normal p99 ms",
                    "normal statuses",
                    "attacker 503 p50 / p99 ms",
                    "server RSS MiB (peak)",
                ],
                rows,
                ".1f",
            ),
            "",
            *checks,
            "",
        ]
    )
