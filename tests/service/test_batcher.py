"""The dynamic batcher's merging, order and admission rules, with a fake network (no model)."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from service.batcher import DynamicBatcher, QueueFullError


def _slow_network(seconds_per_crop: float, calls: list[int]):
    def run(batch: np.ndarray) -> np.ndarray:
        calls.append(int(batch.shape[0]))
        time.sleep(seconds_per_crop * batch.shape[0])
        return batch.reshape(batch.shape[0], -1)[:, :3].copy()  # (n, 3): rows traceable to the input

    return run


def _crops(n: int, first: float) -> np.ndarray:
    return np.arange(first, first + n, dtype=np.float32).reshape(n, 1, 1, 1).repeat(3, axis=1)


def test_concurrent_requests_are_merged_and_answered_in_order() -> None:
    calls: list[int] = []

    async def main() -> list[np.ndarray]:
        b = DynamicBatcher(_slow_network(0.001, calls), max_batch=8, max_wait_s=0.05, queue_size=64)
        b.start()
        outs = await asyncio.gather(*(b.submit(_crops(2, 10 * i)) for i in range(4)))
        await b.stop()
        return list(outs)

    outs = asyncio.run(main())
    assert calls == [8]  # four requests of two crops, one network call
    for i, out in enumerate(outs):
        assert out[:, 0].tolist() == [10 * i, 10 * i + 1]


def test_a_request_that_would_wait_too_long_is_refused_at_once() -> None:
    calls: list[int] = []

    async def main() -> tuple[float | None, list[str], float]:
        # 20 ms a crop: 50 crops/s, so a 1 s delay bound admits about 50 queued crops.
        b = DynamicBatcher(
            _slow_network(0.02, calls), max_batch=4, max_wait_s=0.0, queue_size=512, max_queue_delay_s=1.0
        )
        b.start()
        await b.submit(_crops(4, 0))  # measures the speed
        rate = b.crops_per_s
        tasks = [asyncio.ensure_future(b.submit(_crops(4, 0))) for _ in range(40)]  # 160 crops: ~3 s
        t0 = time.perf_counter()
        results = await asyncio.gather(*tasks, return_exceptions=True)
        refused_s = time.perf_counter() - t0
        await b.stop()
        return rate, [type(r).__name__ for r in results], refused_s

    rate, kinds, _ = asyncio.run(main())
    assert rate is not None and 30 < rate < 60
    served, refused = kinds.count("ndarray"), kinds.count("QueueFullError")
    assert served + refused == 40
    # About 1 s of work is admitted (50 crops = 12-13 requests of 4), the rest refused.
    assert 8 <= served <= 18 and refused >= 20


def test_an_empty_queue_admits_even_a_huge_request_and_the_size_bound_still_holds() -> None:
    calls: list[int] = []

    async def main() -> None:
        b = DynamicBatcher(
            _slow_network(0.001, calls), max_batch=4, max_wait_s=0.0, queue_size=16, max_queue_delay_s=1e-6
        )
        b.start()
        await b.submit(_crops(2, 0))
        out = await b.submit(_crops(12, 0))  # alone in the queue: runs (in chunks of 4)
        assert out.shape == (12, 3)
        with pytest.raises(QueueFullError, match="queue size"):
            await b.submit(_crops(17, 0))
        await b.stop()

    asyncio.run(main())
    assert calls[-3:] == [4, 4, 4]


def test_bad_delay_bound_is_refused() -> None:
    with pytest.raises(ValueError, match="max_queue_delay_s"):
        DynamicBatcher(lambda b: b, max_batch=1, max_wait_s=0, queue_size=1, max_queue_delay_s=0)


def _recording_network(calls: list[list[float]]):
    def run(batch: np.ndarray) -> np.ndarray:
        calls.append(batch[:, 0, 0, 0].tolist())
        time.sleep(0.01)
        return batch.reshape(batch.shape[0], -1)[:, :3].copy()

    return run


def test_clients_share_batches_round_robin_and_each_keeps_its_order() -> None:
    """A client with one request is served in the next batch, not behind a greedy client's queue."""
    calls: list[list[float]] = []

    async def main() -> list[np.ndarray]:
        b = DynamicBatcher(_recording_network(calls), max_batch=4, max_wait_s=0.05, queue_size=64)
        b.start()
        # All queued before the worker looks: the greedy client's twelve first, then the polite one.
        greedy = [asyncio.ensure_future(b.submit(_crops(1, i), "greedy")) for i in range(12)]
        polite = asyncio.ensure_future(b.submit(_crops(1, 100), "polite"))
        outs = await asyncio.gather(*greedy, polite)
        await b.stop()
        return list(outs)

    outs = asyncio.run(main())
    assert calls[0] == [0, 100, 1, 2]  # the polite client's crop rides in the first batch
    assert [c for batch in calls for c in batch if c < 100] == list(range(12))  # greedy: FIFO
    assert [float(o[0, 0]) for o in outs] == [*range(12), 100]  # every answer is its own crops'


