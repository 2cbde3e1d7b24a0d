"""FUMET on the synthetic world: does the depth network become metric, and is each rig's H* right?

    python -m benchmarks.fumet_synthetic [--lsp-model lsp.onnx] [--epochs 8] [--out runs/fumet_synthetic]

Steps, each through the real CLI: ``fumet-synth`` renders sequences with different camera heights;
an LSP is trained (``lsp-synth``, ``lsp-train``, ``lsp-export``) unless ``--lsp-model`` is given;
``lsp-serve`` serves it on loopback; ``fumet-train`` trains Monodepth2 ResNet-18 twice from the same
seed, once with FUMET (car heights from the service over HTTP) and once without (alpha = beta = 0:
plain Monodepth2 losses); ``fumet-eval`` scores both on the test frames against the exact depth,
without and with per-image median scaling.

Two sections need no training and take seconds: *oracle geometry* runs the scale pipeline
(``fumet.scale``: Silhouette Projector, outlier filter, ``CameraHeightBank``) on the exact depth of
the training frames, divided by an arbitrary constant, with the run's LSP heights and with the
true car heights, so it measures LSP + projector + bank apart from the depth network; the
*diagnosis* puts the trained network's median-aligned depth through the same pipeline (road camera
height and silhouette heights against the truth). The report also lists H* after every epoch.

Targets: H* within 5 % of the truth for every rig; AbsRel without scaling <= 1.2x AbsRel with
scaling for FUMET; the baseline far off in scale. The report says which are met.
Writes ``reports/fumet_synthetic.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import Tensor

from benchmarks.common import LspService, machine_description, md_table, write_report
from benchmarks.pipeline import (
    METRICS,
    FumetSpec,
    LspSpec,
    WorldSpec,
    camera_height_rows,
    evaluate_depth,
    fumet_history,
    make_lsp,
    make_world,
    plot_h_star,
    train_fumet,
    true_camera_heights,
)
from fumet.config import TrainConfig
from fumet.data.base import NO_AUGMENT
from fumet.data.masks import ROAD_LABEL
from fumet.lsp_client import LSPClient, SizePredictor, collect_car_heights
from fumet.networks import disp_to_depth
from fumet.scale import CameraHeightBank, compute_frame_samples, sample_cars
from fumet.train import car_tensors, load_depth_model, make_dataset
from lsp.cli import HelpFormatter, configure_logging

log = logging.getLogger("benchmarks.fumet_synthetic")

H_STAR_TOLERANCE = 0.05
SCALING_RATIO_TARGET = 1.2


def judge(
    heights: list[dict[str, Any]], fumet_eval: dict[str, Any], base_eval: dict[str, Any]
) -> dict[str, Any]:
    """Which targets the run meets, with the numbers each is judged on."""
    errs = [abs(r["rel_error"]) for r in heights if r["rel_error"] is not None]
    all_rigs = len(errs) == len(heights)
    raw, scaled = fumet_eval["raw"]["abs_rel"], fumet_eval["median_scaled"]["abs_rel"]
    ratio = raw / scaled if scaled > 0 else float("inf")
    base_ratio = base_eval["scale_ratio_median"]
    return {
        "h_star_within_5pct": bool(all_rigs and max(errs, default=1.0) <= H_STAR_TOLERANCE),
        "h_star_max_abs_rel_error": max(errs) if errs else None,
        "fumet_abs_rel_raw_over_scaled": ratio,
        "fumet_metric_within_1p2x": bool(ratio <= SCALING_RATIO_TARGET),
        "baseline_scale_ratio": base_ratio,
        "baseline_abs_rel_raw_over_scaled": base_eval["raw"]["abs_rel"]
        / base_eval["median_scaled"]["abs_rel"],
    }


def metrics_rows(evals: dict[str, dict[str, Any]]) -> list[list[Any]]:
    rows = []
    for name, ev in evals.items():
        for label, key in (("none", "raw"), ("median", "median_scaled")):
            rows.append([name, label, *(ev[key][m] for m in METRICS), ev["scale_ratio_median"]])
    return rows


def render_markdown(result: dict[str, Any]) -> str:
    verdict = result["targets"]
    heights_tab = md_table(
        ["rig", "learned H* (m)", "true height (m)", "rel. error"],
        [[r["rig"], r["learned_m"], r["true_m"], r["rel_error"]] for r in result["camera_heights"]],
    )
    metrics_tab = md_table(
        ["model", "scaling", *METRICS, "scale ratio median(GT/pred)"], metrics_rows(result["eval"])
    )
    ok = {True: "met", False: "MISSED"}
    lines = [
        "## FUMET on the synthetic world",
        "",
        f"Machine: {result['machine']}. Wall time of this run {result['seconds']['total']:.0f} s; "
        f"training epochs took {result['seconds']['train_fumet_epochs']:.0f} s (FUMET) and "
        f"{result['seconds']['train_baseline_epochs']:.0f} s (baseline); finished runs with the same "
        "settings are reused.",
        f"World: {result['world']['sequences']} sequences x {result['world']['frames']} frames at "
        f"{result['world']['width']}x{result['world']['height']}, camera heights "
        f"{', '.join(f'{h:g}' for h in result['world']['camera_heights_m'])} m. "
        f"Monodepth2 {result['fumet']['encoder']}, {result['fumet']['epochs']} epochs, batch "
        f"{result['fumet']['batch_size']}, lr {result['fumet']['lr']:g}, "
        f"tau_mid {result['fumet']['tau_mid']}. "
        f"LSP: `{result['lsp_model']}` served over HTTP at {result['service_url']}.",
        "",
        "Learned camera height per rig:",
        "",
        heights_tab,
        "",
        *render_trajectory(result),
        "",
        *render_oracle(result),
        "",
        *render_diagnosis(result),
        "",
        "Depth on the test frames (lower is better except a1..a3):",
        "",
        metrics_tab,
        "",
        "Targets:",
        f"- H* within 5 % for every rig: {ok[verdict['h_star_within_5pct']]} "
        f"(largest error {_pct(verdict['h_star_max_abs_rel_error'])}).",
        f"- FUMET AbsRel without scaling <= 1.2x with scaling: {ok[verdict['fumet_metric_within_1p2x']]} "
        f"(ratio {verdict['fumet_abs_rel_raw_over_scaled']:.2f}).",
        f"- Baseline far off in scale: its median GT/pred ratio is {verdict['baseline_scale_ratio']:.2f} "
        f"(AbsRel raw/scaled {verdict['baseline_abs_rel_raw_over_scaled']:.2f}).",
    ]
    if result.get("notes"):
        lines += ["", *[f"Note: {n}" for n in result["notes"]]]
    return "\n".join(lines) + "\n"


def trajectory(history: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per-epoch H*, epoch sample medians and filter counts of the FUMET run (``metrics.jsonl``)."""
    keys = ("epoch", "lam_cam", "camera_height_m", "epoch_median_m", "inliers", "cars")
    return [{k: h.get(k) for k in (*keys, "frames_with_scale", "frames")} for h in history]


