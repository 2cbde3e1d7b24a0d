"""``lsp-export``: an ``lsp-train`` checkpoint to one self-describing ONNX file, checked against torch.

The graph is the legacy (TorchScript) exporter's at opset 17 with a dynamic batch axis: input
``crops`` float32 (N, 3, S, S) prepared by ``lsp.preprocess``, output ``dims_m`` float32 (N, D) in
metres (the model's target de-standardisation is inside the graph). Everything a reader needs is in
the model's ``metadata_props`` (JSON-encoded values): name, backbone, input_size, mean, std, dims,
output_names, output_units, version (hash of the weights), config_hash (the training config), opset.

Before the file is written, ONNX Runtime and torch run the same batch of crops (cut from a real KITTI
frame when ``--parity-kitti`` is given, plus random-masked crops); the export fails when they differ
by more than ``--tolerance-m``. ``--int8`` also writes ``<out stem>.int8.onnx``: ONNX Runtime static
quantisation (per-channel int8 weights, activations calibrated on ``lsp-synth`` renders plus the KITTI
parity crops) of the convolutions, the fastest of ``lsp.quantize.DEFAULT_VARIANTS`` whose heights stay
within ``--int8-tolerance-m`` of fp32 on the parity crops and on a synthetic evaluation set; it prints
every variant's height change and speed ratio against fp32 at the service's batch size.
``--triton-repo DIR`` also writes a Triton model repository for the fp32 model (``lsp.triton``).

    lsp-export --checkpoint runs/lsp/best.pt --out models/lsp.onnx --int8 \
        --parity-kitti tests/data/kitti_object
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import shutil
import tempfile
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from PIL import Image

from lsp.cli import HelpFormatter, configure_logging
from lsp.data.kitti_object import box_mask, read_label
from lsp.model import SizePriorNet, load_checkpoint
from lsp.preprocess import Crop, CropSpec, prepare_batch
from lsp.quantize import (
    DEFAULT_CALIBRATION_SYNTHETIC,
    DEFAULT_EVAL_SYNTHETIC,
    DEFAULT_INT8_TOLERANCE_M,
    DEFAULT_VARIANTS,
    SERVICE_MAX_BATCH,
    Int8Report,
    Variant,
    build_int8,
    format_report,
    synthetic_crops,
)
from lsp.runtime import INPUT_NAME, OUTPUT_NAME, SizePrior
from lsp.triton import (
    DEFAULT_MAX_BATCH,
    DEFAULT_MODEL_NAME,
    DEFAULT_QUEUE_DELAY_US,
    INSTANCE_KINDS,
    write_triton_repository,
)

log = logging.getLogger("lsp.export")

DEFAULT_OPSET = 17
DEFAULT_TOLERANCE_M = 1e-4
METADATA_FORMAT = "1"


class Int8GateError(RuntimeError):
    """No int8 variant kept the heights within the gate's tolerance of fp32."""


class ParityError(RuntimeError):
    """ONNX Runtime and torch disagree by more than the tolerance (in metres)."""

    def __init__(self, max_abs_diff_m: float, tolerance_m: float) -> None:
        super().__init__(
            f"ONNX Runtime differs from torch by {max_abs_diff_m:.3g} m > tolerance {tolerance_m:.3g} m"
        )
        self.max_abs_diff_m = max_abs_diff_m
        self.tolerance_m = tolerance_m


@dataclass
class ExportResult:
    """What ``export_onnx`` wrote and measured."""

    onnx_path: Path
    metadata: dict[str, str]
    parity_crops: int
    parity_max_abs_diff_m: float
    int8_path: Path | None = None
    int8_max_abs_diff_m: float | None = None
    int8_mean_abs_diff_m: dict[str, float] = field(default_factory=dict)
    int8_variant: str | None = None
    int8_report: Int8Report | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["onnx_path"] = str(self.onnx_path)
        d["int8_path"] = str(self.int8_path) if self.int8_path else None
        d["int8_report"] = self.int8_report.to_dict() if self.int8_report else None
        return d


