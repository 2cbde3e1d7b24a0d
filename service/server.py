"""uvicorn as this service runs it: its own limits from ``Settings``, a header timeout, and drain-once.

uvicorn's options do most of the work: ``limit_concurrency`` (beyond it, uvicorn's plain-text 503),
``timeout_keep_alive``, ``timeout_graceful_shutdown`` (a float: fractions are kept). The HTTP parser
is httptools (llhttp, C) when it is installed, else h11 (pure Python), as uvicorn's own "auto"
chooses; ``--http`` picks one. httptools costs the server 0.67-0.79x h11's CPU per request
(pairs of 10-s floods of /healthz and of refused requests on this project's 2-core machine), which is
what a flood of cheap requests spends. Its price: the server's peak RSS under the abuse
benchmark's attacks is 5-30 % higher than with h11 (still under 2x idle). uvloop on top saved more
CPU (0.43x h11 for a refusal) but is not a dependency: over two runs each its RSS and latency could
not be told apart from httptools on asyncio; uvicorn uses it when it is installed.

uvicorn has neither a timeout for a request's headers nor, with httptools, a limit on their size, so
``http_protocol`` subclasses the chosen protocol: a connection that has not sent a complete request
head within ``header_timeout_s`` of opening (or of its previous response) is closed, and a head
larger than ``max_header_bytes`` is answered 400 and closed (with h11, by h11's own
``h11_max_incomplete_event_size``). The body has its own timeout in the app
(``service.parsing.read_body``: 408).

``LspServer`` tells the app the moment shutdown begins (``service.app.begin_drain``), so requests still
sending their body are cut off at once and the batcher drains within what is left of the same grace.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import importlib.util
import logging
import os
import socket
import sys
from typing import Any

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.app import begin_drain
from service.settings import Settings


class _HeadTimer:
    """Closes the connection when ``_head_timeout_s`` passes without a complete request head."""

    _head_timeout_s: float = 10.0
    _head_timer: asyncio.TimerHandle | None = None
    loop: asyncio.AbstractEventLoop
    transport: asyncio.Transport

    def _arm_head_timer(self) -> None:
        self._cancel_head_timer()
        self._head_timer = self.loop.call_later(self._head_timeout_s, self._head_timeout)

    def _cancel_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_timeout(self) -> None:
        self._head_timer = None
        if not self.transport.is_closing():
            self.transport.close()  # no new request head arrived in time


def header_timeout_protocol(timeout_s: float) -> type[H11Protocol]:
    """uvicorn's h11 protocol, closing a connection that does not send a request head in ``timeout_s``."""

    class HeaderTimeoutH11Protocol(_HeadTimer, H11Protocol):
        _head_timeout_s = timeout_s
        _timed_cycle: object = None

        def connection_made(self, transport: asyncio.BaseTransport) -> None:  # type: ignore[override]
            super().connection_made(transport)  # type: ignore[arg-type]
            self._arm_head_timer()

        def _arm_head_timer(self) -> None:
            super()._arm_head_timer()
            self._timed_cycle = self.cycle

        def _head_timeout(self) -> None:
            if self.cycle is self._timed_cycle:
                super()._head_timeout()
            else:
                self._head_timer = None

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


class HeadTooLargeError(Exception):
    """Raised from an httptools callback: the request head is over ``max_header_bytes``."""


