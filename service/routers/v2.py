"""The Open Inference Protocol (KServe v2; Triton's HTTP/REST API) beside the service's own API.

    GET  /v2/health/live, /v2/health/ready       (open, like /healthz and /readyz)
    GET  /v2                                      server metadata
    GET  /v2/models/{name}[/versions/{v}]         model metadata: inputs, outputs, versions, parameters
    GET  /v2/models/{name}[/versions/{v}]/ready
    POST /v2/models/{name}[/versions/{v}]/infer

``infer`` takes either ``crops`` FP32 [N, 3, S, S] prepared by ``lsp.preprocess`` (what a Triton
server given ``lsp-export --triton-repo`` takes: no decoding here) or ``images`` BYTES [N] of encoded
PNG/JPEG/WebP crops (an RGBA crop's alpha is its mask) with an optional ``masks`` BYTES [N], decoded
with the limits and admission control of ``/predict_dims``. Both answer ``dims_m`` FP32 [N, D] metres
(columns: the ``dims`` parameter of the model metadata), with ``model_version`` = the weights' hash.
Tensor data may be JSON or binary (the ``binary_tensor_data`` extension that ``tritonclient`` uses).

Errors are ``{"error": "<one line>"}`` (``service.errors``) with the service's usual status codes:
400 malformed request (JSON, tensor names, datatypes, shapes), 401 token, 404 unknown model or version,
408 slow body, 413 too many items/bytes/pixels, 415 unsupported image, 422 bad items (empty mask,
tiny crop, non-finite crops), 503 not ready, queue full or shutting down (with ``Retry-After``).

The body limit is ``max_bytes``, raised to hold ``max_items`` FP32 crops (plus a JSON header) when
that is larger, and never above ``max_inflight_bytes``.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import json
import struct
from typing import Any

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError

from lsp.runtime import INPUT_NAME, OUTPUT_NAME
from service.admission import ClientDisconnectedError, until_disconnect
from service.batcher import DynamicBatcher
from service.decoding import RawItem
from service.dependencies import (
    get_batcher,
    get_metrics,
    get_settings,
    ready_predictor,
    require_token,
)
from service.errors import ProblemError
from service.metrics import ServiceMetrics
from service.parsing import JSON_IN_THREAD_BYTES, read_body
from service.predictor import Predictor
from service.routers.predict import (
    add_batch_stages,
    client_key,
    decode_items,
    refusals_counted,
    refuse_at_the_door,
    request_timer,
)
from service.settings import Settings
from service.timing import StageTimer
from service.v2_schemas import (
    V2Error,
    V2InferRequest,
    V2InferResponse,
    V2Live,
    V2ModelMetadata,
    V2ModelReady,
    V2Ready,
    V2RequestInput,
    V2ServerMetadata,
    V2TensorMetadata,
)

SERVER_NAME = "lsp-serve"
SERVER_VERSION = "1.0.0"
EXTENSIONS = ["binary_tensor_data"]
PLATFORM = "onnxruntime_onnx"
IMAGES_INPUT = "images"
MASKS_INPUT = "masks"
HEADER_LENGTH = "Inference-Header-Content-Length"
V2_HEADER_BYTES = 64 * 1024  # allowance for the JSON header of a binary FP32 request at max_items

_ERR = {"model": V2Error}
RESPONSES: dict[int | str, dict[str, Any]] = {
    400: {**_ERR, "description": "malformed request: JSON, tensor names, datatypes or shapes"},
    401: {**_ERR, "description": "missing or wrong bearer token"},
    404: {**_ERR, "description": "unknown model or version"},
    408: {**_ERR, "description": "the body did not arrive in time"},
    413: {**_ERR, "description": "too many items, bytes or pixels"},
    415: {**_ERR, "description": "unsupported image format"},
    422: {**_ERR, "description": "bad items (each named by index and reason) or no items"},
    503: {**_ERR, "description": "not ready, queue full or shutting down; see Retry-After"},
}

router = APIRouter(tags=["v2"])


def _bad(detail: str) -> ProblemError:
    return ProblemError(400, "bad-request", detail)


def _not_ready() -> ProblemError:
    return ProblemError(503, "not-ready", "the model is not loaded yet", headers={"Retry-After": "1"})


def check_model(request: Request, name: str, version: str | None) -> Predictor:
    """The served predictor if ``name`` (and ``version``, when given) are what this server serves."""
    settings: Settings = request.app.state.settings
    if name != settings.model_name:
        raise ProblemError(
            404, "unknown-model", f"unknown model {name!r}; this server serves {settings.model_name!r}"
        )
    predictor = ready_predictor(request)
    if version is not None and version != predictor.version:
        raise ProblemError(
            404,
            "unknown-version",
            f"model {name!r} has no version {version!r}; it serves {predictor.version!r}",
        )
    return predictor


def max_body_bytes(settings: Settings, input_size: int) -> int:
    """Body limit of ``infer``: ``max_bytes``, or ``max_items`` FP32 crops and a header if larger,
    capped at ``max_inflight_bytes``."""
    fp32 = settings.max_items * 3 * input_size * input_size * 4 + V2_HEADER_BYTES
    return min(max(settings.max_bytes, fp32), settings.max_inflight_bytes)


def model_parameters(predictor: Predictor, settings: Settings) -> dict[str, str]:
    """The model's metadata as strings (lists and numbers JSON-encoded, as in the ONNX file and in
    ``config.pbtxt``), plus the limits a client needs."""
    params = {k: v if isinstance(v, str) else json.dumps(v) for k, v in predictor.describe().items()}
    params.update(
        version=predictor.version,
        dims=json.dumps(list(predictor.dims)),
        input_size=str(predictor.spec.input_size),
        mean=json.dumps(list(predictor.spec.mean)),
        std=json.dumps(list(predictor.spec.std)),
        min_crop_px=str(settings.min_crop_px),
        max_items=str(settings.max_items),
        max_batch=str(settings.max_batch),
        encoded_inputs=f"{IMAGES_INPUT} BYTES [N] (alpha = mask), optional {MASKS_INPUT} BYTES [N]",
    )
    return params


# -- health and metadata ------------------------------------------------------------------------


@router.get("/v2/health/live", response_model=V2Live, summary="The process is alive")
async def live() -> V2Live:
    return V2Live(live=True)


@router.get("/v2/health/ready", response_model=V2Ready, responses={503: RESPONSES[503]}, summary="Ready")
async def ready(request: Request) -> V2Ready:
    if not request.app.state.ready:
        raise _not_ready()
    return V2Ready(ready=True)


@router.get("/v2", response_model=V2ServerMetadata, dependencies=[Depends(require_token)], summary="Server")
async def server_metadata() -> V2ServerMetadata:
    return V2ServerMetadata(name=SERVER_NAME, version=SERVER_VERSION, extensions=EXTENSIONS)


def _metadata(request: Request, name: str, version: str | None, settings: Settings) -> V2ModelMetadata:
    predictor = check_model(request, name, version)
    side = predictor.spec.input_size
    return V2ModelMetadata(
        name=name,
        versions=[predictor.version],
        platform=PLATFORM,
        inputs=[V2TensorMetadata(name=INPUT_NAME, datatype="FP32", shape=[-1, 3, side, side])],
        outputs=[V2TensorMetadata(name=OUTPUT_NAME, datatype="FP32", shape=[-1, len(predictor.dims)])],
        parameters=model_parameters(predictor, settings),
    )


async def model_metadata(
    request: Request, name: str, settings: Settings = Depends(get_settings)
) -> V2ModelMetadata:
    return _metadata(request, name, None, settings)


async def model_metadata_version(
    request: Request, name: str, version: str, settings: Settings = Depends(get_settings)
) -> V2ModelMetadata:
    return _metadata(request, name, version, settings)


async def model_ready(request: Request, name: str) -> V2ModelReady:
    check_model(request, name, None)
    return V2ModelReady(name=name, ready=True)


async def model_ready_version(request: Request, name: str, version: str) -> V2ModelReady:
    check_model(request, name, version)
    return V2ModelReady(name=name, ready=True)


# -- infer ----------------------------------------------------------------------------------------


def _split_body(body: bytes, header_length: str | None) -> tuple[bytes, bytes]:
    """(JSON header, binary tensor data) of a body, by ``Inference-Header-Content-Length``."""
    if header_length is None:
        return body, b""
    try:
        n = int(header_length)
    except ValueError:
        raise _bad(f"{HEADER_LENGTH} {header_length!r} is not a number") from None
    if not 0 <= n <= len(body):
        raise _bad(f"{HEADER_LENGTH} {n} is outside the body of {len(body)} bytes")
    return body[:n], body[n:]


def _binary_parts(req: V2InferRequest, binary: bytes) -> dict[str, bytes]:
    """Each input's binary data (inputs with ``parameters.binary_data_size``, in order)."""
    parts: dict[str, bytes] = {}
    offset = 0
    for tensor in req.inputs:
        size = (tensor.parameters or {}).get("binary_data_size")
        if size is None:
            continue
        if not isinstance(size, int) or isinstance(size, bool) or size < 0 or offset + size > len(binary):
            raise _bad(f"input {tensor.name!r}: binary_data_size {size!r} does not fit the binary data")
        parts[tensor.name] = binary[offset : offset + size]
        offset += size
    if offset != len(binary):
        raise _bad(f"{len(binary) - offset} bytes of binary data belong to no input")
    return parts


