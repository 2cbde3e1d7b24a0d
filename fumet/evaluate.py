"""``fumet-eval`` and ``fumet-export-gt``: depth metrics of a ``fumet-train`` checkpoint.

``fumet-eval`` predicts depth for every frame of a split part, resizes it to the ground truth's
size, and reports the seven standard metrics plus absolute error (``abs_m``, metres), without and
with per-image median scaling, depths capped to [1e-3, 80] m, and the scale ratio
median(GT)/median(pred) (1.0 for a perfectly metric network). Ground truth comes from a
``gt_depths.npz`` (``fumet-export-gt`` from KITTI velodyne, or Monodepth2's own file) or, without
``--gt``, from the synthetic ``depth_gt_02/<frame>.npy`` beside each sequence.

Examples::

    fumet-export-gt --data-path data/kitti --split eigen --out data/kitti/gt_depths.npz
    fumet-eval --data-path data/kitti --checkpoint runs/fumet/last.pt --split eigen \\
        --gt data/kitti/gt_depths.npz --garg-crop --out runs/fumet/eval
    fumet-eval --data-path data/synth --checkpoint runs/synth/last.pt --split synth --out runs/synth/eval
"""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Subset
from tqdm.auto import tqdm

from fumet.data import NO_AUGMENT, CityscapesPreprocessedDataset, KittiRawDataset, MonoFrameDataset
from fumet.data.kitti_raw import parse_kitti_split
from fumet.data.splits import read_split_lines, resolve_split_dir
from fumet.depth_metrics import METRIC_NAMES, CropName, ImageResult, evaluate_image, summarise
from fumet.networks import DepthNet, disp_to_depth
from lsp.cli import HelpFormatter, configure_logging

log = logging.getLogger("fumet.evaluate")


# --- ground truth -----------------------------------------------------------------------------


def save_gt_file(path: Path, depths: Sequence[np.ndarray], keys: Sequence[str]) -> None:
    """Write ground-truth maps as ``depth_000000``, ... float32 arrays plus their frame ``keys``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"depth_{i:06d}": np.asarray(d, np.float32) for i, d in enumerate(depths)}
    np.savez_compressed(path, keys=np.array(list(keys)), **arrays)


def load_gt_file(path: Path) -> list[np.ndarray]:
    """Ground-truth maps in split order from our format or Monodepth2's (object array ``data``)."""
    with np.load(path, allow_pickle=False) as npz:
        names = sorted(n for n in npz.files if n.startswith("depth_"))
        if names:
            return [np.asarray(npz[n], np.float32) for n in names]
        has_data = "data" in npz.files
    if not has_data:
        raise ValueError(f"{path}: neither depth_XXXXXX keys nor Monodepth2's 'data' array")
    # Monodepth2's export_gt_depth stores an object array, which only pickle can read.
    with np.load(path, allow_pickle=True) as npz:
        return [np.asarray(d, np.float32) for d in npz["data"]]


def synthetic_gt(dataset: KittiRawDataset, index: int) -> np.ndarray:
    """The synthetic world's ground truth of a frame: float32 z metres, 0 = none."""
    path = dataset.depth_gt_path(dataset.records[index])
    if not path.is_file():
        raise FileNotFoundError(
            f"no ground truth for frame {dataset.records[index].key!r}: {path} (pass --gt)"
        )
    return np.load(path).astype(np.float32)


# --- prediction -------------------------------------------------------------------------------


def eval_dataset(
    cfg_dataset: str, data_path: Path, split: str, part: str, size: tuple[int, int]
) -> MonoFrameDataset:
    """The frames of a split part at the network's input size, without augmentation or masks."""
    split_dir = resolve_split_dir(data_path, split)
    common = {"size": size, "frame_offsets": (0,), "augment": NO_AUGMENT, "require_masks": False}
    if cfg_dataset == "cityscapes":
        return CityscapesPreprocessedDataset.from_split(data_path, split_dir, part, **common)
    return KittiRawDataset.from_split(data_path, split_dir, part, **common)


@torch.no_grad()
def predict_depth(
    net: DepthNet, images: torch.Tensor, min_depth_m: float, max_depth_m: float
) -> torch.Tensor:
    """Depth (B, 1, H, W) metres at the input size from images (B, 3, H, W) in [0, 1]."""
    disp = net(images)[("disp", 0)].float()
    return disp_to_depth(disp, min_depth_m, max_depth_m)[1]


