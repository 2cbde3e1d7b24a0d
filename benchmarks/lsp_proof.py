"""The LSP proof: does the learned size prior read a car's size from its appearance?

    python -m benchmarks.lsp_proof --out DIR                 # the full proof (2 CPU cores: ~1 h)
    python -m benchmarks.lsp_proof --out DIR --device cuda --preset gpu
    python -m benchmarks.lsp_proof --out DIR --quick         # toy sizes, under 2 minutes (plumbing)

Steps, each through the project's real CLIs as a subprocess and reused when its output is already
in ``DIR`` (an interrupted proof continues; delete a stage's folder to redo it):

1. ``lsp-synth --catalogue-part train`` renders the DVM-CAR-layout training set: each advert one
   model of the catalogue's train part in one paint colour of its palette, photographed from 2-6
   viewpoints (azimuth anywhere, elevation 0-30 degrees, 1.1-3 car lengths away), each under its
   own daylight (``lsp-synth``'s default ``--lighting varied``), on white as in DVM-CAR; more
   variation of light and colour comes from ``lsp-train``'s augmentations. The cpu preset's
   ``--road-views 0.5`` takes half of each advert's later photos as a driving car's camera sees
   cars instead (from behind or in front, 4-40 m away): an LSP trained on advert views alone read
   the street scenes' city cars some 30 % too long and their sports cars 12 % too tall, on the
   models it trained on as on unseen ones (``benchmarks.lsp_views`` compares the two).
2. ``lsp-train`` trains the LSP with the paper's augmentations (colour jitter, blur, beam
   occlusion, instance occlusion, truncation: all on, ``lsp-train``'s defaults) and the paper's
   loss and optimiser (L1 on standardised targets, AdamW, weight decay 0.05) at the preset's
   backbone and learning-rate schedule.
3. ``lsp-export --int8`` writes ``DIR/lsp.onnx`` and ``DIR/lsp.int8.onnx`` (static int8; its
   activations are calibrated on ``lsp-synth`` renders of train-part models only; no
   ``--parity-kitti``, so no real evaluation frame touches the model).
4. ``fumet-synth --kitti-object N --catalogue-part test`` renders the held-out synthetic
   KITTI-format evaluation set: street scenes whose cars are the catalogue's test models, which
   the training set never shows (unseen models), with exact labels and instance masks. Both sets
   come from the same catalogue edition (``--catalogue-edition``, default the latest: 339 train and
   123 test models; 1 replays the proofs made on the first 154).
5. The LSP table (``lsp.bench_table``'s functions) on that set and on the 30 real KITTI frames of
   ``tests/data/kitti_object_dev`` and ``tests/data/kitti_object`` (58 + 6 cars, 2D box masks),
   each with the fixed prior and the best-constant oracle rows beside the LSP (fp32 and int8).
6. Per body type (synthetic set): the LSP's errors beside a body-type oracle (the train part's
   mean size of each car's true body type); and per body type and view (end-on, oblique, side-on,
   from each label's observation angle), the LSP's median signed length and height errors.
7. The camera-height oracle of the FUMET benchmark (``benchmarks.fumet_synthetic``'s
   ``load_training_frames`` and ``oracle_geometry``) on a small driving world this proof renders
   with ``fumet-synth``: H* from the exact depth and the LSP's car heights, per rig.

Presets (``PRESETS``):

- ``cpu`` (default): ResNet-18 from random weights at 128 px, 5000 photos, batch 32, lr 1e-3 ->
  1e-4 after one warm-up epoch (the paper's augmentations on), for as many epochs as the proof's
  60-minute budget allows (at most 60): ``lsp-train --time-budget-min`` gets what is left after
  rendering, less ``RESERVE_AFTER_TRAINING_MIN`` for the later stages, and picks the epochs from its
  first epoch's time; the report and the run's ``config.json`` record the choice (a replay with
  ``--epochs N`` trains the same run). More epochs kept helping (15 epochs: height AbsRel (All) 0.075,
  30: 0.065), so a fixed count either wastes a fast machine's budget or overruns a slow one's: 15
  epochs took 43 minutes on the 2-core AVX2 EPYC of 2026-12-17, 30 took the same on the AVX-512 one
  of 2026-12-24. The paper's ConvNeXt V2 atto and its 5e-4 -> 4e-4 schedule are made for ImageNet
  weights; from random weights 15 epochs reached only height AbsRel 0.078 against the best
  constant's 0.080 (``reports/lsp_from_scratch.md`` measures why; the backbone and schedule were
  chosen there, on validation photos of the training models). ``--epochs N`` trains exactly N.
  On a CPU with bf16 matrix instructions (AMX or AVX-512 BF16) it trains with bf16 autocast
  (``amp="native-bf16"``): 1.78x the fp32 step for this ResNet-18 on the AVX-512 EPYC
  (``benchmarks.train_speed``, 2026-12-24), so more epochs fit the budget; elsewhere fp32.
- ``gpu``: the paper's recipe (300 px, 15 epochs, batch 32, 5 warm-up epochs) on 20000 photos;
  a first sizing, never run (no GPU was lent to the session that wrote it).
- ``quick`` (``--quick``): toy sizes that check the plumbing in well under 2 minutes; its figures
  mean nothing.

Writes ``DIR/lsp_proof.json``, ``DIR/lsp_proof.md`` and ``DIR/lsp_height_scatter.png``;
``--report reports/lsp_proof`` also copies them to ``reports/``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import machine_description, md_table, run_cli, write_report
from benchmarks.pipeline import WorldSpec, make_world, true_camera_heights
from lsp.bench_table import (
    DatasetTable,
    FixedPrior,
    SizeModel,
    evaluate_dataset,
    to_markdown,
)
from lsp.cli import HelpFormatter, configure_logging
from lsp.data import kitti_object
from lsp.data.kitti_object import CarSample
from lsp.utils.state import RUN_MARKERS
from synth.catalogue import EDITIONS, LATEST_EDITION

log = logging.getLogger("benchmarks.lsp_proof")

REPO = Path(__file__).resolve().parents[1]
#: The real KITTI frames of the repository (evaluation only), with their Car counts.
REAL_SETS: tuple[tuple[str, int], ...] = (
    ("tests/data/kitti_object_dev", 58),
    ("tests/data/kitti_object", 6),
)

# Targets (issue "The LSP reads car size from appearance"), on unseen synthetic models.
HEIGHT_OVER_FIXED_MAX = 0.5
WIDTH_LENGTH_ABS_REL_MAX = 0.05
HARD_OVER_EASY_MAX = 1.3
MEDIAN_SIGNED_HEIGHT_MAX = 0.01
H_STAR_MAX = 0.02
MIN_CARS_PER_LEVEL = 100


@dataclass
class LspTrainSpec:
    """What ``lsp-synth`` renders and how ``lsp-train`` trains on it."""

    images: int = 5000
    image_size: int = 128
    epochs: int = 5
    batch_size: int = 32
    backbone: str = "convnextv2_atto"
    lr: float = 5e-4
    lr_end: float = 4e-4
    warmup_epochs: float = 1.0
    train_workers: int = 0
    seed: int = 0
    # lsp-train --amp; "native-bf16": bf16 autocast on a CPU with bf16 matrix instructions (AMX or
    # AVX-512 BF16), where it measured 1.8x fp32 for this ResNet-18 (elsewhere it is emulated, ~0.1x)
    amp: str = "auto"
    # lsp-synth --road-views: the share of photos seen as a driving car's camera sees cars
    road_views: float = 0.0
    # lsp-train --lowres: down- then up-sampling, so the LSP also sees small, blurred cars
    lowres: bool = False
    # lsp-train --truncation-area / --occlusion-area: shares of the car's visible area the truncation
    # and instance-occlusion augmentations take away (lsp-train's defaults stop at KITTI's Hard)
    truncation_area: tuple[float, float] = (0.1, 0.5)
    occlusion_area: tuple[float, float] = (0.1, 0.6)


@dataclass
class ProofSpec:
    """One proof configuration."""

    lsp: LspTrainSpec = field(default_factory=LspTrainSpec)
    # synth.catalogue edition of the training photos and of the held-out evaluation cars (1: the 154
    # models of the proofs before 2026-12-25; 2: 462, three times the models per body type)
    catalogue_edition: int = LATEST_EDITION
    eval_frames: int = 120
    eval_width: int = 1242
    eval_height: int = 375
    eval_seed: int = 5000
    oracle_world: WorldSpec = field(
        default_factory=lambda: WorldSpec(
            sequences=3, frames=100, width=320, height=96, camera_heights_m=(1.40, 1.65, 1.90), seed=7
        )
    )
    int8_seconds: float = 3.0
    # The resolution sweep: every held-out model rendered alone from this many road views at each of
    # these crop sizes (longest side, px); () skips it.
    sweep_sizes_px: tuple[int, ...] = (24, 40, 64, 128)
    sweep_views_per_model: int = 4
    int8_variants: tuple[str, ...] | None = None  # lsp-export --int8-variants (None: all)
    min_cars_per_level: int = MIN_CARS_PER_LEVEL
    # Minutes the whole proof may take (issue 10: 60 on 2 CPU cores). When set, ``lsp.epochs`` is a
    # cap: lsp-train gets ``--time-budget-min`` = what is left after rendering the training set, less
    # ``RESERVE_AFTER_TRAINING_MIN`` for the stages after it. None: exactly ``lsp.epochs``.
    budget_min: float | None = None


#: Minutes kept for the stages after training (export, evaluation set, tables, oracle): 3.3 on the
#: slower 2-core AVX2 machine of 2026-12-17, 2.2 on the AVX-512 one of 2026-12-24, before the export
#: tried ``qdq-conv-sensitive`` (1-3 min more); the rest is margin for epochs longer than the first.
RESERVE_AFTER_TRAINING_MIN = 8.0


PRESETS: dict[str, ProofSpec] = {
    "cpu": ProofSpec(
        lsp=LspTrainSpec(
            image_size=128,
            epochs=60,
            backbone="resnet18",
            lr=1e-3,
            lr_end=1e-4,
            amp="native-bf16",
            road_views=0.5,
        ),
        budget_min=60.0,
    ),
    "gpu": ProofSpec(
        lsp=LspTrainSpec(
            images=20000, image_size=300, epochs=15, batch_size=32, warmup_epochs=5.0, train_workers=8
        ),
        eval_frames=240,
    ),
    "quick": ProofSpec(
        lsp=LspTrainSpec(
            images=32, image_size=32, epochs=1, batch_size=8, warmup_epochs=1.0, road_views=0.5, lowres=True
        ),
        eval_frames=2,
        eval_width=621,
        eval_height=188,
        oracle_world=WorldSpec(
            sequences=3, frames=12, width=128, height=64, camera_heights_m=(1.40, 1.65, 1.90), seed=7
        ),
        int8_seconds=0.3,
        sweep_sizes_px=(24, 64),
        sweep_views_per_model=1,
        # two, to keep the plumbing's run short: one that passes the gate on AVX2 and one that may not
        int8_variants=("qdq-conv", "qdq-conv-reduce-range-percentile"),
        min_cars_per_level=1,
    ),
}


# --- stages --------------------------------------------------------------------------------------


def _areas_text(lsp: dict[str, Any]) -> str:
    """The truncation / occlusion ranges when they differ from lsp-train's defaults (Hard's limits)."""
    base = LspTrainSpec()
    parts = [
        f"`--{name.replace('_', '-')} {lo:g} {hi:g}`"
        for name in ("truncation_area", "occlusion_area")
        for lo, hi in [tuple(lsp.get(name, getattr(base, name)))]
        if (lo, hi) != tuple(getattr(base, name))
    ]
    return f" ({', '.join(parts)})" if parts else ""


def _edition(spec: dict[str, Any]) -> int:
    """The catalogue edition of a report's spec (reports written before editions existed used 1)."""
    return int(spec.get("catalogue_edition", 1))


