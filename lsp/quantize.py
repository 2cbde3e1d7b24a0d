"""Static int8 quantisation of an exported LSP, its variants, accuracy gate and side-by-side speed.

``lsp-export --int8`` calls ``build_int8``: ONNX Runtime static quantisation (``quantize_static``) with
per-channel int8 weights and activations calibrated on real crops (``lsp-synth`` renders plus the KITTI
fixture's cars), in each of ``DEFAULT_VARIANTS`` (QDQ or QOperator format, which operators, signed or
unsigned activations, an ONNX Runtime graph optimisation saved into the file). Each variant is

- gated: its heights against the fp32 model's, on the export's parity crops and on a synthetic
  evaluation set of renders not used for calibration, must change by at most ``tolerance_m``;
- timed side by side with fp32 at the service's batch size (``SERVICE_MAX_BATCH``, the default
  ``max_batch`` of ``service.settings``), in interleaved rounds, as the median per-round ratio.

``qdq-conv-sensitive`` chooses what stays fp32 by measurement (``sensitive_convs``): each convolution
is quantised alone and scored by the height change it causes on the calibration crops, and the most
harmful ones stay fp32, as few as bring the calibration crops under ``SENSITIVE_MARGIN`` x the gate.
The gate's crop sets are never looked at in that choice.

The fastest variant that passes the gate becomes ``<stem>.int8.onnx``. The export graph of an LSP has
no MatMul: timm's ConvNeXt V2 exports its MLPs as 1x1 convolutions, so the convolutions carry the
network's arithmetic (the head is one Gemm), and quantising only MatMul/Gemm (the former dynamic path)
left the network in fp32.
"""

from __future__ import annotations

import logging
import statistics
import tempfile
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_static,
)

from lsp.preprocess import Crop, CropSpec, prepare_batch
from lsp.runtime import INPUT_NAME

log = logging.getLogger("lsp.quantize")

#: The service's default batch (``service.settings.Settings.max_batch``; a test keeps them equal).
# On CPU cores ConvNeXt runs fastest one crop at a time, one worker per core (2 cores: 1.2-1.3x the
# images/s of batches of 2, ``reports/lsp_speed.md``), and a small batch keeps a client's wait behind
# others' crops short (README, "Serving").
SERVICE_MAX_BATCH = 1
#: The int8 gate: largest height change against fp32 accepted, metres.
DEFAULT_INT8_TOLERANCE_M = 0.005
DEFAULT_CALIBRATION_SYNTHETIC = 32
DEFAULT_EVAL_SYNTHETIC = 24
OPTIMISATION_LEVELS = {
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
}


@dataclass(frozen=True)
class Variant:
    """One way to quantise: format, operators, activation type, and an optional saved ORT optimisation.

    ``saved_optimisation`` ("basic" or "extended") writes the graph ONNX Runtime makes of the QDQ model
    at that level (QDQ pairs fused into QLinearConv and friends) instead of the QDQ graph itself.
    """

    name: str
    quant_format: str = "QDQ"
    op_types: tuple[str, ...] = ("Conv", "MatMul")
    activation_type: str = "QUInt8"
    weight_type: str = "QInt8"
    reduce_range: bool = False  # 7-bit weights: no VPMADDUBSW saturation on AVX2 CPUs without VNNI
    saved_optimisation: str | None = None
    skip_depthwise: bool = False
    calibration: str = "MinMax"  # onnxruntime.quantization.CalibrationMethod name
    fp32_first_conv: bool = False  # the stem sees raw pixels: the usual first layer kept in float
    fp32_last_convs: int = 0  # the last convolutions (graph order) kept in float, next to the head
    # Keep in float the fewest convolutions, most harmful first, that bring the calibration crops'
    # height change under ``SENSITIVE_MARGIN`` x the gate (``sensitive_convs``); at most this many.
    fp32_most_sensitive: int = 0

    @property
    def needs_vnni(self) -> bool:
        """Whether its integer products overflow on x86 CPUs without VNNI: s8 weights at full range,
        whose u8 x s8 pairs ONNX Runtime multiplies with AVX2's saturating VPMADDUBSW there."""
        return self.weight_type == "QInt8" and not self.reduce_range

    def describe(self) -> str:
        weights = f"{'7-bit ' if self.reduce_range else ''}{self.weight_type[1:].lower()}"
        text = (
            f"static {self.quant_format}, per-channel {weights} weights, {self.activation_type[1:].lower()} "
        )
        text += f"activations, ops {'+'.join(self.op_types)}"
        if self.skip_depthwise:
            text += " (depthwise convs left fp32)"
        kept = (["first conv"] if self.fp32_first_conv else []) + (
            [f"last {self.fp32_last_convs} convs"] if self.fp32_last_convs else []
        )
        if self.fp32_most_sensitive:
            kept.append(f"up to {self.fp32_most_sensitive} most sensitive convs (by calibration crops)")
        if kept:
            text += f" ({' and '.join(kept)} left fp32)"
        if self.calibration != "MinMax":
            text += f", {self.calibration.lower()} calibration"
        if self.saved_optimisation:
            text += f", ORT {self.saved_optimisation} optimisation saved"
        return text