def weights_version(state_dict: dict[str, torch.Tensor]) -> str:
    """First 12 hex of sha256 over the weights (names, dtypes, shapes, bytes) in name order."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        # reshape(-1): a 0-dim tensor (BatchNorm's num_batches_tracked) cannot be viewed as bytes.
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()[:12]


def build_metadata(model: SizePriorNet, ckpt: dict[str, Any], *, name: str, opset: int) -> dict[str, str]:
    """The ``metadata_props`` of an exported LSP (string values; lists and numbers JSON-encoded)."""
    spec = model.crop_spec
    cfg = model.config
    return {
        "name": name,
        "format": METADATA_FORMAT,
        "backbone": cfg.backbone,
        "input_size": json.dumps(spec.input_size),
        "input_name": INPUT_NAME,
        "input_layout": "NCHW float32, lsp.preprocess crops",
        "mean": json.dumps(list(spec.mean)),
        "std": json.dumps(list(spec.std)),
        "dims": json.dumps(list(cfg.dims)),
        "output_name": OUTPUT_NAME,
        "output_names": json.dumps(cfg.output_names),
        "output_units": "m",
        "version": weights_version(model.state_dict()),
        "config_hash": str(ckpt.get("config_hash", "unknown")),
        "model_config": json.dumps(cfg.to_dict(), sort_keys=True),
        "opset": json.dumps(opset),
        "exporter": f"torch.onnx legacy (torch {torch.__version__})",
    }


def crops_from_kitti_frame(kitti_root: str | Path, frame: str = "000008", margin: float = 0.15) -> list[Crop]:
    """Car crops of one KITTI object frame, each masked by its label_2 2D box (no instance masks).

    Each crop is the box grown by ``margin`` of its size on every side (clipped to the image), with a
    bool mask that is True inside the box: (RGB uint8 (h, w, 3), bool (h, w)).
    """
    root = Path(kitti_root)
    image_path = root / "training" / "image_2" / f"{frame}.png"
    label_path = root / "training" / "label_2" / f"{frame}.txt"
    for p in (image_path, label_path):
        if not p.is_file():
            raise FileNotFoundError(f"KITTI object file not found: {p}")
    image = np.asarray(Image.open(image_path).convert("RGB"))
    H, W = image.shape[:2]
    crops: list[Crop] = []
    for obj in read_label(label_path):
        if obj.type != "Car":
            continue
        x1, y1, x2, y2 = obj.bbox
        mx, my = margin * (x2 - x1), margin * (y2 - y1)
        cx0, cy0 = max(0, int(x1 - mx)), max(0, int(y1 - my))
        cx1, cy1 = min(W, int(np.ceil(x2 + mx))), min(H, int(np.ceil(y2 + my)))
        mask = box_mask(obj.bbox, H, W)[cy0:cy1, cx0:cx1]
        crops.append((np.ascontiguousarray(image[cy0:cy1, cx0:cx1]), mask))
    return crops


def random_masked_crops(n: int, seed: int = 0, source: np.ndarray | None = None) -> list[Crop]:
    """``n`` crops with random elliptical masks, cut from ``source`` (RGB uint8) or of random texture."""
    rng = np.random.default_rng(seed)
    crops: list[Crop] = []
    for _ in range(n):
        h, w = int(rng.integers(24, 160)), int(rng.integers(24, 240))
        if source is not None and source.shape[0] > h and source.shape[1] > w:
            y, x = int(rng.integers(0, source.shape[0] - h)), int(rng.integers(0, source.shape[1] - w))
            image = np.ascontiguousarray(source[y : y + h, x : x + w])
        else:
            image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        yy, xx = np.mgrid[0:h, 0:w]
        cy, cx = rng.uniform(0.3, 0.7) * h, rng.uniform(0.3, 0.7) * w
        ry, rx = rng.uniform(0.2, 0.5) * h, rng.uniform(0.2, 0.5) * w
        mask = ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0
        crops.append((image, mask))
    return crops


def parity_crops(
    kitti_root: str | Path | None = None, frame: str = "000008", n_random: int = 8
) -> list[Crop]:
    """The crops of the parity check: a KITTI frame's cars (if given) plus random-masked crops."""
    crops: list[Crop] = []
    source = None
    if kitti_root is not None:
        crops += crops_from_kitti_frame(kitti_root, frame)
        source = np.asarray(
            Image.open(Path(kitti_root) / "training" / "image_2" / f"{frame}.png").convert("RGB")
        )
    return crops + random_masked_crops(n_random, seed=0, source=source)


