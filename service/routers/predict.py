"""``POST /predict_dims`` (and ``/v1/predict_dims``): car crops in, dimensions in metres out.

The body is read and parsed by hand (bounded, two content types on one route), so the request
schema is declared in ``openapi_extra``; decoding and crop preparation run in the app's small decode
pool (``decode_threads``: few threads, so they do not crowd out ONNX Runtime's), inference in the
batcher's thread, and the event loop only moves bytes.
"""

from __future__ import annotations

import asyncio
import functools
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, Response

from service.admission import (
    ClientDisconnectedError,
    ClientLimiter,
    DecodeGate,
    PoolClosedError,
    client_address,
    decode_request,
    hold_refusal,
    until_disconnect,
)
from service.batcher import SHUTTING_DOWN, DynamicBatcher, QueueFullError
from service.decoding import DecodeLimits, RawItem, open_all
from service.dependencies import get_batcher, get_metrics, get_predictor, get_settings, require_token
from service.errors import ProblemError
from service.metrics import ServiceMetrics
from service.parsing import parse_items
from service.predictor import Predictor
from service.schemas import PredictResponse, ProblemDetails
from service.settings import Settings
from service.timing import StageTimer

ALL_DIMS = ("height", "width", "length")

MULTIPART_SCHEMA = {
    "type": "object",
    "properties": {
        "image": {
            "type": "array",
            "items": {"type": "string", "format": "binary"},
            "description": "PNG/JPEG/WebP crops; an RGBA image's alpha is its mask",
        },
        "mask": {
            "type": "array",
            "items": {"type": "string", "format": "binary"},
            "description": "optional: one mask image per image part, same order and size",
        },
        "id": {"type": "array", "items": {"type": "string"}, "description": "optional: one id per image"},
    },
    "required": ["image"],
}
REQUEST_BODY = {
    "required": True,
    "content": {
        "application/json": {"schema": {"$ref": "#/components/schemas/PredictRequest"}},
        "multipart/form-data": {"schema": MULTIPART_SCHEMA},
    },
}
_PROBLEM = {"model": ProblemDetails, "content": {"application/problem+json": {}}}
RESPONSES = {
    400: {**_PROBLEM, "description": "malformed JSON or multipart body"},
    401: {**_PROBLEM, "description": "missing or wrong bearer token"},
    413: {**_PROBLEM, "description": "too many items, bytes or pixels"},
    415: {**_PROBLEM, "description": "unsupported content type or image format"},
    422: {**_PROBLEM, "description": "bad items (each named by index and reason) or no items"},
    429: {
        **_PROBLEM,
        "description": "this client already has max_client_requests in flight; see Retry-After",
    },
    408: {**_PROBLEM, "description": "the body did not arrive in time (body_timeout_s of silence)"},
    503: {
        **_PROBLEM,
        "description": "decode or batch queue full, not ready or shutting down; see Retry-After",
    },
}

router = APIRouter(tags=["predict"], dependencies=[Depends(require_token)])


def _predictions(
    ids: list[str], dims_m: np.ndarray, dims: tuple[str, ...], mask_sources: list[str]
) -> list[dict[str, object]]:
    cols = {d: dims.index(d) for d in ALL_DIMS if d in dims}
    rows = dims_m.tolist()
    return [
        {"id": i, **{f"{d}_m": (row[cols[d]] if d in cols else None) for d in ALL_DIMS}, "mask": m}
        for i, row, m in zip(ids, rows, mask_sources, strict=True)
    ]


def busy(settings: Settings, detail: str) -> ProblemError:
    return ProblemError(503, "queue-full", detail, headers={"Retry-After": str(settings.retry_after_s)})


@contextmanager
def refusals_counted(metrics: ServiceMetrics, settings: Settings) -> Iterator[None]:
    """Count a request's refusals (queue full, refused items) and answer a full batch queue with 503."""
    try:
        yield
    except ProblemError as exc:
        if exc.kind == "queue-full":
            metrics.queue_full.inc()
        for e in exc.errors:
            metrics.refused_items.labels(getattr(e, "reason", "invalid_request")).inc()
        raise
    except QueueFullError as exc:
        metrics.queue_full.inc()
        raise busy(settings, str(exc)) from exc


def client_key(request: Request) -> str:
    """Who a request counts against (``ClientLimitMiddleware`` holds its slot while it runs)."""
    return client_address(request.scope)


def door_refusal(state: Any, client: str, *, check_decode_gate: bool = True) -> str | None:
    """Why a request of ``client`` is refused before its body is read (None: let it in): the decode
    gate is full (``check_decode_gate``: a request that is sure to need decoding), or even one more
    crop would wait longer than ``max_queue_delay_s`` for the network. Under overload a refusal then
    costs next to nothing instead of a parse and a decode whose result the batcher would refuse
    anyway. ``state``: the app's; before the batcher exists (not ready) it lets the request in, to be
    answered ``not-ready`` by the route."""
    batcher: DynamicBatcher | None = state.batcher
    if batcher is None:
        return None
    gate: DecodeGate = state.decode_gate
    if check_decode_gate and not gate.admits(client):
        return f"{gate.admitted} requests are decoding or waiting to; try again later"
    return batcher.refusal(1, client)


