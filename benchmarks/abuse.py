"""The abuse section of ``benchmarks.load_test`` (``--abuse``): cheap attacks while a normal client runs.

Each attack runs in its own process (so that its client work never holds the normal client's GIL)
for ``seconds`` while a normal closed-loop client measures its latency; the same client first runs
alone for the baseline. Beside the latencies the clients see, the server's own latency by status
(its ``lsp_http_request_duration_seconds`` histogram, read from ``/metrics`` before and after each
phase) says how much of a wait was the server's. The attacks:

- decode amplification: requests of one-colour RGBA PNGs (tiny to send, large to decode), each as
  large as the service's per-item limit allows and as many per request as its pixel budget allows;
- slow clients: connections that send half a body and stall, and connections that send nothing;
- overload: far more concurrent clients than the service can serve (its answer should be a fast
  refusal: 429 once one address holds ``max_client_requests``, 503 once the queue holds a second of
  work), from one address and spread over eight.

The attackers connect from other loopback addresses (127.0.0.2 and up; the normal client is
127.0.0.1), as attackers on a network would: the service's per-client limit and round-robin batches
work per address, so an attack from the normal client's own address would share its share.

Targets (issue 11): the normal client's p99 under any attack at most 3x its p99 alone; overload
answered 503 in under 1 s; RSS under any attack below 2x the idle RSS after warm-up.
"""

from __future__ import annotations

import asyncio
import io
import math
import multiprocessing
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import httpx
import numpy as np
from PIL import Image
from prometheus_client.parser import text_string_to_metric_families

from benchmarks.common import md_table
from benchmarks.http_load import build_request, cpu_seconds, rss_mb, run_load
from lsp.preprocess import Crop

P99_FACTOR = 3.0
RSS_FACTOR = 2.0
OVERLOAD_503_S = 1.0
ATTACKER_ADDRESSES = tuple(f"127.0.0.{i}" for i in range(2, 10))  # the normal client is 127.0.0.1
REFUSED = (429, 503)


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

        refused = [t for k in REFUSED for t in self.latencies_s.get(k, [])]
        return {
            "statuses": {str(k): v for k, v in sorted(self.statuses.items())},
            "errors": dict(self.errors),
            "latency_ms_by_status": {
                str(k): {"p50": q(v, 50), "p99": q(v, 99), "max": q(v, 100)}
                for k, v in sorted(self.latencies_s.items())
            },
            "refused_latency_ms": (
                {"p50": q(refused, 50), "p99": q(refused, 99), "max": q(refused, 100)} if refused else None
            ),
        }


async def _read_response(reader: asyncio.StreamReader) -> tuple[int, bool]:
    """One HTTP/1.1 response off ``reader``: (status, whether the server keeps the connection)."""
    head = await reader.readuntil(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split(" ", 2)[1])
    headers = dict(line.split(":", 1) for line in lines[1:] if ":" in line)
    fields = {k.strip().lower(): v.strip().lower() for k, v in headers.items()}
    await reader.readexactly(int(fields.get("content-length", "0")))
    return status, fields.get("connection") != "close"