DEFAULT_VARIANTS: tuple[Variant, ...] = (
    Variant("qdq-conv"),
    Variant("qdq-conv-gemm", op_types=("Conv", "MatMul", "Gemm")),
    Variant("qoperator-conv", quant_format="QOperator"),
    Variant("qdq-conv-s8s8", activation_type="QInt8"),
    Variant("qdq-conv-saved-extended", saved_optimisation="extended"),
    Variant("qdq-pointwise", skip_depthwise=True),
    # For x86 CPUs without VNNI (AVX2 only), where u8 x s8 products saturate (ONNX Runtime's docs):
    Variant("qdq-conv-reduce-range", reduce_range=True),
    Variant("qdq-conv-u8u8", weight_type="QUInt8"),
    # The two that came closest to the gate on a ResNet-18 LSP (reports/lsp_int8_resnet18.md):
    Variant("qdq-conv-reduce-range-float-stem", reduce_range=True, fp32_first_conv=True),
    Variant("qdq-conv-reduce-range-percentile", reduce_range=True, calibration="Percentile"),
    # Measured rather than guessed: the convolutions whose int8 form moves the heights most stay fp32
    # (on the 96-px ResNet-18 of a 2026-12-24 ablation: 8 of 20, the stem, the downsampling and the
    # early convs; 1.5-2.6 mm on three crop sets where every other variant moved 6-19 mm; 2.5x fp32).
    Variant("qdq-conv-sensitive", fp32_most_sensitive=10),
)
#: ``sensitive_convs`` stops at this fraction of the gate's tolerance on the calibration crops, so
#: that the gate's own (unseen) crop sets have room.
SENSITIVE_MARGIN = 0.6


def float_convs(model: onnx.ModelProto, variant: Variant) -> list[str]:
    """Names of the convolutions ``variant`` leaves in fp32 (depthwise, first, last ones)."""
    convs = [node.name for node in model.graph.node if node.op_type == "Conv"]
    keep = set(depthwise_convs(model)) if variant.skip_depthwise else set()
    if variant.fp32_first_conv and convs:
        keep.add(convs[0])
    if variant.fp32_last_convs:
        keep.update(convs[-variant.fp32_last_convs :])
    return [name for name in convs if name in keep]


def depthwise_convs(model: onnx.ModelProto) -> list[str]:
    """Names of the grouped (depthwise) convolutions of a model."""
    names = []
    for node in model.graph.node:
        if node.op_type == "Conv":
            group = next((a.i for a in node.attribute if a.name == "group"), 1)
            if group > 1:
                names.append(node.name)
    return names


