"""A bounded load run of ``lsp-serve``: N requests at concurrency C, zero failures, flat memory.

    python -m benchmarks.load_test                        # 2,000 requests, 32 clients, atto at 300 px
    python -m benchmarks.load_test --model models/lsp.onnx --requests 5000
    python -m benchmarks.load_test --abuse                # the abuse section (benchmarks/abuse.py)

The server's resident memory is sampled after a warm-up run (allocators and ONNX Runtime arenas reach
most of their working size there), every half second during the measured run, and at its end. Memory
is "flat" when it grew at most ``--rss-tolerance-mb`` over the measured run's second half (it may
shrink): a leak grows with every request, in both halves alike, while the allocators' last growth
after a short warm-up is over by then (it showed as +29 MiB from the warm-up to the end with +1 MiB from the
middle to the end). The growth from the warm-up to the end is reported beside it. Writes reports/load_test.md
and .json and prints them; exits 1 when a request failed or memory grew.

``--abuse`` runs the abuse section instead: a normal client's p50/p99 alone and beside each attack
(decode amplification, slow clients, overload), the overload's 503 latency and the server's RSS
against its idle RSS; writes reports/load_test_abuse.md and .json; exits 1 when a target is missed.
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
import threading
from pathlib import Path
from typing import Any

from benchmarks.abuse import ATTACK_NAMES, abuse_markdown, run_abuse
from benchmarks.common import LspService, machine_description, md_table, write_report
from benchmarks.http_load import rss_mb, run_load
from benchmarks.lsp_speed import DEFAULT_KITTI, REPO, benchmark_crops, prepare_models
from lsp.cli import HelpFormatter, configure_logging
from lsp.quantize import SERVICE_MAX_BATCH
from service.server import http_implementation

log = logging.getLogger("benchmarks.load_test")


class RssSampler:
    """Samples a process's RSS (MiB) every ``period_s`` in a thread until stopped."""

    def __init__(self, pid: int, period_s: float = 0.5) -> None:
        self.pid, self.period_s = pid, period_s
        self.samples: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.samples.append(rss_mb(self.pid))

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def second_half_rss_growth(samples: list[float], rss_warm: float, rss_end: float) -> tuple[float, float]:
    """The RSS (MiB) at the measured run's middle sample, and the growth from there to the end: what
    a leak keeps adding, once the allocators' growth after the warm-up is over (no samples: the
    warm-up's RSS stands for the middle)."""
    middle = samples[len(samples) // 2] if samples else rss_warm
    return middle, rss_end - middle


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.load_test",
        description=__doc__.split("\n\n")[0],
        formatter_class=HelpFormatter,
    )
    p.add_argument("--model", type=Path, default=None, help="ONNX model (default: export a random-init one)")
    p.add_argument("--backbone", default="convnextv2_atto", help="backbone of the random-init model")
    p.add_argument("--input-size", type=int, default=300, help="input side of the random-init model")
    p.add_argument("--kitti", type=Path, default=DEFAULT_KITTI, help="KITTI object root for real crops")
    p.add_argument("--requests", type=int, default=2000, help="measured requests")
    p.add_argument("--warmup-requests", type=int, default=500, help="requests before the first RSS sample")
    p.add_argument("--concurrency", type=int, default=32, help="concurrent clients")
    p.add_argument("--crops-per-request", type=int, default=1, help="crops per request")
    p.add_argument("--max-batch", type=int, default=SERVICE_MAX_BATCH, help="service --max-batch")
    p.add_argument("--max-wait-ms", type=float, default=5.0, help="service --max-wait-ms")
    p.add_argument(
        "--rss-tolerance-mb",
        type=float,
        default=20.0,
        help="allowed RSS growth over the run's second half, MiB",
    )
    p.add_argument("--out", type=Path, default=REPO / "reports" / "load_test", help="report path stem")
    p.add_argument("--abuse", action="store_true", help="run the abuse section instead of the load run")
    p.add_argument("--abuse-seconds", type=float, default=30.0, help="seconds per abuse phase")
    p.add_argument("--abuse-concurrency", type=int, default=2, help="the normal client's connections")
    p.add_argument(
        "--abuse-attacks",
        nargs="+",
        choices=ATTACK_NAMES,
        default=None,
        metavar="NAME",
        help=f"run only these attacks (default: all of {', '.join(repr(n) for n in ATTACK_NAMES)})",
    )
    p.add_argument(
        "--http", choices=["auto", "httptools", "h11"], default="auto", help="lsp-serve --http (abuse run)"
    )
    p.add_argument(
        "--inference-workers", type=int, default=None, help="lsp-serve --inference-workers (abuse run)"
    )
    p.add_argument(
        "--abuse-out", type=Path, default=REPO / "reports" / "load_test_abuse", help="abuse report path stem"
    )
    return p


def abuse_main(args: argparse.Namespace) -> int:
    """The abuse section against a fresh ``lsp-serve`` with its default limits."""
    crops = benchmark_crops(args.kitti, args.crops_per_request)
    with tempfile.TemporaryDirectory(prefix="lsp-abuse-") as tmp:
        work = Path(tmp)
        model = args.model or prepare_models(work, None, args.backbone, args.input_size)[1]
        extra = ["--log-level", "warning", "--http", args.http, "--server-timing"]
        if args.inference_workers is not None:
            extra += ["--inference-workers", str(args.inference_workers)]
        load_before = os.getloadavg()[0]
        with LspService(model, work / "serve.log", extra_args=extra) as svc:
            pid = svc.pid
            data = run_abuse(
                svc.url,
                pid,
                crops,
                seconds=args.abuse_seconds,
                concurrency=args.abuse_concurrency,
                only=tuple(args.abuse_attacks) if args.abuse_attacks else None,
            )
    data["machine"] = machine_description()
    data["http_parser"] = http_implementation(args.http)
    data["inference_workers"] = args.inference_workers
    data["load_average"] = [load_before, os.getloadavg()[0]]
    markdown = abuse_markdown(data, data["machine"])
    md, js = write_report(args.abuse_out, markdown, data)
    print(markdown)
    print(f"wrote {md} and {js}")
    return 0 if all(data["checks"].values()) else 1


