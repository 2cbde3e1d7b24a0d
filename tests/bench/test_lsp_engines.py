"""``benchmarks.lsp_engines`` and ``SizePrior(engine="openvino")``: ONNX Runtime and OpenVINO on the
same ONNX file, timed and gated.

OpenVINO runs in child processes here: loaded into the test process, it made a later torch training
test crash (a segfault in ``tests/bench/test_train_speed.py``), so it must not share a process with
torch's CPU training; the serving stack never imports torch.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.common import child_env

REPO = Path(__file__).resolve().parents[2]


def _python(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, *argv], cwd=REPO, env=child_env(1), capture_output=True, text=True, timeout=300
    )


def test_engines_run_the_same_model_and_agree(tiny_onnx: Path, kitti_fixture: Path, tmp_path: Path) -> None:
    """Every fp32 / bf16 engine runs the tiny LSP at two batches (3 does not divide the 14 parity
    crops: the padding path), stays within the gate of ONNX Runtime fp32, and the report names what it
    could not run (no int8 model beside this one)."""
    model = tmp_path / "lsp.onnx"
    shutil.copyfile(tiny_onnx, model)
    out = tmp_path / "engines"
    argv = ["--onnx", str(model), "--batches", "1", "3", "--seconds", "0.05", "--rounds", "1"]
    proc = _python("-m", "benchmarks.lsp_engines", *argv, "--kitti", str(kitti_fixture), "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads(out.with_suffix(".json").read_text())
    assert data["openvino"], "openvino is part of the project's extras ('.[openvino]', in '.[all]')"
    assert data["parity_crops"] == 14 and set(data["by_batch"]) == {"1", "3"}
    for engines in data["by_batch"].values():
        assert set(engines) == {"onnxruntime fp32", "openvino fp32", "openvino bf16"}
        assert engines["onnxruntime fp32"]["x_onnxruntime_fp32"] == 1.0
        assert engines["openvino fp32"]["max_height_change_mm"] < 0.1  # same graph, same precision
        assert all(e["images_per_s"] > 0 and e["gate"] for e in engines.values())
    assert set(data["skipped"]) == {"onnxruntime int8", "openvino int8", "openvino int8 + bf16"}
    assert "no int8 model" in data["skipped"]["openvino int8"]
    assert "| openvino bf16 |" in out.with_suffix(".md").read_text()


CHECK_OPENVINO = """
import json, sys
import numpy as np
from lsp.export import random_masked_crops
from lsp.runtime import SizePrior
path = sys.argv[1]
crops = random_masked_crops(5, seed=1)
reference = SizePrior(path, threads=1, max_batch=2).predict(crops)
out = {}
for precision in (None, "f32", "bf16"):
    prior = SizePrior(path, threads=1, max_batch=2, engine="openvino", precision=precision)
    got = prior.predict(crops)
    out[str(precision)] = {"providers": prior.providers, "shape": list(got.shape),
                           "max_diff_m": float(np.abs(got - reference).max())}
print(json.dumps(out))
"""


def test_size_prior_runs_on_openvino_like_onnxruntime(tiny_onnx: Path) -> None:
    """``SizePrior(engine="openvino")``: the same heights as ONNX Runtime's (f32, the default, within
    0.1 mm; bf16 within the int8 gate's 5 mm) through chunks of two and a last chunk of one (two
    compiled sizes), its engine named in ``providers``; settings it cannot take are one-line errors."""
    from lsp.runtime import SizePrior

    proc = _python("-c", CHECK_OPENVINO, str(tiny_onnx))
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["None"]["providers"] == ["OpenVINO CPU (f32)"]  # f32 unless asked (OpenVINO's default: bf16)
    assert got["f32"]["providers"] == ["OpenVINO CPU (f32)"] and got["f32"]["max_diff_m"] < 1e-4
    assert got["None"]["max_diff_m"] < 1e-4
    assert got["bf16"]["providers"] == ["OpenVINO CPU (bf16)"] and got["bf16"]["shape"] == [5, 3]
    assert got["bf16"]["max_diff_m"] < 0.005
    with pytest.raises(ValueError, match="engine must be one of"):
        SizePrior(tiny_onnx, engine="tensorrt")
    with pytest.raises(ValueError, match="OpenVINO setting"):
        SizePrior(tiny_onnx, precision="bf16")
