"""The app factory: ``create_app(settings, predictor=None)``.

Each app owns its predictor, batcher, decode pool and gate, metrics registry and settings
(``app.state``), so several apps can live in one process (tests) without shared globals. The lifespan
loads the ONNX model (unless a predictor is injected), warms it on a real crop (unless already warmed
or ``warmup`` is off), starts the batcher and marks the app ready. ``begin_drain`` (called by
``service.server.LspServer`` the moment shutdown starts) marks it not ready, cuts off requests still
sending their body (503) and fixes the shutdown deadline; the lifespan's end drains the batcher
until that same deadline, so the grace period is spent once.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import numpy as np
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from fastapi_offline import FastAPIOffline
from starlette.routing import BaseRoute

from lsp.preprocess import prepare_crop
from lsp.runtime import SizePrior
from service.admission import ByteBudget, ClientLimiter, ClientLimitMiddleware, DecodeGate, PriorityPool
from service.batcher import DynamicBatcher
from service.decoding import DecodeLimits, limit_png_text
from service.errors import CutoffMiddleware, install_handlers
from service.metrics import MetricsMiddleware, ServiceMetrics
from service.predictor import Predictor
from service.routers import health, metrics, model, predict, v2
from service.schemas import PredictRequest
from service.settings import HEAVY_INPUTS_PER_REQUEST, PIXELS_PER_INPUT_SIDE, Settings
from service.v2_schemas import V2InferRequest

log = logging.getLogger("service")
API_VERSION = "1.0.0"


def load_predictor(settings: Settings) -> SizePrior:
    if settings.model_path is None:
        raise ValueError("no model: pass --model MODEL.onnx or set LSP_MODEL_PATH")
    return SizePrior(
        settings.model_path,
        threads=intra_op_threads(settings),
        max_batch=settings.max_batch,
        spin_wait=settings.spin_wait,
        engine=settings.engine,
        precision=settings.engine_precision if settings.engine == "openvino" else None,
    )


def available_cores() -> int:
    """Cores this process may run on (its affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def inference_workers(settings: Settings) -> int:
    """Batches run at once: ``settings.inference_workers``, else one per core on ONNX Runtime (each on one
    thread: on 2 cores 1.3x the images/s of one two-thread worker, ``reports/lsp_speed.md``) and one on
    OpenVINO (its CPU plugin spreads a batch over the cores itself)."""
    if settings.inference_workers is not None:
        return settings.inference_workers
    return 1 if settings.engine == "openvino" else available_cores()


def intra_op_threads(settings: Settings) -> int | None:
    """Threads of each inference worker: ``settings.threads``, else the cores shared out among the
    workers (None with one worker: the engine's own default, one per core)."""
    workers = inference_workers(settings)
    if settings.threads is not None or workers == 1:
        return settings.threads
    return max(1, available_cores() // workers)


def decode_limits(settings: Settings, predictor: Predictor) -> DecodeLimits:
    """The per-item pixel limit (default: sized from the model's input side), request budget, min side."""
    side = PIXELS_PER_INPUT_SIDE * predictor.spec.input_size
    max_pixels = settings.max_pixels if settings.max_pixels is not None else side * side
    return DecodeLimits(
        max_pixels=max_pixels,
        max_request_pixels=settings.max_request_pixels,
        min_crop_px=settings.min_crop_px,
    )


def heavy_request_pixels(settings: Settings, predictor: Predictor) -> int:
    """Pixels per request beyond which its decoding leaves one decode thread to lighter requests."""
    if settings.heavy_request_pixels is not None:
        return settings.heavy_request_pixels
    return HEAVY_INPUTS_PER_REQUEST * predictor.spec.input_size**2


def warm_up(predictor: Predictor, settings: Settings) -> None:
    """Run the network on a real prepared crop at batch 1 and at a full batch; check what it answers.

    ONNX Runtime's memory arena reaches its peak size before the first request, so the process's memory
    stays flat under load. Raises ``RuntimeError`` (one line) if the answer has the wrong shape or is
    not finite: such a model would fail or lie on every request.
    """
    spec = predictor.spec
    side = spec.input_size
    image = np.full((side, side, 3), 96, np.uint8)
    mask = np.zeros((side, side), bool)
    mask[side // 4 : 3 * side // 4, side // 8 : 7 * side // 8] = True
    crop = prepare_crop(image, mask, spec)
    for n in sorted({1, settings.max_batch}):
        out = np.asarray(predictor.predict_prepared(np.repeat(crop[None], n, axis=0)))
        if out.shape != (n, len(predictor.dims)):
            raise RuntimeError(
                f"warm-up: the model answered shape {out.shape} for {n} crops; expected "
                f"({n}, {len(predictor.dims)}) for dims {list(predictor.dims)}"
            )
        if not np.isfinite(out).all():
            raise RuntimeError(f"warm-up: the model answered non-finite values {out[0].tolist()}")


def begin_drain(app: FastAPI, grace_s: float) -> None:
    """Shutdown has begun: not ready, requests still reading their body cut off (503), deadline set."""
    if app.state.draining:
        return
    app.state.ready = False
    app.state.draining = True
    app.state.drain_deadline = time.monotonic() + grace_s
    for task in list(app.state.body_readers):
        task.cancel("the service is shutting down")


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    m: ServiceMetrics = app.state.metrics
    loop = asyncio.get_running_loop()
    if app.state.predictor is None:
        app.state.predictor = await loop.run_in_executor(None, load_predictor, settings)
    predictor: Predictor = app.state.predictor
    if settings.warmup and not app.state.warmed:
        await loop.run_in_executor(None, warm_up, predictor, settings)
        app.state.warmed = True
    batcher = DynamicBatcher(
        predictor.predict_prepared,
        max_batch=settings.max_batch,
        max_wait_s=settings.max_wait_ms / 1000.0,
        queue_size=settings.queue_size,
        max_queue_delay_s=settings.max_queue_delay_s,
        metrics=m,
        client_load=app.state.client_limiter.in_flight,  # a flood's many requests in flight go last
        workers=inference_workers(settings),
        light_turns=settings.light_turns,
    )
    batcher.start()
    app.state.batcher = batcher
    app.state.decoder = PriorityPool(
        settings.decode_threads,
        name="lsp-decode",
        heavy_priority=heavy_request_pixels(settings, predictor),
        nice=settings.decode_nice,
        light_thread=settings.decode_light_thread,
    )
    app.state.decode_limits = decode_limits(settings, predictor)
    m.model_info.labels(predictor.name, predictor.version).set(1)
    app.state.ready = True
    log.info("serving %s version %s (%s)", predictor.name, predictor.version, ", ".join(predictor.providers))
    try:
        yield
    finally:
        app.state.ready = False
        deadline = app.state.drain_deadline or time.monotonic() + settings.graceful_timeout_s
        log.info("draining %d queued crops", batcher.pending)
        await batcher.stop(max(0.0, deadline - time.monotonic()))
        app.state.decoder.shutdown(wait=True)


def _openapi(app: FastAPI) -> dict[str, Any]:
    """FastAPI's schema plus the JSON request models that the hand-parsed predict route refers to."""
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    request_schema = PredictRequest.model_json_schema(ref_template="#/components/schemas/{model}")
    components.update(request_schema.pop("$defs", {}))
    components["PredictRequest"] = request_schema
    v2_schema = V2InferRequest.model_json_schema(ref_template="#/components/schemas/{model}")
    components.update(v2_schema.pop("$defs", {}))
    components["V2InferRequest"] = v2_schema
    app.openapi_schema = schema
    return schema


# The routes that do work for a client (and count against its max_client_requests).
LIMITED_ROUTES = frozenset({"predict_dims", "predict_dims_v1", "v2_infer", "v2_infer_version"})
# Refused at the door by the middleware; the v2 routes check there once their model name is known
# (a 404 for a wrong name comes first).
DOOR_ROUTES = frozenset({"predict_dims", "predict_dims_v1"})


def create_app(settings: Settings, predictor: Predictor | None = None, warmed: bool = False) -> FastAPI:
    """Build the LSP service.

    Args:
        settings: limits, batching and auth (see ``service.settings.Settings``).
        predictor: a ready model (tests inject one); None loads ``settings.model_path`` at startup.
        warmed: ``predictor`` already passed ``warm_up`` (``lsp-serve`` warms before binding uvicorn).
    """
    if settings.max_bytes > settings.max_inflight_bytes:
        raise ValueError(
            f"max_inflight_bytes ({settings.max_inflight_bytes}) must be >= max_bytes "
            f"({settings.max_bytes}): a full-size body could never be read"
        )
    if settings.max_items > settings.queue_size:
        raise ValueError(
            f"queue_size ({settings.queue_size}) must be >= max_items ({settings.max_items}): "
            "a full-size request could never be queued"
        )
    limit_png_text()
    # /docs and /redoc from the assets fastapi-offline bundles: FastAPI's own pages load them from a
    # CDN, which leaves them blank on an offline host.
    app = FastAPIOffline(
        title="LSP vehicle size prior",
        version=API_VERSION,
        description="Car dimensions (height, width, length in metres) from masked car crops.",
        lifespan=_lifespan,
        redirect_slashes=False,  # a redirect would build its Location from the client's Host header
    )
    app.state.settings = settings
    app.state.predictor = predictor
    app.state.warmed = warmed
    app.state.batcher = None
    app.state.decoder = None
    app.state.decode_gate = DecodeGate(settings.decode_queue)
    app.state.client_limiter = ClientLimiter(settings.max_client_requests)
    app.state.body_budget = ByteBudget(settings.max_inflight_bytes)
    app.state.decode_limits = None
    app.state.body_readers = set()
    app.state.ready = False
    app.state.draining = False
    app.state.drain_deadline = None
    app.state.metrics = ServiceMetrics()
    install_handlers(app)
    guarded: list[BaseRoute] = []  # filled below, once the routers are in
    app.add_middleware(
        ClientLimitMiddleware,
        limiter=app.state.client_limiter,
        guarded=guarded,
        on_refused=app.state.metrics.client_limited.inc,
        retry_after_s=settings.retry_after_s,
        refusal_delay_s=settings.refusal_delay_s,
        refusal_jitter=settings.refusal_jitter,
        door=lambda route, client: (
            predict.door_refusal(app.state, client) if getattr(route, "name", "") in DOOR_ROUTES else None
        ),
        on_busy=app.state.metrics.queue_full.inc,
    )
    app.add_middleware(CutoffMiddleware, retry_after_s=settings.retry_after_s)
    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics)
    for r in (predict.router, health.router, model.router, metrics.router, v2.router):
        app.include_router(r)
    # From the routers themselves (included without a prefix: the same paths), since FastAPI may
    # wrap included routers in app.routes.
    guarded.extend(
        r
        for router in (predict.router, v2.router)
        for r in router.routes
        if getattr(r, "name", "") in LIMITED_ROUTES
    )
    if len(guarded) != len(LIMITED_ROUTES):
        raise RuntimeError(f"client-limited routes missing: {sorted(LIMITED_ROUTES)} vs {guarded}")
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app
