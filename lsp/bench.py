"""``lsp-bench``: the paper's LSP table, the augmentation ablation and the speed figures.

    lsp-bench table --model lsp.onnx [--model lsp_h.onnx] --kitti-object DIR [--kins JSON]
                    [--cityscapes DIR] [--synthetic DIR] [--out reports/lsp_table]
    lsp-bench ablation --out runs/ablation [--images 160 --image-size 64 --epochs 3]
    lsp-bench speed            (runs ``benchmarks.speed``)

The table logic lives in ``lsp.bench_table`` and the ablation in ``lsp.bench_ablation``; this module
only parses flags, reads the data sets and prints.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from lsp.bench_table import (
    FIXED_HEIGHT_M,
    FIXED_LENGTH_M,
    FIXED_WIDTH_M,
    DatasetTable,
    FixedPrior,
    SizeModel,
    evaluate_dataset,
    report_json,
    report_markdown,
    write_report,
)
from lsp.cli import HelpFormatter, configure_logging
from lsp.data import cityscapes3d, kitti_object

log = logging.getLogger("lsp.bench")


def load_models(paths: Sequence[Path], threads: int | None) -> list[SizeModel]:
    """ONNX models written by ``lsp-export``, as ``lsp.runtime.SizePrior`` predictors."""
    from lsp.runtime import SizePrior

    models = []
    for p in paths:
        prior = SizePrior(p, threads=threads)
        log.info("loaded %r", prior)
        models.append(prior)
    return models


def run_table(
    models: Sequence[SizeModel],
    datasets: Sequence[tuple[str, str, list[kitti_object.CarSample]]],
    fixed: FixedPrior,
    batch_size: int = 32,
) -> list[DatasetTable]:
    """Evaluate every model and the fixed prior on every (name, root, samples) data set."""
    tables = []
    for name, root, samples in datasets:
        total = len(samples) * len(models)
        with tqdm(total=total, desc=f"lsp-bench {name}", unit="crop", disable=total == 0) as bar:
            tables.append(evaluate_dataset(name, root, samples, models, fixed, batch_size, bar.update))
    return tables


def collect_datasets(args: argparse.Namespace) -> list[tuple[str, str, list[kitti_object.CarSample]]]:
    """Read every data set named on the command line into car samples."""
    out = []
    if args.kitti_object is not None:
        samples = list(
            tqdm(
                kitti_object.iter_car_samples(args.kitti_object, kins=args.kins, use_instance_maps=True),
                desc="reading KITTI object",
                unit="car",
            )
        )
        out.append(("KITTI object", str(args.kitti_object), samples))
    if args.cityscapes is not None:
        samples = list(
            tqdm(
                cityscapes3d.iter_car_samples(args.cityscapes, split=args.cityscapes_split),
                desc="reading Cityscapes 3D",
            )
        )
        out.append((f"Cityscapes 3D ({args.cityscapes_split})", str(args.cityscapes), samples))
    if args.synthetic is not None:
        samples = list(
            tqdm(kitti_object.iter_car_samples(args.synthetic), desc="reading synthetic", unit="car")
        )
        out.append(("Synthetic (KITTI format)", str(args.synthetic), samples))
    if not out:
        raise SystemExit("lsp-bench table: give at least one of --kitti-object, --cityscapes, --synthetic")
    return out


def cmd_table(args: argparse.Namespace) -> int:
    fixed = FixedPrior(args.fixed_height_m, args.fixed_width_m, args.fixed_length_m)
    models = load_models(args.model, args.threads)
    datasets = collect_datasets(args)
    tables = run_table(models, datasets, fixed, args.batch_size)
    md = report_markdown(tables, fixed)
    print(md)
    if args.out is not None:
        md_path, js_path = write_report(args.out, md, report_json(tables, fixed))
        print(f"wrote {md_path} and {js_path}")
    return 0


def cmd_ablation(args: argparse.Namespace) -> int:
    from lsp.bench_ablation import AblationConfig, run_ablation

    cfg = AblationConfig(
        out=args.out,
        images=args.images,
        eval_frames=args.eval_frames,
        image_size=args.image_size,
        epochs=args.epochs,
        batch_size=args.batch_size,
        backbone=args.backbone,
        seed=args.seed,
        seeds=tuple(args.seeds),
        threads=args.threads,
        lr=args.lr,
        lr_end=args.lr_end,
        warmup_epochs=args.warmup_epochs,
        dvm_data=args.dvm_data,
        eval_data=args.eval_data,
        only=tuple(args.only) if args.only else None,
    )
    result = run_ablation(cfg)
    print(result.markdown)
    print(f"wrote {result.md_path} and {result.json_path}")
    return 0


def run_speed(argv: list[str]) -> int:
    """``lsp-bench speed ARGS`` = ``python -m benchmarks.speed ARGS`` (run from the repository root)."""
    try:
        from benchmarks import speed
    except ModuleNotFoundError as exc:
        raise SystemExit(
            "lsp-bench speed needs the repository's benchmarks/ (run it from the repo root)"
        ) from exc
    return speed.main(argv)


def build_parser() -> argparse.ArgumentParser:
    fmt = HelpFormatter
    p = argparse.ArgumentParser(prog="lsp-bench", description=__doc__.split("\n")[0], formatter_class=fmt)
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("table", help="the LSP table (AbsRel of H/W/L by difficulty)", formatter_class=fmt)
    t.add_argument("--model", type=Path, action="append", default=[], help="LSP ONNX model (repeatable)")
    t.add_argument("--kitti-object", type=Path, default=None, help="KITTI object root (training/ or above)")
    t.add_argument("--kins", type=Path, default=None, help="KINS COCO-style json of visible masks")
    t.add_argument("--cityscapes", type=Path, default=None, help="Cityscapes root (gtBbox3d/, leftImg8bit/)")
    t.add_argument("--cityscapes-split", default="val", help="Cityscapes split to evaluate")
    t.add_argument("--synthetic", type=Path, default=None, help="synthetic KITTI-format set (fumet-synth)")
    t.add_argument("--out", type=Path, default=None, help="write REPORT.md and REPORT.json")
    t.add_argument("--fixed-height-m", type=float, default=FIXED_HEIGHT_M, help="fixed prior height")
    t.add_argument("--fixed-width-m", type=float, default=FIXED_WIDTH_M, help="fixed prior width")
    t.add_argument("--fixed-length-m", type=float, default=FIXED_LENGTH_M, help="fixed prior length")
    t.add_argument("--batch-size", type=int, default=32, help="crops per predictor call")
    t.add_argument("--threads", type=int, default=None, help="ONNX Runtime threads (default: all cores)")
    t.set_defaults(func=cmd_table)

    a = sub.add_parser(
        "ablation", help="train and evaluate the five augmentation configs", formatter_class=fmt
    )
    a.add_argument(
        "--out", type=Path, default=Path("runs/ablation"), help="run folder (data, models, report)"
    )
    a.add_argument("--images", type=int, default=240, help="synthetic DVM-CAR training images (lsp-synth)")
    a.add_argument("--eval-frames", type=int, default=24, help="synthetic KITTI-format evaluation frames")
    a.add_argument("--image-size", type=int, default=64, help="LSP input size (px)")
    a.add_argument("--epochs", type=int, default=3, help="training epochs per config (same for all)")
    a.add_argument("--batch-size", type=int, default=16, help="training batch size")
    a.add_argument("--backbone", default="convnextv2_atto", help="timm backbone name (lsp-train's)")
    a.add_argument("--lr", type=float, default=None, help="peak learning rate (default: lsp.train's)")
    a.add_argument("--lr-end", type=float, default=None, help="final learning rate (default: lsp.train's)")
    a.add_argument("--warmup-epochs", type=float, default=0.5, help="linear warm-up epochs")
    a.add_argument("--seed", type=int, default=0, help="seed of the generated training and evaluation sets")
    a.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=[0, 1, 2],
        help="training seeds; every config is trained once per seed (mean ± std in the report)",
    )
    a.add_argument("--threads", type=int, default=None, help="torch / ONNX Runtime threads")
    a.add_argument(
        "--dvm-data", type=Path, default=None, help="existing DVM-CAR-layout set (skips lsp-synth)"
    )
    a.add_argument(
        "--eval-data", type=Path, default=None, help="existing KITTI-format set (skips fumet-synth)"
    )
    a.add_argument("--only", nargs="*", default=None, help="run only these configs (names as in the table)")
    a.set_defaults(func=cmd_ablation)

    # Listed for --help; main() hands every argument after "speed" to benchmarks.speed unchanged.
    sub.add_parser("speed", help="run benchmarks.speed (all further flags go to it; see its --help)")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["speed"]:
        return run_speed(argv[1:])
    args = build_parser().parse_args(argv)
    configure_logging(logging.DEBUG if args.verbose else logging.INFO)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
