"""Each benchmark script end to end at a toy size, so they keep working (figures are not checked)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from benchmarks import demo, fumet_synthetic, speed

TOY_WORLD = ["--camera-heights", "1.35,1.85", "--frames", "6", "--width", "128", "--height", "64"]


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``benchmarks.demo`` at a toy size: every CLI once, the service over real HTTP."""
    out = tmp_path_factory.mktemp("demo")
    argv = [*TOY_WORLD, "--out", str(out), "--kitti-object-frames", "1", "--kitti-width", "320"]
    argv += ["--kitti-height", "96", "--lsp-images", "24", "--lsp-image-size", "32", "--lsp-epochs", "1"]
    argv += ["--lsp-batch-size", "8", "--epochs", "1", "--batch-size", "2"]
    assert demo.main(argv) == 0
    return out


def test_demo_writes_summary(demo_run: Path, capsys: pytest.CaptureFixture) -> None:
    summary = json.loads((demo_run / "summary.json").read_text())
    assert {r["rig"].split("/")[0] for r in summary["camera_heights"]} == {"2030_01_01", "2030_01_02"}
    assert [d["dataset"] for d in summary["lsp_table"]["datasets"]][-1] == "Synthetic (KITTI format)"
    assert summary["depth"]["n_images"] > 0 and summary["depth"]["raw"]["abs_rel"] > 0
    assert (demo_run / "lsp" / "lsp.onnx").is_file() and (demo_run / "fumet" / "last.pt").is_file()
    assert (demo_run / "h_star.png").stat().st_size > 10_000  # the H* plot against the truth
    text = (demo_run / "summary.md").read_text()
    assert "Learned camera height" in text and "| Fixed height |" in text and "| LSP |" in text
    assert "Outputs:" in text


def test_fumet_synthetic_toy(demo_run: Path, tmp_path: Path) -> None:
    """Reuses the demo's world, LSP and FUMET run; trains the baseline, evaluates both, reports."""
    report = tmp_path / "fumet_synthetic"
    argv = [*TOY_WORLD, "--out", str(demo_run), "--lsp-model", str(demo_run / "lsp" / "lsp.onnx")]
    argv += ["--epochs", "1", "--batch-size", "2", "--tau-mid", "2", "--report", str(report)]
    assert fumet_synthetic.main(argv) == 0
    data = json.loads(report.with_suffix(".json").read_text())
    assert set(data["eval"]) == {"FUMET", "Monodepth2 (no FUMET)"}
    assert set(data["targets"]) >= {"h_star_within_5pct", "fumet_metric_within_1p2x", "baseline_scale_ratio"}
    text = report.with_suffix(".md").read_text()
    assert "Targets:" in text and "Oracle geometry" in text and "Diagnosis" in text
    rows = data["oracle_geometry"]["rows"]
    assert [r["rig"] for r in rows] == sorted(r["rig"] for r in data["camera_heights"])
    assert {"lsp_no_filter_m", "lsp_filtered_m", "true_no_filter_m", "true_filtered_m"} <= set(rows[0])
    assert [t["epoch"] for t in data["trajectory"]] == [1]
    assert set(data["diagnosis"]) >= {"gt_depth", "network", "network_eroded_1px"}
    # The LSP heights come from the FUMET run's own cache: nothing new is asked of the service.
    assert data["oracle_lsp_client"]["crops_predicted"] == 0


def test_oracle_geometry_is_scale_free_and_exact(demo_run: Path, tmp_path: Path) -> None:
    """On exact depth with true car heights the bank's H* is the truth, whatever the depth unit."""
    from benchmarks.pipeline import true_camera_heights
    from fumet.config import TrainConfig
    from fumet.lsp_client import LocalLSP

    cfg = TrainConfig.from_dict(json.loads((demo_run / "fumet" / "config.json").read_text()))
    lsp = LocalLSP(demo_run / "lsp" / "lsp.onnx", cache_dir=tmp_path / "cache")
    frames = fumet_synthetic.load_training_frames(cfg, lsp)
    truth = true_camera_heights(Path(cfg.data_path))
    metres = fumet_synthetic.bank_estimates(frames.depth_gt_m, frames, frames.true_heights_m, cfg)
    unitless = fumet_synthetic.bank_estimates(frames.depth_gt_m / 7.3, frames, frames.true_heights_m, cfg)
    # Only the cars at least 0.3 of the image tall and whole in the image: exact up to pixel
    # sampling. Every car (the official rule) reads high at this tiny size: small cars' silhouettes
    # miss up to a pixel at the top (+2..+4 % on the 320x96 proof world, more here).
    tall = dataclasses.replace(cfg, min_car_height_px=round(0.3 * cfg.height), skip_border_cars=True)
    chosen = fumet_synthetic.bank_estimates(frames.depth_gt_m, frames, frames.true_heights_m, tall)
    assert set(metres["no_filter"]) == set(truth)
    for rig, true_m in truth.items():
        for mode in ("no_filter", "filtered"):
            assert unitless[mode][rig] == pytest.approx(metres[mode][rig], rel=1e-4)
        assert metres["no_filter"][rig] == pytest.approx(true_m, rel=0.2)
        assert chosen["no_filter"][rig] == pytest.approx(true_m, rel=0.03)
    figures = fumet_synthetic.geometry_figures(frames.depth_gt_m, frames, cfg, truth)
    assert figures["road_height_ratio"] == pytest.approx(1.0, rel=0.05)
    # The decomposition's pieces: rows from any depth unit agree, per-rig subsets, sample cars only.
    rows = fumet_synthetic.h_star_rows(frames.depth_gt_m * 3.0, frames, tall, truth)["rows"]
    for row in rows:
        assert row["true_no_filter_m"] == pytest.approx(chosen["no_filter"][row["rig"]], rel=1e-4)
    rig = sorted(truth)[0]
    keep = [i for i, r in enumerate(frames.rig_ids) if r == rig]
    sub = fumet_synthetic.subset_frames(frames, keep)
    assert sub.rig_ids == [rig] * len(keep) and sub.image.shape[0] == len(keep)
    sampled = fumet_synthetic.geometry_figures(sub.depth_gt_m, sub, tall, truth, sample_cars_only=True)
    every = fumet_synthetic.geometry_figures(sub.depth_gt_m, sub, tall, truth)
    assert 0 < sampled["cars"] < every["cars"]
    assert sampled["cam_over_sil_ratio"] == pytest.approx(1.0, rel=0.05)
    bands = fumet_synthetic.depth_ratio_by_row_band(frames.depth_gt_m * 2.0, frames, bands=4)
    assert set(bands) == {"road", "car", "other"} and all(len(v) == 4 for v in bands.values())
    assert bands["road"][-1] == pytest.approx(2.0) and bands["road"][0] is None  # no road at the top
    assert all(v == pytest.approx(2.0) for row in bands.values() for v in row if v is not None)


