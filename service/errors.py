"""RFC 9457 problem details: every error the service answers is ``application/problem+json``.

A refused batch names each bad item: ``{"type", "title", "status", "detail", "instance",
"errors": [{"index": 3, "reason": "empty_mask", "detail": "mask selects no pixel"}]}``.

Under ``/v2`` (the Open Inference Protocol, ``service.routers.v2``) the same errors, with the same
status codes, are answered as the protocol specifies: ``application/json`` ``{"error": "<one line>"}``
(the detail, then each bad item as ``[index] reason: detail``).
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

PROBLEM_JSON = "application/problem+json"
PROBLEM_BASE = "urn:lsp:problem:"
log = logging.getLogger("service")


@dataclass(frozen=True)
class ItemError:
    """Why item ``index`` (0-based, request order) of a batch was refused; ``status`` is its HTTP code."""

    index: int
    reason: str
    detail: str
    status: int = 422

    def to_dict(self) -> dict[str, Any]:
        return {"index": self.index, "reason": self.reason, "detail": self.detail}


class ProblemError(Exception):
    """An error answered as problem+json; ``kind`` becomes the ``type`` URN (``urn:lsp:problem:<kind>``)."""

    def __init__(
        self,
        status: int,
        kind: str,
        detail: str,
        *,
        errors: list[ItemError | dict[str, Any]] | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.kind = kind
        self.detail = detail
        self.errors = errors or []
        self.headers = headers or {}

    @classmethod
    def from_items(cls, errors: list[ItemError], n_items: int) -> ProblemError:
        """One refusal for a whole batch: 413 if any item is too large, else 415 if any is of an
        unsupported type, else 422."""
        statuses = {e.status for e in errors}
        status = 413 if 413 in statuses else 415 if 415 in statuses else 422
        return cls(
            status,
            "invalid-items",
            f"{len(errors)} of {n_items} items refused; the batch was not run",
            errors=sorted(errors, key=lambda e: e.index),
        )


def is_v2_path(path: str) -> bool:
    """True for the Open Inference Protocol's routes (``/v2`` and below), whose errors are ``{"error"}``."""
    return path == "/v2" or path.startswith("/v2/")


def v2_error_text(detail: str, errors: list[dict[str, Any]] | None = None) -> str:
    """One line: the detail, then each bad item as ``[index] reason: detail`` (``loc`` for schema errors)."""
    parts = []
    for e in errors or []:
        where = e.get("index", ".".join(str(p) for p in e.get("loc", ())))
        parts.append(f"[{where}] {e.get('reason', '')}: {e.get('detail', '')}")
    text = f"{detail}: {'; '.join(parts)}" if parts else detail
    return " ".join(text.split())


def problem_for_path(
    path: str,
    status: int,
    kind: str,
    detail: str,
    errors: list[dict[str, Any]] | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    """The error answer for a request to ``path``: problem+json, or the Open Inference Protocol's
    ``{"error": ...}`` on the ``/v2`` routes."""
    if is_v2_path(path):
        return JSONResponse({"error": v2_error_text(detail, errors)}, status_code=status, headers=headers)
    body: dict[str, Any] = {
        "type": PROBLEM_BASE + kind,
        "title": HTTPStatus(status).phrase,
        "status": status,
        "detail": detail,
        "instance": path,
    }
    if errors:
        body["errors"] = errors
    return JSONResponse(body, status_code=status, media_type=PROBLEM_JSON, headers=headers)


def install_handlers(app: FastAPI) -> None:
    """Map every exception to problem+json; only a fault of the service itself is a 500."""

    @app.exception_handler(ProblemError)
    async def _problem(request: Request, exc: ProblemError) -> JSONResponse:
        return problem_for_path(
            request.url.path,
            exc.status,
            exc.kind,
            exc.detail,
            [e.to_dict() if isinstance(e, ItemError) else e for e in exc.errors],
            exc.headers,
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        kind = HTTPStatus(exc.status_code).phrase.lower().replace(" ", "-")
        return problem_for_path(request.url.path, exc.status_code, kind, str(exc.detail), headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [
            {
                "loc": [str(p) for p in e.get("loc", ())],
                "reason": e.get("type", ""),
                "detail": e.get("msg", ""),
            }
            for e in exc.errors()
        ]
        return problem_for_path(
            request.url.path, 422, "invalid-request", "the request does not match the schema", errors
        )

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        log.exception("internal error on %s", request.url.path)
        return problem_for_path(request.url.path, 500, "internal-error", "internal server error")


class CutoffMiddleware:
    """A request cancelled by the server (its graceful-shutdown timeout ran out) is answered 503
    problem+json with Retry-After, instead of uvicorn's plain-text 500, if its response had not started.

    Pure ASGI, inside the metrics middleware so that the 503 is what ``/metrics`` counts.
    """

    def __init__(self, app: ASGIApp, retry_after_s: int = 1) -> None:
        self.app = app
        self.retry_after_s = retry_after_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def send_and_mark(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, send_and_mark)
        except asyncio.CancelledError:
            if started:
                raise
            detail = "the service shut down before this request was answered"
            body: dict[str, Any] = {
                "type": PROBLEM_BASE + "shutting-down",
                "title": HTTPStatus(503).phrase,
                "status": 503,
                "detail": detail,
                "instance": scope.get("path", ""),
            }
            headers = {"Retry-After": str(self.retry_after_s), "Connection": "close"}
            v2 = is_v2_path(scope.get("path", ""))
            response = JSONResponse(
                {"error": detail} if v2 else body,
                status_code=503,
                media_type="application/json" if v2 else PROBLEM_JSON,
                headers=headers,
            )
            await response(scope, receive, send)