@dataclass
class VariantResult:
    """What one variant measured: gate (height change per crop set), coverage and speed vs fp32."""

    name: str
    description: str
    max_height_change_m: dict[str, float] = field(default_factory=dict)
    max_abs_diff_m: float | None = None
    quantized_convs: int = 0
    total_convs: int = 0
    sensitive_fp32: list[str] = field(default_factory=list)  # convs sensitive_convs left in fp32
    ratio_vs_fp32: float | None = None
    ratios_per_round: list[float] = field(default_factory=list)
    images_per_s: float | None = None
    passed_gate: bool = False
    error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Int8Report:
    """All variants' results, the fp32 speed and the chosen variant (None: none passed the gate)."""

    batch_size: int
    tolerance_m: float
    fp32_images_per_s: float
    variants: list[VariantResult]
    chosen: str | None
    crop_sets: dict[str, int]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["variants"] = [v.to_dict() for v in self.variants]
        return d

    def result(self, name: str) -> VariantResult:
        return next(v for v in self.variants if v.name == name)


def synthetic_crops(n: int, seed: int, size_px: int = 300) -> list[Crop]:
    """``n`` car crops rendered as ``lsp-synth`` renders them (image and mask, before letterboxing)."""
    from synth.catalogue import get_model
    from synth.lsp_synth import plan_adverts
    from synth.render import render_car_crop

    crops: list[Crop] = []
    for advert in plan_adverts(n, seed=seed):
        for im in advert.images:
            image, mask, _ = render_car_crop(get_model(im.model_id), im.colour, im.view, size_px=size_px)
            if mask.any():
                crops.append((image, mask))
    return crops[:n]


def inline_shared_initializers(model: onnx.ModelProto) -> onnx.ModelProto:
    """Replace ``Identity`` nodes of initializers by copies of them (in place; returns ``model``).

    The exporter shares equal constants (e.g. the zero biases of a freshly initialised network)
    through Identity nodes; the quantiser needs every Conv bias to be an initializer.
    """
    inits = {t.name: t for t in model.graph.initializer}
    keep = []
    for node in model.graph.node:
        if node.op_type == "Identity" and node.input[0] in inits:
            copy = onnx.TensorProto()
            copy.CopyFrom(inits[node.input[0]])
            copy.name = node.output[0]
            model.graph.initializer.append(copy)
        else:
            keep.append(node)
    del model.graph.node[:]
    model.graph.node.extend(keep)
    return model


class _BatchReader(CalibrationDataReader):
    """A ``CalibrationDataReader``: the calibration batch in equal chunks of at most ``chunk`` crops.

    Equal, because ONNX Runtime's histogram calibrators (Percentile, Entropy) stack the activations
    of every chunk into one array and fail on a shorter last chunk; min-max does not care.
    """

    def __init__(self, batch: np.ndarray, chunk: int = 8) -> None:
        chunk = max(d for d in range(1, max(1, min(chunk, len(batch))) + 1) if len(batch) % d == 0)
        self._items: Iterator[dict[str, np.ndarray]] = iter(
            [{INPUT_NAME: batch[i : i + chunk]} for i in range(0, len(batch), chunk)]
        )

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._items, None)


def quantize_variant(
    fp32_path: Path,
    out_path: Path,
    variant: Variant,
    calibration: np.ndarray,
    also_float: Sequence[str] = (),
    only: Sequence[str] | None = None,
) -> None:
    """Write ``variant`` of ``fp32_path`` at ``out_path``, activations calibrated on the batch.

    ``also_float``: more convolutions (node names) to leave in fp32; ``only``: quantise just these
    convolutions (every other one stays fp32), as ``sensitive_convs`` measures them one at a time.
    """
    reader = _BatchReader(calibration)
    with tempfile.TemporaryDirectory(prefix="lsp-quant-") as tmp:
        source = Path(tmp) / "inlined.onnx"
        model = inline_shared_initializers(onnx.load(str(fp32_path)))
        onnx.save(model, str(source))
        exclude = [*float_convs(model, variant), *also_float]
        if only is not None:
            exclude = [n.name for n in model.graph.node if n.op_type == "Conv" and n.name not in set(only)]
        target = Path(tmp) / "qdq.onnx" if variant.saved_optimisation else out_path
        quiet = logging.getLogger()
        level = quiet.level
        quiet.setLevel(logging.ERROR)  # the quantiser warns on the root logger about pre-processing
        try:
            quantize_static(
                str(source),
                str(target),
                reader,
                quant_format=getattr(QuantFormat, variant.quant_format),
                op_types_to_quantize=list(variant.op_types),
                nodes_to_exclude=exclude,
                per_channel=True,
                calibrate_method=getattr(CalibrationMethod, variant.calibration),
                activation_type=getattr(QuantType, variant.activation_type),
                weight_type=getattr(QuantType, variant.weight_type),
                reduce_range=variant.reduce_range,
            )
        finally:
            quiet.setLevel(level)
        if variant.saved_optimisation:
            options = ort.SessionOptions()
            options.graph_optimization_level = OPTIMISATION_LEVELS[variant.saved_optimisation]
            options.optimized_model_filepath = str(out_path)
            ort.InferenceSession(str(target), options, providers=["CPUExecutionProvider"])


