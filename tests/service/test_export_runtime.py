"""lsp-export (parity check, int8, metadata, CLI) and lsp.runtime (torch-free import, metadata)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from lsp import export as lsp_export
from lsp.export import Int8GateError, ParityError, export_onnx, random_masked_crops
from lsp.model import create_model, load_checkpoint
from lsp.preprocess import prepare_batch
from lsp.quantize import (
    DEFAULT_INT8_TOLERANCE_M,
    DEFAULT_VARIANTS,
    SERVICE_MAX_BATCH,
    Variant,
    conv_coverage,
)
from lsp.runtime import SizePrior
from service.settings import Settings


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


def test_int8_models_that_need_vnni_are_flagged_on_cpus_without_it(caplog) -> None:
    from lsp.quantize import Variant
    from lsp.runtime import int8_saturates_here

    needs = {"int8_needs_vnni": "true"}
    avx2, vnni = frozenset({"sse2", "avx2"}), frozenset({"avx2", "avx512f", "avx512_vnni"})
    assert int8_saturates_here(needs, avx2)
    assert not int8_saturates_here(needs, vnni) and not int8_saturates_here(
        needs, frozenset({"avx2", "amx_int8"})
    )
    assert not int8_saturates_here({"int8_needs_vnni": "false"}, avx2)
    assert not int8_saturates_here({}, avx2)  # fp32, or an int8 from before the flag
    assert not int8_saturates_here(needs, None) and not int8_saturates_here(
        needs, frozenset({"asimd"})
    )  # not x86
    assert Variant("a").needs_vnni and not Variant("b", reduce_range=True).needs_vnni
    assert not Variant("c", weight_type="QUInt8").needs_vnni


def test_int8_export(exported, kitti_crops) -> None:
    result = exported["result"]
    assert exported["int8"] == exported["onnx"].with_name("tiny.int8.onnx") and exported["int8"].is_file()
    int8 = SizePrior(exported["int8"], threads=1)
    assert int8.metadata["quantization"].startswith("int8 static")
    assert int8.version == result.metadata["version"]
    assert int8.metadata["int8_variant"] == result.int8_variant == result.int8_report.chosen
    chosen = next(v for v in DEFAULT_VARIANTS if v.name == result.int8_variant)
    assert json.loads(int8.metadata["int8_needs_vnni"]) is chosen.needs_vnni
    dims = int8.predict(kitti_crops)
    assert dims.shape == (6, 3) and np.isfinite(dims).all()
    assert result.int8_max_abs_diff_m is not None and result.int8_max_abs_diff_m < 0.05
    assert set(result.int8_mean_abs_diff_m) == {"height", "width", "length"}
    assert exported["int8"].stat().st_size < exported["onnx"].stat().st_size


def test_int8_is_static_and_covers_every_convolution(exported) -> None:
    """Static quantisation: QDQ pairs or QLinearConv on all convolutions, no dynamic quantisation."""
    import onnx

    ops = {n.op_type for n in onnx.load(str(exported["int8"])).graph.node}
    assert ops & {"QuantizeLinear", "DequantizeLinear", "QLinearConv"}
    assert not ops & {"DynamicQuantizeLinear", "MatMulInteger", "ConvInteger"}
    fp32_convs = sum(n.op_type == "Conv" for n in onnx.load(str(exported["onnx"])).graph.node)
    quantised, total = conv_coverage(exported["int8"])
    chosen = exported["result"].int8_report.result(exported["result"].int8_variant)
    assert total == fp32_convs > 0
    # Every conv, or every pointwise one where the chosen variant leaves the depthwise convs in fp32.
    assert quantised == chosen.quantized_convs and quantised >= total * 2 // 3


def test_int8_passes_the_gate_on_the_kitti_crops(exported, kitti_crops) -> None:
    report = exported["result"].int8_report
    assert report.batch_size == SERVICE_MAX_BATCH == Settings.model_fields["max_batch"].default
    chosen = report.result(report.chosen)
    assert chosen.passed_gate and set(chosen.max_height_change_m) == {"parity", "synthetic"}
    assert max(chosen.max_height_change_m.values()) <= DEFAULT_INT8_TOLERANCE_M == 0.005
    assert chosen.ratio_vs_fp32 is not None and chosen.ratio_vs_fp32 > 0
    fp32 = SizePrior(exported["onnx"], threads=1).predict(kitti_crops)[:, 0]
    int8 = SizePrior(exported["int8"], threads=1).predict(kitti_crops)[:, 0]
    assert np.abs(int8 - fp32).max() <= DEFAULT_INT8_TOLERANCE_M
    # Every variant was tried and reported; the chosen one is the fastest of those that passed.
    assert [v.name for v in report.variants] == [v.name for v in DEFAULT_VARIANTS]
    passing = [v for v in report.variants if v.passed_gate]
    assert chosen.ratio_vs_fp32 == max(v.ratio_vs_fp32 for v in passing)


@pytest.mark.parametrize(
    ("variants", "tolerance_m", "match"),
    [
        (DEFAULT_VARIANTS[:1], 1e-9, "no int8 variant kept the heights"),
        # E.g. a full disk: every variant fails to be built. The error names the cause, not the gate.
        (
            (Variant("no-such-format", quant_format="NoSuchFormat"),),
            0.005,
            r"could be built \(first error: Attr",
        ),
    ],
    ids=["out-of-tolerance", "none-built"],
)
def test_int8_gate_refuses_when_no_variant_passes(
    exported, kitti_crops, tmp_path, variants, tolerance_m, match
) -> None:
    out = tmp_path / "strict.onnx"
    with pytest.raises(Int8GateError, match=match):
        export_onnx(
            exported["checkpoint"],
            out,
            int8=True,
            crops=kitti_crops[:2],
            int8_calibration=kitti_crops,
            int8_synthetic_eval=kitti_crops[2:4],
            int8_variants=variants,
            int8_tolerance_m=tolerance_m,
            int8_seconds=0.05,
        )
    assert not out.exists() and not out.with_name("strict.int8.onnx").exists()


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
