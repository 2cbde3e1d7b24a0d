"""``benchmarks.render_speed`` runs every renderer it times (it broke once when a job gained a field)."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks import render_speed


def test_render_speed_times_every_row(tmp_path: Path) -> None:
    assert render_speed.main(["--crops", "1", "--frames", "1", "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "render_speed.json").read_text())["rows"]
    assert len(rows) == 5 and all(r["per_wall_second"] > 0 for r in rows)
    assert any("fumet-synth frame" in r["what"] for r in rows)