def sensitive_convs(
    fp32_path: Path,
    variant: Variant,
    calibration: np.ndarray,
    col: int | None,
    tolerance_m: float,
    workdir: Path,
    threads: int | None = None,
) -> list[str]:
    """The convolutions ``variant`` keeps in fp32: fewest first, most harmful first.

    None when the whole model in int8 already changes the calibration crops' heights by at most
    ``SENSITIVE_MARGIN`` x ``tolerance_m``. Otherwise each convolution is quantised alone (the rest
    fp32) and scored by the largest height change it causes on the calibration crops, and the top 1,
    2, ... ``variant.fp32_most_sensitive`` are left in fp32 until the fully built model is within that
    margin (or the most allowed are kept). Only calibration crops are looked at: the gate's sets stay
    unseen.
    """
    reference = predict(session(fp32_path, threads), calibration)

    def change(path: Path) -> float:
        err = np.abs(predict(session(path, threads), calibration) - reference)
        return float((err[:, col] if col is not None else err).max())

    probe = workdir / f"{variant.name}.probe.onnx"
    try:
        quantize_variant(fp32_path, probe, variant, calibration)
        worst = change(probe)
        log.info("int8 %s: every conv int8: %.2f mm on calibration", variant.name, worst * 1e3)
        if worst <= SENSITIVE_MARGIN * tolerance_m:  # nothing to keep: no need to score the convs
            return []
        model = onnx.load(str(fp32_path))
        already = set(float_convs(model, variant))
        candidates = [n.name for n in model.graph.node if n.op_type == "Conv" and n.name not in already]
        score: dict[str, float] = {}
        for name in candidates:
            quantize_variant(fp32_path, probe, variant, calibration, only=[name])
            score[name] = change(probe)
        ranked = sorted(candidates, key=lambda n: -score[n])
        keep: list[str] = []
        for k in range(1, variant.fp32_most_sensitive + 1):
            keep = ranked[:k]
            quantize_variant(fp32_path, probe, variant, calibration, also_float=keep)
            worst = change(probe)
            log.info(
                "int8 %s: %d most sensitive conv(s) fp32: %.2f mm on calibration",
                variant.name,
                k,
                worst * 1e3,
            )
            if worst <= SENSITIVE_MARGIN * tolerance_m:
                break
        return keep
    finally:
        probe.unlink(missing_ok=True)


def conv_coverage(path: str | Path) -> tuple[int, int]:
    """(quantised convolutions, all convolutions) of a model.

    A convolution is quantised when it is a ``QLinearConv`` (or ORT's fused int8 conv) or a ``Conv``
    whose input and weight both come from ``DequantizeLinear`` (QDQ).
    """
    graph = onnx.load(str(path)).graph
    producer = {out: node.op_type for node in graph.node for out in node.output}
    quantised = total = 0
    for node in graph.node:
        if node.op_type in ("QLinearConv", "ConvInteger", "FusedConvInteger"):
            quantised += 1
            total += 1
        elif node.op_type in ("Conv", "FusedConv", "NhwcConv"):
            total += 1
            if all(producer.get(name) == "DequantizeLinear" for name in node.input[:2]):
                quantised += 1
    return quantised, total