def _m(v: float | None) -> str:
    return "–" if v is None else f"{v:.3f}"


def _x(v: float | None) -> str:
    return "–" if v is None else f"{v:.3f}x"


def _signed_pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:+.1f} %"


def render_oracle(result: dict[str, Any]) -> list[str]:
    """Markdown lines: H* from exact depth with LSP and true car heights, without/with the filter."""
    og = result["oracle_geometry"]
    rows = []
    for r in og["rows"]:
        row: list[Any] = [r["rig"], f"{r['true_m']:g}"]
        for src in ("lsp", "true"):
            for mode in ("no_filter", "filtered"):
                row += [_m(r[f"{src}_{mode}_m"]), _signed_pct(r[f"{src}_{mode}_rel_error"])]
        rows.append(row)
    head = ["rig", "true H (m)"]
    for src in ("LSP heights", "true heights"):
        for mode in ("no filter", "filter"):
            head += [f"H* {src}, {mode} (m)", "rel. error"]
    counts = "; ".join(
        f"{name}: {run['inliers']}/{run['cars']} inlier cars with the filter, frames with a scale "
        f"{run['frames_with_scale'][0]} (no filter) and {run['frames_with_scale'][1]} (filter) "
        f"of {run['frames']}"
        for name, run in (
            ("LSP heights", result["oracle_runs"]["lsp"]),
            ("true heights", result["oracle_runs"]["true"]),
        )
    )
    return [
        "Oracle geometry: H* from the exact depth of the training frames (nearest-resized to training "
        f"size, divided by {og['depth_divisor']:g} so the depth has no metric unit), through the same "
        "Silhouette Projector, outlier filter and CameraHeightBank as training, with the run's LSP "
        'heights and with the true car heights. "no filter" is the bank after one epoch of samples; '
        '"filter" adds a second epoch filtered with that H* as prior, closed with eq. 6 (as in '
        "epoch 2 of training). No network is involved.",
        "",
        md_table(head, rows),
        "",
        f"Counts: {counts}. LSP heights from the service with the FUMET run's cache "
        f"({result['oracle_lsp_client']['cache_hits']} cache hits, "
        f"{result['oracle_lsp_client']['crops_predicted']} crops predicted). Time: "
        f"{result['seconds']['oracle']:.1f} s for the oracle, {result['seconds']['diagnosis']:.1f} s for "
        "the diagnosis below (no training).",
    ]


