"""Where a prediction's time went, as a W3C ``Server-Timing`` header (``--server-timing``).

    Server-Timing: app;dur=0.4, read;dur=1.1, open;dur=0.9, decode;dur=14.2, queue;dur=61.0,
                   infer;dur=93.5, reply;dur=0.6, total;dur=171.7

Each stage is the milliseconds since the previous one ended, so the stages add up to ``total``:

- ``app``: from the request reaching the app (its headers parsed by uvicorn) to the route: the
  middlewares, the token check and FastAPI's dependencies;
- ``read``: reading and parsing the body;
- ``open``: checking every image's header in a worker thread (no pixel decoded yet);
- ``decode``: waiting for the decode pool, then decoding and preparing the crops;
- ``queue``: waiting in the batcher until a batch took the crops;
- ``infer``: the batch's network run, until its rows were handed back on the event loop;
- ``reply``: the request's task resuming and building the answer.

What a client measures beyond ``total`` is outside the app: the kernel's queues, uvicorn reading
the request head (after the event loop got round to it) and writing the answer. Browsers show the
header in their developer tools; ``benchmarks.load_test`` reads it to say which stage a slow
request spent its time in. Off by default: it tells any client how loaded the service is.
"""

from __future__ import annotations

import time

STAGES = ("app", "read", "open", "decode", "queue", "infer", "reply")


class StageTimer:
    """A request's stage durations, marked in order on the event loop.

    Args:
        start_s: ``time.perf_counter()`` when the request reached the app.
    """

    def __init__(self, start_s: float) -> None:
        self.start_s = start_s
        self._last_s = start_s
        self.durations_ms: dict[str, float] = {}

    def mark(self, stage: str, at_s: float | None = None) -> None:
        """End ``stage`` at ``at_s`` (default: now); it began where the previous stage ended."""
        at_s = time.perf_counter() if at_s is None else at_s
        self.durations_ms[stage] = (at_s - self._last_s) * 1000.0
        self._last_s = at_s

    def header(self) -> str:
        """The ``Server-Timing`` value: every marked stage, then ``total`` (start to the last mark)."""
        parts = [f"{name};dur={ms:.1f}" for name, ms in self.durations_ms.items()]
        parts.append(f"total;dur={(self._last_s - self.start_s) * 1000.0:.1f}")
        return ", ".join(parts)


def parse_server_timing(value: str) -> dict[str, float]:
    """``{name: milliseconds}`` from a ``Server-Timing`` header value (entries without ``dur``
    are left out; a malformed duration raises ``ValueError`` naming it)."""
    out: dict[str, float] = {}
    for entry in value.split(","):
        name, *params = (p.strip() for p in entry.split(";"))
        for param in params:
            key, _, raw = param.partition("=")
            if key.strip().lower() == "dur" and name:
                try:
                    out[name] = float(raw.strip().strip('"'))
                except ValueError:
                    raise ValueError(f"Server-Timing entry {entry.strip()!r}: dur is not a number") from None
    return out
