"""Per-epoch diagnostics of a FUMET run against ground truth: has the network learned geometry?

Run at every epoch end on a few validation frames that have ground-truth depth (the synthetic
world's ``depth_gt_02``), so a run that learns nothing shows it in its log long before evaluation.
Each figure is a ratio (1.0 is right), measured after aligning the prediction to the ground truth
by the per-frame median ratio ``s = median(GT / pred)``, so they separate geometry from scale:

- ``scale_ratio``: ``s`` itself (median over frames); 1.0 for a metric network.
- ``road_height_ratio``: the road-plane camera height of the aligned depth (``fumet.geometry``,
  the same computation as training) over the same from the ground-truth depth.
- ``silhouette_ratio``: each car's Silhouette Projector height in the aligned depth over the same
  in the ground-truth depth (median over cars).
- ``translation_ratio``: ``s |t_pred|`` over the true camera motion between the frame and its +1
  neighbour (from the world's ``cars.json``; absent for real data).
- ``abs_rel_median``: median-scaled AbsRel on these frames.
"""

from __future__ import annotations

import json
import logging
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fumet.data.base import MonoFrameDataset
from fumet.data.masks import ROAD_LABEL
from fumet.networks import disp_to_depth
from fumet.scale import compute_frame_samples

log = logging.getLogger("fumet.diagnostics")

__all__ = ["epoch_diagnostics", "true_translation_m"]


@lru_cache(maxsize=64)
def _camera_positions(cars_json: Path) -> dict[int, np.ndarray] | None:
    if not cars_json.is_file():
        return None
    doc = json.loads(cars_json.read_text())
    frames = doc.get("frames", []) if isinstance(doc, dict) else []
    out = {
        int(f["frame"]): np.asarray(f["t_world_cam_m"], np.float64) for f in frames if "t_world_cam_m" in f
    }
    return out or None


def true_translation_m(dataset: MonoFrameDataset, index: int, offset: int = 1) -> float | None:
    """Metres the camera moved from a frame to the frame ``offset`` later (synthetic worlds only)."""
    record = dataset.records[index]
    positions = _camera_positions(dataset.data_path / record.folder / "cars.json")
    if positions is None:
        return None
    a, b = positions.get(record.frame_index), positions.get(record.frame_index + offset)
    return None if a is None or b is None else float(np.linalg.norm(b - a))


def _gt_depth(dataset: MonoFrameDataset, index: int, size_hw: tuple[int, int]) -> Tensor | None:
    path_of = getattr(dataset, "depth_gt_path", None)
    if path_of is None:
        return None
    path = path_of(dataset.records[index])
    if not path.is_file():
        return None
    gt = torch.from_numpy(np.load(path).astype(np.float32))[None, None]
    if tuple(gt.shape[-2:]) != size_hw:
        gt = F.interpolate(gt, size=size_hw, mode="nearest")
    return gt


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


@torch.no_grad()
def epoch_diagnostics(
    depth_net: nn.Module,
    pose_net: nn.Module | None,
    dataset: MonoFrameDataset,
    device: torch.device,
    min_depth_m: float = 0.1,
    max_depth_m: float = 100.0,
    max_frames: int = 32,
    depth_scale: float = 1.0,
) -> dict[str, Any] | None:
    """The diagnostics above over up to ``max_frames`` frames of ``dataset`` (None without GT).

    ``depth_scale`` multiplies the network's depth and the pose translation (``--scale-parameter``).
    ``dataset`` must hold the true car heights (``set_car_heights``) and, for the translation
    ratio, frame offset +1 as its second frame. Networks are put in eval mode and restored.
    """
    n = len(dataset)
    if n == 0 or max_frames <= 0:
        return None
    picks = np.linspace(0, n - 1, min(n, max_frames)).round().astype(int)
    was = depth_net.training, pose_net.training if pose_net is not None else False
    depth_net.eval()
    if pose_net is not None:
        pose_net.eval()
    scale, road, sil, trans, abs_rel = [], [], [], [], []
    try:
        for index in dict.fromkeys(picks.tolist()):
            item = dataset[index]
            image = item["image"].to(device)  # (T, 3, H, W)
            H, W = image.shape[-2:]
            gt = _gt_depth(dataset, index, (H, W))
            if gt is None:
                continue
            gt = gt.to(device)
            disp = depth_net(image[0:1])[("disp", 0)].float()
            _, pred = disp_to_depth(disp, min_depth_m, max_depth_m)
            pred = pred * depth_scale
            valid = (gt > 1e-3) & (gt < 80.0)
            if int(valid.sum()) < 16:
                continue
            s = float(torch.median(gt[valid] / pred[valid]))
            aligned = pred * s
            scale.append(s)
            abs_rel.append(float(((aligned[valid] - gt[valid]).abs() / gt[valid]).mean()))
            segms = item["segms"].long().to(device)[None]
            road_mask = (segms == ROAD_LABEL).unsqueeze(1)
            ids = torch.unique(segms[(segms > 0) & (segms < ROAD_LABEL)])
            cars = segms.unsqueeze(1) == ids.view(1, -1, 1, 1)
            heights = item["car_heights_m"].to(device)[None, ids - 1] if ids.numel() else torch.zeros(1, 0)
            K, inv_K = item["K"].to(device)[None], item["inv_K"].to(device)[None]
            # Ground truth is 0 off any surface; keep it out of the road and car masks.
            road_mask &= valid
            cars &= valid
            got = compute_frame_samples(aligned, K, inv_K, road_mask, cars, heights.to(device))
            ref = compute_frame_samples(gt, K, inv_K, road_mask, cars, heights.to(device))
            if bool(got.road_valid[0]) and bool(ref.road_valid[0]) and float(ref.unscaled_height[0]) > 0:
                road.append(float(got.unscaled_height[0] / ref.unscaled_height[0]))
            ok = (ref.silhouette_heights[0] > 0.3) & cars[0].flatten(1).sum(1).gt(20)
            for a, b in zip(got.silhouette_heights[0][ok].tolist(), ref.silhouette_heights[0][ok].tolist(),
                            strict=True):  # fmt: skip
                sil.append(a / b)
            if pose_net is not None and image.shape[0] > 1 and dataset.frame_offsets[1] == 1:
                truth = true_translation_m(dataset, index, 1)
                if truth:
                    _, t = pose_net(image[0:1], image[1:2])
                    trans.append(float(t.float().norm()) * depth_scale * s / truth)
    finally:
        depth_net.train(was[0])
        if pose_net is not None:
            pose_net.train(was[1])
    if not scale:
        return None
    return {
        "frames": len(scale),
        "scale_ratio": _median(scale),
        "abs_rel_median": float(np.mean(abs_rel)),
        "road_height_ratio": _median(road),
        "silhouette_ratio": _median(sil),
        "silhouette_cars": len(sil),
        "translation_ratio": _median(trans),
    }
