"""The LSP's ONNX models on two CPU runtimes, side by side: ONNX Runtime and OpenVINO.

    python -m benchmarks.lsp_engines                          # convnextv2_atto at 300 px, random init
    python -m benchmarks.lsp_engines --onnx DIR/lsp.onnx      # an exported model (+ DIR/lsp.int8.onnx)

ONNX Runtime's CPU provider runs ConvNeXt's depthwise convolutions, LayerNorm, GELU and GRN in fp32
whatever the model's precision, which bounds its int8 gain near 1.5x (``reports/lsp_int8.md``).
OpenVINO (``pip install '.[openvino]'``) compiles the same ONNX files for the CPU it finds: fp32, bf16
where the CPU has bf16 matrix instructions (``INFERENCE_PRECISION_HINT``), and int8 from the QDQ model
``lsp-export --int8`` writes (its remaining float ops in f32, or in bf16: "int8 + bf16"). Each
engine is timed at each batch in interleaved rounds in one process (images/s, median of the rounds,
and its ratio to ONNX Runtime fp32), and checked by the export's
int8 gate: the largest height change against ONNX Runtime fp32 on the parity crops (a KITTI fixture
frame's cars plus random-masked crops), at most ``DEFAULT_INT8_TOLERANCE_M``.

Prints the markdown and writes ``reports/lsp_engines.md`` and ``.json``, with the CPU's flags and the
1-minute load average before and after.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from benchmarks.common import machine_description, md_table, write_report
from benchmarks.lsp_int8 import DEFAULT_KITTI, cpu_description
from lsp.cli import HelpFormatter, configure_logging
from lsp.export import DEFAULT_INT8_TOLERANCE_M, export_onnx, parity_crops
from lsp.preprocess import prepare_batch
from lsp.quantize import DEFAULT_VARIANTS, SERVICE_MAX_BATCH
from lsp.runtime import OpenVinoNetwork, spec_from_metadata

log = logging.getLogger("benchmarks.lsp_engines")
REPO = Path(__file__).resolve().parents[1]

Runner = Callable[[np.ndarray], np.ndarray]

#: engine name -> (runtime, model file "fp32" / "int8", OpenVINO precision hint or None)
ENGINES: dict[str, tuple[str, str, str | None]] = {
    "onnxruntime fp32": ("onnxruntime", "fp32", None),
    "onnxruntime int8": ("onnxruntime", "int8", None),
    "openvino fp32": ("openvino", "fp32", "f32"),
    "openvino bf16": ("openvino", "fp32", "bf16"),
    "openvino int8": ("openvino", "int8", "f32"),
    "openvino int8 + bf16": ("openvino", "int8", "bf16"),
}
BASELINE = "onnxruntime fp32"


def ort_runner(path: Path, threads: int) -> Runner:
    """ONNX Runtime's CPU provider, ``threads`` intra-op threads, float32 (N, 3, S, S) -> (N, D)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    return lambda x: session.run(None, {name: x})[0]


def openvino_missing() -> str | None:
    """Why OpenVINO cannot run here (a line), or None."""
    try:
        import openvino  # noqa: F401
    except ImportError as e:
        return f"openvino is not installed (pip install '.[openvino]'): {e}"
    return None


def images_per_s(run: Runner, x: np.ndarray, seconds: float) -> float:
    run(x)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or n == 0:
        run(x)
        n += 1
    return n * len(x) / (time.perf_counter() - t0)


def max_height_change_m(run: Runner, reference: Runner, crops: np.ndarray, batch: int, col: int) -> float:
    """Largest |height - reference height| (m) over the prepared crops, run ``batch`` at a time (the
    last batch padded by repeating its first crop, so that each runner sees the timed batch size)."""
    worst = 0.0
    for i in range(0, len(crops), batch):
        x = crops[i : i + batch]
        n = len(x)
        if n < batch:
            x = np.concatenate([x, np.repeat(x[:1], batch - n, axis=0)])
        diff = np.abs(run(x)[:n, col] - reference(x)[:n, col])
        worst = max(worst, float(diff.max()))
    return worst


def measure(
    fp32: Path,
    int8: Path | None,
    batches: list[int],
    threads: int,
    seconds: float,
    rounds: int,
    kitti: Path | None,
) -> dict[str, Any]:
    """Every engine that can run here, at every batch: speed rounds and the height gate."""
    probe = ort.InferenceSession(str(fp32), providers=["CPUExecutionProvider"])
    meta = dict(probe.get_modelmeta().custom_metadata_map)
    spec = spec_from_metadata(meta)
    dims = json.loads(meta["dims"])
    col = dims.index("height")
    crops = prepare_batch(parity_crops(kitti), spec)
    missing = openvino_missing()
    skipped: dict[str, str] = {}
    rows: dict[str, Any] = {}
    for batch in batches:
        x = np.random.default_rng(0).random((batch, 3, spec.input_size, spec.input_size), np.float32)
        runners: dict[str, Runner] = {}
        for name, (runtime, which, precision) in ENGINES.items():
            path = fp32 if which == "fp32" else int8
            if path is None:
                skipped[name] = "no int8 model beside the fp32 one"
                continue
            if runtime == "openvino" and missing:
                skipped[name] = missing
                continue
            if runtime == "onnxruntime":
                runners[name] = ort_runner(path, threads)
            else:
                runners[name] = OpenVinoNetwork(path, spec.input_size, threads, precision or "f32")
        reference = runners[BASELINE]
        gate = {k: max_height_change_m(r, reference, crops, batch, col) for k, r in runners.items()}
        speed: dict[str, list[float]] = {k: [] for k in runners}
        for _ in range(rounds):
            for k, r in runners.items():
                speed[k].append(images_per_s(r, x, seconds))
        median = {k: float(np.median(v)) for k, v in speed.items()}
        rows[str(batch)] = {
            k: {
                "images_per_s": round(median[k], 1),
                "rounds": [round(v, 1) for v in speed[k]],
                "x_onnxruntime_fp32": round(median[k] / median[BASELINE], 2),
                "max_height_change_mm": round(gate[k] * 1000, 2),
                "gate": gate[k] <= DEFAULT_INT8_TOLERANCE_M,
            }
            for k in runners
        }
    return {
        "input_size": spec.input_size,
        "backbone": meta.get("backbone", "?"),
        "parity_crops": len(crops),
        "gate_mm": DEFAULT_INT8_TOLERANCE_M * 1000,
        "by_batch": rows,
        "skipped": skipped,
    }


