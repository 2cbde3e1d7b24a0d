"""Speed and cost, in one run: LSP inference and service throughput, renderer speed, FUMET's overheads.

    python -m benchmarks.speed [--quick] [--lsp-model lsp.onnx] [--out reports/speed]

1. LSP inference (torch eager / ONNX Runtime fp32 / int8) and service throughput: runs
   ``benchmarks.lsp_speed``; renderer speed: runs ``benchmarks.render_speed``. Each writes its own
   report; this one collects them. A module that is not there is reported as missing, not faked.
2. FUMET's own cost, measured inside a real ``fumet.train.train`` run on a small synthetic world:
   the share of a training step's wall time spent in camera-height and scale computation
   (back-projection and normals for the metric terms, per-frame camera height, Silhouette Projector,
   outlier filter, scale, L_cam and L_aux: forward time of those functions, timed around their calls;
   the warping's own back-projection is not counted), and the whole step time with FUMET against a
   plain step (alpha = beta = 0) of the same model on the same batch, interleaved batch by batch (the
   total overhead, backward and optimiser included).
3. The pre-training LSP pass of ``fumet.lsp_client``: HTTP requests and seconds of a first pass over
   every car crop of the training frames against ``lsp-serve``, and of a second pass with a new client
   sharing the on-disk cache (it should send nothing).

Writes ``<out>.md`` and ``<out>.json``.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import json
import logging
import os
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks.common import LspService, machine_description, md_table, write_report
from benchmarks.lsp_int8 import cpu_description
from benchmarks.pipeline import WorldSpec, make_world
from lsp.cli import HelpFormatter, configure_logging

log = logging.getLogger("benchmarks.speed")

REPO = Path(__file__).resolve().parents[1]

#: Sub-benchmarks this one runs (module, argv for --quick, argv for the full run).
SUB_BENCHMARKS: dict[str, tuple[list[str], list[str]]] = {
    "lsp_speed": (
        ["--input-size", "64", "--batches", "1", "8", "--seconds", "1", "--service-seconds", "4",
         "--warmup-seconds", "1", "--clients", "4"],
        [],
    ),
    "render_speed": (["--crops", "4", "--frames", "2"], []),
    "train_speed": (["--quick"], []),
}  # fmt: skip


# --- 1. other benchmarks ------------------------------------------------------------------------


def run_sub_benchmark(name: str, argv: list[str], workdir: Path) -> dict[str, Any]:
    """Run ``benchmarks.<name>.main(argv + --out ...)`` and return its JSON report.

    Returns ``{"status": "missing", ...}`` when the module does not exist (yet), and
    ``{"status": "failed", "error": ...}`` when it raises, so one broken piece does not hide the rest.
    """
    try:
        module = importlib.import_module(f"benchmarks.{name}")
    except ModuleNotFoundError as exc:
        if exc.name != f"benchmarks.{name}":
            raise
        return {"status": "missing", "reason": f"benchmarks/{name}.py does not exist"}
    stem = workdir / name
    t0 = time.perf_counter()
    try:
        rc = module.main([*argv, "--out", str(stem)])
    except Exception as exc:  # a sub-benchmark's failure is reported, the others still run
        log.exception("benchmarks.%s failed", name)
        return {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
    data: dict[str, Any] = {"status": "ok" if not rc else f"exit {rc}", "seconds": time.perf_counter() - t0}
    # ``--out`` is a path stem for some benchmarks and a report folder for others: accept both.
    for js, md in (
        (stem.with_suffix(".json"), stem.with_suffix(".md")),
        (stem / f"{name}.json", stem / f"{name}.md"),
    ):
        if js.is_file():
            data["report"] = json.loads(js.read_text())
            if md.is_file():
                data["markdown"] = md.read_text()
            break
    return data


# --- 2. FUMET step share ------------------------------------------------------------------------


@dataclass
class SectionTimer:
    """Wall time spent inside chosen functions, counting only the outermost timed call.

    Calls made inside an *excluded* function (the photometric warping) are not counted either.
    """

    seconds: float = 0.0
    calls: int = 0
    _depth: int = 0

    def timed(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            if self._depth:
                return fn(*args, **kwargs)
            self._depth += 1
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - t0
                self.calls += 1
                self._depth -= 1

        return wrapper

    def excluded(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            self._depth += 1
            try:
                return fn(*args, **kwargs)
            finally:
                self._depth -= 1

        return wrapper


#: Functions of camera-height and scale computation, as ``fumet.train`` reaches them.
TIMED_TRAIN_NAMES = ("compute_frame_samples", "camera_height_loss", "aux_height_loss")
TIMED_GEOMETRY_NAMES = ("backproject", "surface_normals", "pixel_camera_height")


@contextmanager
def instrument_fumet(timer: SectionTimer) -> Iterator[None]:
    """Patch ``fumet.train`` and ``fumet.geometry`` so ``timer`` sees the FUMET-specific calls."""
    import fumet.geometry as G
    import fumet.train as T

    saved: list[tuple[Any, str, Any]] = []
    for mod, names in ((T, TIMED_TRAIN_NAMES), (G, TIMED_GEOMETRY_NAMES)):
        for name in names:
            saved.append((mod, name, getattr(mod, name)))
            setattr(mod, name, timer.timed(getattr(mod, name)))
    saved.append((G, "warp_image", G.warp_image))
    G.warp_image = timer.excluded(G.warp_image)
    try:
        yield
    finally:
        for mod, name, fn in reversed(saved):
            setattr(mod, name, fn)


def fumet_step_cost(
    world: Path, lsp: str, width: int, height: int, steps: int, batch: int, workdir: Path
) -> dict:
    """FUMET's training step against a plain Monodepth2 step, interleaved batch by batch.

    One model and optimiser; every batch of the training loader is stepped twice, once with FUMET's
    losses (epoch 2's lambdas: L_cam and L_aux on, H* 1.5 m for every rig) and once plain
    (alpha = beta = 0), the order alternating from batch to batch. Both steps are whole training
    steps as ``fumet.train`` runs them (forward, losses, backward, optimiser), on the same batch, a
    second apart, so a change of the machine's speed lands on both alike: the ratio is the median of
    the per-batch ratios. The outlier filter's tolerance is opened so that every car is an inlier:
    L_aux then does its full work whatever the untrained networks predict (an upper bound of the
    cost; in a real run part of the cars are outliers). The camera-height/scale share is the forward
    time of the functions ``instrument_fumet`` times, over the FUMET step.
    """
    import dataclasses

    import torch

    from fumet import train as T
    from fumet.config import TrainConfig
    from fumet.losses import lambda_schedule
    from lsp.utils.distributed import init_distributed

    cfg = TrainConfig(
        data_path=str(world), split="synth", out=str(workdir / "fumet_step"), lsp=lsp, width=width,
        height=height, encoder="resnet18", batch_size=batch, num_workers=0, tau_mid=2,
        lsp_cache=str(workdir / "lsp_cache"), alpha=0.01, beta=1.0, outlier_rel_tol=1e6, device="cpu",
    )  # fmt: skip
    plain = dataclasses.replace(cfg, alpha=0.0, beta=0.0)
    info = init_distributed(cfg.device)
    torch.manual_seed(cfg.seed)
    dataset, loader, _ = T.build_data(cfg, info)
    T.load_car_heights(cfg, dataset, info)
    models = T.build_models(cfg, info)
    optimizer, _ = T.build_optimizer(cfg, models)
    models.train()
    lam_cam, lam_aux = lambda_schedule(1, cfg.tau_mid, cfg.aux_eps)  # epoch 2: both terms on
    noise = torch.Generator().manual_seed(0)
    timer = SectionTimer()

    def step(item: dict[str, Any], c: TrainConfig) -> tuple[float, Any]:
        t0 = time.perf_counter()
        n = item["image"].shape[0]
        h_star, has = torch.full((n,), 1.5), torch.ones(n, dtype=torch.bool)
        outputs = T.forward_batch(item, models, c)
        out = T.compute_losses(item, outputs, h_star, has, lam_cam, lam_aux, c, noise)
        optimizer.zero_grad(set_to_none=True)
        out.total.backward()
        optimizer.step()
        return time.perf_counter() - t0, out

    rows: list[dict[str, float]] = []
    batches = iter(loader)
    with instrument_fumet(timer):
        for i in range(steps + 1):  # the first pair warms up and is not counted
            try:
                item = next(batches)
            except StopIteration:
                batches = iter(loader)
                item = next(batches)
            row: dict[str, float] = {}
            for fumet in (True, False) if i % 2 == 0 else (False, True):
                before = timer.seconds
                seconds, out = step(item, cfg if fumet else plain)
                if fumet:
                    row.update(fumet_s=seconds, section_s=timer.seconds - before, cars=out.n_cars)
                    row["inliers"] = int(out.samples.n_inliers.sum()) if out.samples is not None else 0
                else:
                    row["plain_s"] = seconds
            row["ratio"] = row["fumet_s"] / row["plain_s"]
            if i:
                rows.append(row)
    fumet_s = statistics.median(r["fumet_s"] for r in rows)
    section = statistics.median(r["section_s"] for r in rows)
    return {
        "resolution": f"{width}x{height}",
        "batch_size": batch,
        "steps_timed": len(rows),
        "steps": rows,
        "step_s_mean_fumet": fumet_s,
        "step_s_mean_plain": statistics.median(r["plain_s"] for r in rows),
        "camera_height_and_scale_s_per_step": section,
        "camera_height_and_scale_share": section / fumet_s if fumet_s > 0 else None,
        "fumet_over_plain_step_time": statistics.median(r["ratio"] for r in rows),
        "ratio_quartiles": statistics.quantiles([r["ratio"] for r in rows], n=4) if len(rows) > 1 else None,
        "timed_functions": [*TIMED_TRAIN_NAMES, *TIMED_GEOMETRY_NAMES],
    }


# --- 3. LSP client passes -----------------------------------------------------------------------


def lsp_client_passes(world: Path, url: str, width: int, height: int, cache_dir: Path) -> dict[str, Any]:
    """First and second (cached) pre-training pass of ``fumet.lsp_client`` against a live service."""
    from fumet.config import TrainConfig
    from fumet.lsp_client import LSPClient, collect_car_heights
    from fumet.train import make_dataset

    cfg = TrainConfig(
        data_path=str(world), split="synth", out=str(cache_dir), lsp=url, width=width, height=height
    )
    dataset = make_dataset(cfg, "train", None)
    passes = []
    for k in (1, 2):
        client = LSPClient(url, cache_dir=cache_dir)
        t0 = time.perf_counter()
        table = collect_car_heights(dataset, client, show_progress=False)
        seconds = time.perf_counter() - t0
        n_cars = int(sum((~_isnan(v)).sum() for v in table.values()))
        passes.append({"pass": k, "seconds": seconds, "cars": n_cars, **client.stats.as_dict()})
    return {"frames": len(dataset), "passes": passes}


def _isnan(v: Any) -> Any:
    import numpy as np

    return np.isnan(v)


# --- report -------------------------------------------------------------------------------------


def render(result: dict[str, Any]) -> str:
    cpu = result.get("cpu", {})
    lines = ["# Speed and cost", "", f"Machine: {result['machine']}."]
    if cpu:
        lines[-1] += f" CPU: {cpu['name']}; flags: {', '.join(cpu['flags']) or 'none of interest'}."
    if "load_after" in result:
        lines[-1] += (
            f" 1-minute load average {result['load_before'][0]:.2f} at the start, "
            f"{result['load_after'][0]:.2f} at the end of the run (its own work included)."
        )
    lines.append("")
    for name, sub in result["sub_benchmarks"].items():
        lines.append(f"## benchmarks.{name}: {sub['status']}")
        lines.append("")
        if "markdown" in sub:
            body = sub["markdown"].strip().splitlines()
            lines += [ln for ln in body if not ln.startswith("# ")]
        elif "reason" in sub or "error" in sub:
            lines.append(sub.get("reason") or sub.get("error", ""))
        lines.append("")
    cost = result.get("fumet_step")
    if cost:
        lines += [
            "## FUMET training step",
            "",
            md_table(
                ["resolution", "batch", "step s (FUMET)", "step s (plain)", "FUMET/plain",
                 "camera height + scale s/step", "share of step"],
                [[cost[k] for k in ("resolution", "batch_size", "step_s_mean_fumet", "step_s_mean_plain",
                  "fumet_over_plain_step_time", "camera_height_and_scale_s_per_step",
                  "camera_height_and_scale_share")]],
            ),
            "",
            "Share = forward wall time in " + ", ".join(f"`{n}`" for n in cost["timed_functions"])
            + " over the whole step (forward, backward, optimiser); FUMET/plain includes backward. "
            + f"Step times are medians over {cost['steps_timed']} batches, each stepped once with FUMET "
            + "and once plain, in alternating order (the same model and batch); FUMET/plain is the "
            + "median of the per-batch ratios"
            + (" (quartiles " + ", ".join(f"{q:.3f}" for q in cost["ratio_quartiles"]) + ")"
               if cost.get("ratio_quartiles") else "")
            + "; every car an inlier (L_aux at full cost).",
            "",
        ]  # fmt: skip
    client = result.get("lsp_client")
    if client:
        lines += [
            "## LSP pre-training pass (fumet.lsp_client against lsp-serve)",
            "",
            md_table(
                ["pass", "seconds", "HTTP requests (all)", "predict requests", "crops predicted",
                 "cache hits", "cars"],
                [[p.get(k) for k in ("pass", "seconds", "requests_sent", "predict_requests",
                                     "crops_predicted", "cache_hits", "cars")] for p in client["passes"]],
            ),
            "",
            f"{client['frames']} training frames.",
            "",
        ]  # fmt: skip
    return "\n".join(lines) + "\n"


def export_untrained(out: Path, input_size: int) -> Path:
    """A random-init ConvNeXt V2 atto LSP exported by ``lsp.export`` (speed does not depend on weights)."""
    import torch

    from lsp.export import export_onnx, random_masked_crops
    from lsp.model import create_model

    torch.manual_seed(0)
    model = create_model("convnextv2_atto", input_size=input_size)
    ckpt = out / "untrained.pt"
    torch.save(
        {"model_config": model.config.to_dict(), "model": model.state_dict(), "config_hash": "-"}, ckpt
    )
    onnx = out / "untrained.onnx"
    export_onnx(ckpt, onnx, crops=random_masked_crops(4, seed=0))
    return onnx


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.speed",
        description="LSP, service, renderer and FUMET speed figures in one run.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--out", type=Path, default=REPO / "reports" / "speed", help="report stem (.md/.json)")
    p.add_argument("--workdir", type=Path, default=None, help="scratch folder (default: a temporary one)")
    p.add_argument("--quick", action="store_true", help="toy sizes everywhere (seconds; for tests)")
    p.add_argument("--lsp-model", type=Path, default=None, help="LSP ONNX (default: untrained atto export)")
    p.add_argument("--lsp-input-size", type=int, default=300, help="input size of the untrained LSP")
    p.add_argument("--world", type=Path, default=None, help="fumet-synth world (default: render a small one)")
    p.add_argument("--width", type=int, default=320, help="FUMET training width")
    p.add_argument("--height", type=int, default=96, help="FUMET training height")
    p.add_argument("--frames", type=int, default=40, help="frames per sequence of the rendered world")
    p.add_argument("--steps", type=int, default=12, help="timed batches (each: one FUMET and one plain step)")
    p.add_argument("--batch-size", type=int, default=4, help="FUMET batch size")
    p.add_argument(
        "--skip", nargs="*", default=[], help="parts to skip: lsp_speed render_speed train_speed fumet client"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    configure_logging()
    args = build_parser().parse_args(argv)
    if args.quick:
        args.width, args.height, args.frames, args.steps, args.batch_size = 128, 64, 6, 1, 2
        args.lsp_input_size = min(args.lsp_input_size, 32)
    with tempfile.TemporaryDirectory(prefix="bench-speed-") as tmp:
        work = args.workdir or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        result: dict[str, Any] = {
            "machine": machine_description(),
            "cpu": cpu_description(),
            "load_before": list(os.getloadavg()),
            "quick": args.quick,
            "sub_benchmarks": {},
        }
        for name, (quick_argv, full_argv) in SUB_BENCHMARKS.items():
            if name in args.skip:
                continue
            log.info("running benchmarks.%s", name)
            result["sub_benchmarks"][name] = run_sub_benchmark(
                name, quick_argv if args.quick else full_argv, work
            )
        need_world = "fumet" not in args.skip or "client" not in args.skip
        if need_world:
            world = args.world or make_world(
                work / "world",
                WorldSpec(sequences=2, frames=args.frames, width=args.width, height=args.height),
                work / "logs",
            )
            lsp = args.lsp_model or export_untrained(work, args.lsp_input_size)
            result["lsp_model"] = str(lsp)
            if "fumet" not in args.skip:
                log.info("timing FUMET training steps")
                result["fumet_step"] = fumet_step_cost(
                    world,
                    str(lsp),
                    args.width,
                    args.height,
                    args.steps,
                    args.batch_size,
                    work / "fumet",
                )
            if "client" not in args.skip:
                log.info("timing the LSP client passes")
                with LspService(lsp, work / "logs" / "lsp-serve.log") as svc:
                    result["lsp_client"] = lsp_client_passes(
                        world, svc.url, args.width, args.height, work / "client_cache"
                    )
        result["load_after"] = list(os.getloadavg())
        text = render(result)
    print(text)
    md, js = write_report(args.out, text, result)
    print(f"wrote {md} and {js}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
