"""The in-process LSP predictor: one ONNX Runtime session, no torch, no timm.

``SizePrior`` loads a model written by ``lsp-export`` and reads everything it needs from the model's
``metadata_props`` (input size, normalisation, output dims), so a crop is prepared by ``lsp.preprocess``
exactly as in training::

    prior = SizePrior("lsp.onnx", threads=2)
    dims_m = prior.predict([(rgb, mask), rgba])   # (2, 3) metres: height, width, length

A model trained on a subset of the dims (e.g. the height-only LSP of the paper) answers (N, 1) with
``prior.dims == ("height",)``; columns always follow ``prior.dims``, a sub-sequence of
(height, width, length).

The network runs on ONNX Runtime's CPU provider by default; ``engine="openvino"`` runs the same file on
OpenVINO's CPU plugin instead (``pip install 'lsp-fumet[openvino]'``), optionally in bf16
(``precision="bf16"``), which on CPUs with AVX-512 BF16 or AMX also speeds up the depthwise
convolutions and norms that ONNX Runtime leaves in fp32 (``benchmarks.lsp_engines``). The metadata and
the graph checks always come from ONNX Runtime's reading of the file. Keep OpenVINO out of a process
that also trains with torch on the CPU (a torch training step after OpenVINO was loaded crashed).

The serving stack (``service``) imports this module, so it must stay free of torch and timm.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from lsp.preprocess import Crop, CropSpec, prepare_batch

log = logging.getLogger("lsp.runtime")

# x86 flags of the integer dot-product instructions that do not saturate (ONNX Runtime's int8 docs).
VNNI_FLAGS = frozenset({"avx512_vnni", "avx_vnni", "amx_int8"})


def cpu_flags() -> frozenset[str] | None:
    """This CPU's flags from /proc/cpuinfo (None where there is none: not Linux)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def int8_saturates_here(metadata: Mapping[str, str], flags: frozenset[str] | None) -> bool:
    """Whether an int8 model written by ``lsp-export`` may lose accuracy on a CPU with these flags:
    its variant needs VNNI (``int8_needs_vnni``) and the CPU is x86 with AVX2 but without VNNI. The
    export's parity gate held on the CPU that exported; on such a CPU the same model measured 5-6 mm
    (parity crops) and 18 mm (synthetic) of height change."""
    if json.loads(metadata.get("int8_needs_vnni", "false")) is not True or not flags:
        return False
    return "avx2" in flags and not (flags & VNNI_FLAGS)


INPUT_NAME = "crops"
OUTPUT_NAME = "dims_m"
ALL_DIMS: tuple[str, ...] = ("height", "width", "length")
REQUIRED_METADATA: tuple[str, ...] = ("input_size", "mean", "std", "dims", "version", "name")


def spec_from_metadata(metadata: Mapping[str, str]) -> CropSpec:
    """The ``CropSpec`` an exported model expects, from its ``metadata_props`` (JSON-encoded values)."""
    return CropSpec(
        input_size=int(metadata["input_size"]),
        mean=tuple(float(v) for v in json.loads(metadata["mean"])),
        std=tuple(float(v) for v in json.loads(metadata["std"])),
    )


def _static(dim: object) -> int | None:
    return dim if isinstance(dim, int) and dim > 0 else None


def check_graph(session: ort.InferenceSession, spec: CropSpec, dims: tuple[str, ...], path: Path) -> None:
    """Refuse a model whose metadata disagrees with its graph, before it answers anything.

    ``dims`` must be a non-empty sub-sequence of (height, width, length) in that order (a reordered or
    unknown name would put a number under the wrong label), the graph must have one input
    (N, 3, S, S) with S = ``spec.input_size`` and one output whose last axis holds ``len(dims)`` values.
    Symbolic axes are not checked. Raises ``ValueError`` naming the model and what disagrees.
    """
    names = list(dims)
    if not names or any(d not in ALL_DIMS for d in names) or names != [d for d in ALL_DIMS if d in names]:
        raise ValueError(
            f"{path}: metadata dims {names} are not a non-empty sub-sequence of {list(ALL_DIMS)} in order"
        )
    inputs, outputs = session.get_inputs(), session.get_outputs()
    if len(inputs) != 1 or len(outputs) != 1:
        raise ValueError(f"{path}: expected one input and one output, got {len(inputs)} and {len(outputs)}")
    shape = list(inputs[0].shape)
    side = spec.input_size
    expected = (3, side, side)
    if len(shape) != 4 or any(
        _static(d) not in (None, want) for d, want in zip(shape[1:], expected, strict=True)
    ):
        raise ValueError(f"{path}: graph input shape {shape} does not match metadata input_size {side}")
    out_shape = list(outputs[0].shape)
    if len(out_shape) != 2 or _static(out_shape[1]) not in (None, len(names)):
        raise ValueError(
            f"{path}: graph output shape {out_shape} does not match {len(names)} metadata dims {names}"
        )