def httptools_protocol(timeout_s: float, max_head_bytes: int) -> type:
    """uvicorn's httptools protocol with the head timeout and a head size limit (400, closed).

    The size counts the request line's target and every header's name and value as llhttp hands
    them over, and, for a head still incomplete after a read, every byte read since it began (so a
    header that never ends is cut off too). An exception raised in a parser callback reaches uvicorn
    as ``HttpParserCallbackError``, which it answers with its plain-text 400 and a close.
    """
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    class LimitedHttpToolsProtocol(_HeadTimer, HttpToolsProtocol):
        _head_timeout_s = timeout_s
        _awaiting_head = True
        _head_bytes = 0
        _heads_completed = 0

        def connection_made(self, transport: asyncio.BaseTransport) -> None:  # type: ignore[override]
            super().connection_made(transport)  # type: ignore[arg-type]
            self._arm_head_timer()

        def _count_head(self, n: int) -> None:
            self._head_bytes += n
            if self._head_bytes > max_head_bytes:
                raise HeadTooLargeError(f"request head over {max_head_bytes} bytes")

        def data_received(self, data: bytes) -> None:
            awaiting, heads = self._awaiting_head, self._heads_completed
            super().data_received(data)
            # Only a read that ended no head, inside a head that was already open, is all head.
            open_head = awaiting and self._awaiting_head and self._heads_completed == heads
            if open_head and not self.transport.is_closing():
                try:
                    self._count_head(len(data))
                except HeadTooLargeError:
                    self.send_400_response("Request head too large.")

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._head_bytes = 0

        def on_url(self, url: bytes) -> None:
            self._count_head(len(url))
            super().on_url(url)

        def on_header(self, name: bytes, value: bytes) -> None:
            self._count_head(len(name) + len(value) + 4)
            super().on_header(name, value)

        def on_headers_complete(self) -> None:
            self._awaiting_head = False
            self._heads_completed += 1
            self._cancel_head_timer()
            super().on_headers_complete()

        def on_message_complete(self) -> None:
            super().on_message_complete()
            self._awaiting_head = True  # what follows on this connection is the next head

        def on_response_complete(self) -> None:
            pipelined = bool(self.pipeline)  # a pipelined request (head already read) starts now
            super().on_response_complete()
            if not pipelined and not self.transport.is_closing():
                self._arm_head_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            self._cancel_head_timer()
            super().connection_lost(exc)

    return LimitedHttpToolsProtocol


log = logging.getLogger("lsp.serve")

_M_ARENA_MAX = -8  # glibc's mallopt parameter number (malloc.h)


def limit_malloc_arenas(arenas: int) -> bool:
    """Cap glibc's malloc arenas (``mallopt(M_ARENA_MAX, arenas)``); True when applied.

    glibc gives each thread that finds the arenas busy a new one, up to 8 per core, and memory freed
    in one arena is not reused by another: with the decode pool, ONNX Runtime's threads and the
    event loop that fragments. Under the abuse benchmark's attacks two arenas lowered the server's
    peak RSS by 10-16 % (8-address flood: 1.73x idle against 1.96x). Call it before the threads start.
    Nothing is done for ``arenas`` 0, off glibc, or when ``MALLOC_ARENA_MAX`` is set (the user's).
    """
    if arenas <= 0 or "MALLOC_ARENA_MAX" in os.environ or not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others have no mallopt
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    applied = bool(mallopt(_M_ARENA_MAX, arenas))
    if applied:
        log.debug("malloc arenas capped at %d", arenas)
    return applied


def listen_socket(host: str, port: int) -> socket.socket:
    """A bound TCP listening socket for uvicorn (``Server.run(sockets=[...])``) whose accepted
    connections get ``TCP_NODELAY``.

    asyncio turns Nagle's algorithm off only on sockets whose ``proto`` is ``IPPROTO_TCP``, and an
    accepted socket inherits the listener's: ``socket.create_server`` leaves it 0. With Nagle on,
    uvicorn's second write of a response (its body, after the head) waits for the client's delayed
    ACK: ~40 ms on every keep-alive request on Linux (a ``/healthz`` took 44 ms, its head 1.2 ms, on
    this project's machine; uvicorn issue #3149). Raises ``OSError`` when the address cannot be bound.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    try:
        if os.name == "posix":  # as socket.create_server: rebind at once after a restart
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if family == socket.AF_INET6:
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
        sock.bind((host, port))
        sock.listen()
    except OSError:
        sock.close()
        raise
    return sock


def http_implementation(choice: str) -> str:
    """``"httptools"`` or ``"h11"`` for ``--http`` (``auto``: httptools when it is installed)."""
    if choice == "auto":
        return "httptools" if importlib.util.find_spec("httptools") is not None else "h11"
    if choice == "httptools" and importlib.util.find_spec("httptools") is None:
        raise ValueError("--http httptools: the httptools package is not installed (pip install httptools)")
    return choice


def http_protocol(settings: Settings) -> type:
    """The uvicorn protocol class for ``settings.http`` with this service's head timeout and limit."""
    if http_implementation(settings.http) == "httptools":
        return httptools_protocol(settings.header_timeout_s, settings.max_header_bytes)
    return header_timeout_protocol(settings.header_timeout_s)


def uvicorn_options(settings: Settings) -> dict[str, Any]:
    """The ``uvicorn.Config`` keywords for ``settings`` (limits, timeouts, logs)."""
    return {
        "http": http_protocol(settings),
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