def _road_views_text(share: float) -> str:
    return f" --road-views {share:g}" if share else ""


def render_training_set(
    out: Path, spec: LspTrainSpec, workers: int, logs: Path, edition: int = LATEST_EDITION
) -> Path:
    """``lsp-synth`` on the train part of catalogue ``edition`` unless ``out`` already holds a finished
    set."""
    if (out / "lsp_synth_config.json").is_file():
        log.info("reusing training set %s", out)
        return out
    argv = ["lsp-synth", "--out", str(out), "--images", str(spec.images), "--seed", str(spec.seed)]
    argv += ["--catalogue-part", "train", "--catalogue-edition", str(edition)]
    argv += ["--road-views", str(spec.road_views), "--workers", str(workers)]
    run_cli(argv, logs / "lsp-synth.log")
    return out


def _epochs_done(run: Path) -> int:
    metrics = run / "metrics.jsonl"
    return len([ln for ln in metrics.read_text().splitlines() if ln.strip()]) if metrics.is_file() else 0


def _planned_epochs(run: Path, spec: LspTrainSpec) -> int:
    """The epochs the run trains: its config.json's (a time budget's choice) once it has one."""
    config = run / "config.json"
    return int(json.loads(config.read_text())["epochs"]) if config.is_file() else spec.epochs


def resolve_amp(spec: LspTrainSpec, device: str) -> str:
    """The ``lsp-train --amp`` value of ``spec`` on ``device`` (``native-bf16`` resolved here)."""
    if spec.amp != "native-bf16":
        return spec.amp
    from fumet.train import cpu_has_native_bf16

    return "bf16" if device == "cpu" and cpu_has_native_bf16() else "auto"


def train_lsp(
    dvm: Path, run: Path, spec: LspTrainSpec, device: str, logs: Path, time_budget_min: float | None = None
) -> Path:
    """``lsp-train`` with the paper's augmentations; a finished run is reused, a partial one resumed.

    ``time_budget_min``: ``lsp-train --time-budget-min`` (``spec.epochs`` is then the cap); a resumed
    run keeps the epochs its first epoch chose.
    """
    ckpt = run / "last.pt"
    if ckpt.is_file() and _epochs_done(run) >= _planned_epochs(run, spec):
        log.info("reusing finished LSP run %s", run)
        return ckpt
    argv = ["lsp-train", "--data-root", str(dvm), "--out", str(run), "--backbone", spec.backbone]
    argv += ["--image-size", str(spec.image_size), "--epochs", str(spec.epochs)]
    if time_budget_min is not None:
        argv += ["--time-budget-min", f"{max(time_budget_min, 0.01):.2f}"]
    argv += ["--batch-size", str(spec.batch_size), "--lr", str(spec.lr), "--lr-end", str(spec.lr_end)]
    argv += ["--warmup-epochs", str(spec.warmup_epochs), "--workers", str(spec.train_workers)]
    argv += ["--seed", str(spec.seed), "--device", device, "--amp", resolve_amp(spec, device)]
    argv += ["--no-progress", "--no-tensorboard"]
    if spec.lowres:
        argv.append("--lowres")
    argv += ["--truncation-area", *(f"{v:g}" for v in spec.truncation_area)]
    argv += ["--occlusion-area", *(f"{v:g}" for v in spec.occlusion_area)]
    if ckpt.is_file():
        argv += ["--resume", "auto"]
    elif any((run / m).exists() for m in RUN_MARKERS):
        argv.append("--overwrite")
    run_cli(argv, logs / "lsp-train.log")
    return ckpt