#: Engines ``SizePrior`` can run the network on, and OpenVINO's inference precisions for what a file
#: leaves in floating point (the ops a QDQ file quantised run in int8 either way). OpenVINO's own
#: default is bf16 on CPUs with bf16 instructions, so the precision is always set: f32 unless asked.
ENGINES = ("onnxruntime", "openvino")
OPENVINO_PRECISIONS = ("f32", "bf16")


class OpenVinoNetwork:
    """OpenVINO's CPU plugin on an ``lsp-export`` ONNX file: float32 (N, 3, S, S) -> float32 (N, D).

    Compiled for a static input shape per batch size, on first use of that size (static shapes get
    OpenVINO's fastest kernels; a service's batches take a few sizes up to its ``max_batch``). Calls
    of one batch size run one at a time (an infer request is not thread-safe); sizes run in parallel.

    Args:
        path: the ONNX file.
        input_size: S, the model's input side (px).
        threads: OpenVINO's inference threads (None: its default, one per core).
        precision: its ``INFERENCE_PRECISION_HINT``, one of ``OPENVINO_PRECISIONS``.
    """

    def __init__(self, path: Path, input_size: int, threads: int | None, precision: str = "f32") -> None:
        try:
            import openvino
        except ImportError as e:
            raise ValueError(
                f"engine openvino needs the openvino package (pip install 'lsp-fumet[openvino]'): {e}"
            ) from None
        if precision not in OPENVINO_PRECISIONS:
            raise ValueError(f"OpenVINO precision must be one of {OPENVINO_PRECISIONS}, got {precision!r}")
        self._core = openvino.Core()
        self._model = self._core.read_model(str(path))
        self._input_name = self._model.inputs[0].get_any_name()
        self.input_size, self.precision = input_size, precision
        self._config: dict[str, Any] = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": precision}
        if threads is not None:
            self._config["INFERENCE_NUM_THREADS"] = threads
        self._compiled: dict[int, tuple[Any, Any, threading.Lock]] = {}
        self._compile_lock = threading.Lock()
        self._request(1)  # fails here, at load, for a file OpenVINO cannot compile

    def _request(self, batch: int) -> tuple[Any, Any, threading.Lock]:
        with self._compile_lock:
            if batch not in self._compiled:
                model = self._model.clone()
                model.reshape({self._input_name: [batch, 3, self.input_size, self.input_size]})
                compiled = self._core.compile_model(model, "CPU", self._config)
                request = compiled.create_infer_request()
                self._compiled[batch] = (request, compiled.outputs[0], threading.Lock())
            return self._compiled[batch]

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        request, output, lock = self._request(int(batch.shape[0]))
        with lock:
            return np.array(request.infer({0: batch})[output], dtype=np.float32)

    @property
    def description(self) -> str:
        return f"OpenVINO CPU ({self.precision})"


