"""FastAPI dependencies: settings, the app's parts (from ``app.state``) and bearer-token auth.

All are ``async def``: FastAPI runs a plain ``def`` dependency in its thread pool, and five thread
hops per request for attribute reads made refusals under overload wait seconds for a thread.
"""

from __future__ import annotations

import hmac

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.batcher import DynamicBatcher
from service.errors import ProblemError
from service.metrics import ServiceMetrics
from service.predictor import Predictor
from service.settings import Settings

_bearer = HTTPBearer(auto_error=False, description="required when the service runs with a token")


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_metrics(request: Request) -> ServiceMetrics:
    return request.app.state.metrics


def ready_predictor(request: Request) -> Predictor:
    """The served predictor; 503 ``not-ready`` before the model is loaded and warmed up."""
    predictor = request.app.state.predictor
    if predictor is None or not request.app.state.ready:
        raise ProblemError(503, "not-ready", "the model is not loaded yet", headers={"Retry-After": "1"})
    return predictor


async def get_predictor(request: Request) -> Predictor:
    return ready_predictor(request)


async def get_batcher(request: Request) -> DynamicBatcher:
    batcher = request.app.state.batcher
    if batcher is None or not request.app.state.ready:
        raise ProblemError(503, "not-ready", "the model is not loaded yet", headers={"Retry-After": "1"})
    return batcher


async def require_token(
    credentials: HTTPAuthorizationCredentials | None = Depends(_bearer),
    settings: Settings = Depends(get_settings),
) -> None:
    """Check ``Authorization: Bearer <token>`` in constant time when the service has a token."""
    if settings.token is None:
        return
    given = credentials.credentials if credentials is not None else ""
    if not hmac.compare_digest(given.encode(), settings.token.encode()):
        raise ProblemError(
            401,
            "unauthorized",
            "missing or wrong bearer token; send 'Authorization: Bearer <token>'",
            headers={"WWW-Authenticate": 'Bearer realm="lsp"'},
        )