def export_lsp(
    ckpt: Path, out: Path, int8_seconds: float, logs: Path, int8_variants: tuple[str, ...] | None = None
) -> dict[str, Any]:
    """``lsp-export --int8`` to ``out/lsp.onnx`` and ``out/lsp.int8.onnx``; returns its JSON report.

    When the int8 gate refuses every variant the fp32 model is exported alone and the refusal is
    recorded (``int8_refused``); the proof goes on with the fp32 LSP.
    """
    onnx, int8, report = out / "lsp.onnx", out / "lsp.int8.onnx", out / "lsp_export.json"
    if onnx.is_file() and report.is_file():
        log.info("reusing exported %s", onnx)
        data = json.loads(report.read_text())
    else:
        data = _export(ckpt, onnx, report, int8_seconds, logs, int8_variants)
    # Set on reuse too: the int8 row and the report's export line read it.
    data["int8_onnx"] = str(int8) if int8.is_file() else None
    return data


def _export(
    ckpt: Path,
    onnx: Path,
    report: Path,
    int8_seconds: float,
    logs: Path,
    int8_variants: tuple[str, ...] | None,
) -> dict[str, Any]:
    argv = ["lsp-export", "--checkpoint", str(ckpt), "--out", str(onnx), "--name", "lsp"]
    argv += ["--report", str(report)]
    try:
        only = ["--int8-variants", *int8_variants] if int8_variants else []
        run_cli([*argv, "--int8", "--int8-seconds", str(int8_seconds), *only], logs / "lsp-export.log")
        return json.loads(report.read_text())
    except RuntimeError as exc:
        reason, variants = int8_refusal(logs / "lsp-export.log", exc)
        log.warning("int8 export refused; exporting fp32 only: %s", reason)
        run_cli(argv, logs / "lsp-export-fp32.log")
        data = {**json.loads(report.read_text()), "int8_refused": reason, "int8_variants": variants}
        report.write_text(json.dumps(data, indent=2) + "\n")
        return data


def int8_refusal(export_log: Path, exc: Exception) -> tuple[str, str | None]:
    """Why ``lsp-export --int8`` refused (its "export refused:" line) and the variants table it
    printed last (``lsp.quantize.format_report``), read from its log; the exception's first line
    when the log does not say."""
    lines = export_log.read_text(errors="replace").splitlines() if export_log.is_file() else []
    reason = next(
        (ln.split("export refused:", 1)[1].strip() for ln in reversed(lines) if "export refused:" in ln), None
    )
    starts = [i for i, ln in enumerate(lines) if ln.startswith("int8 variants at batch")]
    table = None
    if starts:
        block = lines[starts[-1] :]
        end = next((i for i, ln in enumerate(block) if ln.startswith("chosen:")), len(block) - 1)
        table = "\n".join(block[: end + 1])
    return reason or str(exc).splitlines()[0], table


def render_eval_set(out: Path, spec: ProofSpec, workers: int, logs: Path, part: str = "test") -> Path:
    """``fumet-synth --kitti-object N --catalogue-part PART`` (no driving sequences); returns its root."""
    if not (out / "fumet_synth_config.json").is_file():
        argv = ["fumet-synth", "--out", str(out), "--sequences", "0", "--frames", "1"]
        argv += ["--kitti-object", str(spec.eval_frames), "--catalogue-part", part]
        argv += ["--catalogue-edition", str(spec.catalogue_edition)]
        argv += ["--kitti-width", str(spec.eval_width), "--kitti-height", str(spec.eval_height)]
        argv += ["--seed", str(spec.eval_seed), "--workers", str(workers)]
        run_cli(argv, logs / f"fumet-synth-eval-{part}.log")
    else:
        log.info("reusing evaluation set %s", out)
    return out / "kitti_object"


# --- tables --------------------------------------------------------------------------------------


def lsp_table(
    dataset: str, root: str, samples: list[CarSample], models: dict[str, SizeModel]
) -> tuple[DatasetTable, dict[str, np.ndarray]]:
    """One LSP-table block (``lsp.bench_table``: fixed prior, oracle, then each model); also returns
    each model's predictions (N, len(dims)) metres, for the signed errors and the plot."""
    preds: dict[str, np.ndarray] = {}
    table = evaluate_dataset(
        dataset, root, samples, list(models.values()), labels=list(models), predictions=preds
    )
    return table, preds


def real_samples(repo: Path = REPO) -> tuple[str, list[CarSample]]:
    """The cars of the repository's real KITTI frames (2D box masks); raises naming a missing set."""
    samples: list[CarSample] = []
    roots = []
    for rel, expected in REAL_SETS:
        root = repo / rel
        if not (root / "training" / "label_2").is_dir():
            raise FileNotFoundError(f"{root}: real KITTI frames missing (run from a repository checkout)")
        got = list(kitti_object.iter_car_samples(root))
        if len(got) != expected:
            raise ValueError(f"{root}: expected {expected} Car labels, found {len(got)}")
        samples += got
        roots.append(rel)
    return " + ".join(roots), samples


def signed_height_errors(samples: list[CarSample], pred: np.ndarray, dims: list[str]) -> np.ndarray:
    """(pred - gt) / gt of every car's height."""
    gt = np.array([s.dims_hwl_m[0] for s in samples], dtype=np.float64)
    return (pred[:, dims.index("height")] - gt) / gt


def body_types(eval_root: Path, samples: list[CarSample]) -> list[str] | None:
    """Each sample's catalogue body type from the set's ``meta.json``; None without one."""
    from synth.catalogue import get_model

    meta_path = eval_root / "meta.json"
    if not meta_path.is_file():
        return None
    meta = json.loads(meta_path.read_text())
    by_line = {(f["frame"], o["line"]): o["model_id"] for f in meta["frames"] for o in f["objects"]}
    try:
        return [get_model(by_line[(s.frame_id, s.line_index)]).body_type for s in samples]
    except KeyError:
        return None


def body_type_table(
    samples: list[CarSample],
    pred: np.ndarray,
    dims: list[str],
    groups: list[str],
    edition: int = LATEST_EDITION,
) -> list[dict[str, Any]]:
    """Per body type (every car of the set, All): cars, the LSP's AbsRel of each of its dims and its
    median signed height and length errors, beside a body-type oracle that knows each car's true body
    type and predicts the mean size of the train part's models of that type in catalogue ``edition``
    (what a perfect body-type classifier with no other cue would reach; it needs the ground truth, so
    no predictor can use it)."""
    from synth.catalogue import catalogue_part

    gt = np.array([s.dims_hwl_m for s in samples], dtype=np.float64)
    train = catalogue_part("train", edition)
    type_mean = {b: np.mean([m.dims_m for m in train if m.body_type == b], axis=0) for b in set(groups)}
    oracle = np.array([type_mean[b] for b in groups])
    kinds = np.array(groups)
    rows = []
    for body in [*sorted(set(groups)), "all"]:
        sel = np.ones(len(samples), bool) if body == "all" else kinds == body
        row: dict[str, Any] = {"body_type": body, "n": int(sel.sum())}
        for k, dim in enumerate(("height", "width", "length")):
            rel = (pred[sel, dims.index(dim)] - gt[sel, k]) / gt[sel, k] if dim in dims else None
            row[dim] = None if rel is None else float(np.mean(np.abs(rel)))
            if dim in ("height", "length"):
                row[f"{dim}_median_signed"] = None if rel is None else float(np.median(rel))
            row[f"oracle_{dim}"] = float(np.mean(np.abs(oracle[sel, k] - gt[sel, k]) / gt[sel, k]))
        rows.append(row)
    return rows


