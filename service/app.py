"""The app factory: ``create_app(settings, predictor=None)``.

Each app owns its predictor, batcher, metrics registry and settings (``app.state``), so several apps
can live in one process (tests) without shared globals. The lifespan loads the ONNX model (unless a
predictor is injected), warms it, starts the batcher and marks the app ready; on shutdown it marks
the app not ready and drains the batcher so every accepted request is answered.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import numpy as np
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from lsp.runtime import SizePrior
from service.batcher import DynamicBatcher
from service.errors import install_handlers
from service.metrics import MetricsMiddleware, ServiceMetrics
from service.predictor import Predictor
from service.routers import health, metrics, model, predict
from service.schemas import PredictRequest
from service.settings import Settings

log = logging.getLogger("service")
API_VERSION = "1.0.0"


def load_predictor(settings: Settings) -> SizePrior:
    if settings.model_path is None:
        raise ValueError("no model: pass --model MODEL.onnx or set LSP_MODEL_PATH")
    return SizePrior(
        settings.model_path,
        threads=settings.threads,
        max_batch=settings.max_batch,
        spin_wait=settings.spin_wait,
    )


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    m: ServiceMetrics = app.state.metrics
    loop = asyncio.get_running_loop()
    if app.state.predictor is None:
        app.state.predictor = await loop.run_in_executor(None, load_predictor, settings)
    predictor: Predictor = app.state.predictor
    if settings.warmup:
        # Batch 1 and a full batch: ONNX Runtime's memory arena reaches its peak size before the first
        # request, so the process's memory stays flat under load instead of growing in steps.
        size = predictor.spec.input_size
        for n in sorted({1, settings.max_batch}):
            batch = np.zeros((n, 3, size, size), np.float32)
            await loop.run_in_executor(None, predictor.predict_prepared, batch)
    batcher = DynamicBatcher(
        predictor.predict_prepared,
        max_batch=settings.max_batch,
        max_wait_s=settings.max_wait_ms / 1000.0,
        queue_size=settings.queue_size,
        metrics=m,
    )
    batcher.start()
    app.state.batcher = batcher
    app.state.decoder = concurrent.futures.ThreadPoolExecutor(
        max_workers=settings.decode_threads, thread_name_prefix="lsp-decode"
    )
    m.model_info.labels(predictor.name, predictor.version).set(1)
    app.state.ready = True
    log.info("serving %s version %s (%s)", predictor.name, predictor.version, ", ".join(predictor.providers))
    try:
        yield
    finally:
        app.state.ready = False
        log.info("draining %d queued crops", batcher.pending)
        await batcher.stop(settings.graceful_timeout_s)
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
    app.openapi_schema = schema
    return schema


def create_app(settings: Settings, predictor: Predictor | None = None) -> FastAPI:
    """Build the LSP service.

    Args:
        settings: limits, batching and auth (see ``service.settings.Settings``).
        predictor: a ready model (tests inject one); None loads ``settings.model_path`` at startup.
    """
    if settings.max_items > settings.queue_size:
        raise ValueError(
            f"queue_size ({settings.queue_size}) must be >= max_items ({settings.max_items}): "
            "a full-size request could never be queued"
        )
    app = FastAPI(
        title="LSP vehicle size prior",
        version=API_VERSION,
        description="Car dimensions (height, width, length in metres) from masked car crops.",
        lifespan=_lifespan,
    )
    app.state.settings = settings
    app.state.predictor = predictor
    app.state.batcher = None
    app.state.decoder = None
    app.state.ready = False
    app.state.metrics = ServiceMetrics()
    install_handlers(app)
    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics)
    for r in (predict.router, health.router, model.router, metrics.router):
        app.include_router(r)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app