def load_service_args(args: argparse.Namespace) -> list[str]:
    """``lsp-serve`` flags of the throughput run (the abuse run keeps the service's defaults)."""
    extra = [
        "--max-batch",
        str(args.max_batch),
        "--max-wait-ms",
        str(args.max_wait_ms),
        "--log-level",
        "warning",
    ]
    extra += ["--queue-size", str(max(512, 2 * args.concurrency * args.crops_per_request))]
    # A throughput run, not an overload test: every request is queued however long it waits (the
    # default 1 s bound would refuse part of a closed loop of this many crops; benchmarks.abuse tests it).
    extra += ["--max-queue-delay-s", "600"]
    # The clients share one address and stand for that many hosts: the per-address bound (16 by
    # default, 429 beyond) would refuse half of 32 of them; benchmarks.abuse tests that bound too.
    extra += ["--max-client-requests", str(max(16, args.concurrency))]
    return extra


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging()
    logging.getLogger("httpx").setLevel(logging.WARNING)
    if args.abuse:
        return abuse_main(args)
    crops = benchmark_crops(args.kitti, args.crops_per_request)
    extra = load_service_args(args)
    with tempfile.TemporaryDirectory(prefix="lsp-load-") as tmp:
        work = Path(tmp)
        model = args.model or prepare_models(work, None, args.backbone, args.input_size)[1]
        with LspService(model, work / "serve.log", extra_args=extra) as svc:
            pid = svc.pid
            rss_start = rss_mb(pid)
            warm = run_load(svc.url, crops, concurrency=args.concurrency, n_requests=args.warmup_requests)
            rss_warm = rss_mb(pid)
            with RssSampler(pid) as sampler:
                result = run_load(svc.url, crops, concurrency=args.concurrency, n_requests=args.requests)
            rss_end = rss_mb(pid)
        server_log = (work / "serve.log").read_text(errors="replace")
    if result.failures or warm.failures:
        log.warning("failed requests %s; lsp-serve log tail:\n%s", result.errors, server_log[-4000:])
    growth = rss_end - rss_warm
    rss_mid, second_half_growth = second_half_rss_growth(sampler.samples, rss_warm, rss_end)
    data: dict[str, Any] = {
        "machine": machine_description(),
        "model": str(args.model) if args.model else f"{args.backbone} {args.input_size} px, random init",
        "concurrency": args.concurrency,
        "crops_per_request": args.crops_per_request,
        "warmup": warm.summary(),
        "run": result.summary(),
        "rss_mb": {
            "start": round(rss_start, 1),
            "after_warmup": round(rss_warm, 1),
            "mid_run": round(rss_mid, 1),
            "peak_during_run": round(max(sampler.samples, default=rss_end), 1),
            "end": round(rss_end, 1),
            "growth": round(growth, 1),
            "growth_second_half": round(second_half_growth, 1),
            "deciles_during_run": [
                round(sampler.samples[min(len(sampler.samples) - 1, i * len(sampler.samples) // 10)], 1)
                for i in range(11)
            ]
            if sampler.samples
            else [],
        },
    }
    flat = second_half_growth <= args.rss_tolerance_mb  # shrinking is not a leak
    ok = result.failures == 0 and warm.failures == 0 and flat
    s, r = result.summary(), data["rss_mb"]
    markdown = "\n".join(
        [
            "# LSP service load test",
            "",
            f"{data['model']}; {data['machine']}; `lsp-serve` subprocess on loopback, max batch "
            f"{args.max_batch}, max wait {args.max_wait_ms} ms; {args.concurrency} closed-loop clients, "
            f"{args.crops_per_request} crop(s) per request; {args.warmup_requests} warm-up requests first.",
            "",
            md_table(
                ["requests", "failed", "statuses", "seconds", "requests/s", "p50 ms", "p99 ms"],
                [
                    [
                        s["requests"],
                        s["failures"],
                        s["statuses"],
                        s["elapsed_s"],
                        s["requests_per_s"],
                        s["p50_ms"],
                        s["p99_ms"],
                    ]
                ],
                ".1f",
            ),
            "",
            md_table(
                [
                    "RSS MiB: start",
                    "after warm-up",
                    "mid-run",
                    "peak during run",
                    "end",
                    "growth from warm-up",
                    "growth, second half",
                ],
                [
                    [
                        r["start"],
                        r["after_warmup"],
                        r["mid_run"],
                        r["peak_during_run"],
                        r["end"],
                        r["growth"],
                        r["growth_second_half"],
                    ]
                ],
                ".1f",
            ),
            "",
            f"Result: {'PASS' if ok else 'FAIL'}: {s['failures']} failed requests; memory "
            f"{'flat' if flat else 'NOT flat'} (growth over the run's second half {second_half_growth:+.1f} "
            f"MiB, tolerance {args.rss_tolerance_mb} MiB; from the warm-up to the end {growth:+.1f} MiB).",
            "",
        ]
    )
    md, js = write_report(args.out, markdown, data)
    print(markdown)
    print(f"wrote {md} and {js}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
