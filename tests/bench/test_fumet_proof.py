"""``benchmarks.fumet_proof`` end to end at its smoke size (learns nothing; checks the plumbing)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from benchmarks import fumet_proof
from fumet.evaluate import run_eval


@pytest.fixture(scope="module")
def proof(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("proof")
    report = out / "copy" / "fumet_proof"
    argv = ["--out", str(out), "--preset", "smoke", "--report", str(report), "--ablations"]
    # The rows that train for real: the reference, one official form and a seed row (with their
    # baselines); every row's flags are checked without training (test_every_ablation_rows_flags),
    # the three-seed sentences on made-up rows (test_seed_spread_*, test_seed_summary_*).
    rows = "official_road,next_seed"
    assert fumet_proof.main([*argv, "--ablation-steps", "1", "--ablation-only", rows]) == 0
    return out


def test_report_carries_the_contract(proof: Path) -> None:
    data = json.loads((proof / "fumet_proof.json").read_text())
    # One H* per rig = date folder (--rig-mode rig, the proof's default), its truth keyed the same.
    assert [r["rig"] for r in data["rigs"]] == ["2030_01_01", "2030_01_02", "2030_01_03"]
    assert data["spec"]["train"]["rig_mode"] == "rig"
    for row in data["rigs"]:
        assert set(row) >= {"rig", "true_camera_height_m", "learned_camera_height_m"}
    for name in ("fumet", "baseline"):
        assert set(data[name]) >= {"abs_rel_raw", "abs_rel_median", "checkpoint"}
        assert (proof / data[name]["checkpoint"]).is_file()  # a path inside DIR
    assert "scale_ratio_median" in data["baseline"]
    # The same network after fumet-calibrate's inference refit (H* exists after epoch 2), as a copy.
    other = data["fumet_other_scale"]
    assert other["label"] == "FUMET after `fumet-calibrate` (inference refit)"
    assert other["checkpoint"] != data["fumet"]["checkpoint"] and (proof / other["checkpoint"]).is_file()
    assert other["abs_rel_median"] == pytest.approx(data["fumet"]["abs_rel_median"], rel=1e-6)
    assert other["scale_ratio_median"] != pytest.approx(data["fumet"]["scale_ratio_median"], rel=1e-9)
    # ... and both scales on the val frames, where a choice between them belongs: other frames
    # than the test ones, the same network (median scaling cancels the scale).
    val = other["val"]
    assert set(val) == {"judged", "other"} and val["judged"]["n_images"] > 0
    assert val["judged"]["abs_rel_median"] == pytest.approx(val["other"]["abs_rel_median"], rel=1e-6)
    assert val["judged"]["abs_rel_median"] != pytest.approx(data["fumet"]["abs_rel_median"], rel=1e-9)
    assert val["judged"]["scale_ratio_median"] != pytest.approx(val["other"]["scale_ratio_median"], rel=1e-9)
    assert set(data) >= {"world", "split", "device", "wall_s", "trivial_baselines", "targets"}
    assert (proof / data["world"]["path"] / "fumet_synth_config.json").is_file()
    assert set(data["trivial_baselines"]) == {"constant", "mean_depth"}
    figures = {"h_star_max_abs_rel_error", "fumet_raw_over_median", "fumet_over_baseline_median"}
    verdicts = {k: v for k, v in data["targets"].items() if k not in figures}
    assert len(verdicts) == 8 and all(isinstance(v, bool) for v in verdicts.values()), verdicts
    assert "## Targets" in fumet_proof.render_markdown(data)  # the report renders again from its JSON
    assert "Note: trained beside other runs" in fumet_proof.render_markdown(
        {**data, "notes": ["trained beside other runs"]}
    )
    assert len(data["fumet_history"]) == data["spec"]["train"]["epochs"]
    # Both runs' pose warm-ups: four candidates, the lowest photometric loss kept, in the report.
    for history in (data["fumet_history"], data["baseline_history"]):
        tally = history[0]["pose_candidates"]
        assert len(tally["rec"]) == 4 and tally["kept"] == min(range(4), key=tally["rec"].__getitem__)
    warmup = fumet_proof.pose_warmup_sentence("FUMET", fumet_proof.pose_warmup(data["fumet_history"]))
    assert f"kept {data['fumet_history'][0]['pose_candidates']['kept']}" in warmup
    assert all("diagnostics" in h for h in data["fumet_history"])
    assert (proof / "h_star.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    networks = data["oracle"]["networks"]
    assert set(networks) == {"fumet", "baseline", "init"}
    for net in networks.values():
        assert [r["rig"] for r in net["rows"]] == [r["rig"] for r in data["rigs"]]
        assert set(net["geometry"]) <= {r["rig"] for r in data["rigs"]}
    lsp_cars = data["oracle"]["lsp_heights"]
    assert list(lsp_cars) == [r["rig"] for r in data["rigs"]]
    fields = {"cars", "distinct_heights", "median_ratio", "mean_abs_rel"}
    assert all(set(e) == fields for e in lsp_cars.values())
    text = (proof / "fumet_proof.md").read_text()
    assert "## Where the H* error comes from" in text and "median LSP / true" in text
    assert "## Targets" in text and "trivial: constant depth" in text and "Per-epoch diagnostics" in text
    assert warmup in text
    assert "FUMET after `fumet-calibrate` (inference refit)" in text
    assert "val frames (where a choice between the two scales may be made" in text
    copy = proof / "copy"
    assert (copy / "fumet_proof.md").is_file() and (copy / "fumet_proof_h_star.png").is_file()
    assert "fumet_proof_h_star.png" in (copy / "fumet_proof.md").read_text()


def test_fumet_eval_reproduces_the_json(proof: Path, tmp_path: Path) -> None:
    data = json.loads((proof / "fumet_proof.json").read_text())
    for name in ("fumet", "baseline"):
        argv = ["--data-path", str(proof / data["world"]["path"]), "--checkpoint"]
        argv += [str(proof / data[name]["checkpoint"]), "--split", "synth", "--part", "test"]
        summary = run_eval([*argv, "--out", str(tmp_path / name)])
        assert summary["raw"]["abs_rel"] == pytest.approx(data[name]["abs_rel_raw"], rel=1e-9)
        assert summary["median_scaled"]["abs_rel"] == pytest.approx(data[name]["abs_rel_median"], rel=1e-9)


def test_ablation_rows(proof: Path) -> None:
    data = json.loads((proof / "fumet_ablation.json").read_text())
    assert data["skipped"] == {}  # cpu_bf16 was not asked for
    ran = ["proof", "official_road", "next_seed"]  # ABLATIONS' order
    assert [r["variant"] for r in data["rows"]] == ran
    flags = {r["variant"]: r["flags"] for r in data["rows"]}
    assert flags["proof"] == "(none)" and flags["official_road"] == "--road-masking-epochs 0"
    runs = proof / "ablation"
    configs = {n: json.loads((runs / n / "config.json").read_text()) for n in ran}
    # The reference and the seed rows each get plain Monodepth2 of their own seed and budget.
    by = {r["variant"]: r for r in data["rows"]}
    assert by["proof"]["baseline"]["run"] == "ablation/proof_baseline"
    assert by["next_seed"]["baseline"]["run"] == "ablation/next_seed_baseline"
    assert by["official_road"]["baseline"] is None
    for name, seed in (("proof_baseline", 0), ("next_seed_baseline", 1)):
        cfg = json.loads((runs / name / "config.json").read_text())
        assert cfg["seed"] == seed and cfg["alpha"] == 0 and cfg["beta"] == 0
        assert cfg["max_steps_per_epoch"] == 1
    reference = configs["proof"]
    assert reference["aux_normalisation"] == "official" and reference["first_update_epoch"] == 1
    assert all(c["rig_mode"] == "rig" for c in configs.values())
    assert reference["road_masking"] is False and reference["road_masking_epochs"] == 1
    assert configs["official_road"]["road_masking_epochs"] == 0
    assert flags["next_seed"] == "--seed 1" and configs["next_seed"]["seed"] == 1
    assert reference["seed"] == 0
    text = (proof / "fumet_ablation.md").read_text()
    assert "where we differ from the official code" in text
    # measured or, at this size, unmeasured; seeds that beat no trivial prediction left out
    assert fumet_proof.seed_spread_sentence(data["rows"], data["trivial_abs_rel_median"]) in text
    assert set(data["trivial_abs_rel_median"]) == {"constant", "mean_depth"}
    assert fumet_proof.seed_summary_sentence(data["rows"], trivial=data["trivial_abs_rel_median"]) in text
    assert "over 2 seeds (`proof`, `next_seed`)" in text
    assert "Note: trained apart" in fumet_proof.render_ablation({**data, "notes": ["trained apart"]})
    with_skip = fumet_proof.render_ablation({**data, "skipped": {"cpu_bf16": "no bf16 here"}})
    assert "Not run: `cpu_bf16`: no bf16 here." in with_skip
    ratio = by["next_seed"]["abs_rel_median"] / by["next_seed"]["baseline"]["abs_rel_median"]
    assert f"{ratio:.3f} ({by['next_seed']['baseline']['abs_rel_median']:.3f})" in text
    # The reference's settings, per seed, also after the inference refit, on val and test frames.
    assert by["official_road"]["other_scale"] is None
    for name in ("proof", "next_seed"):
        other = by[name]["other_scale"]
        assert other["checkpoint"] == f"ablation/{name}/last_inference_refit.pt"
        assert (proof / other["checkpoint"]).is_file()
        assert other["abs_rel_median"] == pytest.approx(by[name]["abs_rel_median"], rel=1e-6)
        assert set(other["val"]) == {"judged", "other"}
        assert (proof / f"eval_fumet_inference_refit_val_{name}" / "eval.json").is_file()  # its own folder
    assert "seed row | val: judged scale | val: other scale" in text
    # Each seed row's pose warm-up, FUMET's and its baseline's, from the runs' first epoch.
    for name in ("proof", "next_seed"):
        for warm in (by[name]["pose_warmup"], by[name]["baseline"]["pose_warmup"]):
            assert len(warm["candidates"]["rec"]) == 4 and warm["rec"] is not None
    assert "Pose warm-up per seed" in text and "- `next_seed`: FUMET: candidates' L_rec" in text
    assert "official_road" not in "".join(fumet_proof.warmup_lines(data["rows"]))
    judged = by["next_seed"]["other_scale"]["val"]["judged"]
    assert f"| next_seed | {judged['abs_rel_raw'] / judged['abs_rel_median']:.3f} (" in text


def test_every_ablation_rows_flags() -> None:
    """Each row's ``fumet-train`` arguments (the proof's, then the row's flags) parse to the one
    setting the row names, the rest as the reference's."""
    from fumet.train import config_from_args

    spec = fumet_proof.PRESETS["smoke"]

    def config(name: str) -> dict[str, Any]:
        argv = fumet_proof.train_argv(
            Path("world"), Path("run"), "http://lsp", spec, Path("pretrain"), "cpu", fumet=True
        )
        argv = argv[argv.index("--data-path") :] + fumet_proof.ablation_flags(name, spec)
        return config_from_args(argv)[0].to_dict()

    reference = config("proof")
    changed = {
        "official_scale_losses": {"scale_losses": "per-pixel", "scale_parameter": False},
        "no_scale_parameter": {"scale_parameter": False},
        "all_cars": {"min_car_height_px": 0, "skip_border_cars": False},
        "aux_cars": {"scale_losses": "per-pixel", "scale_parameter": False, "aux_normalisation": "cars"},
        "first_update_0": {"first_update_epoch": 0},
        "official_road": {"road_masking_epochs": 0},
        "road_masked": {"road_masking": True},
        "cpu_bf16": {"cpu_bf16": True},
        "top_silhouette": {"silhouette": "top"},
        "next_seed": {"seed": spec.train.seed + 1},
        "third_seed": {"seed": spec.train.seed + 2},
    }
    assert set(changed) == set(fumet_proof.ABLATIONS) - {"proof"}
    for name, settings in changed.items():
        cfg = config(name)
        diff = {k: v for k, v in cfg.items() if reference.get(k) != v}
        assert diff == settings, name


