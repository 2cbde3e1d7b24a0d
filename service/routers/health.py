"""Liveness (``/healthz``, always open) and readiness (``/readyz``: model loaded and warmed)."""

from __future__ import annotations

from fastapi import APIRouter, Request

from service.errors import ProblemError
from service.schemas import Health, ProblemDetails

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="The process is alive")
async def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz",
    response_model=Health,
    summary="The model is loaded and warmed, and the service is not draining",
    responses={503: {"model": ProblemDetails, "content": {"application/problem+json": {}}}},
)
async def readyz(request: Request) -> Health:
    if not request.app.state.ready:
        raise ProblemError(
            503, "not-ready", "model not loaded yet or shutting down", headers={"Retry-After": "1"}
        )
    return Health(status="ready")
