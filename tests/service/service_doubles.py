"""Test doubles of the service tests: real predictors wrapped to be slow (importable: conftest)."""

from __future__ import annotations

import time

import numpy as np


class SlowPrior:
    """The real predictor, ``delay_s`` slower per batch: requests wait for it (queued, in flight, at
    shutdown)."""

    def __init__(self, inner: object, delay_s: float) -> None:
        self.inner, self.delay_s = inner, delay_s
        self.name, self.version, self.dims = inner.name, inner.version, inner.dims
        self.spec, self.providers = inner.spec, inner.providers

    def describe(self) -> dict:
        return self.inner.describe()

    def predict_prepared(self, batch: np.ndarray) -> np.ndarray:
        time.sleep(self.delay_s)
        return self.inner.predict_prepared(batch)
