"""``make demo``: the whole project end to end on the synthetic world, on a CPU, in minutes.

    python -m benchmarks.demo --out runs/demo

1. ``fumet-synth`` renders driving sequences (two camera heights) and a small KITTI-object-format set;
2. ``lsp-synth`` writes a DVM-CAR-layout car set; ``lsp-train`` trains a small LSP; ``lsp-export``
   exports it to ONNX;
3. ``lsp-bench table`` scores it (and the fixed 1.59 m prior) on the synthetic KITTI-format set and,
   when present, the real KITTI frame of ``tests/data/kitti_object``;
4. ``lsp-serve`` serves the model on loopback; ``fumet-train`` trains Monodepth2 ResNet-18 with FUMET
   for a few epochs, asking the service for every car's height over HTTP; the service is stopped
   at the end, also on error;
5. ``fumet-eval`` scores the depth network without and with median scaling.

It prints a short summary (LSP table rows, learned camera heights against the truth, depth metrics)
and where everything is; ``<out>/summary.md`` and ``summary.json`` keep it. Steps whose outputs exist
are reused, so a second run only re-prints (delete ``--out`` to start afresh).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import Any

from benchmarks.common import LspService, machine_description, md_table, run_cli, write_report
from benchmarks.pipeline import (
    METRICS,
    FumetSpec,
    LspSpec,
    WorldSpec,
    camera_height_rows,
    evaluate_depth,
    fumet_history,
    make_lsp,
    make_world,
    plot_h_star,
    train_fumet,
    true_camera_heights,
)
from lsp.cli import HelpFormatter, configure_logging

log = logging.getLogger("benchmarks.demo")

REPO = Path(__file__).resolve().parents[1]
FIXTURE_KITTI = REPO / "tests" / "data" / "kitti_object"


def lsp_table(onnx: Path, world: Path, out: Path, logs: Path) -> dict[str, Any]:
    """``lsp-bench table`` on the synthetic set (and the real KITTI frame when it is there)."""
    argv = ["lsp-bench", "table", "--model", str(onnx), "--synthetic", str(world)]
    kitti = FIXTURE_KITTI if FIXTURE_KITTI.is_dir() else None
    if kitti is not None:
        argv += ["--kitti-object", str(kitti)]
    run_cli([*argv, "--out", str(out)], logs / "lsp-bench.log")
    return json.loads(out.with_suffix(".json").read_text())


def _table_rows(report: dict[str, Any]) -> list[list[Any]]:
    rows = []
    for ds in report["datasets"]:
        for row in ds["rows"]:
            a = row["abs_rel"]
            rows.append([ds["dataset"], row["label"], a["easy"]["height"], a["moderate"]["height"],
                         a["hard"]["height"], a["all"]["height"], a["all"]["width"], a["all"]["length"],
                         ds["n_by_column"]["all"]])  # fmt: skip
    return rows


def summarise(result: dict[str, Any]) -> str:
    """The demo's printed summary (markdown)."""
    lsp_rows = _table_rows(result["lsp_table"])
    heights = result["camera_heights"]
    ev = result["depth"]
    lines = [
        "# Demo summary",
        "",
        f"Machine: {result['machine']}. Total {result['seconds']['total'] / 60:.1f} min "
        f"({', '.join(f'{k} {v:.0f} s' for k, v in result['seconds'].items() if k != 'total')}).",
        "",
        "LSP table (AbsRel; H = height, W = width, L = length):",
        "",
        md_table(
            ["set", "method", "Easy H", "Mod. H", "Hard H", "All H", "All W", "All L", "cars"], lsp_rows
        ),
        "",
        "Learned camera height H* per rig (FUMET, from car heights served over HTTP):",
        "",
        md_table(
            ["rig", "learned H* (m)", "true (m)", "rel. error"],
            [[r["rig"], r["learned_m"], r["true_m"], r["rel_error"]] for r in heights],
        ),
        "",
        f"Depth on {ev['n_images']} test frames (scale ratio median GT/pred {ev['scale_ratio_median']:.3f}):",
        "",
        md_table(
            ["scaling", *METRICS],
            [
                ["none (metric)", *(ev["raw"][m] for m in METRICS)],
                ["per-image median", *(ev["median_scaled"][m] for m in METRICS)],
            ],
        ),
        "",
        "Outputs:",
        *[f"- {k}: `{v}`" for k, v in result["outputs"].items()],
    ]
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> dict[str, Any]:
    t_start = time.perf_counter()
    out: Path = args.out.resolve()
    logs = out / "logs"
    seconds: dict[str, float] = {}
    heights_m = tuple(float(h) for h in args.camera_heights.split(","))
    world_spec = WorldSpec(
        sequences=len(heights_m),
        frames=args.frames,
        width=args.width,
        height=args.height,
        camera_heights_m=heights_m,
        kitti_object_frames=args.kitti_object_frames,
        kitti_width=args.kitti_width,
        kitti_height=args.kitti_height,
        seed=args.seed,
    )

    def step(name: str, n: int) -> float:
        log.info("[demo %d/5] %s", n, name)
        return time.perf_counter()

    t0 = step("render the synthetic world (fumet-synth)", 1)
    world = make_world(out / "world", world_spec, logs)
    seconds["render"] = time.perf_counter() - t0

    t0 = step("train and export a small LSP (lsp-synth, lsp-train, lsp-export)", 2)
    lsp_spec = LspSpec(args.lsp_images, args.lsp_image_size, args.lsp_epochs, args.lsp_batch_size)
    onnx, ckpt = make_lsp(out / "lsp", lsp_spec, logs)
    seconds["lsp"] = time.perf_counter() - t0

    t0 = step("LSP table (lsp-bench table)", 3)
    table = lsp_table(onnx, world, out / "lsp_table", logs)
    seconds["lsp_table"] = time.perf_counter() - t0

    t0 = step("serve the LSP and train FUMET against it (lsp-serve, fumet-train)", 4)
    spec = FumetSpec(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, tau_mid=args.tau_mid)
    with LspService(onnx, logs / "lsp-serve.log") as svc:
        url = svc.url
        depth_ckpt = train_fumet(world, args.width, args.height, url, out / "fumet", spec, logs)
    seconds["fumet_train"] = time.perf_counter() - t0

    t0 = step("evaluate depth (fumet-eval)", 5)
    depth = evaluate_depth(world, depth_ckpt, out / "eval", logs)
    seconds["eval"] = time.perf_counter() - t0

    history = fumet_history(out / "fumet")
    learned = history[-1]["camera_height_m"] if history else {}
    truth = true_camera_heights(world)
    plot_h_star(history, truth, out / "h_star.png")
    seconds["total"] = time.perf_counter() - t_start
    return {
        "machine": machine_description(),
        "world": world_spec.__dict__,
        "fumet": spec.__dict__,
        "service_url": url,
        "lsp_table": table,
        "camera_heights": camera_height_rows(learned, truth),
        "depth": depth,
        "seconds": seconds,
        "outputs": {
            "synthetic world": str(world),
            "LSP model (ONNX)": str(onnx),
            "LSP checkpoint": str(ckpt),
            "LSP table": str(out / "lsp_table.md"),
            "FUMET run (checkpoint, metrics.jsonl, train.log)": str(out / "fumet"),
            "depth evaluation": str(out / "eval" / "eval.md"),
            "logs of every command": str(logs),
            "H* per epoch against the truth (PNG)": str(out / "h_star.png"),
            "this summary": str(out / "summary.md"),
        },
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.demo",
        description="End-to-end demo on the synthetic world: LSP -> service -> FUMET -> metrics.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder")
    p.add_argument("--camera-heights", default="1.35,1.85", help="one sequence per camera height (m)")
    p.add_argument("--frames", type=int, default=30, help="frames per sequence")
    p.add_argument("--width", type=int, default=320, help="FUMET training width (px, multiple of 32)")
    p.add_argument("--height", type=int, default=96, help="FUMET training height (px, multiple of 32)")
    p.add_argument("--kitti-object-frames", type=int, default=4, help="synthetic KITTI-format frames")
    p.add_argument("--kitti-width", type=int, default=1242, help="synthetic KITTI-format image width")
    p.add_argument("--kitti-height", type=int, default=375, help="synthetic KITTI-format image height")
    p.add_argument("--lsp-images", type=int, default=240, help="lsp-synth images")
    p.add_argument("--lsp-image-size", type=int, default=64, help="LSP input size (px)")
    p.add_argument("--lsp-epochs", type=int, default=3, help="LSP training epochs")
    p.add_argument("--lsp-batch-size", type=int, default=16, help="LSP training batch size")
    p.add_argument("--epochs", type=int, default=4, help="FUMET training epochs")
    p.add_argument("--batch-size", type=int, default=4, help="FUMET batch size")
    p.add_argument("--lr", type=float, default=2e-4, help="FUMET learning rate (short schedule)")
    p.add_argument("--tau-mid", type=int, default=2, help="FUMET epoch where lambda_cam reaches 1")
    p.add_argument("--seed", type=int, default=0, help="seed of the world")
    return p


def main(argv: list[str] | None = None) -> int:
    configure_logging()
    args = build_parser().parse_args(argv)
    result = run(args)
    text = summarise(result)
    print(text)
    write_report(args.out.resolve() / "summary", text, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
