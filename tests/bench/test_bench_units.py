"""Pure pieces of the benchmark scripts: timers, verdicts, report tables, hooks, the service wrapper."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from benchmarks import common, fumet_synthetic, pipeline, speed


def test_section_timer_counts_outermost_calls_and_skips_excluded() -> None:
    timer = speed.SectionTimer()

    @timer.timed
    def inner() -> None:
        time.sleep(0.01)

    @timer.timed
    def outer() -> None:
        inner()
        inner()

    @timer.excluded
    def warp() -> None:
        inner()  # back-projection inside the warping is not camera-height work

    outer()
    assert timer.calls == 1 and 0.02 <= timer.seconds < 0.5
    before = timer.seconds
    warp()
    assert timer.calls == 1 and timer.seconds == before
    inner()
    assert timer.calls == 2


def test_instrumentation_restores_fumet_functions() -> None:
    import fumet.geometry as G
    import fumet.train as T

    originals = (T.compute_frame_samples, G.backproject, G.warp_image)
    with speed.instrument_fumet(speed.SectionTimer()):
        assert T.compute_frame_samples is not originals[0] and G.backproject is not originals[1]
    assert (T.compute_frame_samples, G.backproject, G.warp_image) == originals


def test_missing_sub_benchmark_is_reported(tmp_path: Path) -> None:
    out = speed.run_sub_benchmark("no_such_benchmark_here", [], tmp_path)
    assert out["status"] == "missing" and "no_such_benchmark_here" in out["reason"]


def _eval(raw: float, scaled: float, ratio: float) -> dict:
    metrics = dict.fromkeys(pipeline.METRICS, 0.5)
    return {
        "raw": {**metrics, "abs_rel": raw},
        "median_scaled": {**metrics, "abs_rel": scaled},
        "scale_ratio_median": ratio,
        "n_images": 3,
    }


def test_judge_and_camera_height_rows() -> None:
    rows = pipeline.camera_height_rows({"a": 1.40, "b": 1.90}, {"a": 1.35, "b": 1.85, "c": 1.5})
    assert [r["rig"] for r in rows] == ["a", "b", "c"]
    assert rows[0]["rel_error"] == pytest.approx(0.05 / 1.35) and rows[2]["learned_m"] is None
    verdict = fumet_synthetic.judge(rows[:2], _eval(0.11, 0.10, 1.02), _eval(0.9, 0.2, 30.0))
    assert verdict["h_star_within_5pct"] and verdict["fumet_metric_within_1p2x"]
    assert verdict["baseline_scale_ratio"] == 30.0
    missed = fumet_synthetic.judge(rows, _eval(0.5, 0.1, 3.0), _eval(0.9, 0.2, 30.0))
    assert not missed["h_star_within_5pct"] and not missed["fumet_metric_within_1p2x"]  # rig c learned none
    notes = fumet_synthetic.explain_misses(missed, [{"inliers": 3, "cars": 9, "frames": 4}])
    assert len(notes) == 2


def test_true_camera_heights(tmp_path: Path) -> None:
    for drive, h in (("d1", 1.35), ("d2", 1.85)):
        (tmp_path / "2030_01_01" / drive).mkdir(parents=True)
        (tmp_path / "2030_01_01" / drive / "camera_height.txt").write_text(f"{h}\n")
    assert pipeline.true_camera_heights(tmp_path) == {"2030_01_01/d1": 1.35, "2030_01_01/d2": 1.85}
    with pytest.raises(FileNotFoundError):
        pipeline.true_camera_heights(tmp_path / "2030_01_01" / "d1")
    # Keyed by rig (the date), as `fumet-train --rig-mode rig` keys its H*: one height per rig.
    with pytest.raises(ValueError, match=r"rig '2030_01_01' has camera heights 1\.35 and 1\.85 m"):
        pipeline.true_camera_heights(tmp_path, rig_mode="rig")
    (tmp_path / "2030_01_01" / "d2" / "camera_height.txt").write_text("1.35\n")
    (tmp_path / "2030_01_02" / "d1").mkdir(parents=True)
    (tmp_path / "2030_01_02" / "d1" / "camera_height.txt").write_text("1.9\n")
    assert pipeline.true_camera_heights(tmp_path, rig_mode="rig") == {"2030_01_01": 1.35, "2030_01_02": 1.9}


def test_md_table_formats() -> None:
    text = common.md_table(["a", "b"], [[1.23456, None], ["x", 2]])
    assert text.splitlines() == ["| a | b |", "|---|---|", "| 1.235 | – |", "| x | 2 |"]


def test_cli_falls_back_to_entry_point() -> None:
    cmd = common.cli("lsp-bench")
    assert cmd[0].endswith("lsp-bench") or "from lsp.bench import main" in cmd[-1]
    with pytest.raises(FileNotFoundError):
        common.cli("not-a-project-script")


def test_service_is_stopped_when_the_body_fails(tiny_onnx: Path, tmp_path: Path) -> None:
    svc = common.LspService(tiny_onnx, tmp_path / "serve.log", threads=1)
    with pytest.raises(RuntimeError, match="boom"), svc:
        assert svc.model_info()["name"] == "tiny_lsp"
        proc = svc._proc
        raise RuntimeError("boom")
    assert proc is not None and proc.poll() is not None  # the server process has exited


def test_lsp_bench_speed_hands_flags_to_benchmarks_speed(monkeypatch: pytest.MonkeyPatch) -> None:
    from lsp import bench

    seen: list[list[str]] = []
    monkeypatch.setattr(speed, "main", lambda argv: seen.append(argv) or 0)
    assert bench.main(["speed", "--quick", "--skip", "fumet"]) == 0
    assert seen == [["--quick", "--skip", "fumet"]]


def test_make_lsp_hands_its_schedule_and_augmentations_to_lsp_train(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from lsp.train import parse_config

    calls: list[list[str]] = []
    monkeypatch.setattr(pipeline, "run_cli", lambda argv, log, **kw: calls.append(list(argv)) or 0.0)
    (tmp_path / "lsp" / "dvm" / "resized_DVM").mkdir(parents=True)  # photos "already rendered"
    spec = pipeline.LspSpec(backbone="resnet18", lr=1e-3, lr_end=1e-4, augment=False)
    pipeline.make_lsp(tmp_path / "lsp", spec, tmp_path / "logs")
    train_argv = next(a for a in calls if a[0] == "lsp-train")
    config = parse_config(train_argv[1:])
    assert (config.backbone, config.lr, config.lr_end) == ("resnet18", 1e-3, 1e-4)
    augment = config.augment.to_dict()
    assert not any(augment[name] for name in ("color", "blur", "beam", "instance", "truncation"))
    calls.clear()
    pipeline.make_lsp(tmp_path / "lsp", pipeline.LspSpec(), tmp_path / "logs")
    default = parse_config(next(a for a in calls if a[0] == "lsp-train")[1:])
    assert default.augment.to_dict() == type(default.augment)().to_dict()  # the paper's, all on
    assert (default.lr, default.lr_end) == (5e-4, 4e-4)


def test_ablation_seed_statistics_and_verdicts() -> None:
    """Mean/std over seeds per cell, and 'helps' only when the gain exceeds the seeds' spread."""
    from lsp.bench_ablation import AblationConfig, effect_verdicts, seed_statistics

    def cells(h: float) -> dict[str, dict[str, float | None]]:
        return {"hard": {"height": h, "width": None}, "all": {"height": h / 2, "width": None}}

    st = seed_statistics([cells(0.10), cells(0.12), cells(0.14)])
    assert st["mean"]["hard"]["height"] == pytest.approx(0.12)
    assert st["std"]["hard"]["height"] == pytest.approx(0.02)  # ddof 1
    assert st["mean"]["hard"]["width"] is None

    def entry(mean: float, std: float) -> dict:
        return {"n_seeds": 3, "mean": {"hard": {"height": mean}}, "std": {"hard": {"height": std}}}

    stats = {
        "all": entry(0.080, 0.004),
        "no_beam": entry(0.090, 0.003),  # +0.010 > 0.004: helps
        "no_instance": entry(0.082, 0.005),  # +0.002 < 0.005: noise
        "no_truncation": entry(0.070, 0.002),  # -0.010: hurts
    }
    verdicts = {v["without"]: v for v in effect_verdicts(stats)}
    assert set(verdicts) == {"no_beam", "no_instance", "no_truncation"}  # "none" did not run
    assert verdicts["no_beam"]["verdict"] == "helps"
    assert verdicts["no_beam"]["gain"] == pytest.approx(0.010)
    assert verdicts["no_beam"]["spread"] == pytest.approx(0.004)
    assert verdicts["no_instance"]["verdict"] == "within the seeds' spread"
    assert verdicts["no_truncation"]["verdict"] == "hurts"
    with pytest.raises(ValueError, match="seeds must be distinct"):
        AblationConfig(seeds=(1, 1))