def body_type_markdown(rows: list[dict[str, Any]]) -> str:
    def f(v: float | None, signed: bool = False) -> str:
        return "–" if v is None else (f"{v * 100:+.1f} %" if signed else f"{v:.3f}")

    return md_table(
        ["body type", "cars", "LSP H", "LSP W", "LSP L", "median signed H", "median signed L",
         "oracle H", "oracle W", "oracle L"],
        [
            [r["body_type"], r["n"], f(r["height"]), f(r["width"]), f(r["length"]),
             f(r["height_median_signed"], True), f(r["length_median_signed"], True),
             f(r["oracle_height"]), f(r["oracle_width"]), f(r["oracle_length"])]
            for r in rows
        ],
    )  # fmt: skip


#: View bins: how end-on a car is seen, in degrees (90: from straight behind or in front, 0: side on),
#: ``asin |sin alpha|`` of its label's observation angle. Street scenes see most cars end-on, where a
#: car's length shows only through what its rear or front says about its body type.
VIEW_BINS: tuple[tuple[str, float, float], ...] = (
    ("end-on", 70.0, 90.0),
    ("oblique", 20.0, 70.0),
    ("side-on", 0.0, 20.0),
)


def view_angles_deg(eval_root: Path, samples: list[CarSample]) -> np.ndarray:
    """float (N,) degrees: how end-on each sample's car is seen (``VIEW_BINS``), from its KITTI label."""
    root = kitti_object.resolve_root(eval_root)
    labels: dict[str, list[Any]] = {}
    out = np.empty(len(samples), dtype=np.float64)
    for k, s in enumerate(samples):
        if s.frame_id not in labels:
            labels[s.frame_id] = kitti_object.read_label(root / "label_2" / f"{s.frame_id}.txt")
        alpha = labels[s.frame_id][s.line_index].alpha
        out[k] = math.degrees(math.asin(min(1.0, abs(math.sin(alpha)))))
    return out


def view_table(
    samples: list[CarSample], pred: np.ndarray, dims: list[str], groups: list[str], angles_deg: np.ndarray
) -> list[dict[str, Any]]:
    """Per body type (then all cars), per view bin (``VIEW_BINS``): cars, and the LSP's median signed
    length and height errors ((pred - gt) / gt; None for an empty bin or a dimension the LSP lacks)."""
    gt = np.array([s.dims_hwl_m for s in samples], dtype=np.float64)
    kinds = np.array(groups)
    rows = []
    for body in [*sorted(set(groups)), "all"]:
        in_body = np.ones(len(samples), bool) if body == "all" else kinds == body
        row: dict[str, Any] = {"body_type": body}
        for name, lo, hi in VIEW_BINS:
            sel = in_body & (angles_deg >= lo) & ((angles_deg < hi) if hi < 90.0 else (angles_deg <= hi))
            cell: dict[str, Any] = {"n": int(sel.sum())}
            for k, dim in ((0, "height"), (2, "length")):
                ok = bool(sel.any()) and dim in dims
                rel = (pred[sel, dims.index(dim)] - gt[sel, k]) / gt[sel, k] if ok else None
                cell[f"{dim}_median_signed"] = None if rel is None else float(np.median(rel))
            row[name] = cell
        rows.append(row)
    return rows


def view_markdown(rows: list[dict[str, Any]]) -> str:
    def f(v: float | None) -> str:
        return "–" if v is None else f"{v * 100:+.1f} %"

    header = ["body type"]
    for name, lo, hi in VIEW_BINS:
        header += [f"{name} ({lo:g}-{hi:g}°) cars", "median signed L", "median signed H"]
    body = [
        [r["body_type"]]
        + [
            v
            for name, _, _ in VIEW_BINS
            for v in (r[name]["n"], f(r[name]["length_median_signed"]), f(r[name]["height_median_signed"]))
        ]
        for r in rows
    ]
    return md_table(header, body)


#: Box-height bins in pixels (the label's 2D box): under KITTI's Moderate/Hard minimum of 25 px, under
#: Easy's 40 px, and two larger bins. The street set's All column holds every car, Hard's only cars
#: from 25 px up, so the first bin is where All and Hard part.
BOX_HEIGHT_BINS_PX: tuple[tuple[float, float], ...] = (
    (0.0, 25.0),
    (25.0, 40.0),
    (40.0, 80.0),
    (80.0, math.inf),
)


def _bin_name(lo: float, hi: float) -> str:
    return f"{lo:g}+ px" if math.isinf(hi) else f"{lo:g}-{hi:g} px"


def box_height_table(samples: list[CarSample], pred: np.ndarray, dims: list[str]) -> list[dict[str, Any]]:
    """Per box-height bin (``BOX_HEIGHT_BINS_PX``), then the cars in no KITTI level, then all cars: the
    count, the LSP's height and length AbsRel and median signed errors ((pred - gt) / gt), and the
    fixed prior's height and length AbsRel on the same cars (None where a bin is empty or the LSP lacks
    a dimension). ``pred`` is float (N, len(dims)) metres, row k for ``samples[k]``."""
    gt = np.array([s.dims_hwl_m for s in samples], dtype=np.float64).reshape(-1, 3)
    box_px = np.array([s.box_height_px for s in samples], dtype=np.float64)
    fixed = FixedPrior()
    fixed_m = {"height": fixed.height_m, "length": fixed.length_m}
    groups: list[tuple[str, np.ndarray]] = [
        (_bin_name(lo, hi), (box_px >= lo) & (box_px < hi)) for lo, hi in BOX_HEIGHT_BINS_PX
    ]
    groups.append(("in no KITTI level", np.array([not s.levels for s in samples], dtype=bool)))
    groups.append(("all", np.ones(len(samples), dtype=bool)))
    rows = []
    for name, sel in groups:
        row: dict[str, Any] = {"bin": name, "n": int(sel.sum())}
        for k, dim in ((0, "height"), (2, "length")):
            ok = bool(sel.any()) and dim in dims
            rel = (pred[sel, dims.index(dim)] - gt[sel, k]) / gt[sel, k] if ok else None
            row[dim] = None if rel is None else float(np.mean(np.abs(rel)))
            row[f"{dim}_median_signed"] = None if rel is None else float(np.median(rel))
            row[f"fixed_{dim}"] = (
                float(np.mean(np.abs(fixed_m[dim] - gt[sel, k]) / gt[sel, k])) if sel.any() else None
            )
        rows.append(row)
    return rows