def test_speed_client_passes_toy(demo_run: Path, tmp_path: Path) -> None:
    """The LSP client's first pass asks the service; the second, with a new client, hits the cache."""
    out = tmp_path / "speed"
    argv = ["--quick", "--world", str(demo_run / "world"), "--lsp-model", str(demo_run / "lsp" / "lsp.onnx")]
    argv += [
        "--skip",
        "lsp_speed",
        "render_speed",
        "train_speed",
        "fumet",
        "--out",
        str(out),
        "--workdir",
        str(tmp_path / "w"),
    ]
    assert speed.main(argv) == 0
    first, second = json.loads(out.with_suffix(".json").read_text())["lsp_client"]["passes"]
    assert first["crops_predicted"] == first["cars"] > 0 and first["cache_hits"] == 0
    assert second["crops_predicted"] == 0 and second["cache_hits"] == first["cars"]


def test_speed_fumet_step_interleaves_fumet_and_plain(demo_run: Path, tmp_path: Path) -> None:
    """FUMET and plain steps alternate on the same batches, every car an inlier, medians reported."""
    lsp = str(demo_run / "lsp" / "lsp.onnx")
    cost = speed.fumet_step_cost(demo_run / "world", lsp, 128, 64, 3, 2, tmp_path)
    assert cost["steps_timed"] == len(cost["steps"]) == 3  # the warm-up pair is not counted
    assert (cost["batch_size"], cost["resolution"]) == (2, "128x64")
    for row in cost["steps"]:
        assert row["ratio"] == pytest.approx(row["fumet_s"] / row["plain_s"])
        assert 0 < row["section_s"] < row["fumet_s"]
    assert sum(r["cars"] for r in cost["steps"]) > 0
    assert all(r["inliers"] == r["cars"] for r in cost["steps"])  # the tolerance is open: L_aux ran
    ratios = sorted(r["ratio"] for r in cost["steps"])
    assert cost["fumet_over_plain_step_time"] == pytest.approx(ratios[1])
    text = speed.render({"machine": "m", "sub_benchmarks": {}, "fumet_step": cost})
    assert "alternating order" in text and "quartiles" in text


def test_ablation_toy(demo_run: Path, tmp_path: Path) -> None:
    """Two of the five configurations x two seeds, one epoch each, on the demo's car set and
    KITTI-format set; a second call reuses every finished model."""
    from lsp import bench

    argv = ["ablation", "--out", str(tmp_path), "--dvm-data", str(demo_run / "lsp" / "dvm")]
    argv += ["--eval-data", str(demo_run / "world" / "kitti_object"), "--image-size", "32", "--epochs", "1"]
    argv += ["--batch-size", "8", "--only", "none", "all", "--threads", "1", "--seeds", "0", "1"]
    assert bench.main(argv) == 0
    data = json.loads((tmp_path / "ablation.json").read_text())
    rows = data["table"]["rows"]
    assert [r["label"] for r in rows[:2]] == ["Fixed height", "Best constant (oracle)"]
    assert [r["model"] for r in rows[2:]] == ["none", "all"]
    assert rows[2]["label"].endswith("(mean of 2 seeds)")
    runs = data["training"]
    assert [r["seed"] for r in runs["none"]] == [0, 1]
    assert len({r["config_hash"] for r in runs["none"] + runs["all"]}) == 4
    stats = data["seed_statistics"]["all"]
    heights = [r["abs_rel"]["hard"]["height"] for r in runs["all"]]
    assert stats["n_seeds"] == 2
    assert stats["mean"]["hard"]["height"] == pytest.approx(sum(heights) / 2)
    assert stats["std"]["hard"]["height"] == pytest.approx(abs(heights[0] - heights[1]) / 2**0.5)
    [verdict] = data["verdicts"]  # only none-vs-all ran
    assert verdict["without"] == "none"
    assert verdict["verdict"] in {"helps", "hurts", "within the seeds' spread"}
    text = (tmp_path / "ablation.md").read_text()
    assert "mean ± standard deviation" in text and verdict["verdict"] in text
    mtime = (tmp_path / "models" / "all" / "seed1.onnx").stat().st_mtime_ns
    assert bench.main(argv) == 0  # resumed: nothing retrained
    assert (tmp_path / "models" / "all" / "seed1.onnx").stat().st_mtime_ns == mtime
