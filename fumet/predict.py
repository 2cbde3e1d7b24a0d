"""``fumet-predict``: metric depth maps of images with a trained FUMET depth network.

The counterpart of Monodepth2's ``test_simple``: for every image (files, or folders of them) it
writes ``<stem>_depth.npy`` (float32 metres at the image's own size), ``<stem>_depth.png`` (the
inverse depth colour-mapped with magma, near bright, far dark, the range clipped at the 95th
percentile as Monodepth2 does) and, with ``--figure``, ``<stem>_figure.png``: the image above its
depth map with a colour bar in metres.

The network sees the image resized to the checkpoint's training size (Lanczos, as Monodepth2);
its depth is resized back through the disparity. A checkpoint trained without FUMET's losses
(plain Monodepth2, ``alpha = beta = 0``) has no metric scale, and the log says so.

    fumet-predict --checkpoint runs/fumet/last.pt --out depth/ frames/ car.png
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError
from tqdm.auto import tqdm

from fumet.evaluate import predict_depth, resize_depth
from lsp.cli import HelpFormatter, configure_logging

log = logging.getLogger("fumet.predict")

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")


@dataclass(frozen=True)
class Prediction:
    """One image's outputs: where they were written and the depth range (metres)."""

    image: Path
    npy: Path
    png: Path
    figure: Path | None
    min_depth_m: float
    median_depth_m: float
    max_depth_m: float


def find_images(inputs: Iterable[Path]) -> list[Path]:
    """Image files among ``inputs``: files as given, folders searched (not recursively), sorted."""
    found: list[Path] = []
    for path in inputs:
        if path.is_dir():
            found += sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        elif path.is_file():
            found.append(path)
        else:
            raise FileNotFoundError(f"input {path}: no such file or folder")
    if not found:
        raise ValueError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {', '.join(map(str, inputs))}")
    return found


def colour_map(depth_m: np.ndarray, percentile: float = 95.0, cmap: str = "magma") -> np.ndarray:
    """(H, W) depth in metres -> (H, W, 3) uint8: inverse depth, normalised to its min..percentile."""
    import matplotlib

    disp = 1.0 / np.clip(depth_m, 1e-6, None)
    lo, hi = float(disp.min()), float(np.percentile(disp, percentile))
    norm = np.clip((disp - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    rgba = matplotlib.colormaps[cmap](norm)
    return (rgba[..., :3] * 255.0 + 0.5).astype(np.uint8)


def save_figure(path: Path, image: Image.Image, depth_m: np.ndarray, title: str, cmap: str = "magma") -> None:
    """The image above its depth map, with a colour bar in metres (log-spaced, near at the top)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    h, w = depth_m.shape
    lo, hi = float(np.percentile(depth_m, 1)), float(np.percentile(depth_m, 99))
    fig, axes = plt.subplots(2, 1, figsize=(8, 8 * h / w * 2 + 0.6), constrained_layout=True)
    axes[0].imshow(image)
    axes[0].set_title(title, fontsize=9)
    shown = axes[1].imshow(
        depth_m, cmap=f"{cmap}_r", norm=LogNorm(vmin=max(lo, 1e-3), vmax=max(hi, lo * 1.01))
    )
    axes[1].set_title("metric depth", fontsize=9)
    for ax in axes:
        ax.set_axis_off()
    bar = fig.colorbar(shown, ax=axes[1], orientation="horizontal", fraction=0.08, pad=0.02)
    bar.set_label("depth (m)")
    # Plain numbers at 1-2-5 steps (log colour bars default to crowded 10^x labels).
    bar.ax.xaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    bar.ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    bar.ax.xaxis.set_minor_formatter(NullFormatter())
    fig.savefig(path, dpi=100)
    plt.close(fig)


def predict_images(
    checkpoint: Path,
    images: Sequence[Path],
    out: Path,
    device: str = "auto",
    figure: bool = False,
    show_progress: bool = True,
) -> list[Prediction]:
    """Write the depth outputs of ``images`` into ``out``; returns what was written."""
    from fumet.train import load_depth_model

    if not checkpoint.is_file():
        raise FileNotFoundError(f"--checkpoint {checkpoint}: no such file")
    dev = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device
    net, cfg = load_depth_model(checkpoint, dev)
    if cfg.alpha == 0 and cfg.beta == 0:
        log.warning(
            "%s was trained without FUMET's losses (alpha = beta = 0): its depth has no metric scale",
            checkpoint,
        )
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for path in tqdm(images, desc="depth maps", unit="image", disable=not show_progress):
        try:
            with Image.open(path) as im:
                image = im.convert("RGB")
        except (UnidentifiedImageError, OSError) as e:
            raise ValueError(f"{path}: not a readable image ({e})") from None
        small = image.resize((cfg.width, cfg.height), Image.Resampling.LANCZOS)
        x = torch.from_numpy(np.asarray(small, np.float32) / 255.0).permute(2, 0, 1)[None].to(dev)
        depth = predict_depth(net, x, cfg.min_depth_m, cfg.max_depth_m)[0]
        depth_m = resize_depth(depth, (image.height, image.width))
        stem = out / path.stem
        npy, png = stem.with_name(f"{path.stem}_depth.npy"), stem.with_name(f"{path.stem}_depth.png")
        np.save(npy, depth_m)
        Image.fromarray(colour_map(depth_m)).save(png)
        fig_path = None
        if figure:
            fig_path = stem.with_name(f"{path.stem}_figure.png")
            save_figure(fig_path, image, depth_m, f"{path.name}  ({checkpoint.name})")
        result = Prediction(
            image=path,
            npy=npy,
            png=png,
            figure=fig_path,
            min_depth_m=float(depth_m.min()),
            median_depth_m=float(np.median(depth_m)),
            max_depth_m=float(depth_m.max()),
        )
        results.append(result)
        log.info(
            "%s: depth %.2f / %.2f / %.2f m (min / median / max) -> %s",
            path.name, result.min_depth_m, result.median_depth_m, result.max_depth_m, png,
        )  # fmt: skip
    return results


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fumet-predict",
        description="Metric depth maps (.npy in metres, colour-mapped .png) of images, from a fumet-train "
        "checkpoint.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("inputs", nargs="+", type=Path, help="image files or folders of images")
    p.add_argument(
        "--checkpoint", type=Path, required=True, help="a fumet-train checkpoint (last.pt, best.pt)"
    )
    p.add_argument("--out", type=Path, required=True, help="folder for the outputs")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    p.add_argument(
        "--figure", action="store_true", help="also write <stem>_figure.png with a colour bar in metres"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``fumet-predict``."""
    configure_logging()
    args = build_parser().parse_args(argv)
    try:
        images = find_images(args.inputs)
        predict_images(args.checkpoint, images, args.out, args.device, args.figure, not args.no_progress)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"fumet-predict: error: {e}") from None
