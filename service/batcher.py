"""Dynamic batching: concurrent requests' crops merged into one ONNX Runtime run, off the event loop.

A request submits its prepared crops (n, 3, S, S) and awaits its (n, D) answer. The worker takes
queued requests in arrival order while they fit in ``max_batch`` crops, waits at most ``max_wait_s``
after the oldest one arrived for more, runs the merged batch in a dedicated inference thread and
hands each request its own rows. While one batch runs, the next one fills. With ``workers`` N, up to
N batches run at once, each in its own inference thread (like Triton's model instance count): ONNX
Runtime sessions may be run from several threads, and N single-threaded runs keep the cores busy
when decoding takes one of them for a while, where one N-threaded run waits for its slowest thread.
The queue is bounded in crops: a request that does not fit is refused at once (``QueueFullError``),
which the API answers 503.
It is also bounded in time: once the service's speed is known (crops per second, see
``crops_per_s``), a request whose crops would wait longer than ``max_queue_delay_s`` behind the queue
is refused the same way, so under overload the requests that are admitted are served within about
that delay instead of queueing for the whole ``queue_size`` (512 crops at 50 crops/s: ten seconds).
While the queue stays non-empty the speed is the rate it drains at, timed between the batches'
hand-outs: that counts the event loop's delay in taking the next batch, which under a flood of
requests is a large part of a crop's wait. Timing each batch alone left it out: with the loop
hogged in 20-ms slices that read 2.5x the real drain rate (a test), and under an 8-address flood
requests admitted on a 1-s estimate waited past ``starvation_s``.

Each request names its client (the service passes the client's address). Batches are filled
round-robin over the clients with queued crops (least recently served first), each client's own
requests in arrival order: a client's request waits for at most about one request of every other
client, not for every request another client has queued. With ``client_load`` (the service passes
each client's requests in flight), light clients (a load at most half the mean of the clients with
crops queued) go before heavy ones: a client with a request or two in flight rides in the next batch,
and that batch takes no heavy client's crops (its answer waits for the whole batch), while the
clients that keep many in flight (a flood, from one address or several) take turns with the batches
left. A heavy client whose oldest request has waited longer than ``starvation_s`` is overdue: the
overdue clients, all together, take turns with the light ones (one overdue request, round-robin
over the overdue clients, per ``light_turns`` light requests), so each is still served under a
steady stream of light clients, and a light client waits behind about one overdue request however
many addresses a flood comes from (one per overdue client, as before, put the normal client's p99 at 4x its
unattacked figure under an 8-address flood). With one client it is plain FIFO.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from service.metrics import ServiceMetrics

log = logging.getLogger("service.batcher")

# Hand-outs over which the draining queue's speed is timed: enough to smooth the hand-outs' jitter
# (a batch of 2 crops takes ~50 ms), few enough to follow a change of load within a second or two.
_DRAIN_WINDOW = 16
# Clients whose last batch is remembered before those with nothing queued are forgotten (a
# forgotten client counts as never served: it goes first in its group, as a new client does).
_SERVED_MEMORY = 4096


SHUTTING_DOWN = "the service is shutting down"

# Client classes in a round (``DynamicBatcher._classes``), lower served first.
LIGHT, OVERDUE, HEAVY = 0, 1, 2


class QueueFullError(Exception):
    """The batcher's queue cannot take the crops now (or it is shutting down)."""


@dataclass
class _Job:
    batch: np.ndarray
    future: asyncio.Future[np.ndarray]
    client: str = ""
    enqueued: float = field(default_factory=time.perf_counter)
    times: dict[str, float] | None = None  # submit's: taken_s and done_s, when asked for

    @property
    def n(self) -> int:
        return int(self.batch.shape[0])