def test_skipped_ablations_follow_the_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    from fumet import train

    monkeypatch.setattr(train, "cpu_has_native_bf16", lambda: False)
    assert list(fumet_proof.skipped_ablations("cpu")) == ["cpu_bf16"]
    assert fumet_proof.skipped_ablations("cuda") == {}
    monkeypatch.setattr(train, "cpu_has_native_bf16", lambda: True)
    assert fumet_proof.skipped_ablations("cpu") == {}


def test_full_budget_ablation_reuses_the_proof_run(proof: Path) -> None:
    """Without --ablation-steps the reference row is the proof's own FUMET run, not a second copy."""
    argv = ["--out", str(proof), "--preset", "smoke", "--ablations", "--ablation-only", "next_seed"]
    assert fumet_proof.main(argv) == 0
    rows = {r["variant"]: r for r in json.loads((proof / "fumet_ablation.json").read_text())["rows"]}
    assert list(rows) == ["proof", "next_seed"]
    assert rows["proof"]["run"] == "runs/fumet" and rows["next_seed"]["run"] == "ablation/next_seed"
    assert rows["proof"]["baseline"]["run"] == "runs/baseline"  # the proof's own, not a copy
    assert rows["next_seed"]["baseline"]["run"] == "ablation/next_seed_baseline"
    proof_json = json.loads((proof / "fumet_proof.json").read_text())
    assert rows["proof"]["h_star_rel_errors"] == [r["rel_error"] for r in proof_json["rigs"]]