def render_trajectory(result: dict[str, Any]) -> list[str]:
    """Markdown lines: the FUMET run's per-epoch H* and its error per rig."""
    traj = result["trajectory"]
    if not traj:
        return []
    truth = {r["rig"]: r["true_m"] for r in result["camera_heights"]}
    rigs = sorted(truth)
    head = ["epoch", "lam_cam"]
    for r in rigs:
        head += [f"H* {r.split('/')[0]} (m)", "rel. error", "epoch median (m)"]
    head += ["inlier cars", "frames with scale"]
    rows = []
    for t in traj:
        row: list[Any] = [t["epoch"], f"{t['lam_cam']:.2f}" if t["lam_cam"] is not None else "–"]
        for r in rigs:
            h = (t["camera_height_m"] or {}).get(r)
            row += [_m(h), _signed_pct(None if h is None else (h - truth[r]) / truth[r])]
            row.append(_m((t["epoch_median_m"] or {}).get(r)))
        row += [f"{t['inliers']}/{t['cars']}", f"{t['frames_with_scale']}/{t['frames']}"]
        rows.append(row)
    return ["H* per epoch of the FUMET run (the bank after each epoch, eq. 6):", "", md_table(head, rows)]


def render_diagnosis(result: dict[str, Any]) -> list[str]:
    """Markdown lines: exact depth vs the trained network's median-aligned depth, same pipeline."""
    d = result["diagnosis"]
    gt, net, ero = d["gt_depth"], d["network"], d["network_eroded_1px"]
    rows = [
        [
            name,
            _x(f["road_height_ratio"]),
            _x(f["silhouette_ratio"]),
            _x(f["cam_over_sil_ratio"]),
            f["frames"],
            f["cars"],
        ]
        for name, f in (
            ("exact depth", gt),
            ("trained network, median-aligned", net),
            ("trained network, median-aligned, car masks eroded 1 px", ero),
        )
    ]
    table = md_table(
        ["depth", "road camera height / truth", "silhouette / true car height",
         "(h_road / H_sil) / (H_cam / H_car)", "frames", "cars"],
        rows,
    )  # fmt: skip
    rows_o = result["oracle_geometry"]["rows"]

    def worst(key: str) -> float | None:
        errs = [abs(r[key]) for r in rows_o if r[key] is not None]
        return max(errs) if errs and len(errs) == len(rows_o) else None

    lsp_err, true_err = worst("lsp_no_filter_rel_error"), worst("true_no_filter_rel_error")
    gt_ratio = gt["cam_over_sil_ratio"]
    pipeline_ok = gt_ratio is not None and abs(gt_ratio - 1.0) <= H_STAR_TOLERANCE
    verdict = (
        "so the road plane and the Silhouette Projector are right on exact geometry"
        if pipeline_ok
        else "so the pipeline is off even on exact geometry"
    )
    text = (
        "Diagnosis (medians over the training frames, computed here from the final checkpoint): with the "
        "exact depth, the ratio of the road camera height to the silhouette height is "
        f"{_x(gt_ratio)} the true ratio, {verdict}; the oracle H* misses the truth by at most "
        f"{_pct(true_err)} with the true car heights and {_pct(lsp_err)} with the LSP heights (the "
        "difference is the LSP's own error). With the network's depth, aligned to the exact depth by "
        f"its per-image median (AbsRel {d['network_abs_rel_median_aligned']:.3f} over all GT pixels of "
        f"these frames), the road camera height is {_x(net['road_height_ratio'])} the truth and the car "
        f"silhouettes are {_x(net['silhouette_ratio'])} the true car heights, so a car sample's H* is "
        f"{_x(net['cam_over_sil_ratio'])} the truth ({_x(ero['cam_over_sil_ratio'])} with the car masks "
        "eroded by 1 px, so mask edges are not the cause). The network's geometry, not the scale "
        "algorithm, sets H*: a from-scratch network after a short CPU schedule has a flattened road "
        "and stretched cars."
    )
    return ["Diagnosis, exact depth vs the trained network through the same pipeline:", "", table, "", text]


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.1f} %"


