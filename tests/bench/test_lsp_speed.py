"""benchmarks.lsp_speed's timers and its choice of the in-process reference (no model needed)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from benchmarks.lsp_speed import concurrent_images_per_s, fp32_best, images_per_s


def test_concurrent_runs_add_up_their_rates() -> None:
    def sleepy(batch: np.ndarray) -> None:
        time.sleep(0.02)  # 4 crops per 20 ms: 200 images/s on one thread, releasing the GIL

    batch = np.zeros((4, 3, 2, 2), np.float32)
    one = images_per_s(sleepy, batch, 0.3)
    two = concurrent_images_per_s(sleepy, batch, 2, 0.3)
    assert one == pytest.approx(200, rel=0.25)
    assert two == pytest.approx(2 * one, rel=0.25)  # two threads side by side: twice the rate


def test_the_reference_is_the_fastest_fp32_arrangement_and_batch() -> None:
    network = {
        "torch eager": {1: 90.0, 8: 95.0},  # not ONNX Runtime fp32: never the reference
        "ONNX Runtime fp32": {1: 40.0, 8: 45.0},
        "ONNX Runtime fp32, 2 runs x 1 thread": {1: 47.0, 8: 44.0},
        "ONNX Runtime int8": {1: 60.0, 8: 70.0},
    }
    assert fp32_best(network) == ("ONNX Runtime fp32, 2 runs x 1 thread", 1)


def test_arrangements_parse_and_name_what_is_wrong() -> None:
    import argparse

    from benchmarks.lsp_speed import Arrangement, parse_arrangement

    assert parse_arrangement("2:1") == Arrangement(2, 1, "webp")
    assert parse_arrangement("default:2") == Arrangement(None, 2)
    assert parse_arrangement("2:1:png") == Arrangement(2, 1, "png")
    for bad in ("2", "two:1", "2:0", "0:2", "2:1.5", "2:1:gif", "2:1:png:x"):
        with pytest.raises(argparse.ArgumentTypeError, match=repr(bad)):
            parse_arrangement(bad)


def test_the_ceiling_adds_the_preparation_to_the_network_core_time() -> None:
    from benchmarks.lsp_speed import ceiling_ratio

    # 100 img/s on 2 cores: 20 ms of core time a crop; 5 ms of decoding on top: 20 / 25.
    assert ceiling_ratio(5.0, 100.0, 2) == pytest.approx(0.8)
    assert ceiling_ratio(0.0, 100.0, 2) == pytest.approx(1.0)


def test_medians_per_arrangement_keep_the_first_seen_order() -> None:
    from benchmarks.lsp_speed import arrangement_medians

    def run(label: str, rate: float) -> dict[str, object]:
        return {"arrangement": label, "inference_workers": 1, "max_batch": 2, "image_format": "webp",
                "requests": 10, "failures": 0,
                "crops_per_s": rate, "p50_ms": 1.0, "p99_ms": 2.0, "mean_batch": 2.0,
                "server_cpu_ms_per_crop": 30.0, "elapsed_s": 20.0}  # fmt: skip

    rows = arrangement_medians(
        [run("b", 40.0), run("a", 50.0), run("b", 44.0), run("a", 60.0), run("b", 90.0)], 100
    )
    assert [r["arrangement"] for r in rows] == ["b", "a"]
    assert rows[0]["crops_per_s"] == 44.0 and rows[0]["crops_per_s_each"] == [40.0, 44.0, 90.0]
    assert rows[1]["crops_per_s"] == 55.0 and rows[1]["ratio"] == 0.55 and rows[1]["requests"] == 20