def _count(n: int, settings: Settings) -> None:
    if n == 0:
        raise ProblemError(422, "no-items", "the request holds no crop")
    if n > settings.max_items:
        raise ProblemError(
            413, "too-many-items", f"{n} crops exceed the limit of {settings.max_items} per request"
        )


def _fp32_crops(tensor: V2RequestInput, raw: bytes | None, side: int, settings: Settings) -> np.ndarray:
    """``crops`` as float32 (N, 3, S, S), from binary (little-endian) or JSON data."""
    if tensor.datatype != "FP32":
        raise _bad(f"input {INPUT_NAME!r} must be FP32, got {tensor.datatype}")
    shape = tensor.shape
    if len(shape) != 4 or shape[1:] != [3, side, side] or shape[0] < 0:
        raise _bad(f"input {INPUT_NAME!r} must have shape [N, 3, {side}, {side}], got {shape}")
    _count(shape[0], settings)
    n_values = shape[0] * 3 * side * side
    if raw is not None:
        if len(raw) != 4 * n_values:
            raise _bad(f"input {INPUT_NAME!r} of shape {shape} needs {4 * n_values} bytes, got {len(raw)}")
        batch = np.frombuffer(raw, dtype="<f4").reshape(shape)
    else:
        if tensor.data is None:
            raise _bad(f"input {INPUT_NAME!r} has neither data nor binary_data_size")
        try:
            batch = np.asarray(tensor.data, dtype=np.float32).reshape(-1)
        except (TypeError, ValueError):
            raise _bad(f"input {INPUT_NAME!r}: data must be numbers (flat or nested lists)") from None
        if batch.size != n_values:
            raise _bad(f"input {INPUT_NAME!r} of shape {shape} needs {n_values} values, got {batch.size}")
        batch = batch.reshape(shape)
    if not np.isfinite(batch).all():
        raise ProblemError(422, "non-finite-crops", f"input {INPUT_NAME!r} holds NaN or infinite values")
    return np.ascontiguousarray(batch, dtype=np.float32)