def test_seed_spread_closed_form() -> None:
    def row(name: str, errs: list[float | None], abs_rel: float) -> dict:
        return {"variant": name, "h_star_rel_errors": errs, "abs_rel_median": abs_rel}

    rows = [row("proof", [0.01, -0.03], 0.120), row("aux_cars", [0.2, 0.1], 0.2)]
    rows.append(row("next_seed", [-0.01, 0.0], 0.125))
    spread = fumet_proof.seed_spread(rows)
    assert spread == pytest.approx({"h_star_max_abs_diff": 0.03, "abs_rel_median_abs_diff": 0.005})
    assert "3.0 points" in fumet_proof.seed_spread_sentence(rows)
    assert fumet_proof.seed_spread(rows[:2]) is None  # no twin: the spread is unmeasured
    # A rig that learned nothing in either run is left out; none left: unmeasured.
    assert fumet_proof.seed_spread([row("proof", [None, 0.02], 0.1), rows[2]])["h_star_max_abs_diff"] == 0.02
    assert fumet_proof.seed_spread([row("proof", [None, None], 0.1), rows[2]]) is None
    assert "unmeasured" in fumet_proof.seed_spread_sentence(rows[:2])
    # Three seeds: the range per rig, over the seeds that learned it.
    three = [*rows, row("third_seed", [0.04, None], 0.118)]
    spread = fumet_proof.seed_spread(three)
    assert spread == pytest.approx({"h_star_max_abs_diff": 0.05, "abs_rel_median_abs_diff": 0.007})
    assert "with 3 seeds differ by up to 5.0 points" in fumet_proof.seed_spread_sentence(three)


