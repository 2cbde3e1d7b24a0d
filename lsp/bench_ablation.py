"""The augmentation ablation of the paper: five LSPs trained alike but for their augmentations.

Configurations (``lsp.augment.ABLATIONS``; colour jitter and blur are on in every one, as in the
paper): none of the three robustness augmentations; all but beam occlusion; all but instance
occlusion; all but truncation; all. Each is trained with ``lsp.train.train`` once per seed of
``seeds`` (the seed sets the initialisation, the batch order, the augmentation draws and the
train/validation split) with the same data, epochs and batch size, exported with
``lsp.export.export_onnx``, and evaluated with ``lsp.runtime.SizePrior`` on the synthetic
KITTI-format set (its occlusion and truncation are real, from the renderer's visible and amodal
masks; its cars are the catalogue's test part, models the training set never shows).

The report gives the LSP table of the seed means, then each configuration's mean and standard
deviation over the seeds on the Hard column, and for each augmentation a verdict: it *helps* (or
*hurts*) only when removing it changes the Hard height AbsRel by more than the seeds' spread (the
larger of the two configurations' standard deviations); otherwise the difference is noise.

Data, when not given: ``lsp-synth`` writes the DVM-CAR-layout training set (train part of the
catalogue) and ``fumet-synth --kitti-object --catalogue-part test`` the evaluation set, both under the
run folder. Finished models are reused, so an interrupted ablation continues where it stopped.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lsp.bench_table import (
    ALL_DIMS,
    COLUMNS,
    DatasetTable,
    FixedPrior,
    abs_rel_by_level,
    baseline_rows,
    predict_samples,
    to_markdown,
)
from lsp.data import kitti_object

log = logging.getLogger("lsp.bench.ablation")

#: (augmentation, configuration without it) for the verdicts; each is compared with ``all``.
EFFECTS: tuple[tuple[str, str], ...] = (
    ("beam occlusion", "no_beam"),
    ("instance occlusion", "no_instance"),
    ("truncation", "no_truncation"),
    ("all three robustness augmentations", "none"),
)

#: Row order and labels of the paper's ablation table.
ROWS: tuple[tuple[str, str], ...] = (
    ("none", "No augmentation (colour/blur only)"),
    ("no_beam", "w/o beam occlusion"),
    ("no_instance", "w/o instance occlusion"),
    ("no_truncation", "w/o truncation"),
    ("all", "All augmentations"),
)


@dataclass
class AblationConfig:
    """Budget of the ablation; the defaults finish on a 2-core CPU in tens of minutes."""

    out: Path = Path("runs/ablation")
    images: int = 240
    eval_frames: int = 24
    image_size: int = 64
    epochs: int = 3
    batch_size: int = 16
    backbone: str = "convnextv2_atto"
    seed: int = 0
    seeds: tuple[int, ...] = (0, 1, 2)
    threads: int | None = None
    lr: float | None = None
    lr_end: float | None = None
    warmup_epochs: float = 0.5
    dvm_data: Path | None = None
    eval_data: Path | None = None
    only: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        self.seeds = tuple(self.seeds)
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct and at least one, got {list(self.seeds)}")

    def to_dict(self) -> dict[str, Any]:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()}


@dataclass
class AblationResult:
    markdown: str
    data: dict[str, Any]
    md_path: Path
    json_path: Path


def make_training_set(out: Path, images: int, seed: int) -> Path:
    """A DVM-CAR-layout car set from ``lsp-synth`` (skipped when ``out`` already holds one)."""
    if not (out / "resized_DVM").is_dir():
        from synth import lsp_synth

        rc = lsp_synth.main(["--out", str(out), "--images", str(images), "--seed", str(seed)])
        if rc:
            raise RuntimeError(f"lsp-synth failed with exit code {rc}")
    return out


def make_eval_set(out: Path, frames: int, seed: int) -> Path:
    """A synthetic KITTI-object-format set from ``fumet-synth --kitti-object`` (reused when present)."""
    if not (out / "kitti_object" / "training" / "label_2").is_dir():
        from synth import fumet_synth

        argv = ["--out", str(out), "--sequences", "1", "--frames", "3", "--seed", str(seed + 1000)]
        rc = fumet_synth.main([*argv, "--kitti-object", str(frames), "--catalogue-part", "test"])
        if rc:
            raise RuntimeError(f"fumet-synth failed with exit code {rc}")
    return out / "kitti_object"


def train_and_export(
    cfg: AblationConfig, name: str, data_root: Path, seed: int
) -> tuple[Path, dict[str, Any]]:
    """Train one configuration with one seed and export it; returns (ONNX path, training summary).

    A model whose ONNX file and summary exist already is reused (an interrupted ablation goes on)."""
    from lsp.augment import ABLATIONS
    from lsp.export import export_onnx
    from lsp.train import TrainConfig, train

    run_dir = cfg.out / "models" / name / f"seed{seed}"
    onnx_path, summary_path = run_dir.with_suffix(".onnx"), run_dir.with_suffix(".json")
    if onnx_path.is_file() and summary_path.is_file():
        log.info("reusing %s", onnx_path)
        return onnx_path, json.loads(summary_path.read_text())
    train_cfg = TrainConfig(
        data_root=str(data_root),
        out=str(run_dir),
        backbone=cfg.backbone,
        image_size=cfg.image_size,
        epochs=cfg.epochs,
        batch_size=cfg.batch_size,
        warmup_epochs=cfg.warmup_epochs,
        seed=seed,
        workers=0,
        augment=ABLATIONS[name],
        overwrite=True,  # a run folder without its exported model is an interrupted training
        progress=False,
        tensorboard=False,
        **({"lr": cfg.lr} if cfg.lr is not None else {}),
        **({"lr_end": cfg.lr_end} if cfg.lr_end is not None else {}),
    )
    t0 = time.perf_counter()
    result = train(train_cfg)
    train_s = time.perf_counter() - t0
    export_onnx(result.last_path, onnx_path, name=f"{name}-seed{seed}")
    summary = {
        "seed": seed,
        "train_seconds": round(train_s, 1),
        "val_abs_rel_mean_last": result.metrics[-1].get("val_abs_rel_mean"),
        "config_hash": result.config_hash,
        "onnx": str(onnx_path),
    }
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    return onnx_path, summary


def seed_statistics(per_seed: list[dict[str, dict[str, float | None]]]) -> dict[str, Any]:
    """Mean and standard deviation (ddof 1; 0 for one seed) of each {column: {dim: AbsRel}} cell."""
    mean: dict[str, dict[str, float | None]] = {}
    std: dict[str, dict[str, float | None]] = {}
    for col in per_seed[0]:
        mean[col], std[col] = {}, {}
        for dim in per_seed[0][col]:
            vals = [r[col][dim] for r in per_seed]
            if any(v is None for v in vals):
                mean[col][dim] = std[col][dim] = None
                continue
            arr = np.asarray(vals, dtype=np.float64)
            mean[col][dim] = float(arr.mean())
            std[col][dim] = float(arr.std(ddof=1)) if arr.size > 1 else 0.0
    return {"mean": mean, "std": std}


def effect_verdicts(
    stats: dict[str, dict[str, Any]], column: str = "hard", dim: str = "height"
) -> list[dict[str, Any]]:
    """For each augmentation of ``EFFECTS`` whose two configurations ran: how much removing it
    changes ``column``'s ``dim`` AbsRel (seed means), against the seeds' spread."""
    out = []
    for aug, without in EFFECTS:
        if "all" not in stats or without not in stats:
            continue
        m_all, m_wo = stats["all"]["mean"][column][dim], stats[without]["mean"][column][dim]
        s_all, s_wo = stats["all"]["std"][column][dim], stats[without]["std"][column][dim]
        if None in (m_all, m_wo, s_all, s_wo):
            continue
        gain = m_wo - m_all  # > 0: the error grows without the augmentation, so it helps
        spread = max(s_all, s_wo)
        n_seeds = stats["all"]["n_seeds"]
        if n_seeds < 2:
            verdict = "one seed: no spread to compare with"
        elif gain > spread:
            verdict = "helps"
        elif gain < -spread:
            verdict = "hurts"
        else:
            verdict = "within the seeds' spread"
        out.append(
            {"augmentation": aug, "without": without, "gain": gain, "spread": spread, "verdict": verdict}
        )
    return out


def _pm(mean: float | None, std: float | None) -> str:
    return "-" if mean is None or std is None else f"{mean:.3f} ± {std:.3f}"


def seeds_markdown(
    stats: dict[str, dict[str, Any]], labels: dict[str, str], verdicts: list[dict[str, Any]]
) -> str:
    """The Hard-column table (mean ± std over seeds) and the per-augmentation verdicts."""
    lines = [
        "### Hard column, mean ± standard deviation over the seeds",
        "",
        "| Configuration | seeds | Hard H | Hard W | Hard L | All H |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, st in stats.items():
        cells = [_pm(st["mean"]["hard"][d], st["std"]["hard"][d]) for d in ALL_DIMS]
        cells.append(_pm(st["mean"]["all"]["height"], st["std"]["all"]["height"]))
        lines.append(f"| {labels[name]} | {st['n_seeds']} | " + " | ".join(cells) + " |")
    if verdicts:
        lines += [
            "",
            "### Does each augmentation help? (Hard height AbsRel)",
            "",
            "Gain = AbsRel without it minus AbsRel with all (seed means; > 0 means it helps); spread = the "
            "larger of the two configurations' standard deviations over the seeds.",
            "",
            "| augmentation | gain | spread | verdict |",
            "|---|---:|---:|---|",
        ]
        lines += [
            f"| {v['augmentation']} | {v['gain']:+.4f} | {v['spread']:.4f} | {v['verdict']} |"
            for v in verdicts
        ]
    return "\n".join(lines)


def run_ablation(cfg: AblationConfig) -> AblationResult:
    """Train, export and evaluate every configuration; writes ``<out>/ablation.md`` and ``.json``."""
    import torch

    from lsp.runtime import SizePrior

    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    cfg.out.mkdir(parents=True, exist_ok=True)
    dvm = cfg.dvm_data or make_training_set(cfg.out / "dvm", cfg.images, cfg.seed)
    eval_root = cfg.eval_data or make_eval_set(cfg.out / "eval", cfg.eval_frames, cfg.seed)
    samples = list(kitti_object.iter_car_samples(eval_root))
    if not samples:
        raise ValueError(f"{eval_root}: no Car in the evaluation set")
    names = [n for n, _ in ROWS if cfg.only is None or n in cfg.only]
    table = DatasetTable(
        dataset="Augmentation ablation on the synthetic KITTI-format set",
        root=str(eval_root),
        n_by_column={c: sum(c == "all" or c in s.levels for s in samples) for c in COLUMNS},
        mask_sources={},
    )
    for s in samples:
        table.mask_sources[s.mask_source.value] = table.mask_sources.get(s.mask_source.value, 0) + 1
    table.rows.extend(baseline_rows(samples, FixedPrior()))
    training: dict[str, list[dict[str, Any]]] = {}
    stats: dict[str, dict[str, Any]] = {}
    labels = dict(ROWS)
    runs = [(name, seed) for name in names for seed in cfg.seeds]
    per_seed: dict[str, list[dict[str, dict[str, float | None]]]] = {}
    for k, (name, seed) in enumerate(runs, 1):
        log.info("ablation %d/%d: %s, seed %d", k, len(runs), labels[name], seed)
        onnx_path, summary = train_and_export(cfg, name, dvm, seed)
        prior = SizePrior(onnx_path, threads=cfg.threads)
        abs_rel = abs_rel_by_level(samples, predict_samples(prior, samples), prior.dims)
        training.setdefault(name, []).append({**summary, "abs_rel": abs_rel})
        per_seed.setdefault(name, []).append(abs_rel)
    for name in names:
        stats[name] = {"n_seeds": len(per_seed[name]), **seed_statistics(per_seed[name])}
        n = len(per_seed[name])
        table.rows.append(
            {
                "label": labels[name] + (f" (mean of {n} seeds)" if n > 1 else ""),
                "model": name,
                "dims": list(ALL_DIMS),
                "abs_rel": stats[name]["mean"],
            }
        )
    verdicts = effect_verdicts(stats)
    lr = f", lr {cfg.lr:g}" if cfg.lr is not None else ""
    lr += f" -> {cfg.lr_end:g}" if cfg.lr_end is not None else ""
    budget = (
        f"Budget (same for every row): {cfg.backbone}, {cfg.image_size} px input, "
        f"{cfg.epochs} epochs, batch {cfg.batch_size}{lr}, seeds {', '.join(map(str, cfg.seeds))} "
        f"(data seed {cfg.seed}), DVM-CAR-layout set `{dvm}`."
    )
    markdown = (
        "## LSP augmentation ablation\n\n"
        + budget
        + "\n\n"
        + to_markdown(table)
        + "\n\n"
        + seeds_markdown(stats, labels, verdicts)
        + "\n"
    )
    data = {
        "config": cfg.to_dict(),
        "dims": list(ALL_DIMS),
        "table": table.to_dict(),
        "seed_statistics": stats,
        "verdicts": verdicts,
        "training": training,
    }
    md_path, json_path = cfg.out / "ablation.md", cfg.out / "ablation.json"
    md_path.write_text(markdown)
    json_path.write_text(json.dumps(data, indent=2) + "\n")
    return AblationResult(markdown, data, md_path, json_path)
