"""What the service needs from a model: ``lsp.runtime.SizePrior`` satisfies it (tests inject others)."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from lsp.preprocess import CropSpec


@runtime_checkable
class Predictor(Protocol):
    """A batch predictor of car dimensions.

    ``predict_prepared`` takes float32 (N, 3, S, S) crops prepared by ``lsp.preprocess`` with
    S = ``spec.input_size`` and returns float32 (N, len(dims)) metres. It is called from as many
    threads at once as the service has inference workers (``--inference-workers``): thread-safe.
    """

    @property
    def name(self) -> str: ...

    @property
    def version(self) -> str: ...

    @property
    def dims(self) -> tuple[str, ...]: ...

    @property
    def spec(self) -> CropSpec: ...

    @property
    def providers(self) -> list[str]: ...

    def describe(self) -> dict[str, Any]: ...

    def predict_prepared(self, batch: np.ndarray) -> np.ndarray: ...
