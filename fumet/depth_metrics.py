"""Depth evaluation as pure functions (numpy): the seven standard metrics plus absolute error.

Conventions follow Monodepth2's ``evaluate_depth``: metrics per image on the valid ground-truth
pixels inside the crop, predictions optionally median-scaled per image, clipped to
[``min_depth_m``, ``max_depth_m``], then averaged over images.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

METRIC_NAMES: tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "abs_m")
CropName = Literal["garg", "eigen", "none"]

# Fractions of (height, height, width, width) that bound the evaluated region.
CROPS: dict[str, tuple[float, float, float, float]] = {
    "garg": (0.40810811, 0.99189189, 0.03594771, 0.96405229),
    "eigen": (0.3324324, 0.91351351, 0.0359477, 0.96405229),
}


def compute_depth_metrics(gt_m: np.ndarray, pred_m: np.ndarray) -> dict[str, float]:
    """The standard depth metrics between matching valid depths.

    Args:
        gt_m: ground-truth depths (N,) metres, all > 0.
        pred_m: predicted depths (N,) metres, all > 0.

    Returns:
        ``abs_rel`` mean(|gt - pred| / gt), ``sq_rel`` mean((gt - pred)^2 / gt), ``rmse`` (m),
        ``rmse_log``, ``a1``/``a2``/``a3`` fractions with max(gt/pred, pred/gt) below 1.25, 1.25^2,
        1.25^3, and ``abs_m`` mean |pred - gt| in metres.
    """
    gt = np.asarray(gt_m, np.float64).reshape(-1)
    pred = np.asarray(pred_m, np.float64).reshape(-1)
    if gt.shape != pred.shape:
        raise ValueError(f"gt has {gt.size} values but pred has {pred.size}")
    if gt.size == 0:
        raise ValueError("no valid pixel to evaluate")
    if (gt <= 0).any() or (pred <= 0).any():
        raise ValueError("depths must be positive (mask and clip before calling)")
    thresh = np.maximum(gt / pred, pred / gt)
    diff = gt - pred
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "sq_rel": float(np.mean(diff**2 / gt)),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25**2)),
        "a3": float(np.mean(thresh < 1.25**3)),
        "abs_m": float(np.mean(np.abs(diff))),
    }


def crop_mask(height_px: int, width_px: int, crop: CropName = "none") -> np.ndarray:
    """Bool (H, W) region evaluated: the Garg or Eigen crop, or everything."""
    mask = np.zeros((height_px, width_px), bool)
    if crop == "none":
        mask[:] = True
        return mask
    if crop not in CROPS:
        raise ValueError(f"crop must be one of garg, eigen, none; got {crop!r}")
    t, b, left, r = CROPS[crop]
    y0, y1 = int(t * height_px), int(b * height_px)
    x0, x1 = int(left * width_px), int(r * width_px)
    mask[y0:y1, x0:x1] = True
    return mask


@dataclass(frozen=True)
class ImageResult:
    """One image: metrics without scaling, with per-image median scaling, and the ratio used."""

    raw: dict[str, float]
    median_scaled: dict[str, float]
    ratio: float
    n_pixels: int


def evaluate_image(
    gt_depth_m: np.ndarray,
    pred_depth_m: np.ndarray,
    crop: CropName = "none",
    min_depth_m: float = 1e-3,
    max_depth_m: float = 80.0,
) -> ImageResult | None:
    """Metrics of one depth map against ground truth of the same size (H, W); 0 in gt = no value.

    The ratio is median(gt) / median(pred) over the valid pixels. Returns ``None`` when no pixel
    is valid.
    """
    if gt_depth_m.shape != pred_depth_m.shape:
        raise ValueError(f"gt is {gt_depth_m.shape} but pred is {pred_depth_m.shape}; resize first")
    valid = (gt_depth_m > min_depth_m) & (gt_depth_m < max_depth_m) & crop_mask(*gt_depth_m.shape, crop)
    valid &= np.isfinite(pred_depth_m)
    if not valid.any():
        return None
    gt = gt_depth_m[valid].astype(np.float64)
    pred = pred_depth_m[valid].astype(np.float64)
    ratio = float(np.median(gt) / np.median(pred))
    raw = compute_depth_metrics(gt, np.clip(pred, min_depth_m, max_depth_m))
    scaled = compute_depth_metrics(gt, np.clip(pred * ratio, min_depth_m, max_depth_m))
    return ImageResult(raw, scaled, ratio, int(valid.sum()))


def mean_metrics(rows: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Per-metric mean over images."""
    rows = list(rows)
    if not rows:
        raise ValueError("no image to average")
    return {name: float(np.mean([r[name] for r in rows])) for name in METRIC_NAMES}


def summarise(results: Sequence[ImageResult]) -> dict[str, object]:
    """Means over images with and without median scaling, and the scale ratios' median and std."""
    ratios = np.array([r.ratio for r in results])
    return {
        "n_images": len(results),
        "raw": mean_metrics(r.raw for r in results),
        "median_scaled": mean_metrics(r.median_scaled for r in results),
        "scale_ratio_median": float(np.median(ratios)),
        "scale_ratio_std": float(np.std(ratios / np.median(ratios))),
    }