def test_fumet_proof_names_a_given_lsp_by_its_metadata(tiny_onnx: Path) -> None:
    """With ``--lsp-model`` the report says which model it used (backbone, size, weights version)."""
    from benchmarks.fumet_proof import _lsp_recipe, lsp_identity

    ident = lsp_identity(tiny_onnx)
    assert ident["backbone"] == "convnextv2_atto" and ident["input_size"] == "32"
    assert len(ident["version"]) >= 8
    text = _lsp_recipe({"lsp_given": True, "lsp_identity": ident})
    assert "given: convnextv2_atto at 32 px" in text and ident["version"] in text
    assert _lsp_recipe({"lsp_given": True}) == ""  # an older JSON without the identity


def test_lsp_proof_reads_the_int8_refusal_from_the_export_log(tmp_path: Path) -> None:
    from benchmarks.lsp_proof import int8_refusal

    log = tmp_path / "lsp-export.log"
    log.write_text(
        "INFO exporting\nint8 variants at batch 2 (fp32 100 img/s)\nvariant  convs\nqdq-conv 20/20 FAIL\n"
        "chosen: none (no variant passed the gate)\n"
        "ERROR lsp.export: export refused: no int8 variant kept the heights within 0.005 m of fp32\n"
        "int8 variants at batch 2 (fp32 101 img/s)\nvariant  convs\nqdq-conv 20/20 FAIL\n"
        "chosen: none (no variant passed the gate)\n"
    )
    reason, table = int8_refusal(log, RuntimeError("lsp-export exited with 1; see LOG:\ntail"))
    assert reason == "no int8 variant kept the heights within 0.005 m of fp32"
    assert table is not None and table.startswith("int8 variants at batch 2 (fp32 101 img/s)")
    assert table.endswith("chosen: none (no variant passed the gate)") and table.count("qdq-conv") == 1
    reason, table = int8_refusal(tmp_path / "missing.log", RuntimeError("first line\nsecond"))
    assert (reason, table) == ("first line", None)