def resize_depth(depth: torch.Tensor, size_hw: tuple[int, int]) -> np.ndarray:
    """Resize one depth map (1, H, W) to (H', W') through its disparity (as Monodepth2), float32."""
    disp = 1.0 / depth.clamp_min(1e-6)
    disp = F.interpolate(disp[None], size=size_hw, mode="bilinear", align_corners=False)[0, 0]
    return (1.0 / disp).cpu().numpy().astype(np.float32)


def default_crop(split: str) -> CropName:
    """Garg crop on the Eigen split (the standard benchmark), none elsewhere."""
    return "garg" if split.startswith("eigen") else "none"


def evaluate(
    net: DepthNet,
    dataset: MonoFrameDataset,
    gt_depths: Sequence[np.ndarray] | None,
    crop: CropName = "none",
    min_depth_m: float = 1e-3,
    max_depth_m: float = 80.0,
    net_depth_range: tuple[float, float] = (0.1, 100.0),
    batch_size: int = 4,
    device: str | torch.device = "cpu",
    show_progress: bool = True,
) -> dict[str, Any]:
    """Metrics of ``net`` over ``dataset`` (see the module docstring); ``gt_depths`` None = synthetic."""
    if gt_depths is not None and len(gt_depths) != len(dataset):
        raise ValueError(f"{len(gt_depths)} ground-truth maps for {len(dataset)} frames")
    net = net.to(device).eval()
    results: list[ImageResult] = []
    skipped = 0
    loader = DataLoader(Subset(dataset, range(len(dataset))), batch_size=batch_size)
    for batch in tqdm(loader, desc="evaluating", disable=not show_progress):
        depth = predict_depth(net, batch["image"][:, 0].to(device), *net_depth_range)
        for j, index in enumerate(batch["index"].tolist()):
            gt = gt_depths[index] if gt_depths is not None else synthetic_gt(dataset, index)  # type: ignore[arg-type]
            pred = resize_depth(depth[j], gt.shape)
            res = evaluate_image(gt, pred, crop, min_depth_m, max_depth_m)
            if res is None:
                skipped += 1
            else:
                results.append(res)
    if not results:
        raise RuntimeError("no frame had valid ground truth")
    summary = summarise(results)
    summary.update({"crop": crop, "min_depth_m": min_depth_m, "max_depth_m": max_depth_m, "skipped": skipped})
    return summary


def markdown_report(summary: dict[str, Any], title: str) -> str:
    """The metrics as a markdown table (lower is better for the first five and abs_m)."""
    head = "| scaling | " + " | ".join(METRIC_NAMES) + " |"
    sep = "|---" * (len(METRIC_NAMES) + 1) + "|"
    rows = [
        f"| {label} | " + " | ".join(f"{summary[key][m]:.3f}" for m in METRIC_NAMES) + " |"
        for label, key in (("none (metric)", "raw"), ("per-image median", "median_scaled"))
    ]
    return "\n".join(
        [
            f"# {title}",
            "",
            f"{summary['n_images']} images, crop {summary['crop']}, depth cap "
            f"[{summary['min_depth_m']:g}, {summary['max_depth_m']:g}] m; scale ratio "
            f"median(GT)/median(pred): "
            f"{summary['scale_ratio_median']:.3f} (std {summary['scale_ratio_std']:.3f}).",
            "",
            head,
            sep,
            *rows,
            "",
        ]
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fumet-eval",
        description="Depth metrics of a fumet-train checkpoint, without and with median scaling.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--data-path", type=Path, required=True, help="dataset root")
    p.add_argument("--checkpoint", type=Path, required=True, help="fumet-train checkpoint (last.pt)")
    p.add_argument("--split", required=True, help="split name (splits/NAME/<part>_files.txt) or folder")
    p.add_argument("--part", default="test", choices=("train", "val", "test"), help="split part")
    p.add_argument(
        "--dataset", default=None, choices=("kitti", "cityscapes"), help="loader (default: the checkpoint's)"
    )
    p.add_argument("--gt", type=Path, default=None, help="gt_depths.npz (default: synthetic depth_gt_02)")
    crop = p.add_mutually_exclusive_group()
    crop.add_argument(
        "--garg-crop", dest="crop", action="store_const", const="garg",
        help="Garg crop (the default on splits named eigen*; none elsewhere)",
    )  # fmt: skip
    crop.add_argument("--eigen-crop", dest="crop", action="store_const", const="eigen", help="Eigen crop")
    crop.add_argument("--no-crop", dest="crop", action="store_const", const="none", help="whole image")
    p.set_defaults(crop=None)
    p.add_argument("--min-depth", type=float, default=1e-3, help="depth cap, lower (m)")
    p.add_argument("--max-depth", type=float, default=80.0, help="depth cap, upper (m)")
    p.add_argument("--batch-size", type=int, default=4, help="frames per forward pass")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--max-frames", type=int, default=None, help="evaluate only the first N frames")
    p.add_argument(
        "--metric-scale", default="inference", choices=("inference", "trained"),
        help="with --scale-parameter: the scale refitted by --scale-calibration (inference, the trained "
        "one without a refit) or the trained one",
    )  # fmt: skip
    p.add_argument("--out", type=Path, default=None, help="folder for eval.json and eval.md")
    return p


