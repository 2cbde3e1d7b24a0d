"""FUMET on the synthetic world: does the depth network become metric, and is each rig's H* right?

    python -m benchmarks.fumet_synthetic [--lsp-model lsp.onnx] [--epochs 8] [--out runs/fumet_synthetic]

Steps, each through the real CLI: ``fumet-synth`` renders sequences with different camera heights;
an LSP is trained (``lsp-synth``, ``lsp-train``, ``lsp-export``) unless ``--lsp-model`` is given;
``lsp-serve`` serves it on loopback; ``fumet-train`` trains Monodepth2 ResNet-18 twice from the same
seed, once with FUMET (car heights from the service over HTTP) and once without (alpha = beta = 0:
plain Monodepth2 losses); ``fumet-eval`` scores both on the test frames against the exact depth,
without and with per-image median scaling.

Targets: H* within 5 % of the truth for every rig; AbsRel without scaling <= 1.2x AbsRel with
scaling for FUMET; the baseline far off in scale. The report says which are met.
Writes ``reports/fumet_synthetic.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path
from typing import Any

from benchmarks.common import LspService, machine_description, md_table, write_report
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
    train_fumet,
    true_camera_heights,
)

log = logging.getLogger("benchmarks.fumet_synthetic")

H_STAR_TOLERANCE = 0.05
SCALING_RATIO_TARGET = 1.2


def judge(
    heights: list[dict[str, Any]], fumet_eval: dict[str, Any], base_eval: dict[str, Any]
) -> dict[str, Any]:
    """Which targets the run meets, with the numbers each is judged on."""
    errs = [abs(r["rel_error"]) for r in heights if r["rel_error"] is not None]
    all_rigs = len(errs) == len(heights)
    raw, scaled = fumet_eval["raw"]["abs_rel"], fumet_eval["median_scaled"]["abs_rel"]
    ratio = raw / scaled if scaled > 0 else float("inf")
    base_ratio = base_eval["scale_ratio_median"]
    return {
        "h_star_within_5pct": bool(all_rigs and max(errs, default=1.0) <= H_STAR_TOLERANCE),
        "h_star_max_abs_rel_error": max(errs) if errs else None,
        "fumet_abs_rel_raw_over_scaled": ratio,
        "fumet_metric_within_1p2x": bool(ratio <= SCALING_RATIO_TARGET),
        "baseline_scale_ratio": base_ratio,
        "baseline_abs_rel_raw_over_scaled": base_eval["raw"]["abs_rel"]
        / base_eval["median_scaled"]["abs_rel"],
    }


def metrics_rows(evals: dict[str, dict[str, Any]]) -> list[list[Any]]:
    rows = []
    for name, ev in evals.items():
        for label, key in (("none", "raw"), ("median", "median_scaled")):
            rows.append([name, label, *(ev[key][m] for m in METRICS), ev["scale_ratio_median"]])
    return rows


def render_markdown(result: dict[str, Any]) -> str:
    verdict = result["targets"]
    heights_tab = md_table(
        ["rig", "learned H* (m)", "true height (m)", "rel. error"],
        [[r["rig"], r["learned_m"], r["true_m"], r["rel_error"]] for r in result["camera_heights"]],
    )
    metrics_tab = md_table(
        ["model", "scaling", *METRICS, "scale ratio median(GT/pred)"], metrics_rows(result["eval"])
    )
    ok = {True: "met", False: "MISSED"}
    lines = [
        "## FUMET on the synthetic world",
        "",
        f"Machine: {result['machine']}. Wall time of this run {result['seconds']['total']:.0f} s; "
        f"training epochs took {result['seconds']['train_fumet_epochs']:.0f} s (FUMET) and "
        f"{result['seconds']['train_baseline_epochs']:.0f} s (baseline); finished runs with the same "
        "settings are reused.",
        f"World: {result['world']['sequences']} sequences x {result['world']['frames']} frames at "
        f"{result['world']['width']}x{result['world']['height']}, camera heights "
        f"{', '.join(f'{h:g}' for h in result['world']['camera_heights_m'])} m. "
        f"Monodepth2 {result['fumet']['encoder']}, {result['fumet']['epochs']} epochs, batch "
        f"{result['fumet']['batch_size']}, lr {result['fumet']['lr']:g}, "
        f"tau_mid {result['fumet']['tau_mid']}. "
        f"LSP: `{result['lsp_model']}` served over HTTP at {result['service_url']}.",
        "",
        "Learned camera height per rig:",
        "",
        heights_tab,
        "",
        "Depth on the test frames (lower is better except a1..a3):",
        "",
        metrics_tab,
        "",
        "Targets:",
        f"- H* within 5 % for every rig: {ok[verdict['h_star_within_5pct']]} "
        f"(largest error {_pct(verdict['h_star_max_abs_rel_error'])}).",
        f"- FUMET AbsRel without scaling <= 1.2x with scaling: {ok[verdict['fumet_metric_within_1p2x']]} "
        f"(ratio {verdict['fumet_abs_rel_raw_over_scaled']:.2f}).",
        f"- Baseline far off in scale: its median GT/pred ratio is {verdict['baseline_scale_ratio']:.2f} "
        f"(AbsRel raw/scaled {verdict['baseline_abs_rel_raw_over_scaled']:.2f}).",
    ]
    if result.get("notes"):
        lines += ["", *[f"Note: {n}" for n in result["notes"]]]
    return "\n".join(lines) + "\n"


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.1f} %"


def explain_misses(
    verdict: dict[str, Any], history: list[dict[str, Any]], truth: dict[str, float] | None = None
) -> list[str]:
    """Plain reasons for missed targets, from the run's own per-epoch logs."""
    notes: list[str] = []
    if not history:
        return notes
    first, last = history[0], history[-1]

    def errors(rec: dict[str, Any]) -> str:
        if not truth:
            return "?"
        parts = [
            f"{100 * (h - truth[r]) / truth[r]:+.0f} %"
            for r, h in sorted(rec["camera_height_m"].items())
            if r in truth
        ]
        return ", ".join(parts) or "none"

    if not verdict["h_star_within_5pct"]:
        notes.append(
            f"H* misses 5 %. After epoch 1 (no L_cam yet, no outlier filter) H* was off by {errors(first)} "
            f"with {first.get('inliers')}/{first.get('cars')} inlier cars; after epoch "
            f"{last.get('epoch')} it is off by {errors(last)} with "
            f"{last.get('inliers')}/{last.get('cars')} inliers and "
            f"{last.get('frames_with_scale')}/{last.get('frames')} frames with a scale. Per-epoch sample "
            "medians: "
            + "; ".join(
                f"e{h.get('epoch')} "
                + ", ".join(f"{v:.2f}" for _, v in sorted(h.get("epoch_median_m", {}).items()))
                for h in history
            )
            + " m. A drift once L_cam and the filter are on points at the training loop's feedback "
            "(samples from a young network, filtered with the current H*), not at the LSP."
        )
    if not verdict["fumet_metric_within_1p2x"]:
        notes.append(
            "Metric depth misses 1.2x: the network follows its H*, so its scale is as far off as H* "
            "is; L_cam is weighted alpha * lam_cam (0.01 at most) and starts after the first estimate."
        )
    return notes


