"""``benchmarks.train_speed --quick``: every variant of both trainers timed, the report written."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks import train_speed


def test_train_speed_quick_times_every_variant(tmp_path: Path) -> None:
    out = tmp_path / "train_speed"
    assert train_speed.main(["--quick", "--out", str(out), "--workdir", str(tmp_path / "w")]) == 0
    data = json.loads(out.with_suffix(".json").read_text())
    lsp, fm = data["lsp"], data["fumet"]
    assert set(lsp["variants"]) == set(train_speed.LSP_VARIANTS)
    assert lsp["variants"]["fp32"]["ratio_vs_fp32"] == 1.0
    assert all(v["images_per_s"] > 0 for v in lsp["variants"].values())
    assert all(v > 0 for v in lsp["loader"].values())
    assert set(fm["variants"]) == set(train_speed.FUMET_VARIANTS)
    assert all(v["step_s"] > 0 for v in fm["variants"].values())
    assert fm["loader_frames_per_s_workers_0"] > 0
    text = out.with_suffix(".md").read_text()
    assert "lsp-train step" in text and "fumet-train step" in text and data["cpu"]["name"] in text