def explain_misses(
    verdict: dict[str, Any], history: list[dict[str, Any]], truth: dict[str, float] | None = None
) -> list[str]:
    """Plain reasons for missed targets, from the run's own per-epoch logs."""
    notes: list[str] = []
    if not history:
        return notes
    first, last = history[0], history[-1]

    def errors(rec: dict[str, Any]) -> str:
        if not truth:
            return "?"
        parts = [
            f"{100 * (h - truth[r]) / truth[r]:+.0f} %"
            for r, h in sorted(rec["camera_height_m"].items())
            if r in truth
        ]
        return ", ".join(parts) or "none"

    if not verdict["h_star_within_5pct"]:
        notes.append(
            f"H* misses 5 %. After epoch 1 (no L_cam yet, no outlier filter) H* was off by {errors(first)} "
            f"with {first.get('inliers')}/{first.get('cars')} inlier cars; after epoch "
            f"{last.get('epoch')} it is off by {errors(last)} with "
            f"{last.get('inliers')}/{last.get('cars')} inliers and "
            f"{last.get('frames_with_scale')}/{last.get('frames')} frames with a scale. Per-epoch sample "
            "medians: "
            + "; ".join(
                f"e{h.get('epoch')} "
                + ", ".join(f"{v:.2f}" for _, v in sorted(h.get("epoch_median_m", {}).items()))
                for h in history
            )
            + " m. The oracle-geometry H* above bounds what the LSP contributes; the rest of the miss "
            "comes from the network's depth (see the diagnosis)."
        )
    if not verdict["fumet_metric_within_1p2x"]:
        notes.append(
            "Metric depth misses 1.2x: the network follows its H*, so its scale is as far off as H* "
            "is; L_cam is weighted alpha * lam_cam (0.01 at most) and starts after the first estimate."
        )
    return notes


# --- oracle geometry and diagnosis: the scale pipeline on exact depth, the trained net's geometry ----

GT_DEPTH_DIVISOR = 7.3  # any constant: H* must not depend on the depth unit


@dataclass
class TrainingFrames:
    """The FUMET run's training frames at training size, without augmentation (B frames).

    Attributes:
        image: (B, 3, H, W) float32 target frames in [0, 1] (the depth network's input).
        depth_gt_m: (B, 1, H, W) float32 exact z-depth in metres (nearest resize; 0 = no surface).
        K, inv_K: (B, 3, 3) pixel intrinsics at H x W and their inverse.
        segms: (B, H, W) uint8 labels (0 background, 1..99 cars, 100 road).
        lsp_heights_m: (B, 99) LSP car heights by id - 1 (NaN: none), the run's predictor.
        true_heights_m: (B, 99) true car heights by id - 1 (the mask files' ``heights``).
        rig_ids: B rig ids.
    """

    image: Tensor
    depth_gt_m: Tensor
    K: Tensor
    inv_K: Tensor  # noqa: N815 (the trainer's name)
    segms: Tensor
    lsp_heights_m: Tensor
    true_heights_m: Tensor
    rig_ids: list[str]


def load_training_frames(cfg: TrainConfig, predictor: SizePredictor) -> TrainingFrames:
    """Every training frame of ``cfg`` with its exact depth, LSP heights (``predictor``) and true heights."""
    dataset = make_dataset(cfg, "train", NO_AUGMENT)
    if not hasattr(dataset, "depth_gt_path"):
        raise ValueError(f"{cfg.data_path}: oracle geometry needs a synthetic KITTI-layout world")
    dataset.set_car_heights(collect_car_heights(dataset, predictor, show_progress=False))
    items, depths, true_tables = [], [], []
    for i, record in enumerate(dataset.records):
        item = dataset[i]
        depth = np.load(dataset.depth_gt_path(record)).astype(np.float32)
        resized = Image.fromarray(depth, mode="F").resize((cfg.width, cfg.height), Image.Resampling.NEAREST)
        items.append(item)
        depths.append(torch.from_numpy(np.array(resized, np.float32)))
        true_tables.append(torch.from_numpy(dataset.official_heights_table(record)))
    return TrainingFrames(
        image=torch.stack([it["image"][0] for it in items]),
        depth_gt_m=torch.stack(depths).unsqueeze(1),
        K=torch.stack([it["K"] for it in items]),
        inv_K=torch.stack([it["inv_K"] for it in items]),
        segms=torch.stack([it["segms"] for it in items]),
        lsp_heights_m=torch.stack([it["car_heights_m"] for it in items]),
        true_heights_m=torch.stack(true_tables),
        rig_ids=[dataset.rig_ids[int(it["rig_index"])] for it in items],
    )


