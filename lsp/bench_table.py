"""The paper's LSP table: absolute relative error of car height, width and length by KITTI difficulty.

Rows: two baselines, then each LSP model. The baselines are the fixed car-size prior (height
1.59 m, the paper's fixed-height baseline) and the best constant per dimension for this evaluation
set, labelled an oracle (``best_constant``: the weighted median of the true sizes that minimises the
set's mean AbsRel over all its cars; it needs the ground truth, so no predictor can use it). An LSP
that does not beat the oracle has learnt nothing about individual cars. Each LSP
model is labelled from its output dims (``LSP`` for height/width/length, ``LSP (only height)`` for a
height-only model). Columns: Easy / Moderate / Hard (cumulative, see ``lsp.data.kitti_object``) and
All, each with the mean of |pred - gt| / gt for height, width and length. Car class only.

Everything here is pure over ``CarSample`` lists and size models, so any data reader and any
predictor with ``predict(crops) -> (N, D)`` metres plug in.
"""

from __future__ import annotations

import json
import os
import platform
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from lsp.data.kitti_object import DIFFICULTIES, CarSample, MaskSource

ALL_DIMS: tuple[str, ...] = ("height", "width", "length")
COLUMNS: tuple[str, ...] = (*DIFFICULTIES, "all")

#: The paper's fixed car-height prior (m).
FIXED_HEIGHT_M = 1.59
#: Width and length of the fixed prior (m): the mean KITTI car size used as the Car anchor by
#: common KITTI 3D detectors (SECOND / PointPillars anchors 1.60 m wide, 3.90 m long).
FIXED_WIDTH_M = 1.60
FIXED_LENGTH_M = 3.90

MASK_SOURCE_TEXT: dict[str, str] = {
    MaskSource.KINS.value: "KINS visible polygons",
    MaskSource.INSTANCE_MAP.value: "instance label maps (instance_2 / gtFine instanceIds)",
    MaskSource.BOX.value: "2D box (no instance mask)",
}