def _served_after_a_blocked_batch(
    starvation_s: float,
    max_batch: int = 1,
    greedy_crops: int = 3,
    greedy_load: int = 3,
    greedy_clients: int = 1,
    polite_crops: int = 1,
    light_turns: int = 1,
) -> list[list[float]]:
    """Client "greedy" (``greedy_load`` requests in flight) queues ``greedy_crops`` one-crop requests
    (0, 1, ...) behind a running batch, 0.15 s later "polite" (1 in flight) queues one (100); the
    batches that follow (``polite_crops`` > 1: polite queues that many, 100, 101, ...). With
    ``greedy_clients`` k > 1, clients "greedy0" ... each queue that many,
    client c's j-th crop 10 c + j, in turns (every client's first, then every second, ...)."""
    import threading

    calls: list[list[float]] = []
    hold = threading.Event()

    def network(batch: np.ndarray) -> np.ndarray:
        hold.wait(10)
        calls.append(batch[:, 0, 0, 0].tolist())
        return batch.reshape(batch.shape[0], -1)[:, :3].copy()

    async def main() -> None:
        names = ["greedy"] if greedy_clients == 1 else [f"greedy{c}" for c in range(greedy_clients)]
        load = {**dict.fromkeys(names, greedy_load), "polite": 1, "other": 1}.get
        b = DynamicBatcher(
            network,
            max_batch=max_batch,
            max_wait_s=0.0,
            queue_size=64,
            starvation_s=starvation_s,
            client_load=load,
            light_turns=light_turns,
        )
        b.start()
        running = asyncio.ensure_future(b.submit(_crops(1, -1), "other"))
        await asyncio.sleep(0.05)  # the worker holds "other"'s batch: what follows stays queued
        greedy = [
            asyncio.ensure_future(b.submit(_crops(1, j if greedy_clients == 1 else 10 * c + j), name))
            for j in range(greedy_crops)
            for c, name in enumerate(names)
        ]
        await asyncio.sleep(0.15)
        polite = [asyncio.ensure_future(b.submit(_crops(1, 100 + i), "polite")) for i in range(polite_crops)]
        await asyncio.sleep(0.01)
        hold.set()
        await asyncio.gather(running, *greedy, *polite)
        await b.stop()

    asyncio.run(main())
    return calls[1:]


def test_the_less_loaded_client_goes_first() -> None:
    assert _served_after_a_blocked_batch(starvation_s=10.0) == [[100], [0], [1], [2]]


def test_a_heavy_client_waiting_longer_than_starvation_s_takes_turns_with_lighter_ones() -> None:
    # greedy's crops have waited 0.15 s > 0.1 s: it is served (its oldest first), then the polite
    # client, then greedy again; not all of greedy's before polite's, nor all after.
    assert _served_after_a_blocked_batch(starvation_s=0.1) == [[0], [100], [1], [2]]


def test_overdue_clients_together_take_one_turn_per_light_request() -> None:
    """Four flooding addresses, all overdue, and one polite client: the polite crop waits behind one
    overdue crop, not one per address (an 8-address flood put the normal client's p99 at 4x its
    unattacked figure that way), and the overdue clients still share the batches round-robin."""
    served = _served_after_a_blocked_batch(starvation_s=0.1, greedy_crops=2, greedy_load=16, greedy_clients=4)
    assert served[:2] == [[0], [100]]  # the longest-unserved group first, then the polite crop
    assert served[2:] == [[10], [20], [30], [1], [11], [21], [31]]  # the addresses take turns