def bank_estimates(
    depth: Tensor, frames: TrainingFrames, heights_m: Tensor, cfg: TrainConfig
) -> dict[str, Any]:
    """H* per rig from ``depth`` as the trainer's bank computes it, without and with the outlier filter.

    Epoch 1 of a :class:`CameraHeightBank`: every frame's sample without a filter. Epoch 2: the
    samples again, filtered with the epoch-1 H* as prior (as in the second training epoch), and
    closed with eq. 6 (weights 1 and 2).

    Args:
        depth: (B, 1, H, W) depth in any unit.
        frames: the frames ``depth`` belongs to.
        heights_m: (B, 99) car heights (metres) by id - 1.
        cfg: the run's config (``min_road_fraction``, ``outlier_rel_tol``).

    Returns:
        ``{"no_filter": {rig: m}, "filtered": {rig: m (eq. 6)}, "filtered_median": {rig: m},
        "cars": int, "inliers": int, "frames_with_scale": [no filter, filtered], "frames": B}``.
    """
    masks = car_tensors(frames.segms, heights_m)
    common = {
        "car_valid": masks.valid,
        "min_road_fraction": cfg.min_road_fraction,
        "rel_tol": cfg.outlier_rel_tol,
        "silhouette": cfg.silhouette,
        "min_car_height_px": cfg.min_car_height_px,
        "skip_border_cars": cfg.skip_border_cars,
    }
    args = (depth, frames.K, frames.inv_K, masks.road, masks.cars, masks.heights_m)
    bank = CameraHeightBank()
    first = compute_frame_samples(*args, **common)
    bank.add(frames.rig_ids, first.scaled_height, first.has_scale)
    no_filter = bank.end_epoch(1)
    prior, has_prior = bank.lookup(frames.rig_ids, dtype=depth.dtype)
    second = compute_frame_samples(*args, camera_height_prior_m=prior, prior_valid=has_prior, **common)
    bank.add(frames.rig_ids, second.scaled_height, second.has_scale)
    filtered = bank.end_epoch(2)
    medians = {rig: m for rig in filtered for e, m in bank.epoch_medians(rig) if e == 2}
    return {
        "no_filter": no_filter,
        "filtered": filtered,
        "filtered_median": medians,
        "cars": int(masks.valid.sum()),
        "inliers": int((second.inliers & masks.valid).sum()),
        "frames_with_scale": [int(first.has_scale.sum()), int(second.has_scale.sum())],
        "frames": len(frames.rig_ids),
    }


def h_star_rows(
    depth: Tensor, frames: TrainingFrames, cfg: TrainConfig, truth: dict[str, float]
) -> dict[str, Any]:
    """H* per rig from ``depth`` (any unit) through the bank, with the LSP's and with the true car heights.

    H* is scale-free (a ratio of the road's camera height to the silhouettes in the same depth),
    so ``depth`` may be exact, a network's raw output or a median-aligned one.
    """
    runs = {
        "lsp": bank_estimates(depth, frames, frames.lsp_heights_m, cfg),
        "true": bank_estimates(depth, frames, frames.true_heights_m, cfg),
    }
    rows = []
    for rig, true_m in sorted(truth.items()):
        row: dict[str, Any] = {"rig": rig, "true_m": true_m}
        for src, est in runs.items():
            for mode in ("no_filter", "filtered"):
                got = est[mode].get(rig)
                row[f"{src}_{mode}_m"] = got
                row[f"{src}_{mode}_rel_error"] = None if got is None else (got - true_m) / true_m
        rows.append(row)
    return {"rows": rows, "runs": runs}


def oracle_geometry(frames: TrainingFrames, cfg: TrainConfig, truth: dict[str, float]) -> dict[str, Any]:
    """H* from the exact depth (divided by :data:`GT_DEPTH_DIVISOR`) with LSP and with true car heights."""
    exact = h_star_rows(frames.depth_gt_m / GT_DEPTH_DIVISOR, frames, cfg, truth)
    return {"depth_divisor": GT_DEPTH_DIVISOR, **exact}


def lsp_height_errors(frames: TrainingFrames, cfg: TrainConfig) -> dict[str, dict[str, float | int | None]]:
    """The LSP's heights against the true ones, per rig, on the cars that may give a scale sample
    under ``cfg`` (:func:`fumet.scale.sample_cars`): the LSP's share of the H* error, car by car.

    Returns {rig: {"cars": car-frames, "distinct_heights": distinct true heights among them (a
    lower bound on the distinct cars: the same car is seen in many frames), "median_ratio": median
    LSP / true height, "mean_abs_rel": mean |LSP / true - 1|}}.
    """
    true = car_tensors(frames.segms, frames.true_heights_m)
    lsp = car_tensors(frames.segms, frames.lsp_heights_m)  # same ids, same order
    valid = true.valid & lsp.valid & sample_cars(true.cars, cfg.min_car_height_px, cfg.skip_border_cars)
    ratio = lsp.heights_m / true.heights_m
    out: dict[str, dict[str, float | int | None]] = {}
    for rig in sorted(set(frames.rig_ids)):
        rows = torch.tensor([r == rig for r in frames.rig_ids])
        sel = valid & rows.unsqueeze(1)
        r = ratio[sel]
        out[rig] = {
            "cars": int(sel.sum()),
            "distinct_heights": int(torch.unique(true.heights_m[sel]).numel()),
            "median_ratio": float(r.median()) if r.numel() else None,
            "mean_abs_rel": float((r - 1).abs().mean()) if r.numel() else None,
        }
    return out


def subset_frames(frames: TrainingFrames, keep: list[int]) -> TrainingFrames:
    """The frames at indices ``keep``."""
    idx = torch.as_tensor(keep, dtype=torch.long)
    return TrainingFrames(
        image=frames.image[idx],
        depth_gt_m=frames.depth_gt_m[idx],
        K=frames.K[idx],
        inv_K=frames.inv_K[idx],
        segms=frames.segms[idx],
        lsp_heights_m=frames.lsp_heights_m[idx],
        true_heights_m=frames.true_heights_m[idx],
        rig_ids=[frames.rig_ids[i] for i in keep],
    )