def session(path: str | Path, threads: int | None = None) -> ort.InferenceSession:
    """A CPU session as ``lsp.runtime.SizePrior`` makes it (all graph optimisations, sequential)."""
    options = ort.SessionOptions()
    if threads is not None:
        options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def predict(sess: ort.InferenceSession, batch: np.ndarray, chunk: int = SERVICE_MAX_BATCH) -> np.ndarray:
    """The model's outputs on a prepared batch, run in chunks of at most ``chunk`` crops."""
    return np.concatenate(
        [sess.run(None, {INPUT_NAME: batch[i : i + chunk]})[0] for i in range(0, len(batch), chunk)]
    )


def time_side_by_side(
    sessions: Mapping[str, ort.InferenceSession], batch: np.ndarray, seconds: float, rounds: int = 3
) -> dict[str, list[float]]:
    """images/s of each session on ``batch``, per round; in each round every session runs in turn
    (one warm-up run, then at least two timed runs and ``seconds / rounds`` seconds), so a change of
    background load hits all of them alike."""
    out: dict[str, list[float]] = {name: [] for name in sessions}
    feed = {INPUT_NAME: batch}
    for sess in sessions.values():
        sess.run(None, feed)
    for _ in range(rounds):
        for name, sess in sessions.items():
            sess.run(None, feed)
            iters, t0 = 0, time.perf_counter()
            while iters < 2 or time.perf_counter() - t0 < seconds / rounds:
                sess.run(None, feed)
                iters += 1
            out[name].append(iters * len(batch) / (time.perf_counter() - t0))
    return out


def height_column(dims: Sequence[str]) -> int | None:
    """Index of the height output, or None for a model without one (the gate then uses all columns)."""
    return list(dims).index("height") if "height" in dims else None