def test_light_turns_serves_that_many_light_requests_per_overdue_one() -> None:
    # The overdue client's oldest goes first (it is owed a turn), then the turns repeat: with
    # light_turns 3, three polite crops per overdue one; with 1, turn about; the rest in order.
    served = _served_after_a_blocked_batch(starvation_s=0.1, polite_crops=6, light_turns=3)
    assert served == [[0], [100], [101], [102], [1], [103], [104], [105], [2]]
    served = _served_after_a_blocked_batch(starvation_s=0.1, polite_crops=6, light_turns=1)
    assert served == [[0], [100], [1], [101], [2], [102], [103], [104], [105]]


def test_bad_light_turns_is_refused() -> None:
    with pytest.raises(ValueError, match="light_turns"):
        DynamicBatcher(lambda b: b, max_batch=1, max_wait_s=0, queue_size=1, light_turns=0)


def test_a_light_clients_batch_takes_no_heavy_clients_crops() -> None:
    # The polite crop runs in a batch of its own, not beside a greedy crop that would make its batch
    # twice as long; greedy's crops fill the batches after it.
    served = _served_after_a_blocked_batch(starvation_s=10.0, max_batch=2, greedy_crops=4, greedy_load=16)
    assert served == [[100], [0, 1], [2, 3]]


def test_clients_take_turns_across_batches_least_recently_served_first() -> None:
    """Two clients alike, each three one-crop requests, "a"'s all queued first: one batch each in
    turn, not "a"'s three first because they are older."""
    calls: list[list[float]] = []

    async def main() -> None:
        b = DynamicBatcher(_recording_network(calls), max_batch=1, max_wait_s=0.0, queue_size=64)
        b.start()
        jobs = [b.submit(_crops(1, i), "a") for i in range(3)]
        jobs += [b.submit(_crops(1, 10 + i), "b") for i in range(3)]
        await asyncio.gather(*jobs)
        await b.stop()

    asyncio.run(main())
    assert calls == [[0], [10], [1], [11], [2], [12]]


def _drain_beside_hogs(
    crops: int, max_batch: int, max_wait_s: float, hogs: int, slice_s: float
) -> tuple[float | None, float, list[int]]:
    """Submit ``crops`` one-crop requests (network: 10 ms a crop) while ``hogs`` tasks each hold the
    event loop ``slice_s`` per turn; returns the batcher's speed estimate, the seconds until the
    last answer, and the batch sizes run."""
    calls: list[int] = []

    async def main() -> tuple[float | None, float]:
        b = DynamicBatcher(
            _slow_network(0.01, calls), max_batch=max_batch, max_wait_s=max_wait_s, queue_size=512
        )
        b.start()
        stop = False

        async def hog() -> None:
            while not stop:
                time.sleep(slice_s)
                await asyncio.sleep(0)

        hogging = [asyncio.ensure_future(hog()) for _ in range(hogs)]
        await asyncio.sleep(0)
        t0 = time.perf_counter()
        await asyncio.gather(*(b.submit(_crops(1, i)) for i in range(crops)))
        seconds = time.perf_counter() - t0
        rate = b.crops_per_s
        stop = True
        await asyncio.gather(*hogging)
        await b.stop()
        return rate, seconds

    rate, seconds = asyncio.run(main())
    return rate, seconds, calls


def test_the_speed_under_a_busy_event_loop_is_the_rate_the_queue_drains_at() -> None:
    """A task hogging the event loop (20 ms slices, as a flood's request parsing does) delays every
    step between two batches; the estimate must be the queue's real drain rate, which timing each
    batch alone overstates (it leaves out the wait for the loop to take the next batch)."""
    rate, seconds, _ = _drain_beside_hogs(40, max_batch=1, max_wait_s=0.0, hogs=1, slice_s=0.02)
    drained_per_s = 40 / seconds
    assert rate is not None
    assert 0.75 * drained_per_s < rate < 1.3 * drained_per_s, (rate, drained_per_s)


