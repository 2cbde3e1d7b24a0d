"""``benchmarks.lsp_proof --quick`` end to end (toy sizes: checks the plumbing and the report's contract)."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from benchmarks import lsp_proof

pytestmark = pytest.mark.timeout(240)

BUDGET = ("--budget-min", "30")
ROW_LABELS = ("Fixed height", "Best constant (oracle)", "LSP")
TARGETS = (
    "height AbsRel (All) <= 0.5 x fixed prior's",
    "height AbsRel (All) below the best constant's",
    "width AbsRel (All)",
    "length AbsRel (All)",
    "height AbsRel Hard / Easy",
    "median signed height error",
    "H* from LSP heights on exact geometry, largest rig error",
)


@pytest.fixture(scope="module")
def proof(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("lsp_proof")
    # With a time budget, as the cpu preset runs (the quick preset's one epoch is its cap).
    argv = ["--out", str(out), "--quick", *BUDGET, "--report", str(out / "copy" / "lsp_proof")]
    assert lsp_proof.main(argv) == 0
    return out


def _data(proof: Path) -> dict[str, Any]:
    return json.loads((proof / "lsp_proof.json").read_text())


def test_both_tables_carry_lsp_fixed_and_oracle_rows(proof: Path) -> None:
    data = _data(proof)
    assert data["preset"] == "quick"
    for name in ("synthetic", "real"):
        table = data["tables"][name]
        labels = [r["label"] for r in table["rows"]]
        assert labels[:3] == list(ROW_LABELS), labels
        for row in table["rows"]:
            assert set(row["abs_rel"]) == {"easy", "moderate", "hard", "all"}
            assert all(isinstance(v, float) for v in row["abs_rel"]["all"].values())
    oracle = data["tables"]["synthetic"]["rows"][1]
    assert set(oracle["constants_m"]) == {"height", "width", "length"}


def test_real_table_counts_the_64_real_cars(proof: Path) -> None:
    real = _data(proof)["tables"]["real"]
    assert real["n_by_column"]["all"] == 58 + 6
    assert real["mask_sources"] == {"box": 64}
    assert "tests/data/kitti_object_dev" in real["root"] and "shared" not in real["root"]


def test_synthetic_set_is_held_out(proof: Path) -> None:
    config = json.loads((proof / "eval" / "fumet_synth_config.json").read_text())
    assert config["catalogue_part"] == "test"
    synth_config = json.loads((proof / "dvm" / "lsp_synth_config.json").read_text())
    assert synth_config["catalogue_part"] == "train"
    # Training and evaluation cars come from one catalogue edition, the latest unless asked.
    assert (
        synth_config["catalogue_edition"]
        == config["catalogue_edition"]
        == _data(proof)["spec"]["catalogue_edition"]
    )
    assert (
        config["catalogue_edition"] == 2 and "--catalogue-edition 2" in (proof / "lsp_proof.md").read_text()
    )
    assert _data(proof)["tables"]["synthetic"]["n_by_column"]["all"] > 0


def test_targets_are_listed_and_judged(proof: Path) -> None:
    data = _data(proof)
    by_name = {t["target"]: t for t in data["targets"]}
    assert set(TARGETS) <= set(by_name)
    for t in data["targets"]:
        assert t["pass"] in (True, False, None) and t["bound"]
        if t["pass"] is not None:
            assert t["value"] is not None
    lsp = next(r for r in data["tables"]["synthetic"]["rows"] if r["label"] == "LSP")
    w = lsp["abs_rel"]["all"]["width"]
    assert by_name["width AbsRel (All)"]["value"] == pytest.approx(w)
    assert by_name["width AbsRel (All)"]["pass"] == (w <= 0.05)
    assert len(data["h_star_oracle"]["rows"]) == 3
    text = (proof / "lsp_proof.md").read_text()
    assert "## Targets" in text and "not results" in text and "## H* oracle" in text


def test_models_plot_timings_and_report_copy(proof: Path) -> None:
    data = _data(proof)
    assert (proof / "lsp.onnx").is_file()
    assert data["export"]["int8_onnx"] is None or Path(data["export"]["int8_onnx"]).is_file()
    assert (proof / "lsp_height_scatter.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert data["plot"]["coloured_by"] == "body type"
    assert set(data["seconds"]) >= {"lsp_synth", "lsp_train", "lsp_export", "eval_synth", "h_star_oracle"}
    assert len(data["load_average_before"]) == 3 and len(data["load_average_after"]) == 3
    assert data["wall_s"] < 180
    copy = proof / "copy"
    assert (copy / "lsp_proof_height_scatter.png").is_file()
    assert "lsp_proof_height_scatter.png" in (copy / "lsp_proof.md").read_text()


def test_quick_export_tries_only_its_int8_variants(proof: Path) -> None:
    """``lsp-export --int8-variants``: only the named variants are quantised, timed and reported."""
    report = json.loads((proof / "lsp_export.json").read_text())
    expected = list(lsp_proof.PRESETS["quick"].int8_variants or ())
    assert len(expected) == 2
    if report.get("int8_refused"):  # neither passed the gate at toy size: the table still lists both
        assert all(name in report["int8_variants"] for name in expected)
    else:
        assert [v["name"] for v in report["int8_report"]["variants"]] == expected
        assert report["int8_variant"] in expected


def test_the_time_budget_chose_the_epochs_and_the_report_says_how(proof: Path) -> None:
    data = _data(proof)
    budget = data["lsp_budget"]
    assert data["spec"]["budget_min"] == 30.0 and data["lsp_epochs"] == budget["epochs"] == 1
    assert budget["max_epochs"] == 1 and 18 < budget["time_budget_min"] < 22  # 30 - rendering - 8 reserved
    run_config = json.loads((proof / "lsp_run" / "config.json").read_text())
    assert run_config["epochs"] == 1 and run_config["time_budget_min"] is None  # replays as --epochs 1
    assert "1 epoch(s) (chosen by the proof's 30-min budget" in (proof / "lsp_proof.md").read_text()


def test_a_second_run_reuses_every_stage(proof: Path) -> None:
    before = (proof / "lsp.onnx").stat().st_mtime_ns
    # A folder from before the analysis-only settings existed is still reused (they touch no stage).
    spec_path = proof / "lsp_proof_spec.json"
    saved = json.loads(spec_path.read_text())
    spec_path.write_text(
        json.dumps({k: v for k, v in saved.items() if k not in lsp_proof.ANALYSIS_ONLY_FIELDS})
    )
    assert lsp_proof.main(["--out", str(proof), "--quick", *BUDGET]) == 0
    assert (proof / "lsp.onnx").stat().st_mtime_ns == before
    assert _data(proof)["seconds"]["lsp_train"] < 5


def test_bad_input_is_a_one_line_error(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="--workers must be >= 1"):
        lsp_proof.main(["--out", str(tmp_path), "--quick", "--workers", "0"])
    with pytest.raises(SystemExit, match="--budget-min must exceed the 8 min"):
        lsp_proof.main(["--out", str(tmp_path), "--quick", "--budget-min", "5"])
    with pytest.raises(SystemExit, match="--preset gpu needs --device cuda"):
        lsp_proof.main(["--out", str(tmp_path), "--preset", "gpu"])
    with pytest.raises(SystemExit):  # argparse: invalid choice
        lsp_proof.main(["--out", str(tmp_path), "--quick", "--catalogue-edition", "3"])


def test_a_folder_of_another_preset_is_refused(proof: Path) -> None:
    with pytest.raises(SystemExit, match="holds a proof with other settings"):
        lsp_proof.main(["--out", str(proof)])
    for other in (("--catalogue-edition", "1"), ("--seed", "1")):
        with pytest.raises(SystemExit, match="holds a proof with other settings"):
            lsp_proof.main(["--out", str(proof), "--quick", *BUDGET, *other])


def test_missing_real_frames_are_a_one_line_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(lsp_proof, "REPO", tmp_path)
    with pytest.raises(SystemExit, match="real KITTI frames missing"):
        lsp_proof.main(["--out", str(tmp_path / "out"), "--quick"])


def test_cpu_preset_trains_in_bf16_only_where_the_cpu_has_bf16_instructions(monkeypatch) -> None:
    import fumet.train

    spec = lsp_proof.PRESETS["cpu"].lsp
    assert spec.amp == "native-bf16" and lsp_proof.PRESETS["quick"].lsp.amp == "auto"
    monkeypatch.setattr(fumet.train, "cpu_has_native_bf16", lambda: True)
    assert lsp_proof.resolve_amp(spec, "cpu") == "bf16"
    assert lsp_proof.resolve_amp(spec, "cuda") == "auto"  # CUDA: lsp-train's own bf16/fp16 choice
    monkeypatch.setattr(fumet.train, "cpu_has_native_bf16", lambda: False)
    assert lsp_proof.resolve_amp(spec, "cpu") == "auto"  # emulated bf16 would be ~10x slower: fp32


def test_report_breaks_the_synthetic_errors_down_by_body_type(proof: Path) -> None:
    data = _data(proof)
    rows = data["by_body_type"]
    assert rows[-1]["body_type"] == "all"
    assert (
        rows[-1]["n"] == data["tables"]["synthetic"]["n_by_column"]["all"] == sum(r["n"] for r in rows[:-1])
    )
    lsp_all = lsp_proof._row(data["tables"]["synthetic"], "LSP")["abs_rel"]["all"]
    assert rows[-1]["height"] == pytest.approx(lsp_all["height"])
    assert "## By body type" in (proof / "lsp_proof.md").read_text()


def test_quick_run_rendered_road_views_and_trained_with_lowres(proof: Path) -> None:
    synth_config = json.loads((proof / "dvm" / "lsp_synth_config.json").read_text())
    assert synth_config["road_views"] == lsp_proof.PRESETS["quick"].lsp.road_views
    run_config = json.loads((proof / "lsp_run" / "config.json").read_text())
    assert run_config["augment"]["lowres"] is True


def test_body_type_table_against_hand_computed_errors() -> None:
    from synth.catalogue import catalogue_part

    samples = [SimpleNamespace(dims_hwl_m=hwl) for hwl in ((1.5, 1.6, 3.5), (1.3, 1.8, 4.5), (1.4, 1.8, 4.6))]
    groups = ["city car", "sports", "sports"]
    pred = np.array([[1.65, 1.6, 3.5], [1.3, 1.8, 4.5], [1.4, 1.8, 4.6 * 0.9]])
    rows = {
        r["body_type"]: r
        for r in lsp_proof.body_type_table(samples, pred, ["height", "width", "length"], groups)
    }
    assert rows["city car"]["n"] == 1 and rows["city car"]["height"] == pytest.approx(0.1)
    assert rows["city car"]["height_median_signed"] == pytest.approx(0.1)
    assert rows["sports"]["length"] == pytest.approx(0.05) and rows["sports"]["height"] == 0.0
    assert rows["all"]["n"] == 3 and rows["all"]["height"] == pytest.approx(0.1 / 3)
    sports_h = np.mean([m.height_m for m in catalogue_part("train") if m.body_type == "sports"])
    want = (abs(sports_h - 1.3) / 1.3 + abs(sports_h - 1.4) / 1.4) / 2
    assert rows["sports"]["oracle_height"] == pytest.approx(want)
    first = lsp_proof.body_type_table(samples, pred, ["height", "width", "length"], groups, edition=1)
    sports_h1 = np.mean([m.height_m for m in catalogue_part("train", 1) if m.body_type == "sports"])
    got = next(r for r in first if r["body_type"] == "sports")["oracle_height"]
    assert got == pytest.approx((abs(sports_h1 - 1.3) / 1.3 + abs(sports_h1 - 1.4) / 1.4) / 2)


def test_view_table_against_hand_computed_errors(tmp_path: Path) -> None:
    from lsp.data.kitti_object import KittiObject, write_label

    # alpha -pi/2: seen from straight behind (90 deg end-on); 0.9 rad: 51.6 deg (oblique); pi: side on
    # (labels keep 2 decimals, hence within 0.1 deg).
    alphas = (-1.57, 0.9, 3.14, 1.57)
    (tmp_path / "image_2").mkdir()
    (tmp_path / "label_2").mkdir()
    objs = [KittiObject("Car", 0.0, 0, a, (0, 0, 9, 9), (1.5, 1.7, 4.0), (0, 1.6, 10), 0.0) for a in alphas]
    write_label(tmp_path / "label_2" / "000000.txt", objs)
    samples = [SimpleNamespace(frame_id="000000", line_index=i, dims_hwl_m=(1.5, 1.7, 4.0)) for i in range(4)]
    angles = lsp_proof.view_angles_deg(tmp_path, samples)
    assert angles == pytest.approx([90.0, 51.57, 0.0, 90.0], abs=0.1)
    pred = np.array([[1.5, 1.7, 5.0], [1.65, 1.7, 4.0], [1.5, 1.7, 3.6], [1.5, 1.7, 4.4]])
    groups = ["city car", "city car", "sports", "city car"]
    rows = {
        r["body_type"]: r
        for r in lsp_proof.view_table(samples, pred, ["height", "width", "length"], groups, angles)
    }
    end_on = rows["city car"]["end-on"]
    assert end_on["n"] == 2 and end_on["length_median_signed"] == pytest.approx((0.25 + 0.1) / 2)
    assert rows["city car"]["oblique"] == {
        "n": 1,
        "height_median_signed": pytest.approx(0.1),
        "length_median_signed": 0.0,
    }
    assert rows["city car"]["side-on"] == {"n": 0, "height_median_signed": None, "length_median_signed": None}
    assert rows["sports"]["side-on"]["length_median_signed"] == pytest.approx(-0.1)
    assert rows["all"]["end-on"]["n"] == 2 and [r["body_type"] for r in rows.values()][-1] == "all"
    assert "end-on (70-90°) cars" in lsp_proof.view_markdown(list(rows.values()))


def test_report_breaks_the_synthetic_errors_down_by_view(proof: Path) -> None:
    data = _data(proof)
    assert data["by_view"][-1]["body_type"] == "all"
    total = sum(data["by_view"][-1][name]["n"] for name, _, _ in lsp_proof.VIEW_BINS)
    assert total == data["tables"]["synthetic"]["n_by_column"]["all"]
    assert "## By view (held-out synthetic, every car)" in (proof / "lsp_proof.md").read_text()


def test_box_height_table_against_hand_computed_errors() -> None:
    from lsp.bench_table import FixedPrior

    gt = (1.5, 1.7, 4.0)
    # 10 px and 20 px: under Hard's 25 px, in no level; 30 px Moderate/Hard; 100 px Easy and up.
    samples = [
        SimpleNamespace(dims_hwl_m=gt, box_height_px=10.0, levels=()),
        SimpleNamespace(dims_hwl_m=gt, box_height_px=20.0, levels=()),
        SimpleNamespace(dims_hwl_m=gt, box_height_px=30.0, levels=("moderate", "hard")),
        SimpleNamespace(dims_hwl_m=gt, box_height_px=100.0, levels=("easy", "moderate", "hard")),
    ]
    pred = np.array([[1.8, 1.7, 5.0], [1.5, 1.7, 4.8], [1.35, 1.7, 4.0], [1.5, 1.7, 4.0]])
    rows = {r["bin"]: r for r in lsp_proof.box_height_table(samples, pred, ["height", "width", "length"])}
    assert list(rows) == ["0-25 px", "25-40 px", "40-80 px", "80+ px", "in no KITTI level", "all"]
    small = rows["0-25 px"]
    assert (
        small["n"] == 2 and small["height"] == pytest.approx(0.1) and small["length"] == pytest.approx(0.225)
    )
    assert small["length_median_signed"] == pytest.approx(0.225)
    assert rows["in no KITTI level"] == small | {"bin": "in no KITTI level"}
    assert rows["25-40 px"]["height_median_signed"] == pytest.approx(-0.1)
    assert rows["40-80 px"] == {"bin": "40-80 px", "n": 0} | {
        k: None
        for k in (
            "height",
            "height_median_signed",
            "fixed_height",
            "length",
            "length_median_signed",
            "fixed_length",
        )
    }
    fixed = FixedPrior()
    assert rows["all"]["fixed_height"] == pytest.approx(abs(fixed.height_m - 1.5) / 1.5)
    assert rows["all"]["fixed_length"] == pytest.approx(abs(fixed.length_m - 4.0) / 4.0)
    assert rows["all"]["n"] == 4 and rows["all"]["height"] == pytest.approx(0.2 / 4 + 0.15 / 1.5 / 4)
    assert "cars by box height" in lsp_proof.box_height_markdown(list(rows.values()))


def test_report_breaks_the_synthetic_errors_down_by_box_height(proof: Path) -> None:
    data = _data(proof)
    rows = {r["bin"]: r for r in data["by_box_height"]}
    n = data["tables"]["synthetic"]["n_by_column"]
    assert rows["all"]["n"] == n["all"]
    assert sum(rows[lsp_proof._bin_name(lo, hi)]["n"] for lo, hi in lsp_proof.BOX_HEIGHT_BINS_PX) == n["all"]
    assert rows["all"]["height"] == pytest.approx(
        lsp_proof._row(data["tables"]["synthetic"], "LSP")["abs_rel"]["all"]["height"]
    )
    assert "## By box height (held-out synthetic, every car)" in (proof / "lsp_proof.md").read_text()


def test_hidden_table_groups_cars_by_their_labels(tmp_path: Path) -> None:
    from lsp.data.kitti_object import KittiObject, write_label

    (tmp_path / "image_2").mkdir()
    (tmp_path / "label_2").mkdir()
    # (truncation, occlusion, box height px): whole, occlusion 2, truncated 0.7, small and whole.
    cases = [(0.0, 0, 60.0), (0.0, 2, 60.0), (0.7, 0, 60.0), (0.0, 0, 20.0)]
    objs = [
        KittiObject("Car", t, o, 0.0, (0, 0, 9, h), (1.5, 1.7, 4.0), (0, 1.6, 10), 0.0) for t, o, h in cases
    ]
    write_label(tmp_path / "label_2" / "000000.txt", objs)
    samples = [
        SimpleNamespace(frame_id="000000", line_index=i, dims_hwl_m=(1.5, 1.7, 4.0), box_height_px=h)
        for i, (_, _, h) in enumerate(cases)
    ]
    pred = np.array([[1.5, 1.7, 4.0], [1.65, 1.7, 4.4], [1.2, 1.7, 4.0], [1.5, 1.7, 3.0]])
    rows = {
        r["group"]: r for r in lsp_proof.hidden_table(tmp_path, samples, pred, ["height", "width", "length"])
    }
    assert rows["25 px and up, occlusion 0, truncation <= 0.15"] == {
        "group": "25 px and up, occlusion 0, truncation <= 0.15", "n": 1, "height": 0.0, "length": 0.0,
    }  # fmt: skip
    occluded = rows["25 px and up, occlusion 2"]
    assert (
        occluded["n"] == 1
        and occluded["height"] == pytest.approx(0.1)
        and occluded["length"] == pytest.approx(0.1)
    )
    assert rows["25 px and up, truncation over 0.5"]["height"] == pytest.approx(0.2)
    assert rows["under 25 px, occlusion 0, truncation <= 0.15"]["length"] == pytest.approx(0.25)
    assert rows["under 25 px, the rest"] == {
        "group": "under 25 px, the rest",
        "n": 0,
        "height": None,
        "length": None,
    }
    assert sum(r["n"] for r in rows.values()) == len(samples)


def test_report_breaks_the_synthetic_errors_down_by_occlusion(proof: Path) -> None:
    data = _data(proof)
    assert sum(r["n"] for r in data["by_hidden"]) == data["tables"]["synthetic"]["n_by_column"]["all"]
    assert (
        "## By occlusion and truncation (held-out synthetic, every car)"
        in (proof / "lsp_proof.md").read_text()
    )


def test_resolution_sweep_of_a_constant_prior_is_its_closed_form_error() -> None:
    from lsp.bench_table import FixedPrior
    from synth.catalogue import catalogue_part

    prior = FixedPrior()
    rows = lsp_proof.resolution_sweep(prior, (16, 24), 2, 1, seed=3)
    test = catalogue_part("test", 1)
    assert [r["body_type"] for r in rows][-1] == "all" and rows[-1]["n"] == 2 * len(test)
    vans = [m for m in test if m.body_type == "van"]
    van = next(r for r in rows if r["body_type"] == "van")
    want = np.median([(prior.length_m - m.length_m) / m.length_m for m in vans for _ in range(2)])
    assert van["n"] == 2 * len(vans) and set(van) == {"body_type", "n", "16", "24"}
    assert van["24"]["length_median_signed"] == pytest.approx(want)
    assert van["16"] == van["24"]  # a constant reads every size alike
    assert "16 px: L / H" in lsp_proof.sweep_markdown(rows)
    assert lsp_proof.resolution_sweep(prior, (), 2, 1, seed=3) == []


def test_report_carries_the_resolution_sweep(proof: Path) -> None:
    data = _data(proof)
    sizes = [str(s) for s in lsp_proof.PRESETS["quick"].sweep_sizes_px]
    assert data["resolution_sweep"][-1]["body_type"] == "all"
    assert all(set(r) == {"body_type", "n", *sizes} for r in data["resolution_sweep"])
    assert "## Resolution sweep (held-out models rendered alone)" in (proof / "lsp_proof.md").read_text()


def test_command_line_overrides_reach_the_spec() -> None:
    def spec(*argv: str) -> lsp_proof.ProofSpec:
        return lsp_proof.spec_from_args(lsp_proof.build_parser().parse_args(["--out", "x", *argv]))

    cpu = lsp_proof.PRESETS["cpu"]
    assert spec() == cpu and not cpu.lsp.lowres and cpu.catalogue_edition == 2
    got = spec("--lowres", "--seed", "3", "--catalogue-edition", "1", "--epochs", "7")
    assert (got.lsp.lowres, got.lsp.seed, got.catalogue_edition, got.lsp.epochs) == (True, 3, 1, 7)
    assert got.budget_min is None  # exactly --epochs, whatever the time
    assert spec("--truncation-area", "0.1", "0.9").lsp.truncation_area == (0.1, 0.9)


def test_a_reused_export_still_names_its_int8_model(tmp_path: Path) -> None:
    # A rerun on a finished folder reuses lsp_export.json; the int8 row must not vanish with it.
    (tmp_path / "lsp.onnx").write_bytes(b"fp32")
    (tmp_path / "lsp_export.json").write_text(json.dumps({"int8_variant": "qdq-conv-sensitive"}))
    data = lsp_proof.export_lsp(tmp_path / "missing.pt", tmp_path, 1.0, tmp_path)
    assert data["int8_onnx"] is None and data["int8_variant"] == "qdq-conv-sensitive"
    (tmp_path / "lsp.int8.onnx").write_bytes(b"int8")
    assert lsp_proof.export_lsp(tmp_path / "missing.pt", tmp_path, 1.0, tmp_path)["int8_onnx"] == str(
        tmp_path / "lsp.int8.onnx"
    )
