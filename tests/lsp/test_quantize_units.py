"""``lsp.quantize``'s choice of the convolutions a variant leaves in float (no quantisation run)."""

from __future__ import annotations

import onnx
from onnx import helper

from lsp.quantize import Variant, float_convs


def _three_convs() -> onnx.ModelProto:
    """stem (3 -> 4) -> depthwise (group 4) -> pointwise (4 -> 4): three Conv nodes in graph order."""

    def conv(name: str, x: str, w: str, group: int = 1) -> onnx.NodeProto:
        return helper.make_node("Conv", [x, w], [name + "_out"], name=name, group=group)

    nodes = [conv("stem", "x", "w0"), conv("dw", "stem_out", "w1", group=4), conv("pw", "dw_out", "w2")]
    inits = [
        helper.make_tensor("w0", onnx.TensorProto.FLOAT, [4, 3, 3, 3], [0.0] * 108),
        helper.make_tensor("w1", onnx.TensorProto.FLOAT, [4, 1, 3, 3], [0.0] * 36),
        helper.make_tensor("w2", onnx.TensorProto.FLOAT, [4, 4, 1, 1], [0.0] * 16),
    ]
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1, 3, 8, 8])],
        [helper.make_tensor_value_info("pw_out", onnx.TensorProto.FLOAT, None)],
        inits,
    )
    return helper.make_model(graph)


def test_float_convs_follow_the_variant() -> None:
    model = _three_convs()
    assert float_convs(model, Variant("all-int8")) == []
    assert float_convs(model, Variant("dw", skip_depthwise=True)) == ["dw"]
    assert float_convs(model, Variant("first", fp32_first_conv=True)) == ["stem"]
    assert float_convs(model, Variant("last", fp32_last_convs=1)) == ["pw"]
    both = Variant("ends", fp32_first_conv=True, fp32_last_convs=1, skip_depthwise=True)
    assert float_convs(model, both) == ["stem", "dw", "pw"]  # graph order, no duplicates
    assert float_convs(model, Variant("more-than-there-are", fp32_last_convs=9)) == ["stem", "dw", "pw"]


def test_variant_description_names_what_stays_float_and_the_calibration() -> None:
    text = Variant("v", reduce_range=True, fp32_first_conv=True, fp32_last_convs=4, calibration="Percentile")
    described = text.describe()
    assert "7-bit int8 weights" in described
    assert "first conv and last 4 convs left fp32" in described
    assert "percentile calibration" in described
    assert "calibration" not in Variant("plain").describe()


def _conv_model(path, input_name: str) -> None:
    """One 3x3 conv (3 -> 4 channels) with random weights and a dynamic batch axis."""
    import numpy as np
    from onnx import numpy_helper

    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.normal(size=(4, 3, 3, 3)).astype(np.float32), "w")
    node = helper.make_node("Conv", [input_name, "w"], ["y"], name="conv", pads=[1, 1, 1, 1])
    graph = helper.make_graph(
        [node],
        "g",
        [helper.make_tensor_value_info(input_name, onnx.TensorProto.FLOAT, ["N", 3, 8, 8])],
        [helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, ["N", 4, 8, 8])],
        [w],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))


def test_calibration_chunks_are_equal_so_histogram_calibration_takes_any_count(tmp_path) -> None:
    import numpy as np

    from lsp.quantize import INPUT_NAME, _BatchReader, quantize_variant

    for n, size in ((46, 2), (13, 1), (32, 8), (5, 5)):
        reader = _BatchReader(np.zeros((n, 3, 8, 8), np.float32))
        chunks = [item[INPUT_NAME].shape[0] for item in iter(reader.get_next, None)]
        assert set(chunks) == {size} and sum(chunks) == n
    fp32 = tmp_path / "conv.onnx"
    _conv_model(fp32, INPUT_NAME)
    calib = np.random.default_rng(1).random((13, 3, 8, 8), dtype=np.float32)
    out = tmp_path / "conv.int8.onnx"
    quantize_variant(fp32, out, Variant("pct", calibration="Percentile"), calib)  # 13 crops: chunks of 1
    assert any(n.op_type in ("QuantizeLinear", "QLinearConv") for n in onnx.load(str(out)).graph.node)


def _two_conv_model(path, input_name: str) -> None:
    """conv "even" (3 -> 4, 3x3, evenly spread weights) -> conv "spiky" (4 -> 4, 1x1, one huge weight
    per output channel, on an all-zero input channel, beside small ones that int8 rounds to almost
    nothing) -> mean over space: (N, 4)."""
    import numpy as np
    from onnx import numpy_helper

    rng = np.random.default_rng(0)
    w_even = rng.normal(size=(4, 3, 3, 3)).astype(np.float32)
    w_spiky = rng.uniform(0.2, 1.0, size=(4, 4, 1, 1)).astype(np.float32)
    w_even[0] = 0.0  # channel 0 of "a" is zero, so the spike sets the int8 scale but adds nothing
    w_spiky[:, 0] = 200.0
    nodes = [
        helper.make_node("Conv", [input_name, "we"], ["a"], name="even", pads=[1, 1, 1, 1]),
        helper.make_node("Conv", ["a", "ws"], ["b"], name="spiky"),
        helper.make_node("ReduceMean", ["b"], ["y"], axes=[2, 3], keepdims=0),
    ]
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info(input_name, onnx.TensorProto.FLOAT, ["N", 3, 8, 8])],
        [helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, ["N", 4])],
        [numpy_helper.from_array(w_even, "we"), numpy_helper.from_array(w_spiky, "ws")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))


def test_sensitive_convs_keeps_the_most_harmful_conv_in_float_and_only_as_many_as_needed(tmp_path) -> None:
    import numpy as np

    from lsp.quantize import INPUT_NAME, conv_coverage, quantize_variant, sensitive_convs

    fp32 = tmp_path / "two.onnx"
    _two_conv_model(fp32, INPUT_NAME)
    calib = np.random.default_rng(1).random((8, 3, 8, 8), dtype=np.float32)
    variant = Variant("s", fp32_most_sensitive=1)
    # A tolerance nothing meets: the one allowed float conv is the spiky one, not the first in order.
    assert sensitive_convs(fp32, variant, calib, 0, 1e-9, tmp_path) == ["spiky"]
    # A tolerance everything meets: nothing is kept in float.
    assert sensitive_convs(fp32, variant, calib, 0, 1e9, tmp_path) == []
    assert not list(tmp_path.glob("*.probe.onnx"))
    out = tmp_path / "two.int8.onnx"
    quantize_variant(fp32, out, variant, calib, also_float=["spiky"])
    assert conv_coverage(out) == (1, 2)
    quantize_variant(fp32, out, variant, calib, only=["spiky"])
    assert conv_coverage(out) == (1, 2)
    assert "up to 1 most sensitive convs" in variant.describe()