def test_a_finished_batch_starts_the_next_without_waiting_for_the_event_loop_to_come_round() -> None:
    """With the event loop hogged in 5-ms slices by four tasks (a turn of the loop: 20 ms), a batch's
    end must start the next batch in one turn: the network (10 ms a crop) must run at least 30 % of
    the time. A chain of task wake-ups (the awaiting task, its done-callback, the worker's event, a
    new task) costs a turn each: it ran the network 16 % of the time."""
    _, seconds, calls = _drain_beside_hogs(60, max_batch=2, max_wait_s=0.005, hogs=4, slice_s=0.005)
    busy = 0.01 * sum(calls) / seconds
    assert busy >= 0.3, f"the network ran {100 * busy:.0f} % of the time"


@pytest.mark.parametrize(
    ("load", "expected"),
    [({"flood": 16, "polite": 2}, [[100], [101], [0]]), (None, [[0], [100], [101]])],
    ids=["requests-in-flight", "no-load"],
)
def test_client_load_puts_the_less_loaded_client_first(
    load: dict[str, int] | None, expected: list[list[float]]
) -> None:
    """With the service's requests-in-flight load, the flood's crop (queued first, 16 requests in
    flight) goes after both of the polite client's (2 in flight); without a load, they take turns."""
    calls: list[list[float]] = []

    async def main() -> None:
        b = DynamicBatcher(
            _recording_network(calls),
            max_batch=1,
            max_wait_s=0.05,
            queue_size=64,
            client_load=load.get if load else None,
        )
        b.start()
        jobs = [b.submit(_crops(1, 0), "flood"), *(b.submit(_crops(1, 100 + i), "polite") for i in range(2))]
        await asyncio.gather(*jobs)
        await b.stop()

    asyncio.run(main())
    assert calls == expected


def test_bad_starvation_bound_is_refused() -> None:
    with pytest.raises(ValueError, match="starvation_s"):
        DynamicBatcher(lambda b: b, max_batch=1, max_wait_s=0, queue_size=1, starvation_s=0)


def test_a_job_too_large_for_the_batch_waits_without_reordering_its_client() -> None:
    calls: list[list[float]] = []

    async def main() -> None:
        b = DynamicBatcher(_recording_network(calls), max_batch=4, max_wait_s=0.05, queue_size=64)
        b.start()
        jobs = [
            b.submit(_crops(3, 0), "a"),
            b.submit(_crops(3, 10), "b"),  # does not fit beside a's 3: next batch
            b.submit(_crops(1, 20), "b"),  # fits, but must not overtake b's earlier job
            b.submit(_crops(1, 30), "c"),  # fits: fills the batch
        ]
        await asyncio.gather(*jobs)
        await b.stop()

    asyncio.run(main())
    assert calls[0] == [0, 1, 2, 30]
    assert calls[1] == [10, 11, 12, 20]


def test_the_delay_bound_is_each_clients_own_wait_under_round_robin() -> None:
    """Behind a greedy client's queue a polite client is admitted: it would be served next."""
    import threading

    hold = threading.Event()

    def network(batch: np.ndarray) -> np.ndarray:
        hold.wait(10)
        time.sleep(0.02 * batch.shape[0])  # 50 crops/s
        return batch.reshape(batch.shape[0], -1)[:, :3].copy()

    async def main() -> tuple[str | None, str | None, float | None]:
        b = DynamicBatcher(network, max_batch=4, max_wait_s=0.0, queue_size=512, max_queue_delay_s=0.13)
        b.start()
        hold.set()
        await b.submit(_crops(4, 0), "greedy")  # the speed is known
        b._crops_per_s = 50.0  # pinned to the network's nominal speed: the arithmetic, not the timer
        hold.clear()  # the next batch blocks: what follows stays queued
        running = asyncio.ensure_future(b.submit(_crops(4, 0), "greedy"))
        await asyncio.sleep(0.05)
        queued = [asyncio.ensure_future(b.submit(_crops(1, i), "greedy")) for i in range(6)]
        await asyncio.sleep(0.05)
        reasons = (b.refusal(1, "greedy"), b.refusal(1, "polite"), b.expected_wait_s(1))
        hold.set()
        await asyncio.gather(running, *queued)
        await b.stop()
        return reasons

    greedy, polite, anyone = asyncio.run(main())
    assert greedy is not None and "would wait about 0.1 s" in greedy  # 6 + 1 crops at 50 crops/s
    assert polite is None  # 1 + min(6, 1) crops: 0.04 s
    assert anyone is not None and 0.12 < anyone < 0.16  # without a client: the whole queue, 7 crops


