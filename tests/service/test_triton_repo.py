"""``lsp-export --triton-repo``: the Triton model repository, its config parsed as Triton's ModelConfig."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from lsp import export as lsp_export
from lsp.model import create_model
from lsp.runtime import SizePrior
from lsp.triton import model_config_text, preferred_batch_sizes, write_triton_repository

model_config_pb2 = pytest.importorskip(
    "tritonclient.grpc.model_config_pb2", reason="tritonclient[grpc] (the dev extra) is not installed"
)
from google.protobuf import text_format  # noqa: E402


def parse_config(path: Path) -> object:
    """``config.pbtxt`` parsed strictly (unknown fields or bad syntax raise) as Triton's ModelConfig."""
    return text_format.Parse(path.read_text(encoding="utf-8"), model_config_pb2.ModelConfig())


def test_repository_layout_and_config(exported: dict, tmp_path: Path) -> None:
    prior = SizePrior(exported["onnx"], threads=1)
    model_dir = write_triton_repository(exported["onnx"], tmp_path / "repo", max_batch=24, queue_delay_us=700)
    assert model_dir == tmp_path / "repo" / "lsp"
    assert (model_dir / "1" / "model.onnx").read_bytes() == Path(exported["onnx"]).read_bytes()
    cfg = parse_config(model_dir / "config.pbtxt")
    MC = model_config_pb2
    assert cfg.name == "lsp" and cfg.platform == "onnxruntime_onnx" and cfg.max_batch_size == 24
    assert [(t.name, t.data_type, list(t.dims)) for t in cfg.input] == [
        ("crops", MC.TYPE_FP32, [3, prior.spec.input_size, prior.spec.input_size])
    ]
    assert [(t.name, t.data_type, list(t.dims)) for t in cfg.output] == [
        ("dims_m", MC.TYPE_FP32, [len(prior.dims)])
    ]
    assert list(cfg.dynamic_batching.preferred_batch_size) == [4, 8, 16, 24]
    assert cfg.dynamic_batching.max_queue_delay_microseconds == 700
    assert [(g.kind, g.count) for g in cfg.instance_group] == [
        (MC.ModelInstanceGroup.KIND_CPU, 1),
        (MC.ModelInstanceGroup.KIND_GPU, 1),
    ]
    params = {k: v.string_value for k, v in cfg.parameters.items()}
    assert params == prior.metadata  # every metadata entry, JSON (quotes, braces) intact
    assert json.loads(params["model_config"])["input_size"] == prior.spec.input_size


def test_cli_writes_the_repository_and_refuses_bad_instances(tmp_path: Path, capsys) -> None:
    torch.manual_seed(2)
    model = create_model("convnextv2_atto", dims=("height",), input_size=32)
    ckpt = tmp_path / "h.pt"
    torch.save({"model_config": model.config.to_dict(), "model": model.state_dict()}, ckpt)
    out, repo = tmp_path / "h.onnx", tmp_path / "repo"
    argv = ["--checkpoint", str(ckpt), "--out", str(out), "--parity-random", "2", "--triton-repo", str(repo)]
    with pytest.raises(SystemExit) as exc:
        lsp_export.main([*argv, "--triton-instances", "tpu"])
    assert exc.value.code == 2 and not out.exists()
    assert "--triton-instances must list cpu and/or gpu" in capsys.readouterr().err
    assert lsp_export.main([*argv, "--triton-name", "heights", "--triton-instances", "cpu"]) == 0
    assert "wrote Triton model repository" in capsys.readouterr().out
    cfg = parse_config(repo / "heights" / "config.pbtxt")
    assert cfg.name == "heights"
    assert [g.kind for g in cfg.instance_group] == [model_config_pb2.ModelInstanceGroup.KIND_CPU]
    assert list(cfg.input[0].dims) == [3, 32, 32] and list(cfg.output[0].dims) == [1]
    assert json.loads(cfg.parameters["dims"].string_value) == ["height"]


def test_bad_graph_and_arguments_are_refused(exported: dict) -> None:
    import onnx

    model = onnx.load(str(exported["onnx"]))
    with pytest.raises(ValueError, match="instances must be"):
        model_config_text(model, instances=("tpu",))
    model.graph.input[0].type.tensor_type.shape.dim[2].dim_param = "h"  # a symbolic spatial axis
    with pytest.raises(ValueError, match="axis 2 is symbolic"):
        model_config_text(model)
    assert preferred_batch_sizes(1) == [1] and preferred_batch_sizes(64) == [4, 8, 16, 32, 64]