def hidden_table(
    eval_root: Path, samples: list[CarSample], pred: np.ndarray, dims: list[str]
) -> list[dict[str, Any]]:
    """Per group of how hidden a car is (``HIDDEN_GROUPS``, from its KITTI label's occlusion and
    truncation, split at Hard's 25 px): the count and the LSP's height and length AbsRel (None where
    a group is empty or the LSP lacks a dimension). ``pred`` is float (N, len(dims)) metres."""
    root = kitti_object.resolve_root(eval_root)
    labels: dict[str, list[Any]] = {}
    occ = np.empty(len(samples), dtype=np.int64)
    trunc = np.empty(len(samples), dtype=np.float64)
    for k, s in enumerate(samples):
        if s.frame_id not in labels:
            labels[s.frame_id] = kitti_object.read_label(root / "label_2" / f"{s.frame_id}.txt")
        obj = labels[s.frame_id][s.line_index]
        occ[k], trunc[k] = obj.occluded, obj.truncated
    gt = np.array([s.dims_hwl_m for s in samples], dtype=np.float64).reshape(-1, 3)
    big = np.array([s.box_height_px >= 25.0 for s in samples], dtype=bool)
    whole = (occ == 0) & (trunc <= 0.15)
    groups = {
        "25 px and up, occlusion 0, truncation <= 0.15": big & whole,
        "25 px and up, occlusion 1": big & (occ == 1) & (trunc <= 0.15),
        "25 px and up, occlusion 2": big & (occ == 2) & (trunc <= 0.15),
        "25 px and up, occlusion 3": big & (occ == 3) & (trunc <= 0.15),
        "25 px and up, truncation 0.15-0.5": big & (trunc > 0.15) & (trunc <= 0.5),
        "25 px and up, truncation over 0.5": big & (trunc > 0.5),
        "under 25 px, occlusion 0, truncation <= 0.15": ~big & whole,
        "under 25 px, the rest": ~big & ~whole,
    }
    rows = []
    for name, sel in groups.items():
        row: dict[str, Any] = {"group": name, "n": int(sel.sum())}
        for k, dim in ((0, "height"), (2, "length")):
            ok = bool(sel.any()) and dim in dims
            row[dim] = (
                float(np.mean(np.abs(pred[sel, dims.index(dim)] - gt[sel, k]) / gt[sel, k])) if ok else None
            )
        rows.append(row)
    return rows


def box_height_markdown(rows: list[dict[str, Any]]) -> str:
    def f(v: float | None, signed: bool = False) -> str:
        return "–" if v is None else (f"{v * 100:+.1f} %" if signed else f"{v:.3f}")

    return md_table(
        ["cars by box height", "cars", "LSP H", "fixed H", "median signed H", "LSP L", "fixed L",
         "median signed L"],
        [
            [r["bin"], r["n"], f(r["height"]), f(r["fixed_height"]), f(r["height_median_signed"], True),
             f(r["length"]), f(r["fixed_length"]), f(r["length_median_signed"], True)]
            for r in rows
        ],
    )  # fmt: skip


def resolution_sweep(
    model: SizeModel, sizes_px: tuple[int, ...], views_per_model: int, edition: int, seed: int
) -> list[dict[str, Any]]:
    """The LSP on held-out models rendered alone, at each crop size: per body type (then all), per
    size, the median signed height, width and length errors ((pred - gt) / gt).

    Each test-part model of catalogue ``edition`` is rendered ``views_per_model`` times from a road
    view (``synth.lsp_synth.road_view``: from behind or in front, 4-40 m, a driving car's camera
    height) under the street scenes' sun, tightly framed with its longest side ``size`` px, on
    white: the street set's small crops without its scene. Where the error grows as the size falls,
    the crops' resolution (not the view, not the scene) is what the LSP misreads.
    """
    from lsp.data.kitti_object import cut_to_mask
    from synth.catalogue import catalogue_part
    from synth.lsp_synth import road_view
    from synth.render import FIXED_LIGHTING, render_car_crop

    if not sizes_px or views_per_model < 1:
        return []
    models = catalogue_part("test", edition)
    rng = np.random.default_rng([seed, 17])
    views = [(m, road_view(m, rng)) for m in models for _ in range(views_per_model)]
    gt = np.array([m.dims_m for m, _ in views], dtype=np.float64)
    kinds = np.array([m.body_type for m, _ in views])
    dims = list(model.dims)
    by_size: dict[int, np.ndarray] = {}
    for size in sizes_px:
        crops = []
        for m, view in views:
            image, mask, _ = render_car_crop(m, m.palette[0], view, size_px=size, lighting=FIXED_LIGHTING)
            crops.append(cut_to_mask(image, mask))
        pred = np.asarray(model.predict(crops), dtype=np.float64)
        rel = np.full((len(views), 3), np.nan)
        for k, dim in enumerate(("height", "width", "length")):
            if dim in dims:
                rel[:, k] = (pred[:, dims.index(dim)] - gt[:, k]) / gt[:, k]
        by_size[size] = rel
    rows = []
    for body in [*sorted(set(kinds.tolist())), "all"]:
        sel = np.ones(len(views), bool) if body == "all" else kinds == body
        row: dict[str, Any] = {"body_type": body, "n": int(sel.sum())}
        for size, rel in by_size.items():
            med = np.median(rel[sel], axis=0)
            row[str(size)] = {
                f"{dim}_median_signed": None if np.isnan(v) else float(v)
                for dim, v in zip(("height", "width", "length"), med, strict=True)
            }
        rows.append(row)
    return rows


def sweep_markdown(rows: list[dict[str, Any]]) -> str:
    def f(v: float | None) -> str:
        return "–" if v is None else f"{v * 100:+.1f} %"

    sizes = [k for k in rows[0] if k not in ("body_type", "n")]
    header = ["body type", "renders", *(f"{s} px: L / H" for s in sizes)]
    body = [
        [r["body_type"], r["n"]]
        + [f"{f(r[s]['length_median_signed'])} / {f(r[s]['height_median_signed'])}" for s in sizes]
        for r in rows
    ]
    return md_table(header, body)