def test_the_delay_bound_counts_only_the_crops_served_before_a_less_loaded_client() -> None:
    """Under client_load a polite client's wait leaves out a more loaded client's queue entirely."""
    import threading

    hold = threading.Event()
    load = {"flood": 16, "polite": 1}

    def network(batch: np.ndarray) -> np.ndarray:
        hold.wait(10)
        time.sleep(0.02 * batch.shape[0])  # 50 crops/s
        return batch.reshape(batch.shape[0], -1)[:, :3].copy()

    async def main() -> tuple[float | None, float | None, str | None]:
        b = DynamicBatcher(
            network, max_batch=4, max_wait_s=0.0, queue_size=512, max_queue_delay_s=0.13, client_load=load.get
        )
        b.start()
        hold.set()
        await b.submit(_crops(4, 0), "flood")  # the speed is known
        b._crops_per_s = 50.0  # pinned to the network's nominal speed: the arithmetic, not the timer
        hold.clear()
        running = asyncio.ensure_future(b.submit(_crops(4, 0), "flood"))
        await asyncio.sleep(0.05)
        queued = [asyncio.ensure_future(b.submit(_crops(1, i), "flood")) for i in range(6)]
        await asyncio.sleep(0.05)
        waits = (b.expected_wait_s(1, "polite"), b.expected_wait_s(1, "flood"), b.refusal(1, "flood"))
        hold.set()
        await asyncio.gather(running, *queued)
        await b.stop()
        return waits

    polite, flood, refusal = asyncio.run(main())
    assert polite is not None and flood is not None
    assert polite < 0.03  # its own crop only (round-robin would count min(6, 1) more)
    assert 0.12 < flood < 0.16 and refusal is not None  # 7 crops: beyond the 0.13 s bound


def test_being_overdue_does_not_shorten_a_clients_own_estimated_wait() -> None:
    """A heavy client whose oldest job is overdue has that job served early, but a new request of
    its own would wait its turn with the other heavy clients: the estimate counts them, so being
    overdue cannot let its queue grow past the delay bound (under a flood it did: the queue reached
    twice the bound)."""
    import threading

    hold = threading.Event()
    load = {"a": 16, "b": 16}

    def network(batch: np.ndarray) -> np.ndarray:
        hold.wait(10)
        return batch.reshape(batch.shape[0], -1)[:, :3].copy()

    async def main() -> float | None:
        batcher = DynamicBatcher(
            network,
            max_batch=4,
            max_wait_s=0.0,
            queue_size=512,
            max_queue_delay_s=10.0,
            starvation_s=0.1,
            client_load=load.get,
        )
        batcher.start()
        hold.set()
        await batcher.submit(_crops(4, 0), "a")  # the speed is known
        batcher._crops_per_s = 50.0  # pinned: the arithmetic, not the timer
        hold.clear()
        running = asyncio.ensure_future(batcher.submit(_crops(4, 0), "b"))  # holds the worker
        await asyncio.sleep(0.05)
        queued = [asyncio.ensure_future(batcher.submit(_crops(1, i), "a")) for i in range(3)]
        await asyncio.sleep(0.15)  # a's jobs are now overdue (0.1 s)
        queued += [asyncio.ensure_future(batcher.submit(_crops(1, i), "b")) for i in range(6)]
        await asyncio.sleep(0.01)
        wait = batcher.expected_wait_s(1, "a")
        hold.set()
        await asyncio.gather(running, *queued)
        await batcher.stop()
        return wait

    wait = asyncio.run(main())
    # a's 3 + 1 crops and b's turns, min(6, 4): 8 crops at 50 crops/s (b left out: 0.08 s).
    assert wait is not None and 0.15 < wait < 0.17


def test_a_request_cancelled_while_its_batch_fills_leaves_the_batcher_working() -> None:
    calls: list[list[float]] = []

    async def main() -> np.ndarray:
        b = DynamicBatcher(_recording_network(calls), max_batch=4, max_wait_s=0.2, queue_size=64)
        b.start()
        alone = asyncio.ensure_future(b.submit(_crops(1, 0), "gone"))
        await asyncio.sleep(0.05)  # the worker waits for more crops to fill the batch
        alone.cancel()  # the client went away: its crops leave the queue
        await asyncio.sleep(0.3)  # the fill deadline passes with nothing queued
        out = await asyncio.wait_for(b.submit(_crops(1, 7), "next"), 5)
        await b.stop()
        return out

    assert float(asyncio.run(main())[0, 0]) == 7
    assert calls == [[7]]