def _bytes_elements(tensor: V2RequestInput, raw: bytes | None) -> list[bytes]:
    """The elements of a BYTES tensor [N] (or [N, 1]): 4-byte little-endian length + bytes each in
    binary; base64 strings in JSON."""
    if tensor.datatype != "BYTES":
        raise _bad(f"input {tensor.name!r} must be BYTES, got {tensor.datatype}")
    shape = tensor.shape
    if not (len(shape) == 1 or (len(shape) == 2 and shape[1] == 1)) or shape[0] < 0:
        raise _bad(f"input {tensor.name!r} must have shape [N] or [N, 1], got {shape}")
    n = shape[0]
    if raw is not None:
        out: list[bytes] = []
        offset = 0
        while offset < len(raw):
            if offset + 4 > len(raw):
                raise _bad(f"input {tensor.name!r}: truncated BYTES element length")
            (size,) = struct.unpack_from("<I", raw, offset)
            if offset + 4 + size > len(raw):
                raise _bad(f"input {tensor.name!r}: BYTES element {len(out)} runs past the data")
            out.append(raw[offset + 4 : offset + 4 + size])
            offset += 4 + size
    else:
        if tensor.data is None or not all(isinstance(v, str) for v in tensor.data):
            raise _bad(f"input {tensor.name!r}: JSON BYTES data must be a flat list of base64 strings")
        try:
            out = [base64.b64decode(v, validate=True) for v in tensor.data]
        except (binascii.Error, ValueError) as exc:
            raise _bad(f"input {tensor.name!r}: bad base64 ({exc})") from None
    if len(out) != n:
        raise _bad(f"input {tensor.name!r} of shape {shape} holds {len(out)} elements")
    return out