def build_int8(
    fp32_path: Path,
    workdir: Path,
    spec: CropSpec,
    dims: Sequence[str],
    calibration: Sequence[Crop],
    eval_sets: Mapping[str, Sequence[Crop]],
    *,
    variants: Sequence[Variant] = DEFAULT_VARIANTS,
    tolerance_m: float = DEFAULT_INT8_TOLERANCE_M,
    batch_size: int = SERVICE_MAX_BATCH,
    seconds: float = 6.0,
    rounds: int = 3,
    threads: int | None = None,
) -> tuple[Int8Report, dict[str, Path]]:
    """Quantise every variant under ``workdir``, gate and time them; choose the fastest that passes.

    Args:
        fp32_path: the exported fp32 model.
        workdir: where the variants are written (``<name>.onnx``).
        spec: the model's crop preparation.
        dims: the model's output columns (the gate reads ``height``).
        calibration: crops of the activation calibration.
        eval_sets: named crop sets of the gate (e.g. ``parity``, ``synthetic``), each non-empty.
        variants: what to try.
        tolerance_m: the gate: largest height change against fp32, metres, on every set.
        batch_size: batch of the speed measurement (the service's ``max_batch``).
        seconds: timing per model, over all rounds.
        rounds: interleaved timing rounds (the ratio is the median of the per-round ratios).
        threads: ONNX Runtime intra-op threads (None: one per core, as the service).

    Returns:
        the report and the path of each variant that was written.
    """
    calib = prepare_batch(list(calibration), spec)
    prepared = {name: prepare_batch(list(crops), spec) for name, crops in eval_sets.items()}
    col = height_column(dims)
    fp32 = session(fp32_path, threads)
    reference = {name: predict(fp32, batch) for name, batch in prepared.items()}
    results: list[VariantResult] = []
    paths: dict[str, Path] = {}
    sessions: dict[str, ort.InferenceSession] = {"fp32": fp32}
    for variant in variants:
        res = VariantResult(variant.name, variant.describe())
        results.append(res)
        path = workdir / f"{variant.name}.onnx"
        try:
            t0 = time.perf_counter()
            also_float = (
                sensitive_convs(fp32_path, variant, calib, col, tolerance_m, workdir, threads)
                if variant.fp32_most_sensitive
                else []
            )
            res.sensitive_fp32 = list(also_float)
            quantize_variant(fp32_path, path, variant, calib, also_float=also_float)
            sess = session(path, threads)
            res.quantized_convs, res.total_convs = conv_coverage(path)
            worst = 0.0
            for name, batch in prepared.items():
                err = np.abs(predict(sess, batch) - reference[name])
                res.max_height_change_m[name] = float((err[:, col] if col is not None else err).max())
                worst = max(worst, float(err.max()))
            res.max_abs_diff_m = worst
            res.passed_gate = all(
                np.isfinite(v) and v <= tolerance_m for v in res.max_height_change_m.values()
            )
            paths[variant.name] = path
            sessions[variant.name] = sess
            log.info(
                "int8 %s: quantised in %.1f s, %d/%d convs, max height change %s",
                variant.name,
                time.perf_counter() - t0,
                res.quantized_convs,
                res.total_convs,
                ", ".join(f"{k} {v * 1000:.2f} mm" for k, v in res.max_height_change_m.items()),
            )
        except Exception as exc:  # a variant the quantiser or ORT cannot make is reported, not fatal
            res.error = f"{type(exc).__name__}: {exc}"[:300]
            log.warning("int8 %s failed: %s", variant.name, res.error)
    pool = np.concatenate([calib, *prepared.values()])
    speed_batch = pool[np.arange(batch_size) % len(pool)]
    speeds = time_side_by_side(sessions, speed_batch, seconds, rounds)
    fp32_speed = statistics.median(speeds["fp32"])
    for res in results:
        if res.name in speeds:
            res.ratios_per_round = [
                round(q / f, 4) for q, f in zip(speeds[res.name], speeds["fp32"], strict=True)
            ]
            res.ratio_vs_fp32 = statistics.median(res.ratios_per_round)
            res.images_per_s = statistics.median(speeds[res.name])
    passing = [r for r in results if r.passed_gate and r.ratio_vs_fp32 is not None]
    chosen = max(passing, key=lambda r: r.ratio_vs_fp32 or 0.0).name if passing else None
    report = Int8Report(
        batch_size=batch_size,
        tolerance_m=tolerance_m,
        fp32_images_per_s=fp32_speed,
        variants=results,
        chosen=chosen,
        crop_sets={"calibration": len(calib), **{k: len(v) for k, v in prepared.items()}},
    )
    return report, paths


def format_report(report: Int8Report) -> str:
    """The variants as a plain-text table (what ``lsp-export --int8`` prints)."""
    sets = list(next((v.max_height_change_m for v in report.variants if v.max_height_change_m), {}))
    head = f"{'variant':<26} {'convs':>7} " + " ".join(f"{'dh ' + s + ' mm':>14}" for s in sets)
    head += f" {'x fp32':>7} {'gate':>5}"
    lines = [
        f"int8 variants at batch {report.batch_size} (fp32 {report.fp32_images_per_s:.1f} img/s; gate: "
        f"height change <= {report.tolerance_m * 1000:.1f} mm on {', '.join(sets)})",
        head,
    ]
    for v in report.variants:
        if v.error:
            lines.append(f"{v.name:<26} failed: {v.error}")
            continue
        changes = " ".join(f"{v.max_height_change_m[s] * 1000:>14.2f}" for s in sets)
        ratio = f"{v.ratio_vs_fp32:.2f}" if v.ratio_vs_fp32 is not None else "-"
        lines.append(
            f"{v.name:<26} {v.quantized_convs:>3}/{v.total_convs:<3} {changes} {ratio:>7} "
            f"{'pass' if v.passed_gate else 'FAIL':>5}"
        )
    lines.append(f"chosen: {report.chosen or 'none (no variant passed the gate)'}")
    return "\n".join(lines)
