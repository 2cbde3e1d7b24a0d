"""``benchmarks.lsp_engines``: ONNX Runtime and OpenVINO on the same ONNX file, timed and gated."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from benchmarks import lsp_engines


def test_engines_run_the_same_model_and_agree(tiny_onnx: Path, kitti_fixture: Path, tmp_path: Path) -> None:
    """Every fp32 / bf16 engine runs the tiny LSP at two batches (3 does not divide the 14 parity
    crops: the static-batch padding path), stays within the gate of ONNX Runtime fp32, and the report
    names what it could not run (no int8 model beside this one)."""
    model = tmp_path / "lsp.onnx"
    shutil.copyfile(tiny_onnx, model)
    out = tmp_path / "engines"
    argv = ["--onnx", str(model), "--batches", "1", "3", "--seconds", "0.05", "--rounds", "1"]
    assert lsp_engines.main([*argv, "--kitti", str(kitti_fixture), "--out", str(out)]) == 0
    data = json.loads(out.with_suffix(".json").read_text())
    assert data["openvino"], "openvino is part of the project's extras ('.[openvino]', in '.[all]')"
    assert data["parity_crops"] == 14 and set(data["by_batch"]) == {"1", "3"}
    for engines in data["by_batch"].values():
        assert set(engines) == {"onnxruntime fp32", "openvino fp32", "openvino bf16"}
        assert engines["onnxruntime fp32"]["x_onnxruntime_fp32"] == 1.0
        assert engines["openvino fp32"]["max_height_change_mm"] < 0.5  # same graph, same precision
        assert all(e["images_per_s"] > 0 and e["gate"] for e in engines.values())
    assert set(data["skipped"]) == {"onnxruntime int8", "openvino int8"}
    assert "no int8 model" in data["skipped"]["openvino int8"]
    assert "| openvino bf16 |" in out.with_suffix(".md").read_text()