class DynamicBatcher:
    """Merge concurrent requests into batches for one predictor.

    Args:
        run: the model, float32 (N, 3, S, S) -> float32 (N, D); called from one thread at a time.
        max_batch: most crops per call of ``run`` (a request larger than this runs alone, in chunks).
        max_wait_s: longest the oldest queued request waits for others before its batch runs.
        queue_size: most crops queued (not yet running); beyond it ``submit`` raises ``QueueFullError``.
        max_queue_delay_s: refuse (``QueueFullError``) a request whose crops would wait longer than
            this, estimated as queued crops / measured crops per second; None: no time bound. An
            empty queue always admits.
        metrics: where batch sizes, queue depth and inference time go (optional).
        starvation_s: a heavy client whose oldest queued request has waited longer than this takes
            turns with the light ones (None: twice ``max_queue_delay_s``, or 2 s without one).
        client_load: a client's load (requests in flight, say); light clients are served before
            heavy ones (``_classes``). None: every client alike (plain round-robin).
        workers: most batches running at once (``run`` is then called from that many threads
            at once, so it must be thread-safe; ONNX Runtime's ``InferenceSession.run`` is).
        light_turns: light clients' requests served per overdue request while both are queued
            (1: turn about). The overdue get at least one request in ``light_turns + 1``, so none
            starves.
    """

    def __init__(
        self,
        run: Callable[[np.ndarray], np.ndarray],
        *,
        max_batch: int,
        max_wait_s: float,
        queue_size: int,
        max_queue_delay_s: float | None = None,
        metrics: ServiceMetrics | None = None,
        starvation_s: float | None = None,
        client_load: Callable[[str], float] | None = None,
        workers: int = 1,
        light_turns: int = 1,
    ) -> None:
        if light_turns < 1:
            raise ValueError(f"light_turns must be >= 1, got {light_turns}")
        if max_batch < 1 or queue_size < 1 or max_wait_s < 0:
            raise ValueError("need max_batch >= 1, queue_size >= 1, max_wait_s >= 0")
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        if max_queue_delay_s is not None and max_queue_delay_s <= 0:
            raise ValueError(f"max_queue_delay_s must be > 0 or None, got {max_queue_delay_s}")
        if starvation_s is not None and starvation_s <= 0:
            raise ValueError(f"starvation_s must be > 0 or None, got {starvation_s}")
        self.max_queue_delay_s = max_queue_delay_s
        self.starvation_s = starvation_s or (2.0 * max_queue_delay_s if max_queue_delay_s else 2.0)
        self._client_load = client_load
        self._crops_per_s: float | None = None  # EWMA over batches, on the event loop
        # Hand-outs (time, crops) since the queue last ran dry; the first is the stretch's start.
        self._drained: collections.deque[tuple[float, int]] = collections.deque(maxlen=_DRAIN_WINDOW)
        self._run = run
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self.queue_size = queue_size
        self._metrics = metrics
        self._jobs: collections.deque[_Job] = collections.deque()
        self._batches_taken = 0
        self._last_served: dict[str, int] = {}  # client -> number of the last batch it rode in
        # Each queued client's class when the serving order was last computed.
        self._classes_now: dict[str, int] = {}
        self.light_turns = light_turns
        # Light jobs served since the last overdue one (starts owed: an overdue job waited long).
        self._light_since_overdue = light_turns
        self._pending = 0
        self._wakeup = asyncio.Event()
        self._closing = False
        self._worker: asyncio.Task[None] | None = None
        self.workers = workers
        # Batches taken whose answers are not handed out yet (batch number -> its jobs).
        self._running: dict[int, list[_Job]] = {}
        self._slot_free = asyncio.Event()  # set when a running batch ends
        self._all_done = asyncio.Event()  # set while no batch runs
        self._all_done.set()
        self._event_loop: asyncio.AbstractEventLoop | None = None
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=workers, thread_name_prefix="lsp-infer"
        )

    @property
    def pending(self) -> int:
        """Crops queued and not yet running."""
        return self._pending

    @property
    def crops_per_s(self) -> float | None:
        """The measured speed, a moving average over batches (None before the first): while the queue
        has stayed non-empty for more than ``workers`` hand-outs, the rate it drained at over the last
        ``_DRAIN_WINDOW`` of them; otherwise one batch's crops over its time from being taken off
        the queue to its answers being handed out, times the batches running beside it."""
        return self._crops_per_s

    def expected_wait_s(self, n: int, client: str | None = None) -> float | None:
        """Seconds ``n`` more crops would wait behind the queue (None while the speed is unknown).

        With ``client``, in the service's order (``_fair_order``), the client classed by its load
        alone (its new crops are not overdue). For a heavy client: every light and overdue client's
        crops count in full, another heavy client's up to this client's own queued crops plus ``n``
        (they take turns). For a light client: another light client's count up to its own plus
        ``n``, the overdue clients' together up to the light crops counted over ``light_turns``
        (one overdue job is served per ``light_turns`` light ones), a heavy client's not at all; so
        a client with little queued or in flight waits little behind clients with much.
        """
        rate = self._crops_per_s
        if rate is None or rate <= 0:
            return None
        if client is None:
            return (self._pending + n) / rate
        per_client = self._queues()
        own = sum(job.n for job in per_client.get(client, [])) + n
        # The client classed as if not overdue: being overdue moves up its oldest job, not the new
        # one, which takes its turn with the clients of its load. Else an overdue flooder's
        # estimate would leave out the other flooders and admit it past the bound (its queue grows,
        # its jobs stay overdue: under an 8-address flood the queue held twice the bound).
        classes = self._classes({**per_client, client: []})
        mine = classes.pop(client)
        queued = {other: sum(job.n for job in per_client[other]) for other in classes}
        by_class = {c: [queued[o] for o, oc in classes.items() if oc == c] for c in (LIGHT, OVERDUE, HEAVY)}
        if mine == HEAVY:
            ahead = sum(by_class[LIGHT]) + sum(by_class[OVERDUE]) + sum(min(q, own) for q in by_class[HEAVY])
        else:
            light = own + sum(min(q, own) for q in by_class[LIGHT])
            ahead = light - own + min(sum(by_class[OVERDUE]), -(-light // self.light_turns))
        return (own + ahead) / rate

    def _load(self, client: str) -> float:
        return self._client_load(client) if self._client_load else 0.0

    @property
    def running(self) -> bool:
        return self._worker is not None and not self._worker.done()

    def start(self) -> None:
        if self._worker is None:
            self._event_loop = asyncio.get_running_loop()
            self._worker = self._event_loop.create_task(self._loop(), name="lsp-batcher")

    def refusal(self, n: int, client: str = "") -> str | None:
        """Why ``n`` more crops of ``client`` would be refused now (None: they would be queued).
        With ``n = 1`` it is the check a request can be given at the door, before its body is read or
        decoded. The wait is ``client``'s own in the service's order (``expected_wait_s``)."""
        if self._closing or not self.running:
            return SHUTTING_DOWN
        if self._pending + n > self.queue_size:
            return f"{self._pending} crops queued; {n} more exceed the queue size {self.queue_size}"
        limit = self.max_queue_delay_s
        if limit is None or not self._pending:
            return None
        wait = self.expected_wait_s(n, client)
        if wait is not None and wait > limit:
            return (
                f"{self._pending} crops queued: this request would wait about {wait:.1f} s, more than "
                f"the {limit:g} s a request may wait"
            )
        return None

    async def submit(
        self, batch: np.ndarray, client: str = "", times: dict[str, float] | None = None
    ) -> np.ndarray:
        """Queue prepared crops (n, 3, S, S) and await their (n, D) metres, rows in the same order.

        ``client``: who sent them; clients share the batches round-robin (see the module's docstring).
        ``times``, when given, gets ``taken_s`` (a batch took the crops) and ``done_s`` (their rows
        were handed back on the event loop), both ``time.perf_counter()`` seconds.
        """
        n = int(batch.shape[0])
        if n == 0 and not self._closing and self.running:
            raise ValueError("submit needs at least one crop")
        reason = self.refusal(n, client)
        if reason is not None:
            raise QueueFullError(reason)
        job = _Job(batch, asyncio.get_running_loop().create_future(), client, times=times)
        self._jobs.append(job)
        self._set_pending(self._pending + n)
        self._wakeup.set()
        try:
            return await job.future
        except asyncio.CancelledError:
            if job in self._jobs:  # the client went away before its batch ran: drop its crops
                self._jobs.remove(job)
                self._set_pending(self._pending - n)
            raise

    async def stop(self, timeout_s: float = 30.0) -> None:
        """Refuse new work, finish every queued request (drain), then stop the worker."""
        self._closing = True
        self._wakeup.set()
        if self._worker is not None:
            try:
                await asyncio.wait_for(asyncio.shield(self._worker), timeout_s)
            except asyncio.TimeoutError:
                log.warning(
                    "batcher did not drain within %.1f s; cancelling %d queued crops",
                    timeout_s,
                    self._pending,
                )
                self._worker.cancel()
                # The running batches' answers come for nobody (_finished finds them gone).
                for job in [*(j for jobs in self._running.values() for j in jobs), *self._jobs]:
                    if not job.future.done():
                        job.future.set_exception(QueueFullError("the service stopped"))
                self._running.clear()
                self._all_done.set()
                self._jobs.clear()
                # The batch running now finishes in its thread, for nobody: do not wait for it.
                self._executor.shutdown(wait=False, cancel_futures=True)
                return
        self._executor.shutdown(wait=True)

    def _set_pending(self, value: int) -> None:
        self._pending = value
        if self._metrics is not None:
            self._metrics.queue_depth.set(value)

    def _queues(self) -> dict[str, list[_Job]]:
        """Each client's queued jobs in arrival order; clients in the order of their oldest job."""
        per_client: dict[str, list[_Job]] = {}
        for job in self._jobs:
            per_client.setdefault(job.client, []).append(job)
        return per_client

    def _classes(self, queues: dict[str, list[_Job]]) -> dict[str, int]:
        """Each client's class, lower served first: ``LIGHT``, ``OVERDUE`` (heavy, its oldest job
        waited longer than ``starvation_s``) or ``HEAVY``. Heavy: its load is more than half the mean
        load of the clients with jobs queued; half the mean, not the mean, so that clients flooding
        alike stay in one class as their loads go up and down, taking turns instead of overtaking
        each other."""
        overdue_since = time.perf_counter() - self.starvation_s
        loads = {client: self._load(client) for client in queues}
        mean = sum(loads.values()) / max(1, len(loads))
        classes: dict[str, int] = {}
        for client, jobs in queues.items():
            if 2 * loads[client] <= mean:
                classes[client] = LIGHT
            else:
                classes[client] = OVERDUE if jobs and jobs[0].enqueued <= overdue_since else HEAVY
        return classes

    def _round_robin(self, queues: list[tuple[str, list[_Job]]]) -> list[_Job]:
        """The clients' jobs a round at a time, least recently served first (ties: oldest job
        first, the order of ``queues``), each client's in arrival order."""
        served = self._last_served
        queues = sorted(queues, key=lambda kv: served.get(kv[0], 0))  # never served: 0, first
        rounds = max((len(q) for _, q in queues), default=0)
        return [q[i] for i in range(rounds) for _, q in queues if i < len(q)]

    def _fair_order(self) -> tuple[list[_Job], set[str]]:
        """The queued jobs in serving order, and the clients of class ``HEAVY`` among them.

        The light clients' jobs round-robin, with the overdue clients' jobs round-robin put in, one
        after every ``light_turns`` light jobs served (``_interleave``; all overdue clients together
        take one turn, so that a flood from many addresses whose requests wait long puts one of its
        requests before a light client's, not one per address), then the other heavy
        clients' round-robin. Recomputed for every batch, so a light client is served before a
        heavy one until its queue is empty, and an overdue one is still served under a steady
        stream of light clients."""
        per_client = self._queues()
        if len(per_client) <= 1:  # one client (plain FIFO), or none (its jobs were cancelled)
            self._classes_now = {}
            return list(self._jobs), set()
        classes = self._classes(per_client)
        self._classes_now = classes
        groups = {
            c: [(client, jobs) for client, jobs in per_client.items() if classes[client] == c]
            for c in (LIGHT, OVERDUE, HEAVY)
        }
        order = self._interleave(self._round_robin(groups[LIGHT]), self._round_robin(groups[OVERDUE]))
        order += self._round_robin(groups[HEAVY])
        return order, {client for client, c in classes.items() if c == HEAVY}

    def _interleave(self, light: list[_Job], overdue: list[_Job]) -> list[_Job]:
        """The light jobs with one overdue job after every ``light_turns`` of them, counting the
        light jobs served since the last overdue one (so the turns carry over from batch to batch);
        whatever is left of either list at the end."""
        order: list[_Job] = []
        since, li, oi = self._light_since_overdue, 0, 0
        while li < len(light) or oi < len(overdue):
            if oi < len(overdue) and (since >= self.light_turns or li >= len(light)):
                order.append(overdue[oi])
                oi, since = oi + 1, 0
            else:
                order.append(light[li])
                li, since = li + 1, since + 1
        return order

    def _next_batch(self) -> list[_Job]:
        """Jobs, in serving order, that the next batch would hold: while they fit in ``max_batch``
        (at least one; a job that does not fit waits for the next batch, and so does every later one
        of its client, to keep each client's answers in order).

        A batch that starts with a light (or overdue) client's job takes no heavy client's job: the
        light request's answer waits for its whole batch, and a flood's crop beside it would make
        that batch as long as the flood's own (twice as long at ``max_batch`` 2), while the flood's
        crop gains nothing it would not get in the next batch."""
        order, heavy = self._fair_order()
        taken: list[_Job] = []
        total = 0
        blocked: set[str] = set()
        light_batch = bool(heavy) and bool(order) and order[0].client not in heavy
        for job in order:
            if job.client in blocked or (light_batch and job.client in heavy):
                continue
            if taken and total + job.n > self.max_batch:
                blocked.add(job.client)
                continue
            taken.append(job)
            total += job.n
            if total >= self.max_batch:
                break
        return taken

    def _take(self) -> list[_Job]:
        """Remove and return the next batch's jobs (at least one)."""
        taken = self._next_batch()
        self._batches_taken += 1
        if len(self._last_served) >= _SERVED_MEMORY:  # forget the clients with nothing queued
            queued = {job.client for job in self._jobs}
            self._last_served = {c: b for c, b in self._last_served.items() if c in queued}
        for job in taken:
            self._last_served[job.client] = self._batches_taken
            cls = self._classes_now.get(job.client, LIGHT)
            if cls == OVERDUE:
                self._light_since_overdue = 0
            elif cls == LIGHT:
                self._light_since_overdue += 1
        chosen = {id(job) for job in taken}
        self._jobs = collections.deque(job for job in self._jobs if id(job) not in chosen)
        self._set_pending(self._pending - sum(job.n for job in taken))
        return taken

    def _queued_fill(self) -> int:
        """Crops that the next batch would hold if it ran now."""
        return sum(job.n for job in self._next_batch())

    def _ready(self) -> bool:
        """A batch may be taken now: jobs are queued, a worker is free, and the batch is full, its
        oldest job has waited ``max_wait_s``, or the batcher is draining."""
        if not self._jobs or len(self._running) >= self.workers:
            return False
        if self._closing or time.perf_counter() >= self._jobs[0].enqueued + self.max_wait_s:
            return True
        return self._queued_fill() >= self.max_batch

    async def _loop(self) -> None:
        """Start batches when none finishing can: the first after an idle spell, once it has
        filled or waited ``max_wait_s``, and a worker freed when no batch was ready."""
        while True:
            if not self._jobs:
                if self._closing:
                    await self._all_done.wait()  # drain: the running batches hand out their answers
                    return
                self._wakeup.clear()
                await self._wakeup.wait()
                continue
            if len(self._running) >= self.workers:  # every worker busy: the queue keeps filling
                self._slot_free.clear()
                await self._slot_free.wait()
                continue
            deadline = self._jobs[0].enqueued + self.max_wait_s
            while not self._closing and self._queued_fill() < self.max_batch:
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    break
                self._wakeup.clear()
                try:
                    await asyncio.wait_for(self._wakeup.wait(), remaining)
                except asyncio.TimeoutError:
                    break
            if len(self._running) < self.workers:  # a finishing batch may have started one meanwhile
                self._dispatch()

    def _dispatch(self) -> None:
        """Take the next batch and start it in an inference thread (event loop only).

        Its end is handed back to the loop by one callback (``_finished``), which also starts the
        batch after it: a chain of task wake-ups (the awaiting task, its done-callback, the
        worker's event, a new task) cost one turn of a flooded event loop each, and the network
        idled through them (29 % of the time in a profile of an 8-address flood)."""
        jobs = self._take()
        if not jobs:
            return
        number = self._batches_taken
        beside = len(self._running)  # the batches already running share the cores (see _measure)
        self._running[number] = jobs
        self._all_done.clear()
        batch = jobs[0].batch if len(jobs) == 1 else np.concatenate([j.batch for j in jobs], axis=0)
        loop = self._event_loop
        assert loop is not None
        taken_at = time.perf_counter()
        for job in jobs:
            if job.times is not None:
                job.times["taken_s"] = taken_at

        def done(f: concurrent.futures.Future[np.ndarray]) -> None:  # in the inference thread
            with contextlib.suppress(RuntimeError):  # the loop is closed: stop() gave up on it
                loop.call_soon_threadsafe(self._finished, f, number, beside, taken_at)

        try:
            future = self._executor.submit(self._infer, batch)
        except RuntimeError:  # the executor is shut down (stop() timed out): nobody waits
            self._running.pop(number, None)
            for job in jobs:
                if not job.future.done():
                    job.future.set_exception(QueueFullError("the service stopped"))
            if not self._running:
                self._all_done.set()
            return
        future.add_done_callback(done)

    def _finished(
        self, future: concurrent.futures.Future[np.ndarray], number: int, beside: int, taken_at: float
    ) -> None:
        """On the event loop: hand a batch's rows (or the model's exception) to its jobs, fold its
        speed into the estimate and start the next batch if one is ready."""
        jobs = self._running.pop(number, None)
        if jobs is None:  # stop() timed out and failed its jobs already
            return
        handed_at = time.perf_counter()
        for job in jobs:
            if job.times is not None:
                job.times["done_s"] = handed_at
        exc = QueueFullError("the service stopped") if future.cancelled() else future.exception()
        if exc is not None:  # a model fault: every waiting request gets it (answered 500)
            if not isinstance(exc, QueueFullError):
                crops = sum(job.n for job in jobs)
                log.error("inference failed on a batch of %d crops", crops, exc_info=exc)
            for job in jobs:
                if not job.future.done():
                    job.future.set_exception(exc)
        else:
            out = future.result()
            start = 0
            for job in jobs:
                if not job.future.done():
                    job.future.set_result(out[start : start + job.n])
                start += job.n
            crops = start
            # Beside it: the batches running when it was taken, or taken since (they may be done).
            beside = min(self.workers - 1, max(beside, self._batches_taken - number))
            now = time.perf_counter()
            # Work left at this hand-out: crops queued, or other batches still running.
            left = self._pending > 0 or bool(self._running)
            rate = self._drain_rate(now, crops, busy=left)
            if rate is None and now > taken_at:
                rate = crops * (1 + beside) / (now - taken_at)
            if rate is not None:
                self._measure(rate)
        if not self._running:
            self._all_done.set()
        self._slot_free.set()
        while self._ready():
            self._dispatch()

    def _drain_rate(self, now: float, crops: int, busy: bool) -> float | None:
        """Note a hand-out of ``crops`` at ``now``; the rate the queue drained at over the recent
        hand-outs while it stayed non-empty, or None while there are too few of them. ``busy``: work
        was left (queued, or running beside) at this hand-out, so the next one follows without the
        service waiting for requests. Timed on the event loop, not in the inference thread: the
        wait for the loop to take the next batch and to resume after the network (long when it is
        busy with a flood of requests) is part of every queued crop's wait. With several workers a
        stretch's first hand-outs include batches taken before it began, hence more than
        ``workers`` of them before the rate counts."""
        if self._drained:
            self._drained.append((now, crops))
        elif busy:
            self._drained.append((now, 0))  # the stretch starts: nothing drained yet
        rate = None
        if len(self._drained) > self.workers + 1:
            start = self._drained[0][0]
            drained = sum(n for _, n in list(self._drained)[1:])
            rate = drained / (now - start) if now > start else None
        if not busy:
            self._drained.clear()  # the queue ran dry: the next stretch starts afresh
        return rate

    def _measure(self, rate: float) -> None:
        """Fold one batch's rate (crops per second) into the speed estimate."""
        if rate > 0:
            prev = self._crops_per_s
            self._crops_per_s = rate if prev is None else 0.7 * prev + 0.3 * rate
            if self._metrics is not None:
                self._metrics.crops_per_s.set(self._crops_per_s)

    def _infer(self, batch: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        outs = [self._run(batch[i : i + self.max_batch]) for i in range(0, batch.shape[0], self.max_batch)]
        out = outs[0] if len(outs) == 1 else np.concatenate(outs, axis=0)
        if out.shape[0] != batch.shape[0]:
            raise RuntimeError(f"predictor answered {out.shape[0]} rows for {batch.shape[0]} crops")
        seconds = time.perf_counter() - t0
        if self._metrics is not None:
            self._metrics.inference.observe(seconds)
            for i in range(0, batch.shape[0], self.max_batch):
                self._metrics.batch_size.observe(min(self.max_batch, batch.shape[0] - i))
        return out