def _binary_output(req: V2InferRequest) -> bool:
    """Whether ``dims_m`` goes back as binary data (asked for by the request or by its output)."""
    wanted = bool((req.parameters or {}).get("binary_data_output", False))
    for out in req.outputs or []:
        if out.name != OUTPUT_NAME:
            raise _bad(f"unknown output {out.name!r}; the model's output is {OUTPUT_NAME!r}")
        if "binary_data" in (out.parameters or {}):
            wanted = bool(out.parameters["binary_data"])  # type: ignore[index]
    return wanted


async def _parse(body: bytes, header_length: str | None) -> tuple[V2InferRequest, dict[str, bytes]]:
    header, binary = _split_body(body, header_length)

    def validate() -> V2InferRequest:
        return V2InferRequest.model_validate_json(header)

    try:
        req = await asyncio.to_thread(validate) if len(header) > JSON_IN_THREAD_BYTES else validate()
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or "body"
        raise _bad(f"the request does not match the v2 schema: {where}: {first.get('msg', '')}") from None
    names = [t.name for t in req.inputs]
    if len(set(names)) != len(names):
        raise _bad(f"input names repeat: {names}")
    return req, _binary_parts(req, binary)


async def _batch(
    request: Request,
    req: V2InferRequest,
    parts: dict[str, bytes],
    predictor: Predictor,
    timer: StageTimer | None = None,
) -> np.ndarray:
    """Prepared crops (N, 3, S, S) of a request: the FP32 tensor as given, or the images decoded."""
    settings: Settings = request.app.state.settings
    tensors = {t.name: t for t in req.inputs}
    if set(tensors) == {INPUT_NAME}:
        return _fp32_crops(tensors[INPUT_NAME], parts.get(INPUT_NAME), predictor.spec.input_size, settings)
    if set(tensors) not in ({IMAGES_INPUT}, {IMAGES_INPUT, MASKS_INPUT}):
        raise _bad(
            f"inputs must be {INPUT_NAME!r} (FP32 [N, 3, S, S]) or {IMAGES_INPUT!r} (BYTES [N]) with an "
            f"optional {MASKS_INPUT!r} (BYTES [N]); got {sorted(tensors)}"
        )
    images = _bytes_elements(tensors[IMAGES_INPUT], parts.get(IMAGES_INPUT))
    _count(len(images), settings)
    masks: list[bytes | None] = [None] * len(images)
    if MASKS_INPUT in tensors:
        masks = list(_bytes_elements(tensors[MASKS_INPUT], parts.get(MASKS_INPUT)))
        if len(masks) != len(images):
            raise _bad(f"{len(masks)} masks for {len(images)} images")
    items = [RawItem(img, mask, str(i)) for i, (img, mask) in enumerate(zip(images, masks, strict=True))]
    batch, _ = await decode_items(request, items, predictor, timer)  # header checks, the decode gate (503)
    return batch


def _response(req: V2InferRequest, name: str, predictor: Predictor, dims_m: np.ndarray) -> Response:
    out = np.ascontiguousarray(dims_m, dtype="<f4")
    output: dict[str, Any] = {"name": OUTPUT_NAME, "datatype": "FP32", "shape": list(out.shape)}
    body: dict[str, Any] = {"model_name": name, "model_version": predictor.version, "outputs": [output]}
    if req.id is not None:
        body["id"] = req.id
    if not _binary_output(req):
        output["data"] = out.reshape(-1).tolist()
        return JSONResponse(body)
    raw = out.tobytes()
    output["parameters"] = {"binary_data_size": len(raw)}
    header = json.dumps(body, separators=(",", ":")).encode()
    return Response(
        header + raw, media_type="application/octet-stream", headers={HEADER_LENGTH: str(len(header))}
    )