def run(args: argparse.Namespace) -> dict[str, Any]:
    t_start = time.perf_counter()
    out: Path = args.out
    logs = out / "logs"
    world_spec = WorldSpec(
        sequences=args.sequences,
        frames=args.frames,
        width=args.width,
        height=args.height,
        camera_heights_m=tuple(float(h) for h in args.camera_heights.split(",")),
        seed=args.seed,
    )
    if len(set(world_spec.camera_heights_m[: world_spec.sequences])) < 2:
        raise SystemExit("give at least two sequences with different --camera-heights")
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    world = make_world(out / "world", world_spec, logs)
    seconds["render"] = time.perf_counter() - t0
    truth = true_camera_heights(world)
    t0 = time.perf_counter()
    if args.lsp_model is not None:
        lsp_model = args.lsp_model
    else:
        spec = LspSpec(args.lsp_images, args.lsp_image_size, args.lsp_epochs, seed=args.seed)
        lsp_model, _ = make_lsp(out / "lsp", spec, logs)
    seconds["lsp"] = time.perf_counter() - t0
    fumet_spec = FumetSpec(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        tau_mid=args.tau_mid,
        seed=args.seed,
        max_steps_per_epoch=args.max_steps_per_epoch,
    )
    runs = {"FUMET": out / "fumet", "Monodepth2 (no FUMET)": out / "baseline"}
    evals: dict[str, dict[str, Any]] = {}
    with LspService(lsp_model, logs / "lsp-serve.log", threads=args.threads) as svc:
        url = svc.url
        t0 = time.perf_counter()
        ckpt = train_fumet(world, args.width, args.height, url, runs["FUMET"], fumet_spec, logs)
        seconds["train_fumet"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        base_spec = FumetSpec(**{**fumet_spec.__dict__, "fumet": False})
        base_ckpt = train_fumet(
            world, args.width, args.height, url, runs["Monodepth2 (no FUMET)"], base_spec, logs
        )
        seconds["train_baseline"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    evals["FUMET"] = evaluate_depth(world, ckpt, out / "eval_fumet", logs)
    evals["Monodepth2 (no FUMET)"] = evaluate_depth(world, base_ckpt, out / "eval_baseline", logs)
    seconds["eval"] = time.perf_counter() - t0
    for name, key in (("FUMET", "train_fumet_epochs"), ("Monodepth2 (no FUMET)", "train_baseline_epochs")):
        seconds[key] = sum(float(h.get("epoch_s", 0.0)) for h in fumet_history(runs[name]))
    history = fumet_history(runs["FUMET"])
    learned = history[-1]["camera_height_m"] if history else {}
    heights = camera_height_rows(learned, truth)
    verdict = judge(heights, evals["FUMET"], evals["Monodepth2 (no FUMET)"])
    seconds["total"] = time.perf_counter() - t_start
    result = {
        "machine": machine_description(),
        "world": world_spec.__dict__,
        "fumet": fumet_spec.__dict__,
        "lsp_model": str(lsp_model),
        "service_url": url,
        "camera_heights": heights,
        "camera_height_history": [{"epoch": h["epoch"], **h["camera_height_m"]} for h in history],
        "eval": evals,
        "targets": verdict,
        "seconds": seconds,
    }
    result["notes"] = explain_misses(verdict, history, truth)
    return result


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.fumet_synthetic",
        description="FUMET vs plain Monodepth2 on synthetic sequences with known camera heights.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("runs/fumet_synthetic"), help="run folder")
    p.add_argument(
        "--report", type=Path, default=Path("reports/fumet_synthetic"), help="report stem (.md/.json)"
    )
    p.add_argument("--lsp-model", type=Path, default=None, help="LSP ONNX model (default: train one)")
    p.add_argument("--sequences", type=int, default=2, help="sequences (one camera height each)")
    p.add_argument("--frames", type=int, default=40, help="frames per sequence")
    p.add_argument("--width", type=int, default=320, help="training width (px, multiple of 32)")
    p.add_argument("--height", type=int, default=96, help="training height (px, multiple of 32)")
    p.add_argument("--camera-heights", default="1.35,1.85", help="camera height per sequence (m)")
    p.add_argument("--epochs", type=int, default=8, help="fumet-train epochs (both runs)")
    p.add_argument("--batch-size", type=int, default=4, help="fumet-train batch size")
    p.add_argument("--lr", type=float, default=2e-4, help="Adam learning rate (short CPU schedule)")
    p.add_argument("--tau-mid", type=int, default=4, help="epoch where lambda_cam reaches 1")
    p.add_argument("--max-steps-per-epoch", type=int, default=None, help="cap steps per epoch")
    p.add_argument("--lsp-images", type=int, default=240, help="lsp-synth images (when training an LSP)")
    p.add_argument("--lsp-image-size", type=int, default=64, help="LSP input size (px)")
    p.add_argument("--lsp-epochs", type=int, default=3, help="LSP training epochs")
    p.add_argument("--threads", type=int, default=None, help="ONNX Runtime threads of the service")
    p.add_argument("--seed", type=int, default=0, help="seed of the world and both trainings")
    return p


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    args = build_parser().parse_args(argv)
    result = run(args)
    markdown = render_markdown(result)
    print(markdown)
    md, js = write_report(args.report, markdown, result)
    print(f"wrote {md} and {js}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
