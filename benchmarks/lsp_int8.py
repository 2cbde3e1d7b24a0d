"""The LSP's int8 path and the resize-first preprocessing, measured side by side on this machine.

    python -m benchmarks.lsp_int8                        # convnextv2_atto at 300 px, random init
    python -m benchmarks.lsp_int8 --checkpoint runs/lsp/best.pt

1. ``lsp-export --int8`` on the model (parity crops: the KITTI fixture frame's cars plus random-masked
   crops; calibration: those plus ``lsp-synth`` renders): every static int8 variant's height change
   against fp32 on the parity crops and on a synthetic evaluation set, its convolution coverage and its
   speed ratio against fp32 at the service's batch, timed in interleaved rounds in one process.
2. Where fp32 ONNX Runtime spends its time (per operator type, from ORT's profiler), the bound on what
   quantising the convolutions can gain.
3. ``whiten_and_letterbox`` (resize first) against the full-resolution reference (whiten and letterbox,
   then resize) on large crops, side by side, with their pixel difference.

Prints the markdown and writes ``reports/lsp_int8.md`` and ``.json``, with the CPU's name and flags and
the 1-minute load average before and after.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import os
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
import torch
from PIL import Image

from benchmarks.common import machine_description, md_table, write_report
from lsp.cli import HelpFormatter, configure_logging
from lsp.export import export_onnx, parity_crops
from lsp.model import create_model
from lsp.preprocess import WHITE, CropSpec, as_image_and_mask, mask_bbox, prepare_batch, whiten_and_letterbox
from lsp.quantize import SERVICE_MAX_BATCH

log = logging.getLogger("benchmarks.lsp_int8")
REPO = Path(__file__).resolve().parents[1]
DEFAULT_KITTI = REPO / "tests" / "data" / "kitti_object"
CPU_FLAGS = (
    "avx2",
    "avx512f",
    "avx512_vnni",
    "avx_vnni",
    "avx512_bf16",
    "avx512_fp16",
    "amx_tile",
    "amx_int8",
    "amx_bf16",
)


def cpu_description() -> dict[str, Any]:
    """The CPU's model name and its vector / matrix flags that matter to int8 and bf16 kernels."""
    name, flags = platform.processor() or "unknown", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and name in ("unknown", "x86_64", ""):
                name = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return {
        "name": name,
        "cores": os.cpu_count(),
        "flags": [f for f in CPU_FLAGS if f in flags],
        "missing_flags": [f for f in CPU_FLAGS if f not in flags],
    }


def reference_whiten_and_letterbox(image: np.ndarray, mask: np.ndarray, size: int) -> np.ndarray:
    """The preprocessing before issue 14: whiten and letterbox at full resolution, then resize."""
    image, mask = as_image_and_mask((image, mask))
    y0, y1, x0, x1 = mask_bbox(mask)
    box, box_mask = image[y0:y1, x0:x1], mask[y0:y1, x0:x1]
    h, w = box_mask.shape
    side = max(h, w)
    square = np.full((side, side, 3), WHITE, dtype=np.uint8)
    top, left = (side - h) // 2, (side - w) // 2
    square[top : top + h, left : left + w] = np.where(box_mask[..., None], box, WHITE)
    if side == size:
        return square
    return np.asarray(Image.fromarray(square).resize((size, size), Image.Resampling.BILINEAR))