async def infer(
    request: Request,
    name: str,
    settings: Settings = Depends(get_settings),
    batcher: DynamicBatcher = Depends(get_batcher),
    metrics: ServiceMetrics = Depends(get_metrics),
) -> Response:
    """``dims_m`` FP32 [N, D] (metres) of the crops of one inference request, in order."""
    return await _infer(request, name, None, settings, batcher, metrics)


async def infer_version(
    request: Request,
    name: str,
    version: str,
    settings: Settings = Depends(get_settings),
    batcher: DynamicBatcher = Depends(get_batcher),
    metrics: ServiceMetrics = Depends(get_metrics),
) -> Response:
    """``infer`` on a named version (the weights' hash)."""
    return await _infer(request, name, version, settings, batcher, metrics)


async def _infer(
    request: Request,
    name: str,
    version: str | None,
    settings: Settings,
    batcher: DynamicBatcher,
    metrics: ServiceMetrics,
) -> Response:
    predictor = check_model(request, name, version)
    # FP32 crops need no decoding: the decode gate is checked once the request's inputs are known.
    await refuse_at_the_door(request, settings, metrics, check_decode_gate=False)
    timer = request_timer(request, settings)
    times: dict[str, float] | None = {} if timer is not None else None
    try:
        with refusals_counted(metrics, settings):
            body = await read_body(
                request, max_body_bytes(settings, predictor.spec.input_size), settings.body_timeout_s
            )
            req, parts = await _parse(body, request.headers.get(HEADER_LENGTH))
            del body
            _binary_output(req)  # refuse an unknown output before any work
            if timer is not None:
                timer.mark("read")
            batch = await _batch(request, req, parts, predictor, timer)
            if timer is not None and "decode" not in timer.durations_ms:  # FP32 crops: checked, copied
                timer.mark("decode")
            dims_m = await until_disconnect(
                request.receive, batcher.submit(batch, client_key(request), times)
            )
    except ClientDisconnectedError:
        metrics.disconnected.inc()
        return Response(status_code=499)
    finally:
        request.app.state.body_budget.give(getattr(request.state, "body_bytes", 0))
    metrics.items.inc(batch.shape[0])
    response = _response(req, name, predictor, dims_m)
    if timer is not None and times is not None:
        add_batch_stages(timer, times)
        response.headers["Server-Timing"] = timer.header()
    return response


_AUTH = [Depends(require_token)]
_ROUTES = (
    ("", "", model_metadata, model_ready, infer),
    ("/versions/{version}", "_version", model_metadata_version, model_ready_version, infer_version),
)
for _suffix, _op, _metadata_route, _ready_route, _infer_route in _ROUTES:
    router.add_api_route(
        "/v2/models/{name}" + _suffix,
        _metadata_route,
        methods=["GET"],
        name=f"v2_model_metadata{_op}",
        operation_id=f"v2_model_metadata{_op}",
        response_model=V2ModelMetadata,
        responses={k: RESPONSES[k] for k in (401, 404, 503)},
        dependencies=_AUTH,
        summary="Model metadata: inputs, outputs, versions, parameters",
    )
    router.add_api_route(
        "/v2/models/{name}" + _suffix + "/ready",
        _ready_route,
        methods=["GET"],
        name=f"v2_model_ready{_op}",
        operation_id=f"v2_model_ready{_op}",
        response_model=V2ModelReady,
        responses={k: RESPONSES[k] for k in (401, 404, 503)},
        dependencies=_AUTH,
        summary="The model is loaded and warmed",
    )
    router.add_api_route(
        "/v2/models/{name}" + _suffix + "/infer",
        _infer_route,
        methods=["POST"],
        name=f"v2_infer{_op}",
        operation_id=f"v2_infer{_op}",
        response_model=V2InferResponse,
        responses=RESPONSES,
        dependencies=_AUTH,
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {
                    "application/json": {"schema": {"$ref": "#/components/schemas/V2InferRequest"}},
                    "application/octet-stream": {
                        "schema": {"type": "string", "format": "binary"},
                        "description": f"JSON header ({HEADER_LENGTH} bytes) then binary tensor data",
                    },
                },
            }
        },
        summary="Car dimensions (metres) from prepared FP32 crops or encoded images",
    )