def test_seed_summary_counts_the_seeds_meeting_the_raw_over_median_target() -> None:
    def row(name: str, raw: float, worst: float, baseline: float | None) -> dict:
        return {
            "variant": name,
            "abs_rel_raw": raw,
            "abs_rel_median": 0.1,
            "h_star_max_abs_rel_error": worst,
            "baseline": {"abs_rel_median": baseline} if baseline else None,
        }

    rows = [row("proof", 0.116, 0.045, 0.1), row("all_cars", 0.3, 0.1, None)]
    rows.append(row("next_seed", 0.1007, 0.012, 0.08))
    text = fumet_proof.seed_summary_sentence(rows)
    assert "over 2 seeds (`proof`, `next_seed`)" in text
    assert "largest |H* error| 4.5 % / 1.2 %" in text
    assert "raw / median AbsRel 1.160 / 1.007 (at most 1.10 in 1 of 2)" in text
    assert "baseline 1.000 / 1.250." in text
    assert fumet_proof.seed_summary_sentence(rows[:2]) == ""  # one seed: nothing to summarise


def test_a_seed_that_learned_nothing_never_meets_a_target_and_is_no_spread() -> None:
    """A collapsed run's raw / median AbsRel can fall below 1.10 (seed 2 of the 2026-12-24 study:
    0.363, its median-scaled AbsRel 2.894): it must not count as met, nor widen the seed spread."""
    trivial = {"constant": 0.539, "mean_depth": 0.275}

    def row(name: str, raw: float, median: float, errs: list[float], baseline: float) -> dict:
        worst = max(abs(e) for e in errs)
        return {
            "variant": name,
            "abs_rel_raw": raw,
            "abs_rel_median": median,
            "h_star_rel_errors": errs,
            "h_star_max_abs_rel_error": worst,
            "baseline": {"abs_rel_median": baseline},
        }

    rows = [
        row("proof", 0.130, 0.124, [0.012, 0.008, -0.040], 0.125),
        row("next_seed", 0.132, 0.129, [0.015, 0.015, -0.007], 2.830),
        row("third_seed", 1.051, 2.894, [-0.553, -0.724, -0.532], 1.423),
    ]
    text = fumet_proof.seed_summary_sentence(rows, trivial=trivial)
    assert "(at most 1.10 in 2 of 3)" in text  # not 3 of 3: third_seed's 0.363 does not count
    assert "baseline 0.992 / – (its baseline learned nothing) / – (its baseline learned nothing)." in text
    assert (
        "learned nothing (median-scaled AbsRel not below a trivial prediction's 0.275): `third_seed` (2.894)"
        in text
    )
    assert "in 3 of 3" in fumet_proof.seed_summary_sentence(rows)  # unknown trivial figures: every run counts
    spread = fumet_proof.seed_spread(rows, trivial)
    assert spread == pytest.approx({"h_star_max_abs_diff": 0.033, "abs_rel_median_abs_diff": 0.005})
    sentence = fumet_proof.seed_spread_sentence(rows, trivial)
    assert "with 2 seeds differ by up to 3.3 points" in sentence and "Left out of the spread" in sentence


