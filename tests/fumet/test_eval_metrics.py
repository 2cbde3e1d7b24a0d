"""Depth metrics, crops, the velodyne projection and the ground-truth file, on closed-form cases."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from fumet.depth_metrics import compute_depth_metrics, crop_mask, evaluate_image, summarise
from fumet.evaluate import load_gt_file, save_gt_file
from fumet.velodyne import project_velodyne


def test_perfect_prediction() -> None:
    gt = np.array([2.0, 5.0, 10.0, 40.0])
    m = compute_depth_metrics(gt, gt.copy())
    assert m["abs_rel"] == 0 and m["sq_rel"] == 0 and m["rmse"] == 0 and m["rmse_log"] == 0
    assert m["abs_m"] == 0 and m["a1"] == m["a2"] == m["a3"] == 1.0


def test_prediction_twice_too_far() -> None:
    gt = np.array([2.0, 4.0, 10.0])
    m = compute_depth_metrics(gt, 2 * gt)
    assert m["abs_rel"] == pytest.approx(1.0)
    assert m["sq_rel"] == pytest.approx(np.mean(gt))  # (gt)^2 / gt
    assert m["rmse"] == pytest.approx(math.sqrt(np.mean(gt**2)))
    assert m["rmse_log"] == pytest.approx(math.log(2))
    assert m["abs_m"] == pytest.approx(np.mean(gt))
    # max ratio 2: above 1.25, 1.5625 and 1.953125
    assert m["a1"] == 0 and m["a2"] == 0 and m["a3"] == 0


def test_thresholds_count_fractions() -> None:
    gt = np.ones(4)
    pred = np.array([1.0, 1.3, 1.7, 2.5])  # ratios 1, 1.3, 1.7, 2.5
    m = compute_depth_metrics(gt, pred)
    assert (m["a1"], m["a2"], m["a3"]) == (0.25, 0.5, 0.75)


def test_metrics_refuse_bad_input() -> None:
    with pytest.raises(ValueError, match="positive"):
        compute_depth_metrics(np.array([1.0]), np.array([0.0]))
    with pytest.raises(ValueError, match="no valid pixel"):
        compute_depth_metrics(np.array([]), np.array([]))


def test_median_scaling_and_ratio() -> None:
    gt = np.zeros((10, 20), np.float32)
    gt[5:, :] = np.linspace(5, 30, 20)[None]
    pred = gt / 4 + 1e-3  # a network off by a factor 4 (zeros where gt is empty)
    pred[gt == 0] = 7.0
    res = evaluate_image(gt, pred)
    assert res is not None
    assert res.ratio == pytest.approx(4.0, rel=1e-3)
    assert res.median_scaled["abs_rel"] < 1e-3 and res.raw["abs_rel"] == pytest.approx(0.75, rel=1e-3)
    s = summarise([res, res])
    assert s["n_images"] == 2 and s["scale_ratio_median"] == pytest.approx(4.0, rel=1e-3)
    assert s["scale_ratio_std"] == pytest.approx(0.0)


def test_depth_cap_clips_predictions_and_drops_far_gt() -> None:
    gt = np.array([[10.0, 90.0]])
    pred = np.array([[200.0, 90.0]])
    res = evaluate_image(gt, pred, max_depth_m=80.0)
    assert res is not None and res.n_pixels == 1  # gt 90 m is outside the range
    assert res.raw["abs_m"] == pytest.approx(70.0)  # prediction clipped to 80 m


def test_garg_crop_region() -> None:
    mask = crop_mask(375, 1242, "garg")
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    assert (rows[0], rows[-1] + 1) == (int(0.40810811 * 375), int(0.99189189 * 375))
    assert (cols[0], cols[-1] + 1) == (int(0.03594771 * 1242), int(0.96405229 * 1242))
    assert crop_mask(4, 4, "none").all()
    with pytest.raises(ValueError, match="crop"):
        crop_mask(4, 4, "bogus")  # type: ignore[arg-type]


def test_velodyne_projection_closed_form() -> None:
    # Velodyne axes: x forward, y left, z up; the camera: x right, y down, z forward.
    velo_to_cam = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], float)
    K = np.array([[100.0, 0, 50], [0, 100, 20], [0, 0, 1]])
    P = np.concatenate([K, np.zeros((3, 1))], 1) @ velo_to_cam
    points = np.array(
        [
            [10.0, 0.0, 0.0, 0.5],  # straight ahead -> pixel (50, 20) - 1
            [5.0, -1.0, 0.5, 0.5],  # right and up -> u = 50 + 20, v = 20 - 10
            [20.0, 0.0, 0.0, 0.5],  # behind the first along the same ray: the nearer wins
            [-5.0, 0.0, 0.0, 0.5],  # behind the sensor
            [1.0, 10.0, 0.0, 0.5],  # far outside the image
        ]
    )
    depth = project_velodyne(points, P, (100, 40))
    assert depth[19, 49] == pytest.approx(10.0)
    assert depth[9, 69] == pytest.approx(5.0)
    assert np.count_nonzero(depth) == 2


def test_gt_file_round_trip(tmp_path: Path) -> None:
    maps = [np.random.default_rng(0).random((3, 4)).astype(np.float32), np.zeros((2, 5), np.float32)]
    save_gt_file(tmp_path / "gt.npz", maps, ["a 1 l", "b 2 l"])
    loaded = load_gt_file(tmp_path / "gt.npz")
    assert len(loaded) == 2 and all(np.array_equal(a, b) for a, b in zip(maps, loaded, strict=True))
    # Monodepth2's export_gt_depth layout: one object array "data".
    data = np.empty(2, dtype=object)
    data[0], data[1] = maps
    np.savez(tmp_path / "md2.npz", data=data)
    assert [m.shape for m in load_gt_file(tmp_path / "md2.npz")] == [(3, 4), (2, 5)]
