"""``benchmarks.lsp_views --quick`` end to end (toy sizes: the plumbing and the report's contract)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from benchmarks import lsp_views

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def views(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("lsp_views")
    assert lsp_views.main(["--out", str(out), "--quick", "--report", str(out / "copy" / "lsp_views")]) == 0
    return {"out": out, "data": json.loads((out / "lsp_views.json").read_text())}


def test_every_share_and_seed_is_trained_on_its_own_photos(views: dict[str, Any]) -> None:
    out, data = views["out"], views["data"]
    assert [(m["road_views"], m["seed"]) for m in data["models"]] == [(0.0, 0), (0.0, 1), (0.5, 0), (0.5, 1)]
    for share in (0, 0.5):
        config = json.loads((out / f"dvm_road{share:g}" / "lsp_synth_config.json").read_text())
        assert config["road_views"] == share and config["catalogue_part"] == "train"
    seeds = {
        json.loads((out / "runs" / f"road0.5_seed{s}" / "config.json").read_text())["seed"] for s in (0, 1)
    }
    assert seeds == {0, 1}


def test_validation_shows_trained_models_and_held_out_unseen_ones(views: dict[str, Any]) -> None:
    out = views["out"]
    parts = {
        name: json.loads((out / folder / "kitti_object" / "meta.json").read_text())["catalogue_part"]
        for name, folder in (("validation", "eval_train_part"), ("held-out", "eval_test_part"))
    }
    assert parts == {"validation": "train", "held-out": "test"}


def test_report_has_baselines_means_verdict_and_the_rear_view_reader(views: dict[str, Any]) -> None:
    data = views["data"]
    for name in ("validation", "held-out"):
        assert {"Fixed height", "Best constant (oracle)"} <= set(data["baselines"][name])
        for share in ("0", "0.5"):
            mean, std = data["means"][share][name]["all"]["height"]
            assert mean > 0 and std >= 0
    assert [v["road_views"] for v in data["verdict"]] == ["0.5"]
    assert data["verdict"][0]["verdict"] in ("helps", "hurts", "within the seeds' spread")
    reader = data["rear_view_reader"]
    assert 0 < reader["body_type_oracle_length_abs_rel"] < reader["median_length_abs_rel"]
    md = (views["out"] / "copy" / "lsp_views.md").read_text()
    assert "## Verdict (decided on validation)" in md and "What a rear view can tell" in md


def test_bad_shares_are_a_one_line_error(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="--shares needs at least two shares"):
        lsp_views.main(["--out", str(tmp_path), "--quick", "--shares", "0.5"])
