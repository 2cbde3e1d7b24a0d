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
