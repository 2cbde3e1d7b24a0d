"""Road views in the LSP's training photos: does seeing cars as a driving camera does help?

    python -m benchmarks.lsp_views --out DIR                      # 2 shares x 3 seeds (~35 min, 2 cores)
    python -m benchmarks.lsp_views --out DIR --quick              # toy sizes (plumbing only)

The LSP trains on advert photos (``lsp-synth``: a few metres from the car, any azimuth) and is asked
about cars in street scenes (tens of metres away, mostly from behind or in front). This benchmark
trains LSPs alike but for ``lsp-synth --road-views SHARE`` (the share of each advert's later photos
taken from a driving car's camera instead) and evaluates each on two KITTI-format street sets:

- *validation*: ``fumet-synth --kitti-object --catalogue-part train``, street scenes of the models
  the LSP trained on (the road-scene gap alone, with no unseen model in it; decisions are made here);
- *held-out*: ``--catalogue-part test`` with the LSP proof's frames and seed (unseen models).

Each share is trained once per seed (the seed sets the initialisation, batch order, augmentation
draws and train/validation split; the photos are the same for every seed of a share). The report
gives every row beside the fixed prior and the best-constant oracle, the seeds' mean and standard
deviation, a verdict (road views *help* only when the mean height AbsRel (All) on validation moves by
more than the larger standard deviation of the two shares), the errors by body type, and what the
catalogue itself allows from a rear view (``rear_view_reader``): the length a 1-nearest-neighbour
reader of the exactly measured rear outline would give for unseen models.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import machine_description, md_table, run_cli, write_report
from benchmarks.lsp_proof import (
    PRESETS,
    LspTrainSpec,
    ProofSpec,
    body_type_table,
    body_types,
    render_eval_set,
    render_training_set,
    train_lsp,
)
from lsp.bench_table import FixedPrior, abs_rel_by_level, evaluate_dataset, predict_samples
from lsp.cli import HelpFormatter, configure_logging
from lsp.data import kitti_object

log = logging.getLogger("benchmarks.lsp_views")

DIMS = ("height", "width", "length")


@dataclass
class ViewsSpec:
    """Sizes of the comparison (defaults: the multi-seed LSP ablation's, ~5 min per model)."""

    shares: tuple[float, ...] = (0.0, 0.5)
    seeds: tuple[int, ...] = (0, 1, 2)
    lsp: LspTrainSpec = field(
        default_factory=lambda: replace(
            PRESETS["cpu"].lsp, images=2000, image_size=96, epochs=8, road_views=0.0
        )
    )
    val_frames: int = 60
    val_seed: int = 6000
    # the held-out set: the LSP proof's (same frames, size and seed)
    heldout: ProofSpec = field(default_factory=lambda: replace(PRESETS["cpu"], budget_min=None))


QUICK = ViewsSpec(
    seeds=(0, 1),
    lsp=replace(PRESETS["quick"].lsp, road_views=0.0, lowres=False),
    val_frames=2,
    heldout=replace(PRESETS["quick"], budget_min=None),
)


def rear_view_reader() -> dict[str, Any]:
    """What the catalogue lets a rear view tell about length, for unseen (test-part) models.

    A rear view shows the height, width, ground clearance and beltline against the wheels (the
    absolute scale cue), and the roof's taper; it shows nothing of the length. This reader measures
    those exactly (in wheel radii, plus height / width), standardises them on the train part and
    answers the length of the nearest train model (1-NN); a body-type oracle answers the train part's
    mean length of the car's true body type. Both are over the catalogue's models, each counted once.
    """
    from synth.catalogue import catalogue_part

    def rear(m: Any) -> list[float]:
        r = m.wheel_radius_m
        return [m.height_m / r, m.width_m / r, m.clearance_m / r, m.beltline_m / r, m.roof_width_frac,
                m.height_m / m.width_m]  # fmt: skip

    train, test = catalogue_part("train"), catalogue_part("test")
    x_train, x_test = np.array([rear(m) for m in train]), np.array([rear(m) for m in test])
    mu, sd = x_train.mean(0), x_train.std(0)
    d = ((((x_test - mu) / sd)[:, None] - ((x_train - mu) / sd)[None]) ** 2).sum(-1)
    nearest = d.argmin(1)
    l_train = np.array([m.length_m for m in train])
    l_test = np.array([m.length_m for m in test])
    type_mean = {b: l_train[[m.body_type == b for m in train]].mean() for b in {m.body_type for m in test}}
    by_type = np.array([type_mean[m.body_type] for m in test])
    same_type = np.mean([train[j].body_type == m.body_type for j, m in zip(nearest, test, strict=True)])
    return {
        "models": len(test),
        "rear_1nn_length_abs_rel": float(np.mean(np.abs(l_train[nearest] - l_test) / l_test)),
        "rear_1nn_body_type_accuracy": float(same_type),
        "body_type_oracle_length_abs_rel": float(np.mean(np.abs(by_type - l_test) / l_test)),
        "median_length_abs_rel": float(np.mean(np.abs(np.median(l_train) - l_test) / l_test)),
    }


def _summary(samples: list[Any], pred: np.ndarray, root: Path) -> dict[str, Any]:
    """AbsRel by column, median signed height error and the body-type rows of one model on one set."""
    gt_h = np.array([s.dims_hwl_m[0] for s in samples])
    groups = body_types(root, samples)
    return {
        "abs_rel": abs_rel_by_level(samples, pred, DIMS),
        "median_signed_height": float(np.median((pred[:, 0] - gt_h) / gt_h)),
        "by_body_type": body_type_table(samples, pred, list(DIMS), groups) if groups else None,
    }


def run(out: Path, spec: ViewsSpec, device: str, workers: int) -> dict[str, Any]:
    from lsp.runtime import SizePrior

    t_start = time.perf_counter()
    logs = out / "logs"
    load_before = list(os.getloadavg())
    val_spec = replace(spec.heldout, eval_frames=spec.val_frames, eval_seed=spec.val_seed)
    sets = {
        "validation": render_eval_set(out / "eval_train_part", val_spec, workers, logs, part="train"),
        "held-out": render_eval_set(out / "eval_test_part", spec.heldout, workers, logs, part="test"),
    }
    samples = {name: list(kitti_object.iter_car_samples(root)) for name, root in sets.items()}
    baselines: dict[str, Any] = {}
    for name, root in sets.items():
        table = evaluate_dataset(name, str(root), samples[name], [], FixedPrior())
        baselines[name] = {r["label"]: r["abs_rel"] for r in table.rows}
        baselines[name]["n_by_column"] = table.n_by_column
    models: list[dict[str, Any]] = []
    for share in spec.shares:
        data_spec = replace(spec.lsp, road_views=share)
        dvm = render_training_set(out / f"dvm_road{share:g}", data_spec, workers, logs)
        for seed in spec.seeds:
            run_dir = out / "runs" / f"road{share:g}_seed{seed}"
            ckpt = train_lsp(dvm, run_dir, replace(data_spec, seed=seed), device, logs / run_dir.name)
            onnx = run_dir / "lsp.onnx"
            if not onnx.is_file():
                run_cli(
                    ["lsp-export", "--checkpoint", str(ckpt), "--out", str(onnx)],
                    logs / run_dir.name / "export.log",
                )
            prior = SizePrior(onnx)
            row: dict[str, Any] = {"road_views": share, "seed": seed, "sets": {}}
            for name in sets:
                pred = predict_samples(prior, samples[name])
                row["sets"][name] = _summary(samples[name], pred, sets[name])
            models.append(row)
            log.info(
                "road views %g seed %d: %s",
                share,
                seed,
                {k: v["abs_rel"]["all"] for k, v in row["sets"].items()},
            )
    result = {
        "spec": json.loads(json.dumps(asdict(spec))),
        "device": device,
        "machine": machine_description(),
        "load_average_before": load_before,
        "load_average_after": list(os.getloadavg()),
        "sets": {name: str(root) for name, root in sets.items()},
        "baselines": baselines,
        "models": models,
        "means": _means(models, spec),
        "rear_view_reader": rear_view_reader(),
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    result["verdict"] = verdict(result)
    return result


def _means(models: list[dict[str, Any]], spec: ViewsSpec) -> dict[str, Any]:
    """{share: {set: {column: {dim: [mean, std]}}, ...}} over the seeds, plus two body-type figures."""
    out: dict[str, Any] = {}
    for share in spec.shares:
        rows = [m for m in models if m["road_views"] == share]
        out[f"{share:g}"] = per_set = {}
        for name in rows[0]["sets"]:
            per_set[name] = {}
            for col in ("easy", "hard", "all"):
                per_set[name][col] = {
                    dim: _mean_std([r["sets"][name]["abs_rel"][col][dim] for r in rows]) for dim in DIMS
                }
            per_set[name]["median_signed_height"] = _mean_std(
                [r["sets"][name]["median_signed_height"] for r in rows]
            )
            for body, dim in (("city car", "length"), ("sports", "height")):
                vals = [
                    next(b[dim] for b in r["sets"][name]["by_body_type"] if b["body_type"] == body)
                    for r in rows
                    if r["sets"][name]["by_body_type"]
                    and any(b["body_type"] == body for b in r["sets"][name]["by_body_type"])
                ]
                per_set[name][f"{body} {dim}"] = _mean_std(vals) if vals else None
    return out


def _mean_std(values: list[float]) -> list[float]:
    a = np.asarray(values, dtype=np.float64)
    return [float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0]


def verdict(result: dict[str, Any]) -> list[dict[str, Any]]:
    """Each share against the first (no road views) on validation height AbsRel (All)."""
    shares = list(result["means"])
    base = result["means"][shares[0]]["validation"]["all"]["height"]
    out = []
    for share in shares[1:]:
        m = result["means"][share]["validation"]["all"]["height"]
        spread = max(base[1], m[1])
        delta = m[0] - base[0]
        word = "helps" if delta < -spread else "hurts" if delta > spread else "within the seeds' spread"
        out.append({"road_views": share, "delta_height_all": delta, "spread": spread, "verdict": word})
    return out


def render_markdown(r: dict[str, Any]) -> str:
    s = r["spec"]
    lsp = s["lsp"]

    def ms(v: list[float] | None) -> str:
        return "–" if v is None else f"{v[0]:.3f} ± {v[1]:.3f}"

    def pct(v: list[float]) -> str:
        return f"{v[0] * 100:+.1f} ± {v[1] * 100:.1f} %"

    blocks = []
    for name in ("validation", "held-out"):
        base = r["baselines"][name]
        rows = [
            [
                label,
                "–",
                *[f"{base[label][col][d]:.3f}" for col in ("easy", "hard", "all") for d in DIMS],
                "–",
            ]
            for label in ("Fixed height", "Best constant (oracle)")
        ]
        for share, per_set in r["means"].items():
            m = per_set[name]
            rows.append([f"LSP, road views {share}", str(len(s["seeds"])),
                         *[ms(m[col][d]) for col in ("easy", "hard", "all") for d in DIMS],
                         pct(m["median_signed_height"])])  # fmt: skip
        header = ["row", "seeds", *[f"{c} {d[0].upper()}" for c in ("Easy", "Hard", "All") for d in DIMS],
                  "median signed H"]  # fmt: skip
        n = base["n_by_column"]
        blocks += [
            f"### {name} ({'train-part models' if name == 'validation' else 'unseen test-part models'}; "
            f"cars: Easy {n['easy']}, Hard {n['hard']}, All {n['all']})",
            "",
            md_table(header, rows),
            "",
        ]
    body_rows = [
        [share, name, ms(per_set[name]["city car length"]), ms(per_set[name]["sports height"])]
        for share, per_set in r["means"].items()
        for name in ("validation", "held-out")
    ]
    b = r["rear_view_reader"]
    verdicts = md_table(
        ["road views", "change of mean height AbsRel (All), validation", "seeds' spread", "verdict"],
        [[v["road_views"], f"{v['delta_height_all']:+.4f}", f"{v['spread']:.4f}", f"**{v['verdict']}**"]
         for v in r["verdict"]],
    )  # fmt: skip
    lines = [
        "# Road views in the LSP's training photos",
        "",
        f"Machine: {r['machine']}, device {r['device']}. Load average "
        f"{r['load_average_before'][0]:.2f} before, {r['load_average_after'][0]:.2f} after. "
        f"Wall time {r['wall_s'] / 60:.1f} min.",
        "",
        f"Each LSP: `lsp-synth --images {lsp['images']} --road-views SHARE` (train part), `lsp-train` "
        f"{lsp['backbone']} at {lsp['image_size']} px, {lsp['epochs']} epochs, batch {lsp['batch_size']}, lr "
        f"{lsp['lr']:g} -> {lsp['lr_end']:g}, the paper's augmentations, seeds "
        f"{', '.join(map(str, s['seeds']))}. "
        "Mean ± standard deviation over the seeds; AbsRel of height (H), width (W), length (L).",
        "",
        "## Verdict (decided on validation)",
        "",
        verdicts,
        "",
        "## LSP tables",
        "",
        *blocks,
        "## The two body types the street scenes expose",
        "",
        "Seen from behind, the advert-trained LSP reads city cars as some 40 % too long and sports cars "
        "as too tall (`lsp_proof`'s per-body-type table).",
        "",
        md_table(["road views", "set", "city car length AbsRel", "sports height AbsRel"], body_rows),
        "",
        "## What a rear view can tell about length",
        "",
        f"Over the catalogue's {b['models']} unseen models: a reader that measures a rear view exactly "
        f"(height, width, clearance and beltline in wheel radii, roof taper, height / width) and answers "
        f"the nearest train model's length gets length AbsRel **{b['rear_1nn_length_abs_rel']:.3f}** "
        f"(its nearest model has the right body type for {b['rear_1nn_body_type_accuracy']:.0%}); "
        f"knowing the true body type gives {b['body_type_oracle_length_abs_rel']:.3f}; the train part's "
        f"median length {b['median_length_abs_rel']:.3f}. Street cars are mostly seen from behind or in "
        "front, so a length AbsRel of 0.05 there asks for more than their rear outline carries.",
        "",
    ]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.lsp_views",
        description="LSPs trained alike but for lsp-synth --road-views, on street scenes of trained "
        "and of unseen car models.",
        formatter_class=HelpFormatter,
    )
    ap.add_argument("--out", type=Path, required=True, help="work folder (data, runs, report); reused")
    ap.add_argument("--quick", action="store_true", help="toy sizes: the plumbing only")
    ap.add_argument(
        "--shares", type=float, nargs="+", default=None, help="road-view shares (first: the base)"
    )
    ap.add_argument("--seeds", type=int, nargs="+", default=None, help="training seeds per share")
    ap.add_argument("--device", default="cpu", help="lsp-train device")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="render processes")
    ap.add_argument("--report", type=Path, default=None, help="also write REPORT.md / .json")
    return ap


def main(argv: list[str] | None = None) -> int:
    configure_logging()
    args = build_parser().parse_args(argv)
    spec = QUICK if args.quick else ViewsSpec()
    if args.shares is not None:
        if len(args.shares) < 2 or not all(0.0 <= v <= 1.0 for v in args.shares):
            raise SystemExit(f"--shares needs at least two shares in [0, 1], got {args.shares}")
        spec = replace(spec, shares=tuple(args.shares))
    if args.seeds is not None:
        spec = replace(spec, seeds=tuple(args.seeds))
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    result = run(out, spec, args.device, args.workers)
    markdown = render_markdown(result)
    write_report(out / "lsp_views", markdown, result)
    if args.report is not None:
        write_report(args.report, markdown, result)
    print(markdown)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