class SizeModel(Protocol):
    """Anything that turns car crops into dimensions in metres, in the order of ``dims``."""

    name: str
    dims: tuple[str, ...]

    def predict(self, crops: Sequence[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """(image, mask) crops -> float (N, len(dims)) metres."""
        ...


def best_constant(values_m: np.ndarray) -> float:
    """The constant c minimising mean |c - g| / g over the true values g (float (N,) metres, > 0).

    The objective is convex and piecewise linear in c with slope sum(sign(c - g) / g), so the
    minimiser is a weighted median of g with weights 1 / g: the smallest g at which the cumulative
    weight reaches half of the total.
    """
    g = np.sort(np.asarray(values_m, dtype=np.float64).ravel())
    if g.size == 0 or not np.all(g > 0):
        raise ValueError(
            f"best_constant needs positive true sizes, got {g.size} values (min {g.min(initial=0)})"
        )
    cum = np.cumsum(1.0 / g)
    return float(g[int(np.searchsorted(cum, 0.5 * cum[-1]))])


@dataclass
class FixedPrior:
    """The same size for every car: the fixed-height baseline of the paper."""

    height_m: float = FIXED_HEIGHT_M
    width_m: float = FIXED_WIDTH_M
    length_m: float = FIXED_LENGTH_M
    name: str = "fixed"
    dims: tuple[str, ...] = ALL_DIMS

    def predict(self, crops: Sequence[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        row = np.array([self.height_m, self.width_m, self.length_m], dtype=np.float64)
        return np.tile(row, (len(crops), 1))


def row_label(dims: Sequence[str]) -> str:
    """Paper row name from a model's output dims."""
    dims = tuple(dims)
    if dims == ALL_DIMS:
        return "LSP"
    if dims == ("height",):
        return "LSP (only height)"
    return f"LSP ({', '.join(dims)})"


def predict_samples(
    model: SizeModel, samples: Sequence[CarSample], batch_size: int = 32, progress: Callable | None = None
) -> np.ndarray:
    """Predictions float (N, len(model.dims)) metres for the samples, in order, in batches."""
    out = np.empty((len(samples), len(model.dims)), dtype=np.float64)
    for start in range(0, len(samples), batch_size):
        batch = samples[start : start + batch_size]
        pred = np.asarray(model.predict([s.crop for s in batch]), dtype=np.float64)
        if pred.shape != (len(batch), len(model.dims)):
            raise ValueError(
                f"model {model.name!r} returned shape {pred.shape} for {len(batch)} crops "
                f"and dims {model.dims}"
            )
        out[start : start + len(batch)] = pred
        if progress is not None:
            progress(len(batch))
    return out


def abs_rel_by_level(
    samples: Sequence[CarSample], pred_m: np.ndarray, dims: Sequence[str]
) -> dict[str, dict[str, float | None]]:
    """{column: {dim: mean |pred - gt| / gt or None}} for columns Easy/Moderate/Hard/All.

    ``pred_m`` is float (N, len(dims)) metres; dims a model lacks are None, as are empty columns.
    """
    gt = np.array([s.dims_hwl_m for s in samples], dtype=np.float64).reshape(-1, 3)
    out: dict[str, dict[str, float | None]] = {}
    for col in COLUMNS:
        sel = np.array([col == "all" or col in s.levels for s in samples], dtype=bool)
        errs: dict[str, float | None] = {}
        for dim in ALL_DIMS:
            if dim not in dims or not sel.any():
                errs[dim] = None
                continue
            k, j = ALL_DIMS.index(dim), list(dims).index(dim)
            errs[dim] = float(np.mean(np.abs(pred_m[sel, j] - gt[sel, k]) / gt[sel, k]))
        out[col] = errs
    return out


@dataclass
class DatasetTable:
    """One dataset's block of the LSP table."""

    dataset: str
    root: str
    n_by_column: dict[str, int]
    mask_sources: dict[str, int]
    rows: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "dataset": self.dataset,
            "root": self.root,
            "n_by_column": self.n_by_column,
            "mask_sources": self.mask_sources,
            "rows": self.rows,
        }


#: Row labels of the two baselines in every LSP table.
FIXED_LABEL = "Fixed height"
ORACLE_LABEL = "Best constant (oracle)"


def baseline_rows(samples: Sequence[CarSample], fixed: FixedPrior) -> list[dict[str, Any]]:
    """The fixed prior's row and the oracle best-constant row (``best_constant`` per dimension over
    all the samples) of one evaluation set, in the layout of ``evaluate_dataset``'s rows."""
    gt = np.array([s.dims_hwl_m for s in samples], dtype=np.float64).reshape(-1, 3)
    consts = [best_constant(gt[:, k]) for k in range(len(ALL_DIMS))]
    oracle = FixedPrior(*consts, name="oracle")
    text = " x ".join(f"{c:.2f}" for c in consts)
    return [
        {
            "label": FIXED_LABEL,
            "model": f"fixed {fixed.height_m} x {fixed.width_m} x {fixed.length_m} m (h x w x l)",
            "dims": list(ALL_DIMS),
            "abs_rel": abs_rel_by_level(samples, fixed.predict([None] * len(samples)), ALL_DIMS),
        },
        {
            "label": ORACLE_LABEL,
            "model": f"oracle {text} m (h x w x l): the constants minimising AbsRel over all "
            f"{len(samples)} cars of this set",
            "dims": list(ALL_DIMS),
            "constants_m": dict(zip(ALL_DIMS, consts, strict=True)),
            "abs_rel": abs_rel_by_level(samples, oracle.predict([None] * len(samples)), ALL_DIMS),
        },
    ]


def evaluate_dataset(
    dataset: str,
    root: str,
    samples: Sequence[CarSample],
    models: Sequence[SizeModel],
    fixed: FixedPrior | None = None,
    batch_size: int = 32,
    progress: Callable | None = None,
    labels: Sequence[str] | None = None,
    predictions: dict[str, np.ndarray] | None = None,
) -> DatasetTable:
    """Evaluate the baselines (``baseline_rows``) and every model on one dataset's car samples.

    ``labels`` names the models' rows (default: from their dims, with the model name when several);
    ``predictions``, when given, receives each row's (N, len(dims)) predictions in metres.
    """
    if not samples:
        raise ValueError(f"{dataset} at {root}: no Car samples to evaluate")
    table = DatasetTable(
        dataset=dataset,
        root=root,
        n_by_column={c: sum(c == "all" or c in s.levels for s in samples) for c in COLUMNS},
        mask_sources=dict(Counter(s.mask_source.value for s in samples)),
    )
    table.rows.extend(baseline_rows(samples, fixed or FixedPrior()))
    several = len(models) > 1
    for i, model in enumerate(models):
        pred = predict_samples(model, samples, batch_size, progress)
        label = row_label(model.dims)
        label = labels[i] if labels is not None else f"{label} [{model.name}]" if several else label
        if predictions is not None:
            predictions[label] = pred
        table.rows.append(
            {
                "label": label,
                "model": model.name,
                "dims": list(model.dims),
                "abs_rel": abs_rel_by_level(samples, pred, model.dims),
            }
        )
    return table


def _fmt(v: float | None) -> str:
    return "–" if v is None else f"{v:.3f}"


def mask_source_line(mask_sources: dict[str, int]) -> str:
    """'Masks: 6 from 2D box (no instance mask)' style summary."""
    parts = [f"{n} from {MASK_SOURCE_TEXT.get(k, k)}" for k, n in sorted(mask_sources.items())]
    return "Masks: " + "; ".join(parts)


def to_markdown(table: DatasetTable) -> str:
    """One dataset's block as a markdown table (AbsRel per dimension; lower is better)."""
    head = (
        "| Method | "
        + " | ".join(f"{c.capitalize()} {d[0].upper()}" for c in COLUMNS for d in ALL_DIMS)
        + " |"
    )
    sep = "|---|" + "---:|" * (len(COLUMNS) * len(ALL_DIMS))
    lines = [
        f"### {table.dataset} (`{table.root}`)",
        "",
        "Absolute relative error of height (H), width (W), length (L); Car class only; "
        "Easy ⊂ Moderate ⊂ Hard (KITTI rules, cumulative); All = every car.",
        "Cars per column: " + ", ".join(f"{c.capitalize()} {n}" for c, n in table.n_by_column.items()) + ".",
        mask_source_line(table.mask_sources) + ".",
        "",
        head,
        sep,
    ]
    for row in table.rows:
        cells = [_fmt(row["abs_rel"][c][d]) for c in COLUMNS for d in ALL_DIMS]
        lines.append(f"| {row['label']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def report_markdown(tables: Sequence[DatasetTable], fixed: FixedPrior) -> str:
    """The whole report: one block per dataset plus the fixed prior's values."""
    blocks = ["## LSP table", ""]
    blocks.append(
        f"Fixed prior: height {fixed.height_m} m (the paper's fixed car height); width {fixed.width_m} m "
        f"and length {fixed.length_m} m (mean KITTI car size, the common Car anchor). "
        f"{ORACLE_LABEL}: per dimension, the one size that minimises the mean AbsRel over all cars of "
        "that set (it uses the set's ground truth: a bound for any car-independent prior)."
    )
    for t in tables:
        blocks += ["", to_markdown(t)]
    blocks += ["", f"Machine: {platform.system()} {platform.machine()}, {os.cpu_count()} CPU cores."]
    return "\n".join(blocks) + "\n"


def report_json(tables: Sequence[DatasetTable], fixed: FixedPrior) -> dict[str, Any]:
    return {
        "fixed_prior_m": {"height": fixed.height_m, "width": fixed.width_m, "length": fixed.length_m},
        "metric": "mean absolute relative error |pred - gt| / gt",
        "columns": list(COLUMNS),
        "datasets": [t.to_dict() for t in tables],
        "machine": {"system": platform.system(), "machine": platform.machine(), "cpus": os.cpu_count()},
    }


def write_report(out: str | Path, markdown: str, data: dict[str, Any]) -> tuple[Path, Path]:
    """Write ``<out>.md`` and ``<out>.json`` (a .md/.json suffix on ``out`` is replaced)."""
    out = Path(out)
    if out.suffix in (".md", ".json"):
        out = out.with_suffix("")
    out.parent.mkdir(parents=True, exist_ok=True)
    md, js = out.with_suffix(".md"), out.with_suffix(".json")
    md.write_text(markdown)
    js.write_text(json.dumps(data, indent=2) + "\n")
    return md, js
