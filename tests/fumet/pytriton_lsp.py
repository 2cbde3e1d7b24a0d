"""Serve an ``lsp-export`` ONNX model through PyTriton (Triton's server binary, Python backend) on CPU.

    python tests/fumet/pytriton_lsp.py MODEL.onnx HTTP_PORT GRPC_PORT METRICS_PORT

Run by ``test_client_pytriton.py`` in a Python that has ``nvidia-pytriton``. The wheel ships Triton's
server with the Python backend only (no ONNX Runtime backend), so the ``--triton-repo`` repository
cannot be loaded by it as it stands; the same model is bound instead as a Python model running
``lsp.runtime.SizePrior``, with the names, shapes, batching and parameters of that repository's
``config.pbtxt`` (the model's metadata as string parameters, as ``lsp.triton`` writes them).
Prints ``READY`` once the model is loaded; stops on SIGTERM/SIGINT.
"""

from __future__ import annotations

import sys

import numpy as np
from pytriton.decorators import batch
from pytriton.model_config import DynamicBatcher, ModelConfig, Tensor
from pytriton.models import model as pytriton_model
from pytriton.triton import Triton, TritonConfig

from lsp.runtime import SizePrior


def main(onnx_path: str, http_port: int, grpc_port: int, metrics_port: int) -> None:
    prior = SizePrior(onnx_path, threads=1)
    metadata = prior.metadata
    original = pytriton_model.Model._get_triton_model_config

    def with_parameters(self: pytriton_model.Model) -> object:  # PyTriton has no user parameters
        config = original(self)
        config.backend_parameters.update(
            {k: v for k, v in metadata.items() if k not in config.backend_parameters}
        )
        return config

    pytriton_model.Model._get_triton_model_config = with_parameters  # type: ignore[method-assign]

    @batch
    def infer(crops: np.ndarray) -> dict[str, np.ndarray]:
        return {"dims_m": prior.predict_prepared(crops)}

    side = prior.spec.input_size
    config = TritonConfig(http_port=http_port, grpc_port=grpc_port, metrics_port=metrics_port, log_verbose=0)
    with Triton(config=config) as triton:
        triton.bind(
            model_name="lsp",
            infer_func=infer,
            inputs=[Tensor(name="crops", dtype=np.float32, shape=(3, side, side))],
            outputs=[Tensor(name="dims_m", dtype=np.float32, shape=(len(prior.dims),))],
            config=ModelConfig(max_batch_size=32, batcher=DynamicBatcher(max_queue_delay_microseconds=5000)),
            strict=True,
        )
        triton.run()
        print("READY", flush=True)
        triton.serve()


if __name__ == "__main__":
    main(sys.argv[1], *(int(a) for a in sys.argv[2:5]))