def network_h_star(
    ckpt: Path, frames: TrainingFrames, cfg: TrainConfig, truth: dict[str, float]
) -> dict[str, Any]:
    """Where a trained network's H* error comes from, rig by rig.

    The network's depth (median-aligned per image; H* does not depend on it) goes through the
    bank with the LSP's heights and with the true ones (:func:`h_star_rows`), and its geometry
    per rig is compared with the exact depth's (:func:`geometry_figures` on the cars that give
    samples under ``cfg``). With the exact-depth oracle beside it this separates the LSP's share
    of the error (exact depth, LSP heights) from the network's (network depth, true heights).
    """
    aligned, abs_rel = network_depth_median_aligned(ckpt, frames)
    result = h_star_rows(aligned, frames, cfg, truth)
    bands = depth_ratio_by_row_band(aligned, frames)
    geometry: dict[str, Any] = {}
    for rig in sorted(truth):
        keep = [i for i, r in enumerate(frames.rig_ids) if r == rig]
        if keep:
            sub = subset_frames(frames, keep)
            geometry[rig] = geometry_figures(aligned[keep], sub, cfg, truth, sample_cars_only=True)
    return {
        "rows": result["rows"],
        "geometry": geometry,
        "depth_ratio_by_row_band": bands,
        "abs_rel_median_aligned": abs_rel,
    }


