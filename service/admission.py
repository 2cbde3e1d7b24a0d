"""Admission control and scheduling before the expensive steps.

``ByteBudget`` bounds the request bodies held in memory at once (slow uploads included): beyond it a
request is answered 503 and its connection closed.

``ClientLimiter`` bounds the requests one client address has in flight (past the door, not yet
answered): a client beyond its share is answered 429 at once, so one greedy or hostile client cannot
fill the decode gate and the batch queue that every other client needs. The batcher serves the
clients' queued crops round-robin (``service.batcher``), so a client's place in the queue does not
depend on how many requests another one keeps queued.

``DecodeGate`` counts the requests inside the decode pool (running or waiting for a thread). A request
that finds it full is answered 503 at once, before its images are decoded, so overload costs the
server a parse of the body, not a decode; a client below its fair share of the gate still finds a
reserve of as many slots again, so clients that fill the gate do not lock the others out.

``PriorityPool`` runs decode work cheapest request first: every item of a request is one job whose
priority is the request's pixel count (from its headers), so a client sending one small crop is not
queued behind an attacker's requests of the largest images the limits allow; equal costs run in
arrival order; a request's cost is multiplied by the number of requests its client has in flight.
Jobs of heavy requests (priority at or above ``heavy_priority``) hold at most all but
one of the threads at once: a decode of a large image cannot be interrupted, so without the spare
thread a small request arriving just after two large ones would wait for one of them to finish.
``decode_request`` puts a request's items into the pool and gathers them.

``until_disconnect`` runs a step of a request while watching its connection: when the client goes
away the step is abandoned (its queued decode jobs are cancelled, its queued batch dropped) instead
of being finished for nobody.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import heapq
import itertools
import os
import random
import threading
from collections.abc import Awaitable, Callable, Sequence
from typing import Any, TypeVar

import numpy as np
from starlette.routing import BaseRoute, Match
from starlette.types import ASGIApp, Receive, Scope, Send

from lsp.preprocess import CropError, CropSpec
from service.batcher import SHUTTING_DOWN
from service.decoding import ItemRefusedError, Opened, item_error, prepare_opened
from service.errors import ItemError, ProblemError, problem_for_path

T = TypeVar("T")


class ClientDisconnectedError(Exception):
    """The client closed its connection before its answer was ready."""


class PoolClosedError(RuntimeError):
    """The decode pool is shut down (the service is stopping)."""


class ClientLimitMiddleware:
    """Pure ASGI: ``limiter``'s per-client bound on the ``guarded`` routes (the prediction routes),
    checked before routing, dependencies and the body, since under a flood the refusal is most of
    the server's work: the refused request never reaches FastAPI, and its answer is held
    ``refusal_delay_s`` x (1 +- ``refusal_jitter``) (``hold_refusal``: a client that retries at once
    sends that much less). The client is the ASGI scope's
    (uvicorn's proxy-headers rewrite applied). Inside the metrics middleware, so 429s are counted
    under their route.

    ``door(route, client)``, when given, is asked next: a reason (str) refuses the request with 503
    ``queue-full`` + Retry-After the same way (``on_busy`` counts it; held ``refusal_delay_s`` unless
    the service is shutting down), so an overload's 503s cost no more than its 429s; None lets it in.
    """

    def __init__(
        self,
        app: ASGIApp,
        limiter: ClientLimiter,
        guarded: Sequence[BaseRoute],
        on_refused: Callable[[], None],
        retry_after_s: int,
        refusal_delay_s: float = 0.0,
        door: Callable[[BaseRoute, str], str | None] | None = None,
        on_busy: Callable[[], None] | None = None,
        refusal_jitter: float = 0.0,
    ) -> None:
        self.app, self.limiter, self.guarded = app, limiter, guarded
        self.on_refused, self.retry_after_s = on_refused, retry_after_s
        self.refusal_delay_s, self.refusal_jitter = refusal_delay_s, refusal_jitter
        self.door, self.on_busy = door, on_busy

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        route = None
        if scope["type"] == "http" and scope.get("method") == "POST":
            route = next((r for r in self.guarded if r.matches(scope)[0] == Match.FULL), None)
        if route is None:
            await self.app(scope, receive, send)
            return
        key = client_address(scope)
        if not self.limiter.try_enter(key):
            scope["route"] = route  # the metrics label
            self.on_refused()
            await hold_refusal(self.refusal_delay_s, self.refusal_jitter)
            answer = problem_for_path(
                scope["path"],
                429,
                "too-many-requests",
                f"this client ({key}) already has {self.limiter.in_flight(key)} requests in flight, the "
                "most max_client_requests allows; wait for an answer or try again later",
                headers={"Retry-After": str(self.retry_after_s)},
            )
            await answer(scope, receive, send)
            return
        try:
            reason = self.door(route, key) if self.door is not None else None
            if reason is None:
                await self.app(scope, receive, send)
                return
            scope["route"] = route
            if self.on_busy is not None:
                self.on_busy()
            if reason != SHUTTING_DOWN:
                await hold_refusal(self.refusal_delay_s, self.refusal_jitter)
            answer = problem_for_path(
                scope["path"], 503, "queue-full", reason, headers={"Retry-After": str(self.retry_after_s)}
            )
            await answer(scope, receive, send)
        finally:
            self.limiter.leave(key)


async def hold_refusal(delay_s: float, jitter: float = 0.0) -> None:
    """The tarpit: hold a refusal about ``delay_s`` seconds before it is answered (a client that
    retries at once cannot flood the event loop; other requests go on meanwhile).

    ``jitter`` (a share in [0, 1)) draws the hold uniformly from ``delay_s * (1 +- jitter)``: with a
    fixed hold, a flood's connections refused together come back together, one hold later, and the
    event loop parses them in one burst that every other request waits behind; a drawn hold spreads
    them over the period. The mean hold, and so the refusals a closed-loop flood sends, is unchanged.
    """
    if delay_s <= 0:
        return
    if jitter > 0:
        delay_s *= random.uniform(1.0 - jitter, 1.0 + jitter)
    await asyncio.sleep(delay_s)


def client_address(scope: Scope) -> str:
    """Who a request counts against: its peer address (X-Forwarded-For's, from a trusted proxy)."""
    client = scope.get("client")
    return str(client[0]) if client else "unknown"


class ClientLimiter:
    """At most ``per_client`` requests in flight per client key (event-loop thread only); 0: no limit.

    Keys with nothing in flight are forgotten, so the table holds at most one entry per open request.
    """

    def __init__(self, per_client: int) -> None:
        if per_client < 0:
            raise ValueError(f"per_client must be >= 0 (0: no limit), got {per_client}")
        self.per_client = per_client
        self._in_flight: dict[str, int] = {}

    def in_flight(self, key: str) -> int:
        return self._in_flight.get(key, 0)

    @property
    def clients(self) -> int:
        """Client keys with at least one request in flight."""
        return len(self._in_flight)

    def try_enter(self, key: str) -> bool:
        n = self._in_flight.get(key, 0)
        if self.per_client and n >= self.per_client:
            return False
        self._in_flight[key] = n + 1
        return True

    def leave(self, key: str) -> None:
        n = self._in_flight.get(key, 0) - 1
        if n > 0:
            self._in_flight[key] = n
        else:
            self._in_flight.pop(key, None)


class DecodeGate:
    """At most ``capacity`` requests admitted to decoding at once (event-loop thread only), plus a
    reserve of as many again for clients below their fair share of the gate (``capacity`` divided
    by the clients with requests admitted, at least 1): when the gate is full of one client's (or a
    few clients') requests, another client's first request, and a polite client's next few, still
    get in, so the gate cannot be used to lock the other clients out. Memory stays bounded by
    ``2 x capacity``."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.admitted = 0
        self._per_client: dict[str, int] = {}

    @property
    def full(self) -> bool:
        return self.admitted >= self.capacity

    def admits(self, client: str = "") -> bool:
        """Whether ``try_acquire(client)`` would succeed now."""
        if self.admitted < self.capacity:
            return True
        share = max(1, self.capacity // max(1, len(self._per_client)))
        return self._per_client.get(client, 0) < share and self.admitted < 2 * self.capacity

    def try_acquire(self, client: str = "") -> bool:
        if not self.admits(client):
            return False
        self.admitted += 1
        self._per_client[client] = self._per_client.get(client, 0) + 1
        return True

    def release(self, client: str = "") -> None:
        self.admitted = max(0, self.admitted - 1)
        n = self._per_client.get(client, 0) - 1
        if n > 0:
            self._per_client[client] = n
        else:
            self._per_client.pop(client, None)


class ByteBudget:
    """Bytes of request bodies held in memory at once, over all requests (event-loop thread only)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.held = 0

    def take(self, n: int) -> bool:
        if self.held + n > self.capacity:
            return False
        self.held += n
        return True

    def give(self, n: int) -> None:
        self.held = max(0, self.held - n)


class PriorityPool:
    """``workers`` threads running submitted jobs lowest ``priority`` first (ties: arrival order).

    Jobs with ``priority >= heavy_priority`` (None: no job is heavy) run on at most ``workers - 1``
    threads at once (all of them when ``workers`` is 1), so one thread is always free for lighter jobs.
    ``nice`` > 0 adds that much niceness to the pool's threads (``lower_thread_priority``): on busy
    cores the threads outside the pool (the network's) then run first. With ``light_thread`` (and
    ``heavy_priority`` set, ``workers`` > 1) the free thread is a fixed one that runs light jobs only
    and keeps the process's niceness: a light request's crop, small by definition, then decodes at
    the network's priority instead of waiting for what the network and a flood leave of the cores.
    ``submit`` returns a ``concurrent.futures.Future``; cancelling it before it runs skips the job.
    """

    def __init__(
        self,
        workers: int,
        name: str = "lsp-decode",
        heavy_priority: float | None = None,
        nice: int = 0,
        light_thread: bool = False,
    ) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.nice = nice
        self._heap: list[tuple[float, int, concurrent.futures.Future[Any], Callable[[], Any]]] = []
        self._order = itertools.count()
        self._cv = threading.Condition()
        self._closed = False
        self.heavy_priority = heavy_priority
        self._max_heavy = max(1, workers - 1)
        self.heavy_running = 0
        light = light_thread and heavy_priority is not None and workers > 1
        self._threads = [
            threading.Thread(
                target=self._work, args=(light and i == workers - 1,), name=f"{name}-{i}", daemon=True
            )
            for i in range(workers)
        ]
        for t in self._threads:
            t.start()

    def submit(self, priority: float, fn: Callable[..., T], *args: Any) -> concurrent.futures.Future[T]:
        future: concurrent.futures.Future[T] = concurrent.futures.Future()
        with self._cv:
            if self._closed:
                raise PoolClosedError("the decode pool is shut down")
            heapq.heappush(self._heap, (priority, next(self._order), future, lambda: fn(*args)))
            self._cv.notify_all()  # the one woken might be the light thread, with a heavy job
        return future

    def _is_heavy(self, priority: float) -> bool:
        return self.heavy_priority is not None and priority >= self.heavy_priority

    def _runnable(self, light_only: bool = False) -> bool:
        """A job may start now (lock held): the cheapest one is light, or a heavy slot is free (and
        the thread is not the light one). The heap's top is its cheapest job, so when the top is
        heavy every queued job is."""
        if not self._heap:
            return False
        if not self._is_heavy(self._heap[0][0]):
            return True
        return not light_only and self.heavy_running < self._max_heavy

    def _work(self, light_only: bool = False) -> None:
        if self.nice and not light_only:
            lower_thread_priority(self.nice)
        while True:
            with self._cv:
                while not self._runnable(light_only) and not self._closed:
                    self._cv.wait()
                if not self._runnable(light_only):  # closed: shutdown cancelled and cleared the queue
                    return
                priority, _, future, job = heapq.heappop(self._heap)
                if not future.set_running_or_notify_cancel():
                    continue
                heavy = self._is_heavy(priority)
                self.heavy_running += heavy
            try:
                future.set_result(job())
            except BaseException as exc:  # handed to whoever awaits the future
                future.set_exception(exc)
            finally:
                if heavy:
                    with self._cv:
                        self.heavy_running -= 1
                        self._cv.notify_all()  # a worker may be waiting for this heavy slot

    def shutdown(self, wait: bool = True) -> None:
        """Cancel every job not yet running, then stop the threads (after their current job)."""
        with self._cv:
            self._closed = True
            for _, _, future, _ in self._heap:
                future.cancel()
            self._heap.clear()
            self._cv.notify_all()
        if wait:
            for t in self._threads:
                t.join()


def lower_thread_priority(increment: int) -> bool:
    """Add ``increment`` to the calling thread's niceness (Linux sets it per thread); False where the
    OS does not allow it. CFS gives a nice-10 thread about a tenth of a contended core against a
    nice-0 one, and all of an idle core. Unprivileged processes cannot undo it, hence whole threads."""
    try:
        current = os.getpriority(os.PRIO_PROCESS, 0)  # 0: the calling thread, on Linux
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), current + increment)
    except (OSError, AttributeError):  # not permitted, or no PRIO_PROCESS (not POSIX)
        return False
    return True