def run_eval(argv: list[str] | None = None) -> dict[str, Any]:
    """``fumet-eval`` as a function: prints the markdown table, writes ``--out``, returns the summary."""
    from fumet.train import load_depth_model

    args = build_parser().parse_args(argv)
    device = ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device
    net, cfg = load_depth_model(args.checkpoint, device, metric_scale=args.metric_scale)
    dataset = eval_dataset(
        args.dataset or cfg.dataset, args.data_path, args.split, args.part, (cfg.width, cfg.height)
    )
    gt = load_gt_file(args.gt) if args.gt else None
    if args.max_frames is not None:
        dataset.records = dataset.records[: args.max_frames]
        gt = gt[: args.max_frames] if gt is not None else None
    crop: CropName = args.crop or default_crop(args.split)
    summary = evaluate(
        net, dataset, gt, crop, args.min_depth, args.max_depth, (cfg.min_depth_m, cfg.max_depth_m),
        args.batch_size, device,
    )  # fmt: skip
    summary.update({"checkpoint": str(args.checkpoint), "split": args.split, "part": args.part,
                    "metric_scale": args.metric_scale})  # fmt: skip
    report = markdown_report(summary, f"fumet-eval: {args.checkpoint} on {args.split}/{args.part}")
    print(report)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "eval.json").write_text(json.dumps(summary, indent=2) + "\n")
        (args.out / "eval.md").write_text(report)
    return summary


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``fumet-eval``."""
    configure_logging()
    run_eval(argv)


# --- fumet-export-gt --------------------------------------------------------------------------


def build_export_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fumet-export-gt",
        description="Ground-truth depth of a KITTI split from velodyne scans (Monodepth2's export_gt_depth), "
        "or from the synthetic depth_gt_02 maps.",
        formatter_class=HelpFormatter,
    )
    p.add_argument(
        "--data-path", type=Path, required=True, help="KITTI raw root (with calib and velodyne_points)"
    )
    p.add_argument("--split", required=True, help="split name or folder (e.g. eigen)")
    p.add_argument("--part", default="test", choices=("train", "val", "test"), help="split part")
    p.add_argument(
        "--out", type=Path, default=None, help="output .npz (default <data-path>/gt_depths_<split>.npz)"
    )
    p.add_argument(
        "--source", default="velodyne", choices=("velodyne", "synthetic"), help="where depth comes from"
    )
    p.add_argument(
        "--vel-depth",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="store velodyne x (Monodepth2's Eigen GT) instead of camera z",
    )
    return p


def export_gt(argv: list[str] | None = None) -> Path:
    """``fumet-export-gt`` as a function: writes the ground-truth file and returns its path."""
    from fumet.velodyne import kitti_gt_depth

    args = build_export_parser().parse_args(argv)
    split_dir = resolve_split_dir(args.data_path, args.split)
    records = parse_kitti_split(read_split_lines(split_dir, args.part))
    depths = []
    for rec in tqdm(records, desc="ground truth"):
        camera = 2 if rec.side == "l" else 3
        if args.source == "velodyne":
            depths.append(kitti_gt_depth(args.data_path, rec.folder, rec.frame_index, camera, args.vel_depth))
        else:
            path = args.data_path / rec.folder / f"depth_gt_0{camera}" / f"{rec.frame_index:010d}.npy"
            depths.append(np.load(path).astype(np.float32))
    out = args.out or args.data_path / f"gt_depths_{Path(args.split).name}.npz"
    save_gt_file(out, depths, [r.key for r in records])
    print(f"wrote {len(depths)} ground-truth maps to {out}")
    return out


def export_gt_main(argv: list[str] | None = None) -> None:
    """Entry point of ``fumet-export-gt``."""
    export_gt(argv)


if __name__ == "__main__":
    main()