def plot_heights(
    synth: tuple[list[CarSample], np.ndarray, list[str] | None],
    real: tuple[list[CarSample], np.ndarray],
    fixed_height_m: float,
    path: Path,
) -> Path:
    """PNG: predicted against true height, held-out synthetic cars (by body type) and real cars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11.0, 5.0), dpi=110)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    panels = (
        ("held-out synthetic (unseen models)", synth[0], synth[1], synth[2]),
        ("real KITTI frames (box masks)", real[0], real[1], None),
    )
    for ax, (title, samples, pred_h, groups) in zip(axes, panels, strict=True):
        true_h = np.array([s.dims_hwl_m[0] for s in samples])
        if groups is None:
            ax.scatter(
                true_h, pred_h, s=10, alpha=0.6, color=colours[0], label="car (one colour: no body type)"
            )
        else:
            for i, g in enumerate(sorted(set(groups))):
                sel = np.array([b == g for b in groups])
                ax.scatter(
                    true_h[sel], pred_h[sel], s=10, alpha=0.6, color=colours[i % len(colours)], label=g
                )
        lo = float(min(true_h.min(), pred_h.min(), fixed_height_m)) - 0.05
        hi = float(max(true_h.max(), pred_h.max(), fixed_height_m)) + 0.05
        ax.plot([lo, hi], [lo, hi], "k--", lw=1.0, label="predicted = true")
        ax.axhline(fixed_height_m, color="0.5", lw=1.0, ls=":", label=f"fixed prior {fixed_height_m} m")
        ax.set_xlim(lo, hi)
        ax.set_ylim(lo, hi)
        ax.set_aspect("equal")
        ax.set_xlabel("true height (m)")
        ax.set_ylabel("LSP height (m)")
        ax.set_title(f"{title}: {len(samples)} cars", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    fig.suptitle("LSP: predicted against true car height, one point per car")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


# --- H* oracle -----------------------------------------------------------------------------------


def h_star_oracle(world: Path, onnx: Path, spec: WorldSpec, cache: Path) -> dict[str, Any]:
    """H* from the exact depth of the world's training frames and the LSP's car heights, per rig
    (``benchmarks.fumet_synthetic.oracle_geometry``, the FUMET proof's settings: cars at least 0.3
    of the image height tall and whole in the image)."""
    from benchmarks.fumet_synthetic import load_training_frames, oracle_geometry
    from fumet.config import TrainConfig
    from fumet.lsp_client import make_predictor

    cfg = TrainConfig(
        data_path=str(world),
        split="synth",
        out=str(cache.parent),
        lsp=str(onnx),
        width=spec.width,
        height=spec.height,
        min_car_height_px=round(0.3 * spec.height),
        skip_border_cars=True,
    )
    predictor = make_predictor(str(onnx), cache_dir=cache)
    assert predictor is not None
    frames = load_training_frames(cfg, predictor)
    result = oracle_geometry(frames, cfg, true_camera_heights(world))
    return {"rows": result["rows"], "depth_divisor": result["depth_divisor"], "frames": len(frames.rig_ids)}


# --- targets -------------------------------------------------------------------------------------


def _row(table: dict[str, Any], label: str) -> dict[str, Any]:
    return next(r for r in table["rows"] if r["label"] == label)


def judge(result: dict[str, Any]) -> list[dict[str, Any]]:
    """The issue's targets on the held-out synthetic set, each with its value, bound and verdict."""
    synth = result["tables"]["synthetic"]
    lsp, fixed, oracle = (
        _row(synth, "LSP"),
        _row(synth, "Fixed height"),
        _row(synth, "Best constant (oracle)"),
    )
    h = lsp["abs_rel"]["all"]["height"]
    targets: list[dict[str, Any]] = []

    def add(name: str, value: float | int | None, bound: str, ok: bool | None) -> None:
        targets.append({"target": name, "value": value, "bound": bound, "pass": ok})

    fixed_h = fixed["abs_rel"]["all"]["height"]
    add("height AbsRel (All) <= 0.5 x fixed prior's", h / fixed_h, f"<= {HEIGHT_OVER_FIXED_MAX}",
        h <= HEIGHT_OVER_FIXED_MAX * fixed_h)  # fmt: skip
    oracle_h = oracle["abs_rel"]["all"]["height"]
    add("height AbsRel (All) below the best constant's", h / oracle_h, "< 1", h < oracle_h)
    for dim in ("width", "length"):
        v = lsp["abs_rel"]["all"][dim]
        add(f"{dim} AbsRel (All)", v, f"<= {WIDTH_LENGTH_ABS_REL_MAX}", v <= WIDTH_LENGTH_ABS_REL_MAX)
    easy, hard = lsp["abs_rel"]["easy"]["height"], lsp["abs_rel"]["hard"]["height"]
    ratio = None if easy is None or hard is None or easy == 0 else hard / easy
    add("height AbsRel Hard / Easy", ratio, f"<= {HARD_OVER_EASY_MAX}",
        None if ratio is None else ratio <= HARD_OVER_EASY_MAX)  # fmt: skip
    med = result["signed_height_error"]["synthetic"]["median"]
    add("median signed height error", med, f"within ±{MEDIAN_SIGNED_HEIGHT_MAX:.0%}",
        abs(med) <= MEDIAN_SIGNED_HEIGHT_MAX)  # fmt: skip
    errs = [r["lsp_filtered_rel_error"] for r in result["h_star_oracle"]["rows"]]
    worst = None if any(e is None for e in errs) else max(abs(e) for e in errs)
    add("H* from LSP heights on exact geometry, largest rig error", worst, f"<= {H_STAR_MAX:.0%}",
        None if worst is None else worst <= H_STAR_MAX)  # fmt: skip
    n = synth["n_by_column"]
    fewest = min(n[c] for c in ("easy", "moderate", "hard"))
    least = result["spec"]["min_cars_per_level"]
    add("cars per level (fewest of Easy / Moderate / Hard)", fewest, f">= {least}", fewest >= least)
    return targets


# --- the run -------------------------------------------------------------------------------------


#: ProofSpec fields that only shape the report's analysis, never a stage a later run reuses: a
#: folder whose proof differs only in these (or predates them) is reused.
ANALYSIS_ONLY_FIELDS: tuple[str, ...] = ("sweep_sizes_px", "sweep_views_per_model")


def check_same_spec(out: Path, spec: ProofSpec) -> None:
    """Record the proof's settings in ``out/lsp_proof_spec.json``; a folder that holds a proof with
    other settings is refused (its reused stages would not match this preset)."""
    path = out / "lsp_proof_spec.json"
    wanted = json.loads(json.dumps(asdict(spec)))

    def staged(d: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in d.items() if k not in ANALYSIS_ONLY_FIELDS}

    if path.is_file() and staged(json.loads(path.read_text())) != staged(wanted):
        raise SystemExit(f"{out} holds a proof with other settings ({path}); use a new --out")
    path.write_text(json.dumps(wanted, indent=1) + "\n")