async def decode_request(
    opened: Sequence[Opened | None],
    errors: list[ItemError],
    spec: CropSpec,
    pool: PriorityPool,
    receive: Receive,
    on_done: Callable[[], None],
    weight: int = 1,
    heavy: bool = False,
) -> np.ndarray:
    """Decode and prepare a request's checked items in ``pool`` (priority: the request's pixels times
    ``weight``): float32 (N, 3, S, S) in request order. ``on_done`` runs on the event loop once no job
    of this request is queued or running any more (however it ended).

    The service passes as ``weight`` the requests its client has in flight, so a client's k-th
    concurrent request decodes after other clients' first ones, and a client keeping many requests
    in flight reaches the heavy lane (all threads but one) like a client sending large images.
    ``heavy`` puts the request in the heavy lane whatever its cost (its jobs then queue behind
    every light one): the service passes it for a client with many requests in flight, so a flood
    of small crops leaves a decode thread free for the clients that keep few.

    Raises ``ProblemError`` naming every bad item, ``ClientDisconnectedError`` if the client leaves
    first (the request's queued jobs are cancelled).
    """
    loop = asyncio.get_running_loop()
    cost = float(sum(o.pixels for o in opened if o is not None)) * max(1, weight)
    if heavy and pool.heavy_priority is not None:
        cost = max(cost, pool.heavy_priority)
    # Each job writes its crop into its row: no per-crop array to allocate and copy afterwards.
    out = np.empty((len(opened), 3, spec.input_size, spec.input_size), np.float32)
    try:
        jobs = {
            i: pool.submit(cost, prepare_opened, o, spec, out[i])
            for i, o in enumerate(opened)
            if o is not None
        }
    except PoolClosedError:
        on_done()
        raise
    remaining = len(jobs)

    def one_done() -> None:  # on the event loop: no lock needed
        nonlocal remaining
        remaining -= 1
        if remaining == 0:
            on_done()

    if not jobs:
        on_done()
    for job in jobs.values():  # done callbacks run in the pool's threads: hand over to the loop
        job.add_done_callback(lambda _: loop.call_soon_threadsafe(one_done))

    def cancel_all() -> None:
        for job in jobs.values():
            job.cancel()

    gathered = asyncio.gather(*(asyncio.wrap_future(j) for j in jobs.values()), return_exceptions=True)
    results = await until_disconnect(receive, gathered, cancel_all)
    bad = list(errors)
    for i, result in zip(jobs, results, strict=True):
        if isinstance(result, (ItemRefusedError, CropError)):
            bad.append(item_error(i, result))
        elif isinstance(result, BaseException):
            raise result
    if bad:
        raise ProblemError.from_items(bad, len(opened))
    return out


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
        if on_disconnect is not None:
            on_disconnect()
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