def _overlap_network(active: list[int], peak: list[int], seconds: float):
    """A fake network that records how many of its calls run at once."""
    import threading

    lock = threading.Lock()

    def run(batch: np.ndarray) -> np.ndarray:
        with lock:
            active[0] += 1
            peak[0] = max(peak[0], active[0])
        time.sleep(seconds)
        with lock:
            active[0] -= 1
        return batch.reshape(batch.shape[0], -1)[:, :3].copy()

    return run


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_workers_bound_the_batches_running_at_once(workers: int) -> None:
    active, peak = [0], [0]

    async def main() -> tuple[list[np.ndarray], float]:
        b = DynamicBatcher(
            _overlap_network(active, peak, 0.1), max_batch=1, max_wait_s=0.0, queue_size=64, workers=workers
        )
        b.start()
        t0 = time.perf_counter()
        outs = await asyncio.gather(*(b.submit(_crops(1, i)) for i in range(6)))
        took = time.perf_counter() - t0
        await b.stop()
        return list(outs), took

    outs, took = asyncio.run(main())
    assert peak[0] == workers  # six one-crop batches: as many at once as there are workers
    assert [float(o[0, 0]) for o in outs] == [0, 1, 2, 3, 4, 5]  # each request its own rows
    assert took < 0.1 * (6 / workers) + 0.25  # they really overlapped (6 x 0.1 s of work)


def test_stop_drains_every_running_batch_with_workers() -> None:
    active, peak = [0], [0]

    async def main() -> list[object]:
        b = DynamicBatcher(
            _overlap_network(active, peak, 0.15), max_batch=2, max_wait_s=0.0, queue_size=64, workers=2
        )
        b.start()
        tasks = [asyncio.ensure_future(b.submit(_crops(2, 10 * i))) for i in range(4)]
        await asyncio.sleep(0.05)  # two batches running, two queued
        await b.stop(timeout_s=5)
        return await asyncio.gather(*tasks, return_exceptions=True)

    results = asyncio.run(main())
    assert all(isinstance(r, np.ndarray) for r in results) and peak[0] == 2
    assert [float(r[0, 0]) for r in results] == [0, 10, 20, 30]  # type: ignore[index]


def test_a_drain_that_times_out_fails_the_running_batches_with_a_queue_error() -> None:
    active, peak = [0], [0]

    async def main() -> list[object]:
        b = DynamicBatcher(
            _overlap_network(active, peak, 1.0), max_batch=1, max_wait_s=0.0, queue_size=64, workers=2
        )
        b.start()
        tasks = [asyncio.ensure_future(b.submit(_crops(1, i))) for i in range(3)]
        await asyncio.sleep(0.05)
        await b.stop(timeout_s=0.2)
        return await asyncio.wait_for(asyncio.gather(*tasks, return_exceptions=True), 2)

    results = asyncio.run(main())
    assert [type(r).__name__ for r in results] == ["QueueFullError"] * 3  # none left hanging


def test_the_speed_estimate_counts_the_batches_running_beside() -> None:
    active, peak = [0], [0]

    async def main() -> float | None:
        b = DynamicBatcher(
            _overlap_network(active, peak, 0.1), max_batch=1, max_wait_s=0.0, queue_size=64, workers=2
        )
        b.start()
        for _ in range(3):  # pairs of one-crop batches, side by side: 2 crops per 0.1 s
            await asyncio.gather(b.submit(_crops(1, 0)), b.submit(_crops(1, 1)))
        rate = b.crops_per_s
        await b.stop()
        return rate

    rate = asyncio.run(main())
    assert rate is not None and 16 < rate < 22  # 20 crops/s, not one batch's 10


def test_bad_workers_are_refused() -> None:
    with pytest.raises(ValueError, match="workers"):
        DynamicBatcher(lambda b: b, max_batch=1, max_wait_s=0.0, queue_size=1, workers=0)