async def refuse_at_the_door(
    request: Request,
    settings: Settings,
    metrics: ServiceMetrics,
    *,
    check_decode_gate: bool = True,
) -> None:
    """503 ``queue-full`` when ``door_refusal`` says so, held ``refusal_delay_s`` first, as a 429's
    is, unless the service is shutting down. The ``/predict_dims`` routes get the same check from
    ``ClientLimitMiddleware``, before FastAPI; the v2 routes call this once the model is known."""
    reason = door_refusal(request.app.state, client_key(request), check_decode_gate=check_decode_gate)
    if reason is not None:
        metrics.queue_full.inc()
        if reason != SHUTTING_DOWN:  # the tarpit (see Settings)
            await hold_refusal(settings.refusal_delay_s, settings.refusal_jitter)
        raise busy(settings, reason)


async def decode_items(
    request: Request, items: list[RawItem], predictor: Predictor, timer: StageTimer | None = None
) -> tuple[np.ndarray, list[str]]:
    """If the decode gate admits the request (else 503): headers checked in a worker thread
    (413/415/422 without decoding a pixel), then the pixels decoded in the app's pool (weighted by the
    requests the client has in flight: ``decode_request``). The gate slot
    is taken before the headers are opened, so at most ``decode_queue`` requests open or decode at
    once, and freed once the pool holds no job of this request any more. ``timer`` (optional) gets
    the ``open`` and ``decode`` stages."""
    settings: Settings = request.app.state.settings
    limits: DecodeLimits = request.app.state.decode_limits
    gate: DecodeGate = request.app.state.decode_gate
    client = client_key(request)
    if not gate.try_acquire(client):
        raise busy(settings, f"{gate.admitted} requests are decoding or waiting to; try again later")
    release = functools.partial(gate.release, client)
    handed_over = False  # after this, decode_request frees the slot (once its jobs are done)
    try:
        opened, errors = await asyncio.to_thread(open_all, items, limits)
        handed_over = True
        if timer is not None:
            timer.mark("open")
        limiter: ClientLimiter = request.app.state.client_limiter
        batch = await decode_request(
            opened,
            errors,
            predictor.spec,
            request.app.state.decoder,
            request.receive,
            release,
            weight=limiter.in_flight(client),
            # A client alone keeps every thread: the heavy lane protects other clients' requests.
            heavy=0 < settings.heavy_client_requests <= limiter.in_flight(client) and limiter.clients > 1,
        )
        if timer is not None:
            timer.mark("decode")
        return batch, [o.mask_source for o in opened if o is not None]
    except PoolClosedError:
        raise busy(settings, "the service is shutting down") from None
    finally:
        if not handed_over:
            release()


async def predict_dims(
    request: Request,
    settings: Settings = Depends(get_settings),
    predictor: Predictor = Depends(get_predictor),
    batcher: DynamicBatcher = Depends(get_batcher),
    metrics: ServiceMetrics = Depends(get_metrics),
) -> Response:
    """Dimensions (height, width, length, metres) of each car crop, in request order (the door's
    503, before the body, is ``ClientLimitMiddleware``'s: ``door_refusal``)."""
    try:
        return await _answer(request, settings, predictor, batcher, metrics, client_key(request))
    finally:  # the body's bytes leave memory with the request
        request.app.state.body_budget.give(getattr(request.state, "body_bytes", 0))


async def _answer(
    request: Request,
    settings: Settings,
    predictor: Predictor,
    batcher: DynamicBatcher,
    metrics: ServiceMetrics,
    client: str,
) -> Response:
    timer = request_timer(request, settings)
    times: dict[str, float] | None = {} if timer is not None else None
    try:
        with refusals_counted(metrics, settings):
            items = await parse_items(
                request, settings.max_items, settings.max_bytes, settings.body_timeout_s
            )
            if timer is not None:
                timer.mark("read")
            batch, mask_sources = await decode_items(request, items, predictor, timer)
            dims_m = await until_disconnect(request.receive, batcher.submit(batch, client, times))
    except ClientDisconnectedError:
        metrics.disconnected.inc()
        return Response(status_code=499)  # nginx's "client closed request": nobody reads it
    metrics.items.inc(len(items))
    body = {
        "model": {
            "name": predictor.name,
            "version": predictor.version,
            "input_size": predictor.spec.input_size,
        },
        "predictions": _predictions([it.id for it in items], dims_m, predictor.dims, mask_sources),
    }
    response = JSONResponse(body)
    if timer is not None and times is not None:
        add_batch_stages(timer, times)
        response.headers["Server-Timing"] = timer.header()
    return response


def request_timer(request: Request, settings: Settings) -> StageTimer | None:
    """A ``StageTimer`` for this request (``app`` marked: arrival to now) if ``server_timing`` is on."""
    if not settings.server_timing:
        return None
    now = time.perf_counter()
    timer = StageTimer(request.scope.get("state", {}).get("arrived_s", now))
    timer.mark("app", now)
    return timer


def add_batch_stages(timer: StageTimer, times: dict[str, float]) -> None:
    """Mark ``queue``, ``infer`` (from the batcher's ``times``) and ``reply`` (until now)."""
    if "taken_s" in times and "done_s" in times:
        timer.mark("queue", times["taken_s"])
        timer.mark("infer", times["done_s"])
    timer.mark("reply")


for _path, _name in (("/predict_dims", "predict_dims"), ("/v1/predict_dims", "predict_dims_v1")):
    router.add_api_route(
        _path,
        predict_dims,
        methods=["POST"],
        name=_name,
        operation_id=_name,
        response_model=PredictResponse,
        responses=RESPONSES,
        openapi_extra={"requestBody": REQUEST_BODY},
        summary="Car dimensions (metres) from masked crops",
    )
