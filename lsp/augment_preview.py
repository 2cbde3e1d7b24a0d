"""``lsp-augment-preview``: a PNG grid showing what each LSP augmentation does to DVM-CAR images.

One row per image, one column per augmentation (original, colour, blur, beam, instance, truncation,
all together); every cell is what the network sees before normalisation: the augmented crop passed
through ``lsp.preprocess.whiten_and_letterbox``.

    lsp-augment-preview --data-root /data/DVM-CAR --out runs/augment_grid.png --n 6 --seed 0
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

import albumentations as A
import cv2
import numpy as np
from PIL import Image
from tqdm import tqdm

from lsp.augment import (
    AugmentConfig,
    BeamOcclusion,
    InstanceOcclusion,
    Truncation,
    build_augmentations,
    reseed,
)
from lsp.cli import HelpFormatter, configure_logging
from lsp.data.dvmcar import DvmCarDataset, load_records, sample_seed
from lsp.preprocess import whiten_and_letterbox

log = logging.getLogger("lsp.augment_preview")


def preview_columns(config: AugmentConfig | None = None) -> list[tuple[str, A.Compose | None]]:
    """(title, pipeline) per grid column; single-augmentation columns apply theirs with p = 1."""
    cfg = config or AugmentConfig()
    return [
        ("original", None),
        ("colour", A.Compose([A.ColorJitter(cfg.brightness, cfg.contrast, cfg.saturation, cfg.hue, p=1.0)])),
        ("blur", A.Compose([A.GaussianBlur(blur_limit=cfg.blur_limit, p=1.0)])),
        ("beam", A.Compose([BeamOcclusion(p=1.0)])),
        ("instance", A.Compose([InstanceOcclusion(p=1.0)])),
        ("truncation", A.Compose([Truncation(p=1.0)])),
        ("all", build_augmentations(cfg)),
    ]


#: What each column shows, for the legend under the grid.
COLUMN_LEGEND = {
    "original": "the crop as prepared for the network: mask whitened outside, letterboxed",
    "colour": "brightness, contrast, saturation and hue jitter",
    "blur": "Gaussian blur",
    "beam": "bars across the car (poles, trunks) cut its mask into pieces",
    "instance": "a vehicle- or person-shaped occluder in front; its region leaves the mask",
    "truncation": "the car shifted so part of it leaves the frame (image edge)",
    "all": "the training pipeline: every augmentation with its own probability",
}


def render_grid(
    samples: Sequence[tuple[np.ndarray, np.ndarray]],
    columns: Sequence[tuple[str, A.Compose | None]],
    cell_px: int = 160,
    seed: int = 0,
) -> np.ndarray:
    """RGB uint8 grid of the letterboxed, whitened augmented crops: a header of column titles, one
    row per sample, and a legend saying what each column does."""
    header_px, line_px = 24, 18
    legend = [f"{title}: {COLUMN_LEGEND[title]}" for title, _ in columns if title in COLUMN_LEGEND]
    legend_px = 8 + line_px * len(legend)
    height = header_px + len(samples) * cell_px + legend_px
    grid = np.full((height, len(columns) * cell_px, 3), 255, np.uint8)
    for k, text in enumerate(legend):
        y = header_px + len(samples) * cell_px + 4 + line_px * (k + 1) - 5
        cv2.putText(grid, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    for c, (title, _) in enumerate(columns):
        cv2.putText(
            grid, title, (c * cell_px + 6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA
        )
    for r, (image, mask) in enumerate(tqdm(samples, desc="preview", unit="img")):
        for c, (_, pipeline) in enumerate(columns):
            img, m = image, mask
            if pipeline is not None:
                reseed(pipeline, sample_seed(seed, c, r))
                out = pipeline(image=image, mask=mask.astype(np.uint8))
                img, m = out["image"], out["mask"].astype(bool)
            y0, x0 = header_px + r * cell_px, c * cell_px
            cell = (
                whiten_and_letterbox(img, m, cell_px - 4)
                if m.any()
                else np.full((cell_px - 4,) * 2 + (3,), 200, np.uint8)
            )
            grid[y0 + 2 : y0 + cell_px - 2, x0 + 2 : x0 + cell_px - 2] = cell
            cv2.rectangle(grid, (x0, y0), (x0 + cell_px - 1, y0 + cell_px - 1), (210, 210, 210), 1)
    return grid


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lsp-augment-preview",
        description="Write a PNG grid of examples of each LSP augmentation on DVM-CAR images.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--data-root", type=Path, required=True, help="unzipped DVM-CAR release")
    p.add_argument("--out", type=Path, required=True, help="output PNG path")
    p.add_argument("--n", type=int, default=6, help="number of images (grid rows)")
    p.add_argument("--seed", type=int, default=0, help="picks the images and the augmentation draws")
    p.add_argument("--cell-px", type=int, default=160, help="side of one grid cell in pixels")
    return p


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    configure_logging()
    records = load_records(args.data_root)
    rng = np.random.default_rng(args.seed)
    picks = rng.choice(len(records), size=min(args.n, len(records)), replace=False)
    dataset = DvmCarDataset([records[i] for i in sorted(picks)])
    samples = [dataset[i][:2] for i in range(len(dataset))]
    grid = render_grid(samples, preview_columns(), cell_px=args.cell_px, seed=args.seed)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(grid).save(args.out)
    log.info("wrote %s (%d images x %d columns)", args.out, len(samples), len(preview_columns()))


if __name__ == "__main__":
    main()
