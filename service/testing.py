"""A real uvicorn server in a background thread on a free loopback port, for integration tests.

    with LiveServer(create_app(settings)) as live:
        httpx.get(f"{live.url}/healthz")

The server runs as ``lsp-serve`` runs it (``service.server``: the app's limits and timeouts, the
header timeout, drain-once shutdown). Used by this project's tests of the service and of the FUMET
client; handy for anyone testing a client of the LSP API against the real server rather than a mock.
"""

from __future__ import annotations

import threading
import time
from types import TracebackType
from typing import Any

import uvicorn

from service.server import LspServer, listen_socket, uvicorn_options
from service.settings import Settings


class LiveServer:
    """uvicorn serving ``app`` on ``127.0.0.1:<free port>``; ``url`` is its base URL.

    ``timeout_graceful_shutdown_s`` overrides the app's ``graceful_timeout_s`` (None: keep it).
    """

    def __init__(self, app: Any, timeout_graceful_shutdown_s: float | None = None) -> None:
        self.sock = listen_socket("127.0.0.1", 0)  # as lsp-serve's: its connections get TCP_NODELAY
        self.port: int = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        settings = getattr(getattr(app, "state", None), "settings", None)
        options = uvicorn_options(settings if isinstance(settings, Settings) else Settings())
        options.update(log_level="warning", access_log=False)
        if timeout_graceful_shutdown_s is not None:
            options["timeout_graceful_shutdown"] = timeout_graceful_shutdown_s
        self.server = LspServer(uvicorn.Config(app, **options), app)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def start(self, timeout_s: float = 30.0) -> LiveServer:
        """Start serving; returns once uvicorn reports started (raises after ``timeout_s``)."""
        self.thread.start()
        deadline = time.monotonic() + timeout_s
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"uvicorn did not start on {self.url} within {timeout_s} s")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        """Ask uvicorn to exit (in-flight requests drain) and wait for its thread."""
        self.server.should_exit = True
        self.thread.join(timeout=60)
        self.sock.close()

    def __enter__(self) -> LiveServer:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()