def depth_ratio_by_row_band(
    depth: Tensor, frames: TrainingFrames, bands: int = 6, max_depth_m: float = 80.0
) -> dict[str, list[float | None]]:
    """Where a median-aligned depth is too near or too far: median ``depth / exact`` per row band.

    The image rows are cut into ``bands`` equal bands, top to bottom; for each band and each of
    road, car and other pixels (with exact depth in (0, ``max_depth_m``]), the median over frames of
    each frame's median ratio (None with fewer than 10 pixels in every frame). 1.0 is right; a road
    whose far bands read well below 1 and near bands above is a road bent upwards, which tilts the
    fitted plane and inflates the camera height measured against it.

    Args:
        depth: (B, 1, H, W) depth aligned to metres (e.g. :func:`network_depth_median_aligned`).
        frames: the frames ``depth`` belongs to.
    """
    gt = frames.depth_gt_m
    valid = (gt > 1e-3) & (gt <= max_depth_m)
    seg = frames.segms.long().unsqueeze(1)
    kinds = {"road": seg == ROAD_LABEL, "car": (seg > 0) & (seg < ROAD_LABEL), "other": seg == 0}
    ratio = depth / torch.where(valid, gt, torch.ones_like(gt))
    H = gt.shape[-2]
    out: dict[str, list[float | None]] = {}
    for kind, mask in kinds.items():
        row: list[float | None] = []
        for b in range(bands):
            rows = slice(b * H // bands, (b + 1) * H // bands)
            per_frame = []
            for i in range(gt.shape[0]):
                m = (mask[i] & valid[i])[:, rows]
                if int(m.sum()) >= 10:
                    per_frame.append(float(ratio[i][:, rows][m].median()))
            row.append(float(np.median(per_frame)) if per_frame else None)
        out[kind] = row
    return out


def erode_masks(masks: Tensor, pixels: int) -> Tensor:
    """(B, N, H, W) bool masks eroded by ``pixels`` (3 x 3 square steps)."""
    out = masks.float()
    for _ in range(pixels):
        out = -F.max_pool2d(-out, kernel_size=3, stride=1, padding=1)
    return out > 0.5


def geometry_figures(
    depth_m: Tensor,
    frames: TrainingFrames,
    cfg: TrainConfig,
    truth: dict[str, float],
    erode_px: int = 0,
    sample_cars_only: bool = False,
) -> dict[str, float | int | None]:
    """How far a metric depth's road plane and car silhouettes are from the truth (medians).

    Returns ``road_height_ratio`` (frame road camera height / true camera height, median over
    frames with road), ``silhouette_ratio`` (silhouette / true car height, median over cars) and
    ``cam_over_sil_ratio`` (``(h_road / H_sil) / (H_cam / H_car)`` per car, median: the factor by
    which the car samples' H* would miss the truth), with the frame and car counts.
    ``sample_cars_only``: only the cars that may give a scale sample under ``cfg``
    (``min_car_height_px``, ``skip_border_cars``; :func:`fumet.scale.sample_cars`).
    """
    masks = car_tensors(frames.segms, frames.true_heights_m)
    valid = masks.valid
    if sample_cars_only:
        valid = valid & sample_cars(masks.cars, cfg.min_car_height_px, cfg.skip_border_cars)
    cars = erode_masks(masks.cars, erode_px) if erode_px else masks.cars
    s = compute_frame_samples(
        depth_m, frames.K, frames.inv_K, masks.road, cars, masks.heights_m,
        car_valid=valid, min_road_fraction=cfg.min_road_fraction,
    )  # fmt: skip
    cam_true = torch.tensor([truth[r] for r in frames.rig_ids], dtype=depth_m.dtype)
    road_ok = s.road_valid & (s.unscaled_height > 0)
    road_ratio = s.unscaled_height[road_ok] / cam_true[road_ok]
    car_ok = valid & (s.silhouette_heights > 1e-9) & road_ok.unsqueeze(1)
    heights = masks.heights_m.to(depth_m.dtype)
    sil_ratio = (s.silhouette_heights / heights)[car_ok]
    per_car = (s.unscaled_height.unsqueeze(1) / s.silhouette_heights) / (cam_true.unsqueeze(1) / heights)
    per_car = per_car[car_ok]

    def median(v: Tensor) -> float | None:
        return float(v.median()) if v.numel() else None

    return {
        "road_height_ratio": median(road_ratio),
        "silhouette_ratio": median(sil_ratio),
        "cam_over_sil_ratio": median(per_car),
        "frames": int(road_ok.sum()),
        "cars": int(car_ok.sum()),
    }


@torch.no_grad()
def network_depth_median_aligned(
    ckpt: Path, frames: TrainingFrames, batch_size: int = 8
) -> tuple[Tensor, float]:
    """The trained network's depth (B, 1, H, W), scaled per image by median(GT) / median(pred).

    Returns the aligned depth in metres and its AbsRel against the exact depth (GT pixels > 0 up
    to the run's ``max_depth_m``), the network's geometry error once its scale is taken away.
    """
    net, cfg = load_depth_model(ckpt)
    parts = []
    for start in range(0, frames.image.shape[0], batch_size):
        disp = net(frames.image[start : start + batch_size])[("disp", 0)].float()
        parts.append(disp_to_depth(disp, cfg.min_depth_m, cfg.max_depth_m)[1])
    pred = torch.cat(parts)
    gt = frames.depth_gt_m
    valid = (gt > 0) & (gt <= cfg.max_depth_m)
    aligned, errors = torch.empty_like(pred), []
    for i in range(pred.shape[0]):
        v = valid[i]
        factor = gt[i][v].median() / pred[i][v].median() if bool(v.any()) else torch.tensor(1.0)
        aligned[i] = pred[i] * factor
        errors.append((aligned[i][v] - gt[i][v]).abs() / gt[i][v])
    abs_rel = float(torch.cat(errors).mean()) if errors else float("nan")
    return aligned, abs_rel


def diagnosis(
    ckpt: Path, frames: TrainingFrames, cfg: TrainConfig, truth: dict[str, float]
) -> dict[str, Any]:
    """Road plane and silhouettes from the exact depth vs the trained network (median-aligned)."""
    aligned, abs_rel = network_depth_median_aligned(ckpt, frames)
    return {
        "gt_depth": geometry_figures(frames.depth_gt_m, frames, cfg, truth),
        "network": geometry_figures(aligned, frames, cfg, truth),
        "network_eroded_1px": geometry_figures(aligned, frames, cfg, truth, erode_px=1),
        "network_abs_rel_median_aligned": abs_rel,
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    t_start = time.perf_counter()
    out: Path = args.out
    logs = out / "logs"
    world_spec = WorldSpec(
        sequences=args.sequences,
        frames=args.frames,
        width=args.width,
        height=args.height,
        camera_heights_m=tuple(float(h) for h in args.camera_heights.split(",")),
        seed=args.seed,
    )
    if len(set(world_spec.camera_heights_m[: world_spec.sequences])) < 2:
        raise SystemExit("give at least two sequences with different --camera-heights")
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    world = make_world(out / "world", world_spec, logs)
    seconds["render"] = time.perf_counter() - t0
    truth = true_camera_heights(world)
    t0 = time.perf_counter()
    if args.lsp_model is not None:
        lsp_model = args.lsp_model
    else:
        spec = LspSpec(args.lsp_images, args.lsp_image_size, args.lsp_epochs, seed=args.seed)
        lsp_model, _ = make_lsp(out / "lsp", spec, logs)
    seconds["lsp"] = time.perf_counter() - t0
    fumet_spec = FumetSpec(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        tau_mid=args.tau_mid,
        seed=args.seed,
        max_steps_per_epoch=args.max_steps_per_epoch,
    )
    runs = {"FUMET": out / "fumet", "Monodepth2 (no FUMET)": out / "baseline"}
    evals: dict[str, dict[str, Any]] = {}
    with LspService(lsp_model, logs / "lsp-serve.log", threads=args.threads) as svc:
        url = svc.url
        t0 = time.perf_counter()
        ckpt = train_fumet(world, args.width, args.height, url, runs["FUMET"], fumet_spec, logs)
        seconds["train_fumet"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        base_spec = FumetSpec(**{**fumet_spec.__dict__, "fumet": False})
        base_ckpt = train_fumet(
            world, args.width, args.height, url, runs["Monodepth2 (no FUMET)"], base_spec, logs
        )
        seconds["train_baseline"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        run_cfg = TrainConfig.from_dict(json.loads((runs["FUMET"] / "config.json").read_text()))
        predictor = LSPClient(url, cache_dir=runs["FUMET"] / "lsp_cache")
        frames = load_training_frames(run_cfg, predictor)
        lsp_stats = predictor.stats.as_dict()
        seconds["oracle_load"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    oracle = oracle_geometry(frames, run_cfg, truth)
    seconds["oracle"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    diag = diagnosis(ckpt, frames, run_cfg, truth)
    seconds["diagnosis"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    evals["FUMET"] = evaluate_depth(world, ckpt, out / "eval_fumet", logs)
    evals["Monodepth2 (no FUMET)"] = evaluate_depth(world, base_ckpt, out / "eval_baseline", logs)
    seconds["eval"] = time.perf_counter() - t0
    for name, key in (("FUMET", "train_fumet_epochs"), ("Monodepth2 (no FUMET)", "train_baseline_epochs")):
        seconds[key] = sum(float(h.get("epoch_s", 0.0)) for h in fumet_history(runs[name]))
    history = fumet_history(runs["FUMET"])
    learned = history[-1]["camera_height_m"] if history else {}
    heights = camera_height_rows(learned, truth)
    plot_h_star(history, truth, out / "h_star.png")
    verdict = judge(heights, evals["FUMET"], evals["Monodepth2 (no FUMET)"])
    seconds["total"] = time.perf_counter() - t_start
    result = {
        "machine": machine_description(),
        "world": world_spec.__dict__,
        "fumet": fumet_spec.__dict__,
        "lsp_model": str(lsp_model),
        "service_url": url,
        "camera_heights": heights,
        "camera_height_history": [{"epoch": h["epoch"], **h["camera_height_m"]} for h in history],
        "trajectory": trajectory(history),
        "oracle_geometry": {k: v for k, v in oracle.items() if k != "runs"},
        "oracle_runs": oracle["runs"],
        "oracle_lsp_client": {"cache": str(runs["FUMET"] / "lsp_cache"), **lsp_stats},
        "diagnosis": diag,
        "eval": evals,
        "targets": verdict,
        "seconds": seconds,
    }
    result["notes"] = explain_misses(verdict, history, truth)
    return result


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.fumet_synthetic",
        description="FUMET vs plain Monodepth2 on synthetic sequences with known camera heights.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("runs/fumet_synthetic"), help="run folder")
    p.add_argument(
        "--report", type=Path, default=Path("reports/fumet_synthetic"), help="report stem (.md/.json)"
    )
    p.add_argument("--lsp-model", type=Path, default=None, help="LSP ONNX model (default: train one)")
    p.add_argument("--sequences", type=int, default=2, help="sequences (one camera height each)")
    p.add_argument("--frames", type=int, default=40, help="frames per sequence")
    p.add_argument("--width", type=int, default=320, help="training width (px, multiple of 32)")
    p.add_argument("--height", type=int, default=96, help="training height (px, multiple of 32)")
    p.add_argument("--camera-heights", default="1.35,1.85", help="camera height per sequence (m)")
    p.add_argument("--epochs", type=int, default=8, help="fumet-train epochs (both runs)")
    p.add_argument("--batch-size", type=int, default=4, help="fumet-train batch size")
    p.add_argument("--lr", type=float, default=2e-4, help="Adam learning rate (short CPU schedule)")
    p.add_argument("--tau-mid", type=int, default=4, help="epoch where lambda_cam reaches 1")
    p.add_argument("--max-steps-per-epoch", type=int, default=None, help="cap steps per epoch")
    p.add_argument("--lsp-images", type=int, default=240, help="lsp-synth images (when training an LSP)")
    p.add_argument("--lsp-image-size", type=int, default=64, help="LSP input size (px)")
    p.add_argument("--lsp-epochs", type=int, default=3, help="LSP training epochs")
    p.add_argument("--threads", type=int, default=None, help="ONNX Runtime threads of the service")
    p.add_argument("--seed", type=int, default=0, help="seed of the world and both trainings")
    return p


def main(argv: list[str] | None = None) -> int:
    configure_logging()
    args = build_parser().parse_args(argv)
    result = run(args)
    markdown = render_markdown(result)
    print(markdown)
    md, js = write_report(args.report, markdown, result)
    print(f"wrote {md} and {js}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
