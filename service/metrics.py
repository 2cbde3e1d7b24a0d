"""Prometheus metrics of one app, in its own ``CollectorRegistry`` (no process-global state).

``MetricsMiddleware`` counts every HTTP request by route template (not raw path), method (the
standard methods; any other is ``other``) and status, and times it: every label has a bounded set of
values, whatever clients send; the batcher reports batch sizes, queue depth and
inference time.
"""

from __future__ import annotations

import time
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from starlette.types import ASGIApp, Message, Receive, Scope, Send

LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
STANDARD_METHODS: frozenset[str] = frozenset(
    {"GET", "HEAD", "POST", "PUT", "DELETE", "CONNECT", "OPTIONS", "TRACE", "PATCH"}
)


def method_label(method: str) -> str:
    """The request method as a metric label: a standard method, or ``other``."""
    return method if method in STANDARD_METHODS else "other"


class ServiceMetrics:
    """The service's metrics; ``registry`` is what ``GET /metrics`` renders."""

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry or CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "lsp_http_requests", "HTTP requests answered", ["route", "method", "status"], registry=r
        )
        self.latency = Histogram(
            "lsp_http_request_duration_seconds",
            "HTTP request latency, seconds",
            ["route", "method", "status"],
            buckets=LATENCY_BUCKETS_S,
            registry=r,
        )
        self.batch_size = Histogram(
            "lsp_batch_size", "crops per ONNX Runtime run", buckets=BATCH_BUCKETS, registry=r
        )
        self.inference = Histogram(
            "lsp_inference_seconds",
            "time of one ONNX Runtime run, seconds",
            buckets=LATENCY_BUCKETS_S,
            registry=r,
        )
        self.queue_depth = Gauge("lsp_queue_depth", "crops waiting for the network", registry=r)
        self.crops_per_s = Gauge(
            "lsp_batcher_crops_per_second",
            "the batcher's measured speed, which --max-queue-delay-s divides by (0: not yet known)",
            registry=r,
        )
        self.items = Counter("lsp_predicted_items", "crops answered with dimensions", registry=r)
        self.refused_items = Counter("lsp_refused_items", "crops refused, by reason", ["reason"], registry=r)
        self.queue_full = Counter(
            "lsp_queue_full", "requests answered 503 because the queue was full", registry=r
        )
        self.client_limited = Counter(
            "lsp_client_limited",
            "requests answered 429 because their client had max_client_requests in flight",
            registry=r,
        )
        self.disconnected = Counter(
            "lsp_client_disconnects", "requests abandoned because their client disconnected", registry=r
        )
        self.model_info = Gauge(
            "lsp_model_info", "the served model (value 1)", ["name", "version"], registry=r
        )


class MetricsMiddleware:
    """Pure ASGI middleware (cheaper than BaseHTTPMiddleware) recording request count and latency."""

    def __init__(self, app: ASGIApp, metrics: ServiceMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        scope.setdefault("state", {})["arrived_s"] = start  # where a Server-Timing header starts
        status = 500

        async def send_and_record(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_and_record)
        finally:
            route: Any = scope.get("route")
            labels = (
                getattr(route, "path", None) or "<unmatched>",
                method_label(scope.get("method", "")),
                str(status),
            )
            self.metrics.requests.labels(*labels).inc()
            self.metrics.latency.labels(*labels).observe(time.perf_counter() - start)
