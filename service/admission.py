"""Admission control before the expensive steps: a bounded decode queue and client-disconnect watching.

``DecodeGate`` counts the requests inside the decode pool (running or waiting for a thread). A request
that finds it full is answered 503 at once, before its images are decoded, so overload costs the
server a parse of the body, not a decode. ``until_disconnect`` runs a step of a request while watching
its connection: when the client goes away the step is abandoned (a decode stops between items, a
queued batch is dropped) instead of being finished for nobody.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import TypeVar

from starlette.types import Receive

T = TypeVar("T")


class ClientDisconnectedError(Exception):
    """The client closed its connection before its answer was ready."""


class DecodeGate:
    """At most ``capacity`` requests admitted to decoding at once (event-loop thread only)."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.admitted = 0

    @property
    def full(self) -> bool:
        return self.admitted >= self.capacity

    def try_acquire(self) -> bool:
        if self.full:
            return False
        self.admitted += 1
        return True

    def release(self) -> None:
        self.admitted = max(0, self.admitted - 1)


async def _wait_for_disconnect(receive: Receive) -> None:
    """Return once the ASGI server reports the client gone (call only after the body was read)."""
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            return


async def until_disconnect(
    receive: Receive, work: Awaitable[T], on_disconnect: Callable[[], None] | None = None
) -> T:
    """Await ``work``; if the client disconnects first, call ``on_disconnect``, cancel ``work`` and
    raise ``ClientDisconnectedError``."""
    task = asyncio.ensure_future(work)
    watcher = asyncio.ensure_future(_wait_for_disconnect(receive))
    try:
        await asyncio.wait({task, watcher}, return_when=asyncio.FIRST_COMPLETED)
    except asyncio.CancelledError:
        task.cancel()
        raise
    finally:
        watcher.cancel()
    if task.done():
        return task.result()
    if on_disconnect is not None:
        on_disconnect()
    task.cancel()
    raise ClientDisconnectedError("the client disconnected")
