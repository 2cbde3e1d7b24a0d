"""LSP inference speed: torch eager vs ONNX Runtime fp32 vs int8, and the HTTP service against both.

    python -m benchmarks.lsp_speed                       # convnextv2_atto at 300 px, random init
    python -m benchmarks.lsp_speed --checkpoint runs/lsp/best.pt --threads 2

1. images/s of the network alone at batch 1, 8, 32: torch eager, ONNX Runtime fp32, ONNX Runtime int8
   (the same ``lsp-export`` files the service loads; weights do not change the speed, so a random-init
   model is the default when no checkpoint is given).
2. The service: ``lsp-serve`` as a subprocess on loopback, ``--clients`` concurrent clients each sending
   ``--crops-per-request`` RGBA PNG crops per multipart request (closed loop). Reported as images/s, p50
   and p99 latency, and as a ratio to in-process ONNX Runtime at its best batch (network only: the
   service also decodes and prepares every crop, and shares the cores with the clients).
   ``--arrangements W:B ...`` runs one fresh service per inference-worker count W and max batch B,
   ``--rounds`` times in turn (A B A B: a shift of the shared machine's load hits every arrangement),
   and reports each row, each arrangement's median and the server's CPU time per crop.
3. The ceiling: the service's own decoding and preparation (``service.decoding.prepare_items`` on the
   request's PNG bytes) timed in-process on one thread. A server that did nothing but that and the
   network on the same cores would reach ``1 / (1 + prep_s * best / cores)`` of the in-process best;
   the report prints that bound beside the measured ratio, so a shortfall is split into what decoding
   costs and what the HTTP path loses on top.
4. The same server, model and clients on the Open Inference Protocol (``POST /v2/models/lsp/infer``):
   the clients prepare the crops (``lsp.preprocess``) and send FP32 tensors, as the FUMET v2 client
   does: images/s, p50, p99 beside ``/predict_dims``.

Writes ``reports/lsp_speed.md`` and ``.json`` and prints the markdown.
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.common import LspService, machine_description, md_table, write_report
from benchmarks.http_load import cpu_seconds, encode_multipart_crops, run_load, run_v2_load
from fumet.lsp_client import IMAGE_FORMATS
from lsp.cli import HelpFormatter, configure_logging
from lsp.export import crops_from_kitti_frame, export_onnx, random_masked_crops
from lsp.model import create_model, load_checkpoint
from lsp.preprocess import Crop, as_image_and_mask, prepare_batch
from lsp.quantize import SERVICE_MAX_BATCH
from lsp.runtime import SizePrior
from service.decoding import DecodeLimits, RawItem, prepare_items

log = logging.getLogger("benchmarks.lsp_speed")
SERVICE_RATIO_TARGET = 0.9  # service images/s over in-process fp32 at its best batch
REPO = Path(__file__).resolve().parents[1]
DEFAULT_KITTI = REPO / "tests" / "data" / "kitti_object"


def prepare_models(
    workdir: Path, checkpoint: Path | None, backbone: str, input_size: int
) -> tuple[Path, Path, Path]:
    """(checkpoint, fp32 ONNX, int8 ONNX): the given checkpoint or a seeded random-init one, exported."""
    if checkpoint is None:
        torch.manual_seed(0)
        model = create_model(backbone, input_size=input_size)
        checkpoint = workdir / "random_init.pt"
        torch.save({"model_config": model.config.to_dict(), "model": model.state_dict()}, checkpoint)
    result = export_onnx(checkpoint, workdir / "lsp.onnx", int8=True, crops=random_masked_crops(4))
    assert result.int8_path is not None
    return checkpoint, result.onnx_path, result.int8_path


def benchmark_crops(kitti_root: Path | None, n: int) -> list[Crop]:
    """``n`` crops: the KITTI frame's cars (when found) then random-masked crops cut from it."""
    if kitti_root is not None and (kitti_root / "training" / "label_2").is_dir():
        cars = crops_from_kitti_frame(kitti_root)
        return (cars * (n // len(cars) + 1))[:n]
    return random_masked_crops(n)


def images_per_s(
    fn: Callable[[np.ndarray], Any], batch: np.ndarray, min_seconds: float, min_iters: int = 3
) -> float:
    """Throughput of ``fn`` on ``batch`` (N, 3, S, S): one warm-up call, then timed calls."""
    fn(batch)
    iters, t0 = 0, time.perf_counter()
    while iters < min_iters or time.perf_counter() - t0 < min_seconds:
        fn(batch)
        iters += 1
    return iters * batch.shape[0] / (time.perf_counter() - t0)


def concurrent_images_per_s(
    fn: Callable[[np.ndarray], Any], batch: np.ndarray, workers: int, min_seconds: float, min_iters: int = 3
) -> float:
    """Throughput of ``workers`` threads calling ``fn`` on ``batch`` side by side (how the service's
    inference workers share one session): one warm-up call each, then each thread times its own calls
    from a common start to its last finished call; the threads' rates add up."""
    rates = [0.0] * workers

    def loop(i: int) -> None:
        fn(batch)
        start.wait()
        iters, t0 = 0, time.perf_counter()
        while iters < min_iters or time.perf_counter() - t0 < min_seconds:
            fn(batch)
            iters += 1
        rates[i] = iters * batch.shape[0] / (time.perf_counter() - t0)

    start = threading.Barrier(workers)
    threads = [threading.Thread(target=loop, args=(i,), daemon=True) for i in range(workers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(rates)


Timer = Callable[[np.ndarray, float], float]  # (batch, min seconds) -> images/s


def timed(fn: Callable[[np.ndarray], Any]) -> Timer:
    """``fn`` called in a loop on one thread (``images_per_s``)."""
    return lambda batch, seconds: images_per_s(fn, batch, seconds)


def inprocess_fp32(fp32: Path, threads: int, max_batch: int) -> dict[str, Timer]:
    """The in-process fp32 arrangements the service is compared with: one session on ``threads``
    threads and, with more than one thread, ``threads`` concurrent runs of one thread each (what
    ``lsp-serve --inference-workers`` does)."""
    one = SizePrior(fp32, threads=threads, max_batch=max_batch).predict_prepared
    timers = {"ONNX Runtime fp32": timed(one)}
    if threads > 1:
        single = SizePrior(fp32, threads=1, max_batch=max_batch).predict_prepared
        timers[f"ONNX Runtime fp32, {threads} runs x 1 thread"] = lambda batch, seconds: (
            concurrent_images_per_s(single, batch, threads, seconds)
        )
    return timers


def network_speed(
    checkpoint: Path,
    fp32: Path,
    int8: Path,
    crops: list[Crop],
    batches: list[int],
    threads: int,
    seconds: float,
) -> dict[str, dict[int, float]]:
    model, _ = load_checkpoint(checkpoint)
    torch.set_num_threads(threads)
    spec = model.crop_spec
    big = prepare_batch(crops[: max(batches)], spec)

    def torch_eager(x: np.ndarray) -> Any:
        with torch.inference_mode():
            return model(torch.from_numpy(x))

    int8_run = SizePrior(int8, threads=threads, max_batch=max(batches)).predict_prepared
    timers = {"torch eager": timed(torch_eager), **inprocess_fp32(fp32, threads, max(batches))}
    timers["ONNX Runtime int8"] = timed(int8_run)
    out: dict[str, dict[int, float]] = {}
    for name, timer in timers.items():
        out[name] = {}
        for b in batches:
            out[name][b] = timer(big[:b], seconds)
            log.info("%-32s batch %3d: %7.1f img/s", name, b, out[name][b])
    return out


def fp32_best(network: dict[str, dict[int, float]]) -> tuple[str, int]:
    """(engine, batch) of the fastest in-process fp32 figure: the service's reference."""
    fp32 = [
        (name, b) for name, speeds in network.items() if name.startswith("ONNX Runtime fp32") for b in speeds
    ]
    return max(fp32, key=lambda nb: network[nb[0]][nb[1]])


def parse_batch_stats(metrics: str) -> dict[str, float]:
    values = {}
    for line in metrics.splitlines():
        for key in ("lsp_batch_size_sum", "lsp_batch_size_count"):
            if line.startswith(key + " "):
                values[key] = float(line.split()[1])
    count = values.get("lsp_batch_size_count", 0.0)
    return {"batches": count, "mean_batch": values.get("lsp_batch_size_sum", 0.0) / count if count else 0.0}


def _measured(before: dict[str, float], after: dict[str, float], summary: dict[str, Any]) -> dict[str, Any]:
    """``summary`` with the mean batch the server ran between two ``parse_batch_stats`` readings."""
    batches = after["batches"] - before["batches"]
    summary["mean_batch"] = (
        (after["mean_batch"] * after["batches"] - before["mean_batch"] * before["batches"]) / batches
        if batches
        else 0.0
    )
    return summary


@dataclass(frozen=True)
class Arrangement:
    """How one service run is set up: ``--inference-workers`` (None: the service's default),
    ``--max-batch``, and how the clients encode the crops (``fumet.lsp_client.IMAGE_FORMATS``)."""

    workers: int | None
    max_batch: int
    image_format: str = "webp"

    @property
    def label(self) -> str:
        return f"{self.workers or 'default'} x max batch {self.max_batch}, {self.image_format}"


def parse_arrangement(text: str) -> Arrangement:
    """``W:B`` or ``W:B:FORMAT`` (``default`` for the service's worker count; FORMAT ``webp``, the
    FUMET client's, or ``png``) as an ``Arrangement``; a malformed one raises
    ``argparse.ArgumentTypeError`` naming it."""
    fields = text.split(":")
    try:
        if len(fields) not in (2, 3):
            raise ValueError
        workers, batch, image_format = (*fields, "webp")[:3]
        arrangement = Arrangement(None if workers == "default" else int(workers), int(batch), image_format)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"arrangement {text!r}: give WORKERS:MAX_BATCH[:FORMAT], e.g. 2:1, default:2 or 2:1:png"
        ) from None
    if (arrangement.workers is not None and arrangement.workers < 1) or arrangement.max_batch < 1:
        raise argparse.ArgumentTypeError(f"arrangement {text!r}: workers and max batch must be >= 1")
    if arrangement.image_format not in IMAGE_FORMATS:
        raise argparse.ArgumentTypeError(
            f"arrangement {text!r}: format must be one of {', '.join(IMAGE_FORMATS)}"
        )
    return arrangement


def preparation_cost(crops: list[Crop], spec: Any, seconds: float, image_format: str) -> dict[str, float]:
    """CPU milliseconds per crop of the service's decoding and preparation, on one thread: the request's
    parts as the HTTP clients send them (``encode_multipart_crops`` in ``image_format``) through
    ``service.decoding.prepare_items``, repeated for at least ``seconds``."""
    parts = encode_multipart_crops(crops, image_format)
    items = [RawItem(data, None, name) for _, (name, data, _) in parts]
    limits = DecodeLimits(max_pixels=1 << 30, max_request_pixels=1 << 34)
    prepare_items(items, spec, limits)  # warm-up
    n, cpu0, t0 = 0, time.thread_time(), time.perf_counter()
    while n < 3 or time.perf_counter() - t0 < seconds:
        prepare_items(items, spec, limits)
        n += 1
    crops_done = n * len(items)
    return {
        "cpu_ms_per_crop": round((time.thread_time() - cpu0) / crops_done * 1000, 3),
        "wall_ms_per_crop": round((time.perf_counter() - t0) / crops_done * 1000, 3),
        "mean_pixels": round(float(np.mean([as_image_and_mask(c)[1].size for c in crops]))),
        "mean_bytes": round(float(np.mean([len(data) for _, (_, data, _) in parts]))),
    }


def ceiling_ratio(prep_cpu_ms: float, best_images_per_s: float, cores: int) -> float:
    """The share of the in-process best a server reaches if each crop costs the network's core time
    (``cores / best``) plus ``prep_cpu_ms`` of decoding and preparation on the same ``cores``."""
    network_core_s = cores / best_images_per_s
    return network_core_s / (network_core_s + prep_cpu_ms / 1000.0)


def service_speed(
    fp32: Path,
    crops: list[Crop],
    args: argparse.Namespace,
    workdir: Path,
    arrangement: Arrangement,
    v2: bool,
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """(``/predict_dims`` with server-side decoding, then with ``v2`` the v2 ``infer`` route with
    client-side preprocessing): the same server, model and clients, one after the other, the server
    set up as ``arrangement``. Each summary carries the server's CPU milliseconds per crop."""
    extra = [
        "--max-batch",
        str(arrangement.max_batch),
        "--max-wait-ms",
        str(args.max_wait_ms),
        "--log-level",
        "warning",
    ]
    extra += ["--queue-size", str(max(512, args.clients * args.crops_per_request * 2))]
    # A throughput run, not an overload test: every request is queued however long it waits (the
    # default 1 s bound would refuse part of a closed loop of this many crops; benchmarks.abuse tests it).
    extra += ["--max-queue-delay-s", "600"]
    if args.service_threads:
        extra += ["--threads", str(args.service_threads)]
    if arrangement.workers is not None:
        extra += ["--inference-workers", str(arrangement.workers)]
    request_crops = crops[: args.crops_per_request]
    spec = SizePrior(fp32).spec

    def cpu_per_crop(cpu_before: float, summary: dict[str, Any]) -> dict[str, Any]:
        spent = cpu_seconds(svc.pid) - cpu_before
        summary["server_cpu_ms_per_crop"] = round(spent / max(1, summary["crops"]) * 1000, 2)
        return summary

    with LspService(fp32, workdir / "serve.log", extra_args=extra) as svc:
        load = {"concurrency": args.clients, "image_format": arrangement.image_format}
        run_load(svc.url, request_crops, duration_s=args.warmup_seconds, **load)
        before, cpu0 = parse_batch_stats(svc.metrics_text()), cpu_seconds(svc.pid)
        result = run_load(svc.url, request_crops, duration_s=args.service_seconds, **load)
        after = parse_batch_stats(svc.metrics_text())
        v1 = cpu_per_crop(cpu0, _measured(before, after, result.summary()))
        if not v2:
            return v1, None
        cpu0 = cpu_seconds(svc.pid)
        v2_result = run_v2_load(
            svc.url, request_crops, spec, concurrency=args.clients, duration_s=args.service_seconds
        )
        v2_summary = cpu_per_crop(
            cpu0, _measured(after, parse_batch_stats(svc.metrics_text()), v2_result.summary())
        )
    return v1, v2_summary


def arrangement_medians(runs: list[dict[str, Any]], best: float) -> list[dict[str, Any]]:
    """One row per arrangement, in first-seen order: the median over its rounds of images/s, p50,
    p99, mean batch and server CPU per crop, its requests and failures summed, and the ratio of its
    median images/s to ``best``."""
    out: list[dict[str, Any]] = []
    for label in dict.fromkeys(r["arrangement"] for r in runs):
        rows = [r for r in runs if r["arrangement"] == label]
        median = {
            key: round(statistics.median(r[key] for r in rows), 2)
            for key in (
                "crops_per_s",
                "p50_ms",
                "p99_ms",
                "mean_batch",
                "server_cpu_ms_per_crop",
                "elapsed_s",
            )
        }
        out.append(
            {
                "arrangement": label,
                "inference_workers": rows[0]["inference_workers"],
                "max_batch": rows[0]["max_batch"],
                "image_format": rows[0]["image_format"],
                "rounds": len(rows),
                "requests": sum(r["requests"] for r in rows),
                "failures": sum(r["failures"] for r in rows),
                **median,
                "crops_per_s_each": [r["crops_per_s"] for r in rows],
                "ratio": round(median["crops_per_s"] / best, 3),
            }
        )
    return out


def _each(values: list[float]) -> str:
    return ", ".join(f"{v:.1f}" for v in values)


def render(data: dict[str, Any]) -> str:
    batches = data["batches"]
    rows = [[name, *(speeds[str(b)] for b in batches)] for name, speeds in data["network"].items()]
    svc = data["service"]
    lines = [
        "# LSP speed",
        "",
        f"{data['backbone']} at {data['input_size']} px, {data['machine']}; {data['threads']} thread(s) for "
        f"torch and ONNX Runtime; weights: {data['weights']}. One run on a machine shared with other jobs.",
        "",
        "## Network only (images/s)",
        "",
        md_table(["engine", *(f"batch {b}" for b in batches)], rows, ".1f"),
        "",
        f"int8 vs fp32 on the export's parity crops: max |diff| {data['int8_max_abs_diff_m'] * 100:.2f} cm.",
        "",
        "## HTTP service",
        "",
        f"`lsp-serve` on loopback (max wait {data['service_config']['max_wait_ms']} ms, ONNX Runtime "
        f"threads {data['service_config']['threads'] or 'default'}), {data['service_config']['clients']} "
        f"concurrent clients x {data['service_config']['crops_per_request']} crops per multipart request, "
        f"{svc['elapsed_s']:.0f} s a row, one fresh service per row, the arrangements in turn for "
        f"{data['service_config'].get('rounds', 1)} round(s). Clients share the machine's cores with the "
        "server; the service also decodes and prepares the crops. Server CPU: the lsp-serve process's "
        "CPU time (every thread) over the crops it answered.",
        "",
        md_table(
            [
                "round",
                "workers x max batch, format",
                "requests (failed)",
                "images/s",
                "p50 ms",
                "p99 ms",
                "mean batch",
                "server CPU ms/crop",
                "ratio",
            ],
            [
                [
                    row.get("round", 1),
                    row.get("arrangement", "default"),
                    f"{row['requests']} ({row['failures']})",
                    row["crops_per_s"],
                    row["p50_ms"],
                    row["p99_ms"],
                    row["mean_batch"],
                    row.get("server_cpu_ms_per_crop", "-"),
                    row.get("ratio", data["ratio"]),
                ]
                for row in data.get("service_runs", [svc])
            ],
            ".2f",
        ),
        "",
        *(
            [
                "Median per arrangement:",
                "",
                md_table(
                    [
                        "workers x max batch",
                        "rounds",
                        "images/s (each)",
                        "p50 ms",
                        "server CPU ms/crop",
                        "ratio",
                    ],
                    [
                        [
                            row["arrangement"],
                            row["rounds"],
                            f"{row['crops_per_s']:.1f} ({_each(row['crops_per_s_each'])})",
                            row["p50_ms"],
                            row["server_cpu_ms_per_crop"],
                            row["ratio"],
                        ]
                        for row in data["service_by_arrangement"]
                    ],
                    ".2f",
                ),
                "",
            ]
            if len(data.get("service_runs", [])) > 1
            else []
        ),
        f"In-process best = mean of the fastest fp32 arrangement "
        f"({data.get('inprocess_best_engine', 'ONNX Runtime fp32')}) at batch {data['inprocess_best_batch']} "
        f"before and right after the service runs ({data['inprocess_best_before_after'][0]:.1f}, "
        f"{data['inprocess_best_before_after'][1]:.1f} img/s), {data['inprocess_best']:.1f} img/s. 1-min "
        f"load average of the machine: {data['load_average_1min']['before_service']:.1f} before, "
        f"{data['load_average_1min']['after_service']:.1f} after the service runs ({os.cpu_count()} cores).",
        "",
        *(
            [
                "**Ceiling.** The service's own decoding and preparation of one request's crops "
                "(`service.decoding.prepare_items` on the bytes the clients send, timed on one thread) "
                f"against the network's core time at the in-process best ({data['threads']} / "
                f"{data['inprocess_best']:.1f} = {data['threads'] / data['inprocess_best'] * 1000:.2f} ms a "
                "crop): a server that spent nothing else on the same cores would reach the ceiling below.",
                "",
                md_table(
                    [
                        "crops sent as",
                        "bytes a crop",
                        "px a crop",
                        "decode + prepare, CPU ms a crop",
                        "ceiling",
                    ],
                    [
                        [fmt, c["mean_bytes"], c["mean_pixels"], c["cpu_ms_per_crop"], c["ceiling_ratio"]]
                        for fmt, c in prep.items()
                    ],
                    ".2f",
                ),
                "",
                f"The first arrangement reaches {data['ratio']:.2f}x, {data['ratio_to_ceiling']:.2f} of its "
                f"format's ceiling ({data['ceiling_ratio']:.2f}x; the rest: HTTP, multipart parsing, "
                "answers, hand-overs between threads).",
                "",
            ]
            if (prep := data.get("preparation"))
            else []
        ),
        f"Target ratio >= {SERVICE_RATIO_TARGET:g} (issue 14), first arrangement: "
        f"{'reached' if data['ratio'] >= SERVICE_RATIO_TARGET else 'not reached'} ({data['ratio']:.3f}).",
        "",
        *(
            [
                f"Against one session on all {data['threads']} threads at its best batch "
                f"({data['one_session_best']['images_per_s']:.1f} img/s at batch "
                f"{data['one_session_best']['batch']}, before the service run only), the first row is "
                f"{data['ratio_vs_one_session']:.2f}x.",
                "",
            ]
            if "one_session_best" in data and data.get("inprocess_best_engine") != "ONNX Runtime fp32"
            else []
        ),
    ]
    v2 = data.get("service_v2")
    if v2:
        lines += [
            "## Open Inference Protocol: client-side preprocessing",
            "",
            f"Right after, the same server and clients on `POST /v2/models/lsp/infer`: each request's "
            f"crops prepared by the client (`lsp.preprocess`, timed with the request) and sent as a binary "
            f"FP32 tensor, {v2['elapsed_s']:.0f} s, {v2['requests']} requests, {v2['failures']} failed.",
            "",
            md_table(
                ["path", "images/s", "p50 ms", "p99 ms", "mean batch"],
                [
                    [
                        "/predict_dims (server decodes the crops)",
                        svc["crops_per_s"],
                        svc["p50_ms"],
                        svc["p99_ms"],
                        svc["mean_batch"],
                    ],
                    [
                        "v2 infer (client prepares FP32)",
                        v2["crops_per_s"],
                        v2["p50_ms"],
                        v2["p99_ms"],
                        v2["mean_batch"],
                    ],
                ],
                ".2f",
            ),
            "",
        ]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.lsp_speed",
        description=__doc__.split("\n\n")[0],
        formatter_class=HelpFormatter,
    )
    p.add_argument("--backbone", default="convnextv2_atto", help="timm convnextv2_* backbone")
    p.add_argument("--input-size", type=int, default=300, help="network input side, pixels")
    p.add_argument(
        "--checkpoint", type=Path, default=None, help="lsp-train checkpoint (default: random init)"
    )
    p.add_argument("--kitti", type=Path, default=DEFAULT_KITTI, help="KITTI object root for real crops")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 2, 8, 32], help="batch sizes")
    p.add_argument("--threads", type=int, default=2, help="torch / ONNX Runtime threads in-process")
    p.add_argument("--seconds", type=float, default=3.0, help="minimum timing per engine and batch")
    p.add_argument("--clients", type=int, default=16, help="concurrent HTTP clients")
    p.add_argument("--crops-per-request", type=int, default=8, help="crops per request")
    p.add_argument("--service-seconds", type=float, default=20.0, help="measured service load duration")
    p.add_argument("--warmup-seconds", type=float, default=3.0, help="service load before measuring")
    p.add_argument("--max-batch", type=int, default=SERVICE_MAX_BATCH, help="service --max-batch")
    p.add_argument("--max-wait-ms", type=float, default=5.0, help="service --max-wait-ms")
    p.add_argument("--service-threads", type=int, default=None, help="service --threads (default: cores)")
    p.add_argument(
        "--service-workers",
        type=int,
        nargs="+",
        default=None,
        help="service --inference-workers, one service run each, side by side (default: its own); the "
        "first is the one the ratio and the v2 run use",
    )
    p.add_argument(
        "--arrangements",
        type=parse_arrangement,
        nargs="+",
        default=None,
        metavar="W:B",
        help="service arrangements, one fresh service each: W inference workers ('default': the service's) "
        "and max batch B, e.g. default:2 2:1 2:2; the first is the one the ratio and the v2 run use "
        "(default: --service-workers at --max-batch)",
    )
    p.add_argument(
        "--rounds", type=int, default=1, help="times every arrangement runs, in turn (medians reported)"
    )
    p.add_argument("--out", type=Path, default=REPO / "reports" / "lsp_speed", help="report path stem")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging()
    logging.getLogger("httpx").setLevel(logging.WARNING)
    crops = benchmark_crops(args.kitti, max(max(args.batches), args.crops_per_request))
    with tempfile.TemporaryDirectory(prefix="lsp-speed-") as tmp:
        work = Path(tmp)
        ckpt, fp32, int8 = prepare_models(work, args.checkpoint, args.backbone, args.input_size)
        int8_diff = float(
            np.abs(SizePrior(int8).predict(crops[:8]) - SizePrior(fp32).predict(crops[:8])).max()
        )
        network = network_speed(ckpt, fp32, int8, crops, args.batches, args.threads, args.seconds)
        best_engine, best_batch = fp32_best(network)
        spec = SizePrior(fp32).spec
        arrangements = args.arrangements or [
            Arrangement(w, args.max_batch) for w in (args.service_workers or [None])
        ]
        prep = {}
        for image_format in dict.fromkeys(a.image_format for a in arrangements):
            prep[image_format] = preparation_cost(
                crops[: args.crops_per_request], spec, args.seconds, image_format
            )
            log.info(
                "decoding and preparing a %s crop: %.2f ms CPU",
                image_format,
                prep[image_format]["cpu_ms_per_crop"],
            )
        load_before = os.getloadavg()[0]
        runs: list[dict[str, Any]] = []
        service_v2 = None
        for r in range(args.rounds):
            for i, arrangement in enumerate(arrangements):
                run, v2 = service_speed(fp32, crops, args, work, arrangement, v2=r == 0 and i == 0)
                runs.append(
                    {
                        "round": r + 1,
                        "arrangement": arrangement.label,
                        "inference_workers": arrangement.workers,
                        "max_batch": arrangement.max_batch,
                        "image_format": arrangement.image_format,
                        **run,
                    }
                )
                log.info("round %d, %s: %.1f img/s", r + 1, arrangement.label, run["crops_per_s"])
                service_v2 = service_v2 or v2
        load_during = os.getloadavg()[0]
        # The machine is shared: measure the in-process baseline again right after the service run
        # and compare against the mean of both, so a change of background load hits both sides.
        timer = inprocess_fp32(fp32, args.threads, best_batch)[best_engine]
        again = timer(prepare_batch(crops[:best_batch], spec), args.seconds)
    best_before = network[best_engine][best_batch]
    best = (best_before + again) / 2
    by_arrangement = arrangement_medians(runs, best)
    service = by_arrangement[0]
    for cost in prep.values():
        cost["ceiling_ratio"] = round(ceiling_ratio(cost["cpu_ms_per_crop"], best, args.threads), 3)
    ceiling = prep[service["image_format"]]["ceiling_ratio"]
    data = {
        "machine": machine_description(),
        "backbone": args.backbone,
        "input_size": args.input_size,
        "weights": str(args.checkpoint) if args.checkpoint else "random init (seed 0)",
        "threads": args.threads,
        "batches": args.batches,
        "network": {name: {str(b): round(v, 2) for b, v in d.items()} for name, d in network.items()},
        "int8_max_abs_diff_m": int8_diff,
        "service_config": {
            "max_batch": service["max_batch"],
            "max_wait_ms": args.max_wait_ms,
            "threads": args.service_threads,
            "inference_workers": service["inference_workers"],
            "clients": args.clients,
            "crops_per_request": args.crops_per_request,
            "rounds": args.rounds,
        },
        "service": service,
        "service_by_arrangement": by_arrangement,
        "service_runs": runs,
        "service_v2": service_v2,
        "preparation": prep,
        "ceiling_ratio": ceiling,
        "inprocess_best": round(best, 2),
        "inprocess_best_before_after": [round(best_before, 2), round(again, 2)],
        "load_average_1min": {
            "before_service": round(load_before, 2),
            "after_service": round(load_during, 2),
        },
        "inprocess_best_batch": best_batch,
        "inprocess_best_engine": best_engine,
        "ratio": service["ratio"],
        "ratio_to_ceiling": round(service["ratio"] / ceiling, 3),
    }
    for row in runs:
        row["ratio"] = round(row["crops_per_s"] / best, 3)
    one = network["ONNX Runtime fp32"]
    one_batch = max(one, key=one.get)
    # The older reference, one session on every thread at its best batch (before the service run only).
    data["one_session_best"] = {"batch": one_batch, "images_per_s": round(one[one_batch], 2)}
    data["ratio_vs_one_session"] = round(service["crops_per_s"] / one[one_batch], 3)
    markdown = render(data)
    md, js = write_report(args.out, markdown, data)
    print(markdown)
    print(f"wrote {md} and {js}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