def spec_from_args(args: argparse.Namespace) -> ProofSpec:
    """The preset (``--preset`` / ``--quick``) with the command line's overrides applied."""
    spec: ProofSpec = PRESETS["quick" if args.quick else args.preset]
    overrides: dict[str, Any] = {
        k: v
        for k, v in (("images", args.images), ("epochs", args.epochs), ("seed", args.seed))
        if v is not None
    }
    for name in ("truncation_area", "occlusion_area"):
        if getattr(args, name) is not None:
            overrides[name] = tuple(getattr(args, name))
    if args.lowres:
        overrides["lowres"] = True
    if overrides:  # the preset's sizes changed; the report's settings say so
        spec = replace(spec, lsp=replace(spec.lsp, **overrides))
        if "epochs" in overrides:  # exactly these epochs, whatever the time
            spec = replace(spec, budget_min=None)
    if args.budget_min is not None:
        spec = replace(spec, budget_min=args.budget_min)
    if args.catalogue_edition is not None:
        spec = replace(spec, catalogue_edition=args.catalogue_edition)
    return spec


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Every stage; returns the report's data."""
    from lsp.runtime import SizePrior

    t_start = time.perf_counter()
    spec = spec_from_args(args)
    out: Path = args.out.resolve()
    logs = out / "logs"
    out.mkdir(parents=True, exist_ok=True)
    load_before = list(os.getloadavg())
    seconds: dict[str, float] = {}

    def stage(name: str, t0: float) -> None:
        seconds[name] = round(time.perf_counter() - t0, 2)

    check_same_spec(out, spec)
    real_root, real = real_samples(REPO)  # fail early, before any rendering, when the frames are missing
    t0 = time.perf_counter()
    dvm = render_training_set(out / "dvm", spec.lsp, args.workers, logs, spec.catalogue_edition)
    stage("lsp_synth", t0)
    t0 = time.perf_counter()
    train_budget = None
    if spec.budget_min is not None:
        train_budget = spec.budget_min - (time.perf_counter() - t_start) / 60 - RESERVE_AFTER_TRAINING_MIN
        log.info("proof budget %.0f min: lsp-train gets %.1f min", spec.budget_min, train_budget)
    ckpt = train_lsp(dvm, out / "lsp_run", spec.lsp, args.device, logs, train_budget)
    stage("lsp_train", t0)
    t0 = time.perf_counter()
    export = export_lsp(ckpt, out, spec.int8_seconds, logs, spec.int8_variants)
    stage("lsp_export", t0)
    t0 = time.perf_counter()
    eval_root = render_eval_set(out / "eval", spec, args.workers, logs)
    stage("eval_synth", t0)

    t0 = time.perf_counter()
    models: dict[str, SizeModel] = {"LSP": SizePrior(out / "lsp.onnx")}
    if export.get("int8_onnx"):
        models["LSP int8"] = SizePrior(export["int8_onnx"])
    synth = list(kitti_object.iter_car_samples(eval_root))
    synth_table, synth_pred = lsp_table("Held-out synthetic (unseen models)", str(eval_root), synth, models)
    real_table, real_pred = lsp_table("Real KITTI frames (box masks)", real_root, real, models)
    dims = list(models["LSP"].dims)
    stage("tables", t0)

    t0 = time.perf_counter()
    world = make_world(out / "oracle_world", spec.oracle_world, logs)
    stage("oracle_world", t0)
    t0 = time.perf_counter()
    oracle = h_star_oracle(world, out / "lsp.onnx", spec.oracle_world, out / "oracle_cache" / "lsp_cache")
    stage("h_star_oracle", t0)
    t0 = time.perf_counter()
    sweep = resolution_sweep(
        models["LSP"], spec.sweep_sizes_px, spec.sweep_views_per_model, spec.catalogue_edition, spec.eval_seed
    )
    stage("resolution_sweep", t0)

    signed: dict[str, Any] = {}
    for name, samples, pred in (("synthetic", synth, synth_pred["LSP"]), ("real", real, real_pred["LSP"])):
        e = signed_height_errors(samples, pred, dims)
        signed[name] = {"median": float(np.median(e)), "mean": float(np.mean(e)), "n": len(e)}
    groups = body_types(eval_root, synth)
    by_body = by_view = None
    if groups:
        by_body = body_type_table(synth, synth_pred["LSP"], dims, groups, spec.catalogue_edition)
        by_view = view_table(synth, synth_pred["LSP"], dims, groups, view_angles_deg(eval_root, synth))
    by_box = box_height_table(synth, synth_pred["LSP"], dims)
    by_hidden = hidden_table(eval_root, synth, synth_pred["LSP"], dims)
    png = plot_heights(
        (synth, synth_pred["LSP"][:, dims.index("height")], groups),
        (real, real_pred["LSP"][:, dims.index("height")]),
        FixedPrior().height_m,
        out / "lsp_height_scatter.png",
    )
    result: dict[str, Any] = {
        "out": str(out),
        "preset": "quick" if args.quick else args.preset,
        "device": args.device,
        "spec": asdict(spec),
        "machine": machine_description(),
        "load_average_before": load_before,
        "load_average_after": list(os.getloadavg()),
        "seconds": seconds,
        "metric": "mean absolute relative error |pred - gt| / gt",
        "tables": {"synthetic": synth_table.to_dict(), "real": real_table.to_dict()},
        "signed_height_error": signed,
        "h_star_oracle": oracle,
        "resolution_sweep": sweep,
        "export": export,
        "training_metrics_last": _last_metrics(out / "lsp_run"),
        "lsp_epochs": _planned_epochs(out / "lsp_run", spec.lsp),
        "lsp_amp": resolve_amp(spec.lsp, args.device),
        "lsp_budget": _budget_decision(out / "lsp_run"),
        "plot": {"png": png.name, "coloured_by": "body type" if groups else "one colour (no body types)"},
        "by_body_type": by_body,
        "by_view": by_view,
        "by_box_height": by_box,
        "by_hidden": by_hidden,
    }
    result["targets"] = judge(result)
    result["wall_s"] = round(time.perf_counter() - t_start, 2)
    return result


def _last_metrics(run: Path) -> dict[str, Any] | None:
    lines = (run / "metrics.jsonl").read_text().splitlines() if (run / "metrics.jsonl").is_file() else []
    return json.loads(lines[-1]) if lines else None


def _budget_decision(run: Path) -> dict[str, Any] | None:
    """The time budget's choice (``lsp-train --time-budget-min``), from epoch 1's metrics row."""
    lines = (run / "metrics.jsonl").read_text().splitlines() if (run / "metrics.jsonl").is_file() else []
    return next((row["budget"] for row in map(json.loads, lines) if row.get("budget")), None)


def _epochs_text(r: dict[str, Any]) -> str:
    """'45 epoch(s)', with the time budget's arithmetic when one chose them."""
    epochs = r.get("lsp_epochs", r["spec"]["lsp"]["epochs"])
    b = r.get("lsp_budget")
    if not b:
        return f"{epochs} epoch(s)"
    return (
        f"{epochs} epoch(s) (chosen by the proof's {r['spec']['budget_min']:g}-min budget: "
        f"{b['time_budget_min']:.1f} min left for training, epoch 1 took {b['first_epoch_s']:.0f} s, "
        f"at most {b['max_epochs']})"
    )


def _amp_text(amp: str, device: str) -> str:
    if amp == "bf16":
        return "bf16 (`--amp bf16`)"
    return "fp32" if amp in ("auto", "none") and not str(device).startswith("cuda") else f"`--amp {amp}`"


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{v * 100:+.1f} %"


def _abs(v: float | None) -> str:
    return "–" if v is None else f"{v:.3f}"


