"""A Triton model repository for an exported LSP: ``DIR/<name>/1/model.onnx`` and ``DIR/<name>/config.pbtxt``.

The config is read from the ONNX graph itself, so it cannot disagree with the model: platform
``onnxruntime_onnx``, ``max_batch_size``, the input (``crops`` FP32 [3, S, S]) and output (``dims_m``
FP32 [D]) with the graph's names, element types and shapes less the batch axis, dynamic batching with
preferred batch sizes and a queue delay, one instance group per device kind asked for, and every
``metadata_props`` entry of the model (version, dims, input_size, mean, std, ...) as a string
parameter. Triton serves it at ``/v2/models/<name>``; the FUMET client reads the parameters from
``/v2/models/<name>/config`` (``fumet.lsp_client.V2Client``).

Written as protobuf text format by hand (no Triton package needed at export time); the tests parse
it with ``tritonclient``'s generated ``model_config_pb2`` messages.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import onnx
from google.protobuf import text_encoding

DEFAULT_MODEL_NAME = "lsp"
DEFAULT_MAX_BATCH = 32
DEFAULT_QUEUE_DELAY_US = 5000
INSTANCE_KINDS = {"cpu": "KIND_CPU", "gpu": "KIND_GPU"}
# ONNX TensorProto element types -> Triton data types (those an LSP graph can hold).
_TRITON_TYPES = {
    onnx.TensorProto.FLOAT: "TYPE_FP32",
    onnx.TensorProto.FLOAT16: "TYPE_FP16",
    onnx.TensorProto.DOUBLE: "TYPE_FP64",
    onnx.TensorProto.INT64: "TYPE_INT64",
    onnx.TensorProto.INT32: "TYPE_INT32",
    onnx.TensorProto.UINT8: "TYPE_UINT8",
}


@dataclass(frozen=True)
class TensorConfig:
    """One graph input or output as Triton sees it: name, Triton type, dims without the batch axis."""

    name: str
    data_type: str
    dims: tuple[int, ...]


def _tensor(value: onnx.ValueInfoProto, fallback_last: int | None = None) -> TensorConfig:
    """The Triton view of a graph tensor whose first axis is the (dynamic) batch axis.

    A symbolic non-batch axis is refused, except the last one when ``fallback_last`` gives its size.
    """
    ttype = value.type.tensor_type
    if ttype.elem_type not in _TRITON_TYPES:
        raise ValueError(f"graph tensor {value.name!r}: ONNX element type {ttype.elem_type} not supported")
    axes = list(ttype.shape.dim)
    if len(axes) < 2:
        raise ValueError(f"graph tensor {value.name!r} has {len(axes)} axes; expected a batch axis and more")
    dims: list[int] = []
    for i, axis in enumerate(axes[1:], start=1):
        if axis.HasField("dim_value") and axis.dim_value > 0:
            dims.append(int(axis.dim_value))
        elif i == len(axes) - 1 and fallback_last is not None:
            dims.append(fallback_last)
        else:
            raise ValueError(f"graph tensor {value.name!r} axis {i} is symbolic; Triton needs its size")
    return TensorConfig(value.name, _TRITON_TYPES[ttype.elem_type], tuple(dims))


def _quote(text: str) -> str:
    """A protobuf text-format string literal (C escapes; non-ASCII as escaped UTF-8 bytes)."""
    return '"' + text_encoding.CEscape(text.encode("utf-8"), as_utf8=False) + '"'


def preferred_batch_sizes(max_batch: int) -> list[int]:
    """Powers of two from 4 up to ``max_batch``, and ``max_batch`` itself (sorted, unique)."""
    sizes = {n for n in (4, 8, 16, 32, 64, 128, 256) if n < max_batch}
    sizes.add(max_batch)
    return sorted(sizes)


def model_config_text(
    model: onnx.ModelProto,
    name: str = DEFAULT_MODEL_NAME,
    *,
    max_batch: int = DEFAULT_MAX_BATCH,
    queue_delay_us: int = DEFAULT_QUEUE_DELAY_US,
    instances: Sequence[str] = ("cpu", "gpu"),
    instance_count: int = 1,
) -> str:
    """``config.pbtxt`` of an exported LSP (protobuf text format of Triton's ``ModelConfig``).

    Args:
        model: the ONNX model written by ``lsp-export`` (graph and ``metadata_props``).
        name: the model's name in the repository (the folder name, and ``/v2/models/<name>``).
        max_batch: Triton's ``max_batch_size``: most crops in one run of the model.
        queue_delay_us: longest a request waits for others to fill a preferred batch, microseconds.
        instances: device kinds that get an instance group, of ``cpu`` and ``gpu`` (a server without
            a GPU refuses to load a model with a GPU group: give ``("cpu",)`` there).
        instance_count: model instances per group (per GPU for the GPU group).
    """
    if max_batch < 1 or queue_delay_us < 0 or instance_count < 1:
        raise ValueError("max_batch and instance_count must be >= 1 and queue_delay_us >= 0")
    kinds = list(dict.fromkeys(instances))
    if not kinds or any(k not in INSTANCE_KINDS for k in kinds):
        raise ValueError(f"instances must be a non-empty list of {sorted(INSTANCE_KINDS)}: {list(instances)}")
    graph = model.graph
    inputs = [v for v in graph.input if v.name not in {init.name for init in graph.initializer}]
    if len(inputs) != 1 or len(graph.output) != 1:
        raise ValueError(f"expected one graph input and one output: {len(inputs)} and {len(graph.output)}")
    meta = {p.key: p.value for p in model.metadata_props}
    n_dims = len(json.loads(meta["dims"])) if "dims" in meta else None
    tin, tout = _tensor(inputs[0]), _tensor(graph.output[0], fallback_last=n_dims)

    def tensor_block(t: TensorConfig) -> str:
        dims = ", ".join(str(d) for d in t.dims)
        return f"  {{\n    name: {_quote(t.name)}\n    data_type: {t.data_type}\n    dims: [ {dims} ]\n  }}"

    groups = ",\n".join(
        f"  {{\n    name: {_quote(f'{name}_{kind}')}\n    kind: {INSTANCE_KINDS[kind]}\n"
        f"    count: {instance_count}\n  }}"
        for kind in kinds
    )
    preferred = ", ".join(str(n) for n in preferred_batch_sizes(max_batch))
    params = "".join(
        f"parameters {{\n  key: {_quote(key)}\n  value: {{ string_value: {_quote(value)} }}\n}}\n"
        for key, value in sorted(meta.items())
    )
    return (
        f"# Written by lsp-export: the LSP {meta.get('name', name)} version {meta.get('version', '?')}.\n"
        f"name: {_quote(name)}\n"
        'platform: "onnxruntime_onnx"\n'
        f"max_batch_size: {max_batch}\n"
        "version_policy: { latest: { num_versions: 1 } }\n"
        f"input [\n{tensor_block(tin)}\n]\n"
        f"output [\n{tensor_block(tout)}\n]\n"
        "dynamic_batching {\n"
        f"  preferred_batch_size: [ {preferred} ]\n"
        f"  max_queue_delay_microseconds: {queue_delay_us}\n"
        "}\n"
        f"instance_group [\n{groups}\n]\n"
        f"{params}"
    )


def write_triton_repository(
    onnx_path: str | Path,
    repo_dir: str | Path,
    name: str = DEFAULT_MODEL_NAME,
    *,
    max_batch: int = DEFAULT_MAX_BATCH,
    queue_delay_us: int = DEFAULT_QUEUE_DELAY_US,
    instances: Sequence[str] = ("cpu", "gpu"),
    instance_count: int = 1,
) -> Path:
    """Write ``repo_dir/<name>/1/model.onnx`` (a copy of ``onnx_path``) and ``repo_dir/<name>/config.pbtxt``.

    An existing ``repo_dir/<name>`` is replaced; other models in ``repo_dir`` are left alone. Returns
    the model's folder. Arguments as ``model_config_text``.
    """
    if not name or "/" in name or name in (".", ".."):
        raise ValueError(f"bad Triton model name {name!r}")
    onnx_path = Path(onnx_path)
    text = model_config_text(
        onnx.load(str(onnx_path)),
        name,
        max_batch=max_batch,
        queue_delay_us=queue_delay_us,
        instances=instances,
        instance_count=instance_count,
    )
    model_dir = Path(repo_dir) / name
    if model_dir.exists():
        shutil.rmtree(model_dir)
    (model_dir / "1").mkdir(parents=True)
    shutil.copyfile(onnx_path, model_dir / "1" / "model.onnx")
    (model_dir / "config.pbtxt").write_text(text, encoding="utf-8")
    return model_dir