async def _post_loop(
    url: str,
    body: bytes,
    ctype: str,
    stop: Any,
    clients: int,
    stats: AttackStats,
    addresses: tuple[str, ...] = ATTACKER_ADDRESSES[:1],
) -> None:
    """``clients`` closed loops over keep-alive connections, spread evenly over the source addresses.

    Plain HTTP/1.1 on asyncio streams with the request written once, as a flood tool (wrk, h2load)
    sends it: the attacker's own cost per request stays far below the server's, so its latencies are
    the server's. (One ``httpx.AsyncClient`` for 200 connections spent seconds per request in its own
    pool on these cores: its "503 in 11 s" was the client's.)
    """
    host, port = url.removeprefix("http://").split(":")
    request = (
        f"POST /predict_dims HTTP/1.1\r\nHost: {host}:{port}\r\nContent-Type: {ctype}\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    ).encode("latin-1") + body

    async def one(address: str) -> None:
        writer = None
        while not stop.is_set():
            try:
                if writer is None:
                    reader, writer = await asyncio.open_connection(host, int(port), local_addr=(address, 0))
                t0 = time.perf_counter()
                writer.write(request)
                status, keep = await _read_response(reader)
                stats.record(status, time.perf_counter() - t0)
            except (OSError, asyncio.IncompleteReadError, ValueError) as exc:
                stats.errors[type(exc).__name__] += 1
                keep = False
                await asyncio.sleep(0.05)
            if not keep and writer is not None:
                writer.close()
                writer = None
        if writer is not None:
            writer.close()

    await asyncio.gather(*(one(addresses[i % len(addresses)]) for i in range(clients)))


@dataclass(frozen=True)
class Attack:
    """An attack: what it does (for the report), and how (picklable: it runs in a child process).

    ``kind`` "post": ``args`` = (body, content type, clients, source addresses) sent in closed loops;
    "hold": ``args`` = (stalled, idle) connections of ``slow_clients``.
    """

    detail: str
    kind: str
    args: tuple[Any, ...]


async def _run_attack(attack: Attack, url: str, stop: Any, stats: AttackStats) -> None:
    if attack.kind == "post":
        body, ctype, clients, addresses = attack.args
        await _post_loop(url, body, ctype, stop, clients, stats, addresses)
    elif attack.kind == "hold":
        await _hold_connections(url, stop, stats, *attack.args)
    else:
        raise ValueError(f"unknown attack kind {attack.kind!r}")


def _attack_process(attack: Attack, url: str, ready: Any, stop: Any, out: Any) -> None:
    """Child process: set ``ready``, run ``attack`` until ``stop`` is set, put its summary on ``out``."""
    stats = AttackStats()
    ready.set()
    try:
        asyncio.run(_run_attack(attack, url, stop, stats))
    except Exception as exc:  # reported to the parent, which fails the phase with it
        out.put({"error": f"{type(exc).__name__}: {exc}"})
        raise
    out.put(stats.summary())


def decode_amplification(model: dict[str, Any], clients: int = 4) -> Attack:
    """Requests of the largest one-colour images the limits allow, as many as the budget allows."""
    side = math.isqrt(int(model["max_pixels"]))
    per_request = max(1, min(int(model["max_items"]), int(model["max_request_pixels"]) // (side * side)))
    png = one_colour_png(side)
    req = httpx.Request(
        "POST", "http://x/", files=[("image", (f"{i}.png", png, "image/png")) for i in range(per_request)]
    )
    body, ctype = req.read(), req.headers["content-type"]
    return Attack(
        f"{clients} clients, {per_request} x {side}x{side} one-colour PNGs ({len(body)} B) per request",
        "post",
        (body, ctype, clients, ATTACKER_ADDRESSES[:1]),
    )


def slow_clients(stalled: int = 20, idle: int = 50) -> Attack:
    """``stalled`` connections send a header and half a 1 MB body then stop; ``idle`` send nothing.
    Each reconnects when the server closes it (as an attacker would)."""
    return Attack(
        f"{stalled} half-body uploads that stall, {idle} silent connections from {ATTACKER_ADDRESSES[0]} "
        "(status 0: closed)",
        "hold",
        (stalled, idle),
    )


_HALF_BODY = (
    b"POST /predict_dims HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
    b"Content-Length: 1048576\r\n\r\n" + b'{"instances": [' + b" " * 524_288
)


async def _hold_connections(
    url: str, stop: Any, stats: AttackStats, stalled: int, idle: int, address: str = ATTACKER_ADDRESSES[0]
) -> None:
    async def hold(send: bytes) -> None:
        host, port = url.removeprefix("http://").split(":")
        while not stop.is_set():
            t0 = time.perf_counter()
            try:
                reader, writer = await asyncio.open_connection(host, int(port), local_addr=(address, 0))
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
                    except OSError:  # reset by the server (e.g. beyond its connection limit)
                        data = b""
                    if not data:  # the server closed the connection
                        stats.record(0, time.perf_counter() - t0)
                        break
                    if data.startswith(b"HTTP/1.1 "):
                        stats.record(int(data[9:12]), time.perf_counter() - t0)
            finally:
                writer.close()

    await asyncio.gather(*[hold(_HALF_BODY) for _ in range(stalled)], *[hold(b"") for _ in range(idle)])


def overload(crops: list[Crop], clients: int = 200, addresses: int = 1) -> Attack:
    """``clients`` closed-loop clients sending valid requests from ``addresses`` source addresses, far
    beyond what the service can serve; they retry at once, ignoring Retry-After, as a flood does."""
    body, ctype = build_request(crops)
    source = ATTACKER_ADDRESSES[:addresses]
    where = source[0] if addresses == 1 else f"{source[0]}-{source[-1].rsplit('.', 1)[1]}"
    return Attack(
        f"{clients} concurrent clients from {where}, {len(crops)} crop(s) per request",
        "post",
        (body, ctype, clients, source),
    )


def server_latency(before: str, after: str, route: str = "/predict_dims") -> dict[str, dict[str, float]]:
    """The server's latency by status between two ``/metrics`` texts, from its histogram's buckets:
    per status the request count and the upper bounds (ms) of the buckets holding p50 and p99."""

    def buckets(text: str) -> dict[str, dict[float, float]]:
        out: dict[str, dict[float, float]] = {}
        for family in text_string_to_metric_families(text):
            if family.name != "lsp_http_request_duration_seconds":
                continue
            for sample in family.samples:
                if sample.name.endswith("_bucket") and sample.labels.get("route") == route:
                    le = float(sample.labels["le"])
                    status = out.setdefault(sample.labels["status"], {})
                    status[le] = status.get(le, 0.0) + sample.value
        return out

    start, end = buckets(before), buckets(after)
    result: dict[str, dict[str, float]] = {}
    for status, counts in end.items():
        cumulative = sorted((le, n - start.get(status, {}).get(le, 0.0)) for le, n in counts.items())
        total = cumulative[-1][1]
        if total <= 0:
            continue

        p50, p99 = (next(le for le, n in cumulative if n >= q * total) * 1000 for q in (0.5, 0.99))
        result[status] = {"count": int(total), "p50_le_ms": p50, "p99_le_ms": p99}
    return result


class CpuMeter:
    """Cores each process used from construction to ``cores()``: CPU seconds over wall seconds.

    ``pids`` names the processes to watch; this process (the normal client's load generator) is
    always counted as ``normal_client``. On a machine whose cores the attacker, the client and the
    server share, these say how much of the machine the attack took from the server.
    """

    def __init__(self, pids: dict[str, int | None]) -> None:
        self._pids = {name: pid for name, pid in pids.items() if pid is not None}
        self._t0 = time.perf_counter()
        self._start = self._sample({})

    def _sample(self, fallback: dict[str, float]) -> dict[str, float]:
        out = {"normal_client": time.process_time()}
        for name, pid in self._pids.items():
            try:
                out[name] = cpu_seconds(pid)
            except OSError:  # the process is gone: it used nothing since the fallback's sample
                out[name] = fallback.get(name, 0.0)
        return out

    def cores(self) -> dict[str, float]:
        """Cores used per process since construction (1.0: one core busy the whole time)."""
        wall = max(time.perf_counter() - self._t0, 1e-9)
        end = self._sample(self._start)
        return {name: round((end[name] - self._start[name]) / wall, 2) for name in self._start}


def _sample_rss(pid: int, stop: threading.Event, samples: list[float]) -> threading.Thread:
    def run() -> None:
        while not stop.wait(0.25):
            samples.append(rss_mb(pid))

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


ATTACK_NAMES = ("decode amplification", "slow clients", "overload", "overload, 8 addresses")


def attacks_for(model: dict[str, Any], crops: list[Crop]) -> dict[str, Attack]:
    """Every attack of the abuse section by name (``ATTACK_NAMES``), for the model ``/v1/model`` describes."""
    return {
        "decode amplification": decode_amplification(model),
        "slow clients": slow_clients(),
        "overload": overload(crops),
        "overload, 8 addresses": overload(crops, addresses=8),
    }


def run_abuse(
    url: str,
    pid: int,
    crops: list[Crop],
    *,
    seconds: float,
    concurrency: int,
    warmup_s: float = 2.0,
    only: tuple[str, ...] | None = None,
) -> dict[str, Any]:
    """Baseline, then each attack (``only``: those of ``ATTACK_NAMES``; None: all) with the normal
    client beside it; returns the figures and checks."""
    unknown = sorted(set(only or ()) - set(ATTACK_NAMES))
    if unknown:
        raise ValueError(f"unknown attack(s) {unknown}; known: {list(ATTACK_NAMES)}")
    model = httpx.get(url + "/v1/model", timeout=30).json()
    run_load(url, crops, concurrency=concurrency, duration_s=warmup_s)
    idle_rss = rss_mb(pid)
    meter = CpuMeter({"server": pid})
    baseline = run_load(url, crops, concurrency=concurrency, duration_s=seconds).summary()
    baseline["cpu_cores"] = meter.cores()
    attacks = {k: v for k, v in attacks_for(model, crops).items() if only is None or k in only}
    phases: dict[str, Any] = {}
    ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: no threads of ours forked
    for name, attack in attacks.items():
        ready, stop, results, samples = ctx.Event(), ctx.Event(), ctx.Queue(), [rss_mb(pid)]
        before = httpx.get(url + "/metrics", timeout=30).text
        child = ctx.Process(target=_attack_process, args=(attack, url, ready, stop, results), daemon=True)
        child.start()
        if not ready.wait(120):
            raise RuntimeError(f"the {name} attacker process did not start")
        sampler_stop = threading.Event()
        sampler = _sample_rss(pid, sampler_stop, samples)
        time.sleep(0.5)  # let the attack reach its steady state
        meter = CpuMeter({"server": pid, "attacker": child.pid})
        normal = run_load(url, crops, concurrency=concurrency, duration_s=seconds).summary()
        cores = meter.cores()
        stop.set()
        sampler_stop.set()
        attacker = results.get(timeout=60)
        if "error" in attacker:
            raise RuntimeError(f"the {name} attacker failed: {attacker['error']}")
        child.join(30)
        sampler.join(30)
        after = httpx.get(url + "/metrics", timeout=30).text
        phases[name] = {
            "attack": attack.detail,
            "normal_client": normal,
            "attacker": attacker,
            "server_latency": server_latency(before, after),
            "rss_peak_mb": round(max(samples), 1),
            "cpu_cores": cores,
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
    for name, phase in phases.items():
        if not name.startswith("overload"):
            continue
        refused = phase["attacker"].get("refused_latency_ms")
        checks[f"{name}: refusal (429/503) p99 < {OVERLOAD_503_S:g} s"] = (
            bool(refused) and refused["p99"] < OVERLOAD_503_S * 1000
        )
        # The same inside the server (its histogram's bucket bound): the rest of the client's wait is
        # the kernel's queues and the attackers' own event loops on the shared cores.
        server = [v["p99_le_ms"] for k, v in phase.get("server_latency", {}).items() if int(k) in REFUSED]
        checks[f"{name}: server-side refusal p99 <= {OVERLOAD_503_S:g} s"] = (
            bool(server) and max(server) <= OVERLOAD_503_S * 1000
        )
    return checks


def _cores(cores: dict[str, float] | None) -> str:
    if not cores:
        return "–"
    names = ("server", "attacker", "normal_client")
    return " / ".join(f"{cores[k]:.2f}" if k in cores else "–" for k in names)


def abuse_markdown(data: dict[str, Any], machine: str) -> str:
    """The abuse report as markdown."""
    base = data["baseline"]
    idle = data["idle_rss_mb"]
    rows = [["no attack", "–", base["p50_ms"], base["p99_ms"], base["statuses"], "–", "–", idle]]
    rows[0].append(_cores(base.get("cpu_cores")))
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
        refused = phase["attacker"].get("refused_latency_ms")
        rows[-1][5] = f"{refused['p50']:.0f} / {refused['p99']:.0f}" if refused else "–"
        server = phase.get("server_latency", {})
        rows[-1].insert(
            6,
            " ".join(f"{k}: {v['p50_le_ms']:g}/{v['p99_le_ms']:g}" for k, v in sorted(server.items())) or "–",
        )
        rows[-1].append(_cores(phase.get("cpu_cores")))
    details = [f"- {name}: {phase['attack']}" for name, phase in data["attacks"].items()]
    checks = [f"- {'PASS' if ok else 'FAIL'}: {name}" for name, ok in data["checks"].items()]
    stages = _stage_table(data)
    m = data["model"]
    return "\n".join(
        [
            "# LSP service under abuse",
            "",
            f"{m['name']} at {m['input_size']} px; {machine}; `lsp-serve` subprocess on loopback "
            f"(HTTP parser {data.get('http_parser', 'h11')}) with default limits "
            f"(max_pixels {m['max_pixels']}, max_request_pixels {m['max_request_pixels']})"
            + (f", inference workers {data['inference_workers']}" if data.get("inference_workers") else "")
            + ". "
            f"A normal client ({data['normal_concurrency']} closed-loop connection(s)) runs "
            f"{data['seconds_per_phase']:g} s alone, then the same beside each attack. Attacker, client and "
            "server share the machine's cores: on a loaded machine these timings say little. The attacker "
            "runs in its own process; the server-side column is the service's own latency histogram for "
            "every /predict_dims request of the phase (attacker's and normal client's), as bucket bounds; "
            "the cores column is each process's CPU time over the phase's wall time (what the attack took "
            "from the server on the shared cores)."
            + (
                " 1-minute load average {:.2f} before, {:.2f} after.".format(*data["load_average"])
                if "load_average" in data
                else ""
            ),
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
                    "attacker 429/503 p50 / p99 ms",
                    "server-side p50/p99 ms by status (≤ bucket)",
                    "server RSS MiB (peak)",
                    "cores used: server / attacker / normal client",
                ],
                rows,
                ".1f",
            ),
            "",
            *stages,
            *checks,
            "",
        ]
    )


def _stage_table(data: dict[str, Any]) -> list[str]:
    """The normal client's Server-Timing breakdown per phase (lines of markdown; none without it)."""
    phases = [("no attack", data["baseline"])]
    phases += [(name, phase["normal_client"]) for name, phase in data["attacks"].items()]
    phases = [(name, n["server_timing"]) for name, n in phases if n.get("server_timing")]
    if not phases:
        return []
    names = list(dict.fromkeys(k for _, st in phases for k in st["all"] if k not in ("total", "latency")))
    rows = [
        [name, f"{st['requests']['all']} / {st['requests']['slowest_1pct']}"]
        + [f"{st['all'].get(k, 0):.0f} / {st['slowest_1pct'].get(k, 0):.0f}" for k in (*names, "latency")]
        for name, st in phases
    ]
    return [
        "Where the normal client's time went, from each answer's Server-Timing header (`lsp-serve "
        "--server-timing`; `service/timing.py` says what each stage holds): mean ms over all its answered "
        "requests / over its slowest 1 %; `outside` is the client's latency beyond the server's total "
        "(uvicorn reading the request and writing the answer once the event loop gets to them, the "
        "kernel, the client's own loop).",
        "",
        md_table(["phase", "requests (all / slowest 1 %)", *names, "latency"], rows, ".1f"),
        "",
    ]