def test_lsp_height_errors_per_rig_on_the_sample_cars_only() -> None:
    """Rig a's LSP reads 10 % high, rig b's 20 % low; a short car and a car at the border are left out."""
    import torch

    from benchmarks.fumet_synthetic import TrainingFrames, lsp_height_errors
    from fumet.config import TrainConfig

    segms = torch.zeros(2, 40, 60, dtype=torch.uint8)
    segms[:, 5:35, 10:20] = 1  # 30 rows: a sample car
    segms[:, 30:35, 30:40] = 2  # 5 rows: too short
    segms[:, 5:35, 50:60] = 3  # touches the right edge
    true = torch.full((2, 99), float("nan"))
    true[:, :3] = torch.tensor([1.5, 1.4, 1.6])
    lsp = true.clone()
    lsp[0, 0], lsp[1, 0] = 1.65, 1.2
    frames = TrainingFrames(
        image=torch.zeros(2, 3, 40, 60),
        depth_gt_m=torch.ones(2, 1, 40, 60),
        K=torch.eye(3).repeat(2, 1, 1),
        inv_K=torch.eye(3).repeat(2, 1, 1),
        segms=segms,
        lsp_heights_m=lsp,
        true_heights_m=true,
        rig_ids=["a", "b"],
    )
    cfg = TrainConfig(min_car_height_px=20, skip_border_cars=True)
    got = lsp_height_errors(frames, cfg)
    assert got["a"]["cars"] == 1 and got["a"]["distinct_heights"] == 1
    assert got["a"]["median_ratio"] == pytest.approx(1.1) and got["a"]["mean_abs_rel"] == pytest.approx(0.1)
    assert got["b"]["median_ratio"] == pytest.approx(0.8) and got["b"]["mean_abs_rel"] == pytest.approx(0.2)
    everything = lsp_height_errors(frames, TrainConfig(min_car_height_px=0, skip_border_cars=False))
    assert everything["a"]["cars"] == 3 and everything["a"]["median_ratio"] == pytest.approx(1.0)