def _export_graph(model: SizePriorNet, path: Path, opset: int) -> None:
    """The legacy TorchScript exporter with a dynamic batch axis (fastest graph under ONNX Runtime)."""
    size = model.config.input_size
    dummy = torch.zeros(2, 3, size, size)
    with warnings.catch_warnings():  # the legacy exporter is chosen on purpose (DESIGN.md section 7)
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            model,
            (dummy,),
            str(path),
            dynamo=False,
            opset_version=opset,
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
            do_constant_folding=True,
        )


def _write_metadata(path: Path, metadata: dict[str, str], doc: str, check: bool = True) -> None:
    proto = onnx.load(str(path))
    del proto.metadata_props[:]
    for key, value in metadata.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.doc_string = doc
    proto.producer_name = "lsp-export"
    if check:
        onnx.checker.check_model(proto)
    onnx.save(proto, str(path))


def check_parity(
    onnx_path: str | Path, model: SizePriorNet, batch: np.ndarray, tolerance_m: float = DEFAULT_TOLERANCE_M
) -> float:
    """Max |ONNX Runtime - torch| in metres over ``batch`` (N, 3, S, S); raises ``ParityError`` above tol."""
    with torch.inference_mode():
        expected = model(torch.from_numpy(batch)).numpy()
    got = SizePrior(onnx_path, threads=1).predict_prepared(batch)
    diff = float(np.abs(got - expected).max())
    if not np.isfinite(diff) or diff > tolerance_m:
        raise ParityError(diff, tolerance_m)
    return diff


def quantize_int8(
    fp32_path: Path,
    int8_path: Path,
    metadata: dict[str, str],
    spec: CropSpec,
    dims: Sequence[str],
    parity: Sequence[Crop],
    *,
    calibration: Sequence[Crop] | None = None,
    synthetic_eval: Sequence[Crop] | None = None,
    variants: Sequence[Variant] = DEFAULT_VARIANTS,
    tolerance_m: float = DEFAULT_INT8_TOLERANCE_M,
    batch_size: int = SERVICE_MAX_BATCH,
    seconds: float = 6.0,
) -> Int8Report:
    """Static int8 variants of ``fp32_path``; the fastest that passes the gate is written at ``int8_path``.

    Calibration (default): the parity crops plus ``DEFAULT_CALIBRATION_SYNTHETIC`` renders; gate sets:
    the parity crops and ``synthetic_eval`` (default: ``DEFAULT_EVAL_SYNTHETIC`` other renders). Raises
    ``Int8GateError`` (nothing written) when no variant passes.
    """
    if calibration is None:
        calibration = [*parity, *synthetic_crops(DEFAULT_CALIBRATION_SYNTHETIC, seed=101)]
    if synthetic_eval is None:
        synthetic_eval = synthetic_crops(DEFAULT_EVAL_SYNTHETIC, seed=202)
    with tempfile.TemporaryDirectory(prefix="lsp-int8-") as tmp:
        report, paths = build_int8(
            fp32_path,
            Path(tmp),
            spec,
            dims,
            calibration,
            {"parity": parity, "synthetic": synthetic_eval},
            variants=variants,
            tolerance_m=tolerance_m,
            batch_size=batch_size,
            seconds=seconds,
        )
        log.info("%s", format_report(report))
        if report.chosen is None:
            errors = [v.error for v in report.variants if v.error]
            if len(errors) == len(report.variants):  # nothing was measured: say why, not "out of tolerance"
                raise Int8GateError(f"no int8 variant could be built (first error: {errors[0]})")
            raise Int8GateError(
                f"no int8 variant kept the heights within {tolerance_m} m of fp32\n{format_report(report)}"
            )
        chosen = next(v for v in variants if v.name == report.chosen)
        _write_metadata(
            paths[chosen.name],
            {
                **metadata,
                "quantization": f"int8 {chosen.describe()}",
                "int8_variant": chosen.name,
                "int8_needs_vnni": json.dumps(chosen.needs_vnni),
            },
            "LSP int8",
            check=chosen.saved_optimisation is None,  # ORT's fused operators are not in the ONNX schema
        )
        shutil.move(str(paths[chosen.name]), int8_path)
    return report