def render_markdown(r: dict[str, Any]) -> str:
    """The Markdown report."""
    s, lsp = r["spec"], r["spec"]["lsp"]
    verdict = {True: "**pass**", False: "**FAIL**", None: "not measured"}
    targets = md_table(
        ["target", "value", "bound", "verdict"],
        [[t["target"], t["value"], t["bound"], verdict[t["pass"]]] for t in r["targets"]],
    )
    oracle = md_table(
        ["rig", "true (m)", "H* LSP, no filter", "H* LSP, filtered", "H* true heights, filtered"],
        [
            [
                row["rig"],
                row["true_m"],
                _pct(row["lsp_no_filter_rel_error"]),
                _pct(row["lsp_filtered_rel_error"]),
                _pct(row["true_filtered_rel_error"]),
            ]
            for row in r["h_star_oracle"]["rows"]
        ],
    )
    stages = md_table(["stage", "wall (s)"], [[k, v] for k, v in r["seconds"].items()], floatfmt=".1f")
    signed = r["signed_height_error"]
    int8 = r["export"].get("int8_onnx")
    lines = [
        "# LSP proof: car size from appearance",
        "",
        f"Preset `{r['preset']}` on {r['device']}; machine: {r['machine']}. Load average "
        f"{r['load_average_before'][0]:.2f} before, {r['load_average_after'][0]:.2f} after. "
        f"Wall time {r['wall_s'] / 60:.1f} min (stages reused from an earlier run count 0).",
        "",
        f"Training: `lsp-synth --catalogue-part train --catalogue-edition {_edition(s)} "
        f"--images {lsp['images']}"
        f"{_road_views_text(lsp.get('road_views', 0.0))}`, `lsp-train` "
        f"{lsp['backbone']} at {lsp['image_size']} px, {_epochs_text(r)}, batch {lsp['batch_size']}, "
        f"lr {lsp['lr']:g} -> {lsp['lr_end']:g} after {lsp['warmup_epochs']:g} warm-up epochs, "
        f"autocast {_amp_text(r.get('lsp_amp', lsp.get('amp', 'auto')), r['device'])}, every paper "
        f"augmentation on{' and `--lowres`' if lsp.get('lowres') else ''}"
        f"{_areas_text(lsp)}, seed {lsp['seed']}; exported "
        "with `lsp-export --int8` "
        f"({'int8 model written' if int8 else 'int8 refused: ' + str(r['export'].get('int8_refused'))}).",
        *(
            ["", "The int8 variants `lsp-export` tried:", "", "```", r["export"]["int8_variants"], "```", ""]
            if not int8 and r["export"].get("int8_variants")
            else []
        ),
        f"Evaluation: `fumet-synth --kitti-object {s['eval_frames']} --catalogue-part test "
        f"--catalogue-edition {_edition(s)}` at "
        f"{s['eval_width']} x {s['eval_height']} (car models the training set never shows), and the real "
        "KITTI frames of the repository.",
        "",
        *(
            ["**Quick run: toy sizes that check the plumbing; these figures are not results.**", ""]
            if r["preset"] == "quick"
            else []
        ),
        "## Targets (held-out synthetic set, fp32 LSP)",
        "",
        targets,
        "",
        f"Median signed height error: synthetic {_pct(signed['synthetic']['median'])} "
        f"({signed['synthetic']['n']} cars), real {_pct(signed['real']['median'])} "
        f"({signed['real']['n']} cars).",
        "",
        "## LSP table",
        "",
        to_markdown(DatasetTable(**r["tables"]["synthetic"])),
        "",
        to_markdown(DatasetTable(**r["tables"]["real"])),
        "",
        f"![predicted against true height]({r['plot']['png']})",
        "",
        f"Points coloured by {r['plot']['coloured_by']} on the synthetic panel; "
        "the real panel has one colour (KITTI labels carry no body type).",
        "",
        *(
            [
                "## By body type (held-out synthetic, every car)",
                "",
                "AbsRel per dimension; the body-type oracle predicts, for each car, the mean size of the "
                "train part's models of its true body type (an oracle: it needs the ground truth).",
                "",
                body_type_markdown(r["by_body_type"]),
                "",
            ]
            if r.get("by_body_type")
            else []
        ),
        *(
            [
                "## By box height (held-out synthetic, every car)",
                "",
                "AbsRel (H, L) and median signed errors of the LSP and the fixed prior's AbsRel, by the "
                "height of each car's 2D box in the frame. Cars under 25 px (and those more occluded or "
                "truncated than Hard allows) are in no KITTI level: they count in All, not in Hard, so "
                "they are where the two columns part.",
                "",
                box_height_markdown(r["by_box_height"]),
                "",
            ]
            if r.get("by_box_height")
            else []
        ),
        *(
            [
                "## By occlusion and truncation (held-out synthetic, every car)",
                "",
                "The LSP's height and length AbsRel by how hidden each car is, from its label's occlusion "
                "level and truncation, for cars from Hard's 25 px up and under it.",
                "",
                md_table(
                    ["cars", "n", "LSP H", "LSP L"],
                    [[g["group"], g["n"], _abs(g["height"]), _abs(g["length"])] for g in r["by_hidden"]],
                ),
                "",
            ]
            if r.get("by_hidden")
            else []
        ),
        *(
            [
                "## By view (held-out synthetic, every car)",
                "",
                "How end-on each car is seen, from its label's observation angle alpha (asin |sin alpha|: "
                "90° from straight behind or in front, 0° side on), and the LSP's median signed errors "
                "there.",
                "",
                view_markdown(r["by_view"]),
                "",
            ]
            if r.get("by_view")
            else []
        ),
        *(
            [
                "## Resolution sweep (held-out models rendered alone)",
                "",
                f"Each held-out model rendered alone {s.get('sweep_views_per_model', 0)} times from a road "
                "view (from behind or in front, 4-40 m away, a driving car's camera height, the street "
                "scenes' sun) on white, tightly framed at each crop size (longest side); the LSP's "
                "median signed length / height errors. The street set's small crops without its scene.",
                "",
                sweep_markdown(r["resolution_sweep"]),
                "",
            ]
            if r.get("resolution_sweep")
            else []
        ),
        "## H* oracle: the LSP's heights through the FUMET scale pipeline on exact geometry",
        "",
        f"World: `fumet-synth` {s['oracle_world']['sequences']} sequences x {s['oracle_world']['frames']} "
        f"frames at {s['oracle_world']['width']} x {s['oracle_world']['height']}; "
        f"{r['h_star_oracle']['frames']} training frames; exact depth divided by "
        f"{r['h_star_oracle']['depth_divisor']:g}; cars at least 0.3 of the image height tall, whole.",
        "",
        oracle,
        "",
        "## Wall time per stage",
        "",
        stages,
    ]
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.lsp_proof",
        description="The LSP proof: train on synthetic DVM-CAR photos, evaluate on unseen car models "
        "and on real KITTI frames.",
        formatter_class=HelpFormatter,
    )
    ap.add_argument(
        "--out", type=Path, required=True, help="proof folder (data, run, models, report); reused"
    )
    ap.add_argument(
        "--preset", choices=sorted(PRESETS), default="cpu", help="sizes and budgets (see PRESETS)"
    )
    ap.add_argument("--quick", action="store_true", help="toy sizes (--preset quick): the plumbing only")
    ap.add_argument("--device", default="cpu", help="lsp-train device: cpu | cuda | cuda:N")
    ap.add_argument(
        "--workers", type=int, default=min(2, os.cpu_count() or 1), help="render worker processes"
    )
    ap.add_argument("--report", type=Path, default=None, help="also copy the report to REPORT.md/.json + PNG")
    ap.add_argument("--images", type=int, default=None, help="override the preset's training photos")
    ap.add_argument(
        "--lowres",
        action="store_true",
        help="train with lsp-train --lowres (down- then up-sampling: small, blurred cars too)",
    )
    ap.add_argument(
        "--seed",
        type=int,
        default=None,
        help="seed of the training photos (lsp-synth) and of training (lsp-train); the presets use 0, "
        "the evaluation sets keep theirs",
    )
    ap.add_argument(
        "--epochs",
        type=int,
        default=None,
        help="train exactly this many epochs (the cpu preset otherwise trains as many as its time budget "
        "allows, at most 60)",
    )
    for flag, what in (("--truncation-area", "truncation"), ("--occlusion-area", "instance occlusion")):
        ap.add_argument(
            flag,
            nargs=2,
            type=float,
            metavar=("LOW", "HIGH"),
            default=None,
            help=f"override the preset's share of the car's visible area that {what} takes away "
            "(lsp-train's; the presets keep its default, which stops at KITTI's Hard)",
        )
    ap.add_argument(
        "--budget-min",
        type=float,
        default=None,
        help="minutes the whole proof may take (cpu preset: 60); lsp-train gets what is left after "
        f"rendering, less {RESERVE_AFTER_TRAINING_MIN:g} min for the later stages",
    )
    ap.add_argument(
        "--catalogue-edition",
        type=int,
        choices=EDITIONS,
        default=None,
        help=f"catalogue edition of the training and evaluation cars (default {LATEST_EDITION}; 1 replays "
        "the proofs made before the catalogue grew)",
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    configure_logging()
    args = build_parser().parse_args(argv)
    if args.preset == "gpu" and not str(args.device).startswith("cuda"):
        raise SystemExit("--preset gpu needs --device cuda")
    if args.workers < 1:
        raise SystemExit(f"--workers must be >= 1, got {args.workers}")
    for name in ("images", "epochs"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise SystemExit(f"--{name} must be >= 1, got {value}")
    if args.budget_min is not None and not args.budget_min > RESERVE_AFTER_TRAINING_MIN:
        raise SystemExit(
            f"--budget-min must exceed the {RESERVE_AFTER_TRAINING_MIN:g} min kept for the later stages"
        )
    try:
        result = run(args)
    except (FileNotFoundError, ValueError) as exc:  # missing or wrong input data: one line
        raise SystemExit(f"lsp_proof: {exc}") from None
    markdown = render_markdown(result)
    md, js = write_report(args.out.resolve() / "lsp_proof", markdown, result)
    print(markdown)
    print(f"wrote {md} and {js}")
    if args.report is not None:
        png = f"{args.report.name}_height_scatter.png"
        write_report(args.report, markdown.replace(f"]({result['plot']['png']})", f"]({png})"), result)
        shutil.copyfile(args.out / result["plot"]["png"], args.report.parent / png)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