def render(data: dict[str, Any]) -> str:
    lines = [
        "# LSP on ONNX Runtime and OpenVINO",
        "",
        f"{data['backbone']} at {data['input_size']} px, weights: {data['weights']}; {data['machine']}; "
        f"ONNX Runtime {data['onnxruntime']}, OpenVINO {data.get('openvino') or 'not installed'}; "
        f"{data['threads']} thread(s) per engine.",
        f"CPU: {data['cpu']['name']}; flags: {', '.join(data['cpu']['flags']) or 'none of interest'}.",
        f"1-minute load average {data['load_average_1min']['before']:.2f} before, "
        f"{data['load_average_1min']['after']:.2f} after (this benchmark's own threads included).",
        "",
        "Images/s (median of interleaved rounds in one process, random inputs) and the ratio to ONNX "
        f"Runtime fp32 at the same batch; gate: the largest height change against ONNX Runtime fp32 on "
        f"the {data['parity_crops']} parity crops, at most {data['gate_mm']:g} mm (the int8 export's gate).",
        "",
    ]
    for batch, engines in data["by_batch"].items():
        lines += [f"## Batch {batch}", ""]
        lines.append(
            md_table(
                ["engine", "images/s", "x ONNX Runtime fp32", "per round", "max height change (mm)", "gate"],
                [
                    [
                        k,
                        v["images_per_s"],
                        v["x_onnxruntime_fp32"],
                        ", ".join(map(str, v["rounds"])),
                        v["max_height_change_mm"],
                        "pass" if v["gate"] else "FAIL",
                    ]
                    for k, v in engines.items()
                ],
                floatfmt=".2f",
            )
        )
        lines.append("")
    for name, why in data["skipped"].items():
        lines.append(f"- not run: {name}: {why}")
    return "\n".join(lines).rstrip() + "\n"


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.lsp_engines",
        description="The LSP's ONNX models on ONNX Runtime and OpenVINO (fp32, bf16, int8), side by side.",
        formatter_class=HelpFormatter,
    )
    ap.add_argument(
        "--onnx",
        type=Path,
        default=None,
        help="an lsp-export fp32 model (its <stem>.int8.onnx beside it is used when present); default: "
        "export a random-init --backbone at --input-size with the int8 variant qdq-conv",
    )
    ap.add_argument("--backbone", default="convnextv2_atto", help="model of the default export")
    ap.add_argument("--input-size", type=int, default=300, help="input side of the default export (px)")
    ap.add_argument(
        "--batches",
        type=int,
        nargs="+",
        default=sorted({SERVICE_MAX_BATCH, 2, 8}),
        help="batch sizes to time (default: the service's, 2 and 8)",
    )
    ap.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1), help="threads per engine")
    ap.add_argument("--seconds", type=float, default=2.0, help="seconds per engine per round")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds")
    ap.add_argument("--kitti", type=Path, default=DEFAULT_KITTI, help="KITTI root of the parity frame")
    ap.add_argument("--out", type=Path, default=REPO / "reports" / "lsp_engines", help="report path stem")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging()
    load_before = os.getloadavg()[0]
    kitti = args.kitti if (args.kitti / "training" / "label_2").is_dir() else None
    with tempfile.TemporaryDirectory(prefix="lsp-engines-") as tmp:
        fp32, weights = args.onnx, str(args.onnx)
        if fp32 is None:
            import torch

            from lsp.model import create_model

            torch.manual_seed(0)
            model = create_model(args.backbone, input_size=args.input_size)
            ckpt = Path(tmp) / "random_init.pt"
            torch.save({"model_config": model.config.to_dict(), "model": model.state_dict()}, ckpt)
            variants = [v for v in DEFAULT_VARIANTS if v.name == "qdq-conv"]
            export_onnx(ckpt, Path(tmp) / "lsp.onnx", int8=True, int8_variants=variants, int8_seconds=0.5)
            fp32, weights = Path(tmp) / "lsp.onnx", "random init (seed 0)"
        int8 = fp32.with_name(f"{fp32.stem}.int8.onnx")
        int8_path = int8 if int8.is_file() else None
        result = measure(fp32, int8_path, args.batches, args.threads, args.seconds, args.rounds, kitti)
    try:
        import openvino

        ov_version: str | None = openvino.__version__
    except ImportError:
        ov_version = None
    data = {
        "machine": machine_description(),
        "cpu": cpu_description(),
        "onnxruntime": ort.__version__,
        "openvino": ov_version,
        "weights": weights,
        "threads": args.threads,
        **result,
        "load_average_1min": {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)},
    }
    markdown = render(data)
    md, js = write_report(args.out, markdown, data)
    print(markdown)
    print(f"wrote {md} and {js}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