def test_parallel_runs_stop_at_the_first_failure(tmp_path: Path) -> None:
    """A run that fails early stops its partner at once, with the failing run's log tail."""
    import sys
    import time

    logs, runs = tmp_path / "logs", tmp_path / "runs"
    logs.mkdir()
    jobs = {
        "slow": [sys.executable, "-c", "import time; time.sleep(60)"],
        "broken": [sys.executable, "-c", "print('no LSP'); raise SystemExit(3)"],
    }
    t0 = time.perf_counter()
    with pytest.raises(RuntimeError, match=r"fumet-train broken failed with exit code 3(.|\n)*no LSP"):
        fumet_proof.train_runs(jobs, runs, logs, epochs=1, parallel=True)
    assert time.perf_counter() - t0 < 30


def test_evaluation_is_reused_only_for_the_same_checkpoint(
    proof: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A report rebuilt from finished runs reuses their evaluations, never another checkpoint's."""
    import shutil

    from benchmarks import pipeline

    data = json.loads((proof / "fumet_proof.json").read_text())
    world, ckpt, out, logs = proof / data["world"]["path"], tmp_path / "last.pt", tmp_path / "eval", tmp_path
    shutil.copy(proof / data["fumet"]["checkpoint"], ckpt)
    first = pipeline.evaluate_depth(world, ckpt, out, logs)
    assert first["raw"]["abs_rel"] == pytest.approx(data["fumet"]["abs_rel_raw"], rel=1e-9)
    calls: list[list[str]] = []
    real = pipeline.run_cli
    monkeypatch.setattr(pipeline, "run_cli", lambda argv, log: (calls.append(argv), real(argv, log))[1])
    assert pipeline.evaluate_depth(world, ckpt, out, logs) == first and calls == []
    shutil.copy(proof / data["baseline"]["checkpoint"], ckpt)  # other weights under the same path
    second = pipeline.evaluate_depth(world, ckpt, out, logs)
    assert len(calls) == 1
    assert second["raw"]["abs_rel"] == pytest.approx(data["baseline"]["abs_rel_raw"], rel=1e-9)
    assert pipeline.evaluate_depth(world, ckpt, out, logs, part="val") != second  # other arguments
    assert len(calls) == 2


def test_a_collapsed_seed_without_an_inference_refit_is_reported_not_fatal() -> None:
    """A run whose geometry collapsed has no road to refit on: fumet-calibrate refuses, and the
    reports say so instead of failing (a seed of the 2026-12-24 study did that)."""
    refused = {
        "label": "FUMET after `fumet-calibrate` (inference refit)",
        "refused": "fumet-calibrate: error: no road",
    }
    fine = {
        "label": refused["label"],
        "abs_rel_raw": 0.13,
        "abs_rel_median": 0.12,
        "scale_ratio_median": 1.02,
        "val": {
            "judged": {
                "abs_rel_raw": 0.127,
                "abs_rel_median": 0.120,
                "scale_ratio_median": 1.05,
                "n_images": 9,
            },
            "other": {
                "abs_rel_raw": 0.126,
                "abs_rel_median": 0.120,
                "scale_ratio_median": 1.04,
                "n_images": 9,
            },
        },
    }
    rows = [
        {
            "variant": "proof",
            "abs_rel_raw": 0.13,
            "abs_rel_median": 0.124,
            "scale_ratio_median": 1.03,
            "other_scale": fine,
        },
        {
            "variant": "third_seed",
            "abs_rel_raw": 11.0,
            "abs_rel_median": 0.9,
            "scale_ratio_median": 9.0,
            "other_scale": refused,
        },
    ]
    text = "\n".join(fumet_proof.other_scale_table(rows))
    assert "| proof | 1.058 (1.050) | 1.050 (1.040) | 1.048 (1.030) | 1.083 (1.020) |" in text
    assert (
        "`third_seed` has no other scale: `fumet-calibrate` refused (fumet-calibrate: error: no road)."
        in text
    )
    assert "| third_seed |" not in text
    assert fumet_proof.other_scale_table(rows[1:]) == [
        "`third_seed` has no other scale: `fumet-calibrate` refused (fumet-calibrate: error: no road).",
        "",
    ]
    assert "refused (fumet-calibrate: error: no road)" in fumet_proof._other_scale_val_lines(refused)[0]
    assert fumet_proof._other_scale_val_lines(None) == []


def test_pose_warmup_in_words_with_one_network_or_none() -> None:
    one = [{"epoch": 1, "rec": 0.077, "diagnostics": {"translation_ratio": 0.46}}, {"epoch": 2}]
    assert fumet_proof.pose_warmup(one) == {"candidates": None, "translation_ratio": 0.46, "rec": 0.077}
    words = fumet_proof.pose_warmup_sentence("baseline", fumet_proof.pose_warmup(one))
    assert words == "baseline: one pose network, s|t| / true motion 0.46 after it"
    no_diag = fumet_proof.pose_warmup(
        [{"epoch": 1, "rec": 0.07, "pose_candidates": {"rec": [0.07, 0.06], "kept": 1, "steps": 9}}]
    )
    assert fumet_proof.pose_warmup_sentence("FUMET", no_diag) == (
        "FUMET: candidates' L_rec 0.0700 / 0.0600, kept 1, no translation diagnostic"
    )
    assert fumet_proof.pose_warmup([]) is None
    assert fumet_proof.pose_warmup_sentence("FUMET", None) == "FUMET: no warm-up record"
    assert fumet_proof.warmup_lines([{"variant": "proof", "pose_warmup": None, "baseline": None}]) == []
