"""uvicorn as this service runs it: its own limits from ``Settings``, a header timeout, and drain-once.

uvicorn's options do most of the work: ``limit_concurrency`` (beyond it, uvicorn's plain-text 503),
``timeout_keep_alive``, ``h11_max_incomplete_event_size`` (the largest request head; beyond it, 400),
``timeout_graceful_shutdown`` (a float: fractions are kept). uvicorn has no timeout for a request's
headers, so ``header_timeout_protocol`` adds one to its h11 protocol: a connection that has not sent a
complete request head within ``header_timeout_s`` of opening (or of its previous response) is closed.
The body has its own timeout in the app (``service.parsing.read_body``: 408).

``LspServer`` tells the app the moment shutdown begins (``service.app.begin_drain``), so requests still
sending their body are cut off at once and the batcher drains within what is left of the same grace.
"""

from __future__ import annotations

import asyncio
import socket
from typing import Any

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.app import begin_drain
from service.settings import Settings


def header_timeout_protocol(timeout_s: float) -> type[H11Protocol]:
    """uvicorn's h11 protocol, closing a connection that does not send a request head in ``timeout_s``."""

    class HeaderTimeoutH11Protocol(H11Protocol):
        _head_timer: asyncio.TimerHandle | None = None
        _timed_cycle: object = None

        def connection_made(self, transport: asyncio.BaseTransport) -> None:  # type: ignore[override]
            super().connection_made(transport)  # type: ignore[arg-type]
            self._arm_head_timer()

        def _arm_head_timer(self) -> None:
            self._cancel_head_timer()
            self._timed_cycle = self.cycle
            self._head_timer = self.loop.call_later(timeout_s, self._head_timeout)

        def _cancel_head_timer(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_timeout(self) -> None:
            self._head_timer = None
            if self.cycle is self._timed_cycle and not self.transport.is_closing():
                self.transport.close()  # no new request head arrived in time

        def handle_events(self) -> None:
            super().handle_events()
            if self.cycle is not self._timed_cycle:  # a new request's head was parsed
                self._cancel_head_timer()
                self._timed_cycle = self.cycle

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing() and (self.cycle is None or self.cycle.response_complete):
                self._arm_head_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            self._cancel_head_timer()
            super().connection_lost(exc)

    return HeaderTimeoutH11Protocol


def uvicorn_options(settings: Settings) -> dict[str, Any]:
    """The ``uvicorn.Config`` keywords for ``settings`` (limits, timeouts, logs)."""
    return {
        "http": header_timeout_protocol(settings.header_timeout_s),
        "limit_concurrency": settings.limit_concurrency,
        "proxy_headers": True,
        "forwarded_allow_ips": settings.forwarded_allow_ips,
        "timeout_keep_alive": settings.keep_alive_s,
        "h11_max_incomplete_event_size": settings.max_header_bytes,
        "timeout_graceful_shutdown": settings.graceful_timeout_s,
        "access_log": settings.access_log,
        "log_level": settings.log_level,
    }


class LspServer(uvicorn.Server):
    """``uvicorn.Server`` that starts the app's drain (``begin_drain``) as soon as shutdown begins."""

    def __init__(self, config: uvicorn.Config, app: Any) -> None:
        super().__init__(config)
        self.lsp_app = app

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        state = getattr(self.lsp_app, "state", None)
        if state is not None and hasattr(state, "draining"):
            begin_drain(self.lsp_app, float(self.config.timeout_graceful_shutdown or 0.0))
        await super().shutdown(sockets)
