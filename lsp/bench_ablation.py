"""The augmentation ablation of the paper: five LSPs trained alike but for their augmentations.

Configurations (``lsp.augment.ABLATIONS``; colour jitter and blur are on in every one, as in the
paper): none of the three robustness augmentations; all but beam occlusion; all but instance
occlusion; all but truncation; all. Each is trained with ``lsp.train.train`` from the same seed with
the same data, epochs and batch size, exported with ``lsp.export.export_onnx``, and evaluated with
``lsp.runtime.SizePrior`` on the synthetic KITTI-format set (its occlusion and truncation are real,
from the renderer's visible and amodal masks), in the layout of the LSP table.

Data, when not given: ``lsp-synth`` writes the DVM-CAR-layout training set and ``fumet-synth
--kitti-object`` the evaluation set, both under the run folder.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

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
    threads: int | None = None
    lr: float | None = None
    warmup_epochs: float = 0.5
    dvm_data: Path | None = None
    eval_data: Path | None = None
    only: tuple[str, ...] | None = None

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
        rc = fumet_synth.main([*argv, "--kitti-object", str(frames)])
        if rc:
            raise RuntimeError(f"fumet-synth failed with exit code {rc}")
    return out / "kitti_object"


def train_and_export(cfg: AblationConfig, name: str, data_root: Path) -> tuple[Path, dict[str, Any]]:
    """Train one configuration and export it; returns (ONNX path, training summary)."""
    from lsp.augment import ABLATIONS
    from lsp.export import export_onnx
    from lsp.train import TrainConfig, train

    run_dir = cfg.out / "models" / name
    train_cfg = TrainConfig(
        data_root=str(data_root),
        out=str(run_dir),
        backbone=cfg.backbone,
        image_size=cfg.image_size,
        epochs=cfg.epochs,
        batch_size=cfg.batch_size,
        warmup_epochs=cfg.warmup_epochs,
        seed=cfg.seed,
        workers=0,
        augment=ABLATIONS[name],
        **({"lr": cfg.lr} if cfg.lr is not None else {}),
    )
    t0 = time.perf_counter()
    result = train(train_cfg)
    train_s = time.perf_counter() - t0
    onnx_path = cfg.out / "models" / f"{name}.onnx"
    export_onnx(result.last_path, onnx_path, name=name)
    summary = {
        "train_seconds": round(train_s, 1),
        "val_abs_rel_mean_last": result.metrics[-1].get("val_abs_rel_mean"),
        "config_hash": result.config_hash,
        "onnx": str(onnx_path),
    }
    return onnx_path, summary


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
    training: dict[str, Any] = {}
    labels = dict(ROWS)
    for k, name in enumerate(names, 1):
        log.info("ablation %d/%d: %s", k, len(names), labels[name])
        onnx_path, training[name] = train_and_export(cfg, name, dvm)
        prior = SizePrior(onnx_path, threads=cfg.threads)
        pred = predict_samples(prior, samples)
        table.rows.append(
            {
                "label": labels[name],
                "model": name,
                "dims": list(prior.dims),
                "abs_rel": abs_rel_by_level(samples, pred, prior.dims),
            }
        )
    budget = (
        f"Budget (same for every row): {cfg.backbone}, {cfg.image_size} px input, "
        f"{cfg.epochs} epochs, batch {cfg.batch_size}, seed {cfg.seed}, DVM-CAR-layout set `{dvm}`."
    )
    markdown = "## LSP augmentation ablation\n\n" + budget + "\n\n" + to_markdown(table) + "\n"
    data = {
        "config": cfg.to_dict(),
        "dims": list(ALL_DIMS),
        "table": table.to_dict(),
        "training": training,
    }
    md_path, json_path = cfg.out / "ablation.md", cfg.out / "ablation.json"
    md_path.write_text(markdown)
    json_path.write_text(json.dumps(data, indent=2) + "\n")
    return AblationResult(markdown, data, md_path, json_path)
