"""Liveness (``/healthz``, always open) and readiness (``/readyz``: model loaded and warmed)."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from service.errors import ProblemError
from service.schemas import Health, ProblemDetails

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="The process is alive")
async def healthz() -> Health:
    return Health(status="ok")


@router.head("/healthz", include_in_schema=False)
async def healthz_head() -> Response:
    """``HEAD /healthz``: 200 and no body (load balancers probe with HEAD)."""
    return Response(status_code=200)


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
