"""lsp-export (parity check, int8, metadata, CLI) and lsp.runtime (torch-free import, metadata)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from lsp import export as lsp_export
from lsp.export import ParityError, export_onnx, random_masked_crops
from lsp.model import create_model, load_checkpoint
from lsp.preprocess import prepare_batch
from lsp.runtime import SizePrior


def test_runtime_and_service_import_without_torch() -> None:
    code = (
        "import sys, lsp.runtime, service.app, service.main\n"
        "bad = sorted(m for m in ('torch', 'timm', 'onnx', 'albumentations', 'cv2') if m in sys.modules)\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_export_metadata_and_parity(exported, prior, kitti_crops) -> None:
    result = exported["result"]
    assert result.parity_crops == len(kitti_crops) + 4
    assert result.parity_max_abs_diff_m <= 1e-4
    meta = prior.metadata
    model, _ = load_checkpoint(exported["checkpoint"])
    assert meta["version"] == lsp_export.weights_version(model.state_dict())
    assert meta["config_hash"] == "0123456789ab" and meta["backbone"] == "convnextv2_atto"
    assert json.loads(meta["output_names"]) == ["height_m", "width_m", "length_m"]
    assert meta["output_units"] == "m" and json.loads(meta["input_size"]) == 64
    assert prior.spec == model.crop_spec and prior.dims == ("height", "width", "length")
    batch = prepare_batch(kitti_crops, prior.spec)
    with torch.inference_mode():
        expected = model(torch.from_numpy(batch)).numpy()
    for n in (1, 3, 6):  # the batch axis is dynamic
        np.testing.assert_allclose(prior.predict_prepared(batch[:n]), expected[:n], atol=1e-4)
    assert prior.predict_prepared(batch[:0]).shape == (0, 3)
    with pytest.raises(ValueError, match="expected a batch"):
        prior.predict_prepared(batch[:, :, :32, :32])


def test_int8_export(exported, kitti_crops) -> None:
    result = exported["result"]
    int8 = SizePrior(exported["int8"], threads=1)
    assert int8.metadata["quantization"].startswith("int8") and int8.version == result.metadata["version"]
    dims = int8.predict(kitti_crops)
    assert dims.shape == (6, 3) and np.isfinite(dims).all()
    assert result.int8_max_abs_diff_m is not None and result.int8_max_abs_diff_m < 0.05
    assert set(result.int8_mean_abs_diff_m) == {"height", "width", "length"}
    assert exported["int8"].stat().st_size < exported["onnx"].stat().st_size


def test_parity_failure_refuses_the_export(exported, tmp_path, monkeypatch) -> None:
    real_export = lsp_export._export_graph

    def export_a_different_model(model, path, opset):  # a broken exporter: the graph is not the model
        broken = create_model("convnextv2_atto", input_size=64)
        broken.load_state_dict(model.state_dict())
        with torch.no_grad():
            broken.head[-1].bias += 0.01
        real_export(broken.eval(), path, opset)

    monkeypatch.setattr(lsp_export, "_export_graph", export_a_different_model)
    out = tmp_path / "broken.onnx"
    with pytest.raises(ParityError, match="tolerance") as info:
        export_onnx(exported["checkpoint"], out, crops=random_masked_crops(3))
    assert info.value.max_abs_diff_m > 1e-4
    assert not out.exists()
    assert lsp_export.main(["--checkpoint", str(exported["checkpoint"]), "--out", str(out)]) == 1
    assert not out.exists()


def test_cli_and_height_only_model(tmp_path, capsys) -> None:
    torch.manual_seed(1)
    model = create_model("convnextv2_atto", dims=("height",), input_size=32)
    ckpt = tmp_path / "h.pt"
    torch.save({"model_config": model.config.to_dict(), "model": model.state_dict()}, ckpt)
    out = tmp_path / "h.onnx"
    assert (
        lsp_export.main(["--checkpoint", str(ckpt), "--out", str(out), "--report", str(tmp_path / "r.json")])
        == 0
    )
    assert "max |onnx - torch|" in capsys.readouterr().out
    prior = SizePrior(out)
    assert prior.dims == ("height",) and prior.metadata["config_hash"] == "unknown"
    assert prior.predict(random_masked_crops(2)).shape == (2, 1)
    assert json.loads((tmp_path / "r.json").read_text())["parity_max_abs_diff_m"] <= 1e-4


def test_height_only_model_served_with_nulls(serve, tmp_path) -> None:
    import io

    import httpx
    from PIL import Image

    from service.settings import Settings

    model = create_model("convnextv2_atto", dims=("height",), input_size=32)
    ckpt = tmp_path / "h.pt"
    torch.save({"model_config": model.config.to_dict(), "model": model.state_dict()}, ckpt)
    export_onnx(ckpt, tmp_path / "h.onnx", crops=random_masked_crops(2))
    live = serve(Settings(model_path=tmp_path / "h.onnx", threads=1, max_wait_ms=0))
    buf = io.BytesIO()
    Image.fromarray(np.full((20, 30, 4), 200, np.uint8)).save(buf, format="PNG")
    resp = httpx.post(live.url + "/predict_dims", files=[("image", ("a.png", buf.getvalue(), "image/png"))])
    assert resp.status_code == 200, resp.text
    pred = resp.json()["predictions"][0]
    assert pred["height_m"] > 0 and pred["width_m"] is None and pred["length_m"] is None