class SizePrior:
    """ONNX Runtime LSP: masked car crops in, car dimensions in metres out.

    Args:
        onnx_path: a model written by ``lsp-export`` (fp32 or int8).
        threads: intra-op threads of the session (None: ONNX Runtime's default, one per core).
        providers: ONNX Runtime execution providers in priority order (None: CPU).
        max_batch: ``predict`` runs the network on chunks of at most this many crops (bounds memory).
        spin_wait: let idle ONNX Runtime threads spin (lowest latency in a tight loop); a server whose
            cores are shared with decoding and HTTP work runs faster with False.
        engine: what runs the network, one of ``ENGINES`` ("onnxruntime": ``providers``; "openvino":
            ``OpenVinoNetwork`` with ``threads``).
        precision: OpenVINO's inference precision, one of ``OPENVINO_PRECISIONS`` (None: f32); only
            with the openvino engine.
    """

    def __init__(
        self,
        onnx_path: str | Path,
        threads: int | None = None,
        providers: Sequence[str] | None = None,
        max_batch: int = 8,
        spin_wait: bool = True,
        engine: str = "onnxruntime",
        precision: str | None = None,
    ) -> None:
        path = Path(onnx_path)
        if not path.is_file():
            raise FileNotFoundError(f"LSP ONNX model not found: {path}")
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
        if precision is not None and engine != "openvino":
            raise ValueError(f"precision {precision!r} is an OpenVINO setting; engine {engine!r} takes none")
        options = ort.SessionOptions()
        if threads is not None:
            if threads < 1:
                raise ValueError(f"threads must be >= 1, got {threads}")
            options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if not spin_wait:
            options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.path = path
        self.max_batch = max_batch
        self._session = ort.InferenceSession(
            str(path), sess_options=options, providers=list(providers or ["CPUExecutionProvider"])
        )
        meta = dict(self._session.get_modelmeta().custom_metadata_map)
        missing = [k for k in REQUIRED_METADATA if k not in meta]
        if missing:
            raise ValueError(f"{path} lacks lsp-export metadata {missing}; re-export it with lsp-export")
        self._metadata = meta
        self._spec = spec_from_metadata(meta)
        self._dims = tuple(json.loads(meta["dims"]))
        check_graph(self._session, self._spec, self._dims, path)
        if int8_saturates_here(meta, cpu_flags()):
            log.warning(
                "%s: int8 variant %s needs VNNI, which this CPU lacks: its heights may be off by "
                "several mm; re-export it here (lsp-export --int8 picks a variant that passes) or serve fp32",
                path,
                meta.get("int8_variant"),
            )
        inputs = self._session.get_inputs()
        self._input_name = inputs[0].name
        self.engine = engine
        self._openvino: OpenVinoNetwork | None = None
        self._run: Callable[[np.ndarray], np.ndarray] = self._run_onnxruntime
        if engine == "openvino":
            self._openvino = OpenVinoNetwork(path, self._spec.input_size, threads, precision or "f32")
            self._run = self._openvino

    def _run_onnxruntime(self, batch: np.ndarray) -> np.ndarray:
        return self._session.run(None, {self._input_name: batch})[0]

    @property
    def metadata(self) -> dict[str, str]:
        """The model's ``metadata_props`` as written by ``lsp-export`` (values are strings, some JSON)."""
        return dict(self._metadata)

    @property
    def name(self) -> str:
        return self._metadata["name"]

    @property
    def version(self) -> str:
        """Hash of the weights (first 12 hex of sha256): changes whenever the model does."""
        return self._metadata["version"]

    @property
    def dims(self) -> tuple[str, ...]:
        """Output columns, a sub-sequence of (height, width, length)."""
        return self._dims

    @property
    def spec(self) -> CropSpec:
        """Crop preparation the model expects (input size, mean/std)."""
        return self._spec

    @property
    def providers(self) -> list[str]:
        """What runs the network: ONNX Runtime's execution providers, or OpenVINO and its precision."""
        if self._openvino is not None:
            return [self._openvino.description]
        return self._session.get_providers()

    def describe(self) -> dict[str, Any]:
        """Metadata decoded to Python values, for logs and ``GET /v1/model``."""
        decoded: dict[str, Any] = {}
        for key, value in self._metadata.items():
            try:
                decoded[key] = json.loads(value)
            except (json.JSONDecodeError, TypeError):
                decoded[key] = value
        return decoded

    def predict_prepared(self, batch: np.ndarray) -> np.ndarray:
        """Run the network on prepared crops.

        Args:
            batch: float32 (N, 3, S, S) from ``lsp.preprocess.prepare_batch`` with S = ``spec.input_size``.

        Returns:
            float32 (N, D) metres, columns in the order of ``dims``. N = 0 gives (0, D).
        """
        size = self._spec.input_size
        if batch.ndim != 4 or batch.shape[1:] != (3, size, size):
            raise ValueError(f"expected a batch (N, 3, {size}, {size}), got {batch.shape}")
        if batch.shape[0] == 0:
            return np.zeros((0, len(self._dims)), np.float32)
        batch = np.ascontiguousarray(batch, dtype=np.float32)
        outs = [self._run(batch[i : i + self.max_batch]) for i in range(0, batch.shape[0], self.max_batch)]
        return np.concatenate(outs, axis=0).astype(np.float32, copy=False)

    def predict(self, crops: Sequence[Crop]) -> np.ndarray:
        """Dimensions of each crop: (N, D) metres (D = 3: height, width, length for the full LSP).

        A crop is (RGB uint8 (H, W, 3), bool mask (H, W)) or an RGBA uint8 (H, W, 4) image whose alpha
        is the mask. Raises ``lsp.preprocess.CropError`` (with ``.index``) for a crop that is unusable.
        """
        return self.predict_prepared(prepare_batch(list(crops), self._spec))

    def __repr__(self) -> str:
        return (
            f"SizePrior(name={self.name!r}, version={self.version!r}, dims={self.dims}, "
            f"input_size={self.spec.input_size}, providers={self.providers})"
        )