def large_crop(h: int, w: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A photo-sized crop: smooth image with noise, elliptical car-like mask filling most of it."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    image = np.stack([yy * 200 // h, xx * 200 // w, (yy + xx) * 100 // (h + w)], axis=2)
    image = (image + rng.integers(0, 40, (h, w, 1))).astype(np.uint8)
    mask = ((yy - h / 2) / (0.45 * h)) ** 2 + ((xx - w / 2) / (0.48 * w)) ** 2 <= 1.0
    return image, mask


def ms_per_call(fn: Callable[[], Any], seconds: float) -> float:
    fn()
    iters, t0 = 0, time.perf_counter()
    while iters < 3 or time.perf_counter() - t0 < seconds:
        fn()
        iters += 1
    return (time.perf_counter() - t0) / iters * 1000


def preprocess_speed(sizes: list[tuple[int, int]], input_size: int, seconds: float) -> list[dict[str, Any]]:
    """Reference vs resize-first on each crop size, interleaved (three rounds), median ms per crop."""
    rows = []
    for h, w in sizes:
        image, mask = large_crop(h, w)
        old_ms, new_ms = [], []

        def old_path(image: np.ndarray = image, mask: np.ndarray = mask) -> np.ndarray:
            return reference_whiten_and_letterbox(image, mask, input_size)

        def new_path(image: np.ndarray = image, mask: np.ndarray = mask) -> np.ndarray:
            return whiten_and_letterbox(image, mask, input_size)

        for _ in range(3):
            old_ms.append(ms_per_call(old_path, seconds))
            new_ms.append(ms_per_call(new_path, seconds))
        diff = np.abs(
            whiten_and_letterbox(image, mask, input_size).astype(int)
            - reference_whiten_and_letterbox(image, mask, input_size).astype(int)
        )
        old, new = float(np.median(old_ms)), float(np.median(new_ms))
        rows.append(
            {
                "crop": f"{w}x{h}",
                "reference_ms": round(old, 2),
                "resize_first_ms": round(new, 2),
                "speedup": round(old / new, 2),
                "mean_abs_diff_levels": round(float(diff.mean()), 3),
                "share_over_16_levels": round(float((diff > 16).mean()), 4),
            }
        )
        log.info("preprocess %s: %.1f ms -> %.1f ms (%.2fx)", rows[-1]["crop"], old, new, old / new)
    return rows


def op_profile(fp32: Path, batch: np.ndarray, runs: int = 3) -> dict[str, float]:
    """Share of fp32 ONNX Runtime kernel time per operator type (ORT's profiler, ``runs`` runs)."""
    with tempfile.TemporaryDirectory(prefix="lsp-prof-") as tmp:
        options = ort.SessionOptions()
        options.enable_profiling = True
        options.profile_file_prefix = str(Path(tmp) / "prof")
        options.inter_op_num_threads = 1
        sess = ort.InferenceSession(str(fp32), options, providers=["CPUExecutionProvider"])
        for _ in range(runs + 1):
            sess.run(None, {"crops": batch})
        events = json.loads(Path(sess.end_profiling()).read_text())
    per_op: collections.Counter[str] = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
            per_op[e["args"]["op_name"]] += e["dur"]
    total = sum(per_op.values()) or 1
    return {op: round(100 * t / total, 1) for op, t in per_op.most_common()}


def render(data: dict[str, Any]) -> str:
    rep = data["int8"]
    cpu = data["cpu"]
    sets = list(rep["crop_sets"])
    rows = []
    for v in rep["variants"]:
        if v["error"]:
            rows.append(
                [v["name"], v["description"], "failed", *(None for _ in sets[1:]), None, None, v["error"]]
            )
            continue
        rows.append(
            [
                v["name"],
                v["description"],
                f"{v['quantized_convs']}/{v['total_convs']}",
                *(v["max_height_change_m"][s] * 1000 for s in sets[1:]),
                v["ratio_vs_fp32"],
                ", ".join(f"{r:.2f}" for r in v["ratios_per_round"]),
                "pass" if v["passed_gate"] else "FAIL",
            ]
        )
    chosen = next((v for v in rep["variants"] if v["name"] == rep["chosen"]), None)
    target = chosen is not None and chosen["ratio_vs_fp32"] >= 1.5
    load = data["load_average_1min"]
    prof = data["fp32_op_share_pct"]
    conv_share = prof.get("Conv", 0.0) + prof.get("FusedConv", 0.0)
    bound = 100 / max(1e-9, 100 - conv_share)
    lines = [
        "# LSP int8 and resize-first preprocessing",
        "",
        f"{data['backbone']} at {data['input_size']} px, weights: {data['weights']}; {data['machine']}, "
        f"ONNX Runtime {data['onnxruntime']} (CPU execution provider).",
        f"CPU: {cpu['name']}, {cpu['cores']} cores; flags: {', '.join(cpu['flags']) or 'none'}"
        + (f" (absent: {', '.join(cpu['missing_flags'])})" if cpu["missing_flags"] else "")
        + ".",
        f"1-minute load average: {load['before']:.2f} before, {load['after_export']:.2f} after the int8 "
        f"export, {load['after']:.2f} at the end (the later two include this benchmark's own threads; the "
        "machine is shared; ratios are from one process, models timed in interleaved rounds).",
        "",
        "## Static int8 variants (`lsp-export --int8`)",
        "",
        f"Speed at batch {rep['batch_size']} (the service's default `max_batch`); fp32 "
        f"{rep['fp32_images_per_s']:.1f} img/s in the same rounds. Gate: height change against fp32 at most "
        f"{rep['tolerance_m'] * 1000:.1f} mm on the parity crops ({rep['crop_sets'].get('parity')}) and on "
        f"the synthetic evaluation set ({rep['crop_sets'].get('synthetic')} renders not used for "
        f"calibration); calibration on {rep['crop_sets'].get('calibration')} crops.",
        "",
        md_table(
            [
                "variant",
                "what",
                "convs int8",
                *(f"max dh {s} (mm)" for s in sets[1:]),
                "x fp32 (median)",
                "per round",
                "gate",
            ],
            rows,
            ".2f",
        ),
        "",
        f"Chosen (fastest that passes the gate): **{rep['chosen'] or 'none'}**"
        + (f", {chosen['ratio_vs_fp32']:.2f}x fp32." if chosen else "."),
        f"Target int8 >= 1.5x fp32: **{'reached' if target else 'not reached'}**. The per-round ratios "
        "show how much the shared machine's load moved the figures; variants within a few hundredths of "
        "each other are not told apart by this run.",
        "",
        "## Where fp32 spends its time",
        "",
        f"ONNX Runtime's profiler, fp32 at batch {data['profile_batch']}: share of kernel time per operator.",
        "",
        md_table(["operator", "share %"], [[k, v] for k, v in list(prof.items())[:10]], ".1f"),
        "",
        f"Convolutions are {conv_share:.0f}% of the fp32 time; the rest is LayerNorm, GELU, GRN's "
        "ReduceL2/Mul/Add and layout reorders, which int8 does not touch (QDQ adds Quantize/Dequantize "
        f"around them). Even free convolutions would bound the speed-up at {bound:.2f}x.",
        "",
        "## Preprocessing: resize first",
        "",
        f"`whiten_and_letterbox` to {data['input_size']} px on a synthetic photo-sized crop with an "
        "elliptical mask: the full-resolution reference (whiten, letterbox, then resize) against resize "
        "first; median ms per crop of three interleaved rounds; pixel difference in grey levels (0-255).",
        "",
        md_table(
            ["crop", "reference ms", "resize-first ms", "speed-up", "mean |diff|", "share > 16 levels"],
            [
                [
                    r["crop"],
                    r["reference_ms"],
                    r["resize_first_ms"],
                    r["speedup"],
                    r["mean_abs_diff_levels"],
                    r["share_over_16_levels"],
                ]
                for r in data["preprocess"]
            ],
            ".2f",
        ),
        "",
        "Not tried: a bf16 / fp16 model, and other execution providers (oneDNN, OpenVINO) that might use "
        "the AMX tiles; whether ONNX Runtime's own int8 kernels use AMX or VNNI here was not checked.",
        "",
    ]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.lsp_int8",
        description=__doc__.split("\n\n")[0],
        formatter_class=HelpFormatter,
    )
    p.add_argument("--backbone", default="convnextv2_atto", help="timm convnextv2_* backbone")
    p.add_argument("--input-size", type=int, default=300, help="network input side, pixels")
    p.add_argument(
        "--checkpoint", type=Path, default=None, help="lsp-train checkpoint (default: random init)"
    )
    p.add_argument("--kitti", type=Path, default=DEFAULT_KITTI, help="KITTI object root (parity crops)")
    p.add_argument("--int8-seconds", type=float, default=6.0, help="timing per model, over 3 rounds")
    p.add_argument("--preprocess-seconds", type=float, default=0.5, help="timing per crop size and round")
    p.add_argument("--out", type=Path, default=REPO / "reports" / "lsp_int8", help="report path stem")
    p.add_argument(
        "--rerender", action="store_true", help="only rewrite <out>.md from the figures in <out>.json"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging()
    if args.rerender:
        data = json.loads(args.out.with_suffix(".json").read_text())
        md, _ = write_report(args.out, render(data), data)
        print(render(data))
        return 0
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="lsp-int8-") as tmp:
        work = Path(tmp)
        ckpt = args.checkpoint
        if ckpt is None:
            torch.manual_seed(0)
            model = create_model(args.backbone, input_size=args.input_size)
            ckpt = work / "random_init.pt"
            torch.save({"model_config": model.config.to_dict(), "model": model.state_dict()}, ckpt)
        kitti = args.kitti if (args.kitti / "training" / "label_2").is_dir() else None
        result = export_onnx(
            ckpt, work / "lsp.onnx", int8=True, crops=parity_crops(kitti), int8_seconds=args.int8_seconds
        )
        load_after_export = os.getloadavg()[0]
        assert result.int8_report is not None
        input_size = int(result.metadata["input_size"])
        prof_batch = prepare_batch(parity_crops(kitti)[:8], CropSpec(input_size=input_size))
        profile = op_profile(result.onnx_path, prof_batch)
    pre = preprocess_speed([(1500, 2000), (2000, 3000), (375, 1242)], input_size, args.preprocess_seconds)
    data = {
        "machine": machine_description(),
        "cpu": cpu_description(),
        "onnxruntime": ort.__version__,
        "backbone": result.metadata["backbone"],
        "input_size": input_size,
        "weights": str(args.checkpoint) if args.checkpoint else "random init (seed 0)",
        "service_max_batch": SERVICE_MAX_BATCH,
        "int8": result.int8_report.to_dict(),
        "int8_kitti_parity_max_abs_diff_m": result.int8_max_abs_diff_m,
        "profile_batch": len(prof_batch),
        "fp32_op_share_pct": profile,
        "preprocess": pre,
        "load_average_1min": {
            "before": round(load_before, 2),
            "after_export": round(load_after_export, 2),
            "after": round(os.getloadavg()[0], 2),
        },
    }
    markdown = render(data)
    md, js = write_report(args.out, markdown, data)
    print(markdown)
    print(f"wrote {md} and {js}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