def export_onnx(
    checkpoint: str | Path,
    out: str | Path,
    *,
    opset: int = DEFAULT_OPSET,
    int8: bool = False,
    name: str | None = None,
    crops: Sequence[Crop] | None = None,
    tolerance_m: float = DEFAULT_TOLERANCE_M,
    int8_tolerance_m: float = DEFAULT_INT8_TOLERANCE_M,
    int8_calibration: Sequence[Crop] | None = None,
    int8_synthetic_eval: Sequence[Crop] | None = None,
    int8_variants: Sequence[Variant] = DEFAULT_VARIANTS,
    int8_seconds: float = 6.0,
) -> ExportResult:
    """Export an ``lsp-train`` checkpoint to ONNX, check parity with torch, optionally quantise.

    Args:
        checkpoint: the checkpoint (needs ``model_config``, ``model``; ``config_hash`` if present).
        out: fp32 model path; with ``int8`` the quantised one goes to ``<stem>.int8.onnx`` beside it.
        opset: ONNX opset of the legacy exporter.
        int8: also write the static int8 model (``quantize_int8``) and measure its change against fp32.
        name: model name in the metadata (default: the output file's stem).
        crops: crops of the parity check (default: ``parity_crops()``, random-masked crops).
        tolerance_m: the largest ONNX-vs-torch difference accepted, metres.
        int8_tolerance_m: the int8 gate, largest height change against fp32, metres.
        int8_calibration, int8_synthetic_eval, int8_variants, int8_seconds: see ``quantize_int8``.

    Returns:
        an ``ExportResult``; nothing is written at ``out`` when the parity check fails (``ParityError``)
        or no int8 variant passes its gate (``Int8GateError``).
    """
    out = Path(out)
    model, ckpt = load_checkpoint(checkpoint)
    metadata = build_metadata(model, ckpt, name=name or out.stem, opset=opset)
    spec: CropSpec = model.crop_spec
    crops = list(crops) if crops is not None else parity_crops()
    if not crops:
        raise ValueError("the parity check needs at least one crop")
    batch = prepare_batch(crops, spec)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="lsp-export-") as tmp:
        tmp_fp32 = Path(tmp) / "model.onnx"
        log.info(
            "exporting %s (%s, %d px) at opset %d", checkpoint, model.config.backbone, spec.input_size, opset
        )
        _export_graph(model, tmp_fp32, opset)
        _write_metadata(tmp_fp32, metadata, f"LSP {model.config.backbone}: crops -> dims in metres")
        diff = check_parity(tmp_fp32, model, batch, tolerance_m)
        log.info(
            "parity on %d crops: max |onnx - torch| = %.3g m (tolerance %.3g m)",
            len(crops),
            diff,
            tolerance_m,
        )
        result = ExportResult(out, metadata, len(crops), diff)
        if int8:
            tmp_int8 = Path(tmp) / "model.int8.onnx"
            result.int8_report = quantize_int8(
                tmp_fp32,
                tmp_int8,
                metadata,
                spec,
                model.config.dims,
                crops,
                calibration=int8_calibration,
                synthetic_eval=int8_synthetic_eval,
                variants=int8_variants,
                tolerance_m=int8_tolerance_m,
                seconds=int8_seconds,
            )
            result.int8_variant = result.int8_report.chosen
            fp32_pred = SizePrior(tmp_fp32, threads=1).predict_prepared(batch)
            int8_pred = SizePrior(tmp_int8, threads=1).predict_prepared(batch)
            err = np.abs(int8_pred - fp32_pred)
            result.int8_path = out.with_name(f"{out.stem}.int8.onnx")
            result.int8_max_abs_diff_m = float(err.max())
            result.int8_mean_abs_diff_m = {
                d: float(err[:, i].mean()) for i, d in enumerate(model.config.dims)
            }
            shutil.move(str(tmp_int8), result.int8_path)
        shutil.move(str(tmp_fp32), out)
    return result


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lsp-export",
        description="Export an LSP checkpoint to ONNX (metres out, metadata inside), checked against torch.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--checkpoint", required=True, type=Path, help="lsp-train checkpoint (.pt)")
    p.add_argument("--out", required=True, type=Path, help="output ONNX model (fp32)")
    p.add_argument("--int8", action="store_true", help="also write <out stem>.int8.onnx, static int8")
    p.add_argument(
        "--int8-tolerance-m",
        type=float,
        default=DEFAULT_INT8_TOLERANCE_M,
        help="int8 gate: max height change against fp32 (m) on the parity and synthetic crops",
    )
    p.add_argument(
        "--int8-seconds", type=float, default=6.0, help="timing of each int8 variant and fp32, seconds"
    )
    p.add_argument(
        "--int8-variants",
        nargs="+",
        choices=[v.name for v in DEFAULT_VARIANTS],
        default=None,
        metavar="NAME",
        help="quantise and time only these variants (default: all of "
        f"{', '.join(v.name for v in DEFAULT_VARIANTS)}); the fastest that passes the gate is kept",
    )
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET, help="ONNX opset (legacy exporter)")
    p.add_argument("--name", default=None, help="model name in the metadata (default: output file stem)")
    p.add_argument("--parity-kitti", type=Path, default=None, help="KITTI object root for parity crops")
    p.add_argument("--parity-frame", default="000008", help="KITTI frame id whose cars are parity crops")
    p.add_argument("--parity-random", type=int, default=8, help="random-masked crops in the parity check")
    p.add_argument("--tolerance-m", type=float, default=DEFAULT_TOLERANCE_M, help="max ONNX-torch diff (m)")
    p.add_argument("--report", type=Path, default=None, help="write the export result as JSON here")
    t = p.add_argument_group("Triton model repository")
    t.add_argument(
        "--triton-repo", type=Path, default=None, help="also write DIR/<name>/1/model.onnx and config.pbtxt"
    )
    t.add_argument("--triton-name", default=DEFAULT_MODEL_NAME, help="model name in the repository")
    t.add_argument("--triton-max-batch", type=int, default=DEFAULT_MAX_BATCH, help="max_batch_size")
    t.add_argument(
        "--triton-queue-delay-us",
        type=int,
        default=DEFAULT_QUEUE_DELAY_US,
        help="dynamic batching: longest wait for a preferred batch, microseconds",
    )
    t.add_argument(
        "--triton-instances",
        default="cpu,gpu",
        help="instance groups, comma-separated of cpu and gpu (a server without a GPU needs cpu)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    instances = [k.strip() for k in args.triton_instances.split(",") if k.strip()]
    if args.triton_repo is not None and (not instances or set(instances) - set(INSTANCE_KINDS)):
        parser.error(f"--triton-instances must list cpu and/or gpu, got {args.triton_instances!r}")
    configure_logging()
    crops = parity_crops(args.parity_kitti, args.parity_frame, args.parity_random)
    try:
        result = export_onnx(
            args.checkpoint,
            args.out,
            opset=args.opset,
            int8=args.int8,
            name=args.name,
            crops=crops,
            tolerance_m=args.tolerance_m,
            int8_tolerance_m=args.int8_tolerance_m,
            int8_seconds=args.int8_seconds,
            int8_variants=tuple(v for v in DEFAULT_VARIANTS if v.name in (args.int8_variants or [v.name])),
        )
    except (ParityError, Int8GateError) as exc:
        log.error("export refused: %s", exc)
        return 1
    print(f"wrote {result.onnx_path} (version {result.metadata['version']})")
    print(
        f"parity: max |onnx - torch| = {result.parity_max_abs_diff_m:.3g} m over {result.parity_crops} crops"
    )
    if result.int8_report is not None:
        print(format_report(result.int8_report))
    if result.int8_path is not None:
        per_dim = ", ".join(f"{d} {v * 100:.2f} cm" for d, v in result.int8_mean_abs_diff_m.items())
        print(
            f"wrote {result.int8_path}: int8 vs fp32 max |diff| = {result.int8_max_abs_diff_m:.4f} m; "
            f"mean |diff| {per_dim}"
        )
    if args.triton_repo is not None:
        try:
            model_dir = write_triton_repository(
                result.onnx_path,
                args.triton_repo,
                args.triton_name,
                max_batch=args.triton_max_batch,
                queue_delay_us=args.triton_queue_delay_us,
                instances=instances,
            )
        except ValueError as exc:
            log.error("Triton repository not written: %s", exc)
            return 2
        print(f"wrote Triton model repository {model_dir} (config.pbtxt, 1/model.onnx)")
    if args.report is not None:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(json.dumps(result.to_dict(), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
