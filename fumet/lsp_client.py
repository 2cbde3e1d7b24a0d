"""Car dimensions for the FUMET trainer: the LSP service over HTTP, or the ONNX model in process.

Both predictors have one interface::

    predictor.predict(crops) -> np.ndarray (N, 3)   # metres: height, width, length (NaN if not served)
    predictor.model_version  -> str                  # changes whenever the model does

``LSPClient`` sends batches of crops asynchronously (``httpx.AsyncClient``) with bounded concurrency,
retries with exponential backoff (tenacity) on 5xx and 429 answers and connection errors (honouring
``Retry-After``), never on other 4xx (``LSPRequestError`` carries the RFC 9457 problem detail), checks that
every answer comes from the model version it started with (``LSPModelChangedError`` otherwise), and
caches answers on disk keyed by (sha256 of the crop's pixels and mask, model version) as they
arrive, so a second run, or a retry after a failure, asks only for what is missing. Cache rows carry
a checksum; damaged rows and files are detected, logged and recomputed (``PredictionCache``).
``predict`` works with or without a running event loop; ``apredict`` is its async form.
``LocalLSP`` wraps ``lsp.runtime.SizePrior`` and shares the cache. ``V2Client`` (an ``LSPClient``:
same batching, retries, version check and cache) speaks the Open Inference Protocol instead, to
``lsp-serve``'s ``/v2``, Triton or KServe: it prepares the crops itself with ``lsp.preprocess`` and
sends FP32 tensors. ``make_predictor`` picks one from a ``--lsp`` spelling.

``collect_car_heights`` is the pre-training pass: every car of the training frames, cut from the
full-resolution image with its visible mask (the frame's ``segms`` resized nearest to image size),
goes through a predictor once; the result is a per-frame table of car heights.
"""

from __future__ import annotations

import asyncio
import base64
import concurrent.futures
import datetime
import email.utils
import hashlib
import io
import json
import logging
import math
import os
import random
import sqlite3
import threading
import time
from collections.abc import Awaitable, Callable, Coroutine, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeVar

import httpx
import numpy as np
import tenacity
from PIL import Image
from tqdm.auto import tqdm

from lsp.preprocess import MIN_CROP_PX, Crop, CropSpec, as_image_and_mask, mask_bbox, prepare_batch

try:
    import fcntl
except ImportError:  # Windows: no advisory lock around the cache repair
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)

T = TypeVar("T")
DIM_NAMES = ("height_m", "width_m", "length_m")
ALL_DIMS = ("height", "width", "length")
CACHE_FILE = "lsp_cache.sqlite"
MAX_DELAY_S = 30.0  # cap of the retry backoff and of a Retry-After, seconds


class SizePredictor(Protocol):
    """What the trainer needs from a source of car dimensions."""

    @property
    def model_version(self) -> str: ...

    def predict(self, crops: Sequence[Crop]) -> np.ndarray: ...


class LSPRequestError(RuntimeError):
    """The service refused a request (4xx): retrying cannot help. ``problem`` is the problem+json body."""

    def __init__(self, status_code: int, problem: dict[str, Any] | str) -> None:
        self.status_code = status_code
        self.problem = problem
        if isinstance(problem, dict):
            detail = problem.get("detail") or problem.get("error") or problem.get("title") or ""
            items = problem.get("errors") or problem.get("items") or []
            text = f"{detail} {items}" if items else str(detail)
        else:
            text = problem
        super().__init__(f"LSP service refused the request with HTTP {status_code}: {text}")


class LSPUnavailableError(RuntimeError):
    """The service kept failing (5xx, 429 or connection errors) after every retry."""


class LSPModelChangedError(RuntimeError):
    """An answer came from another model version than the one this client started with."""

    def __init__(self, message: str, expected: str, got: str) -> None:
        super().__init__(message)
        self.expected = expected
        self.got = got


class LSPCacheError(RuntimeError):
    """The on-disk cache cannot be opened or rebuilt; the message names the file."""


def crop_key(crop: Crop) -> str:
    """sha256 (hex) of a crop's RGB pixels, mask and shape: the cache key, independent of encoding."""
    image, mask = as_image_and_mask(crop)
    digest = hashlib.sha256()
    digest.update(np.asarray(image.shape, np.int64).tobytes())
    digest.update(np.ascontiguousarray(image).tobytes())
    digest.update(np.packbits(mask).tobytes())
    return digest.hexdigest()


#: Lossless encodings the client sends crops in, with their MIME types. WebP (the default) is about 4x
#: faster to encode than PNG at its fastest level, 2x faster for the service to decode and 40 % smaller
#: (``benchmarks.lsp_speed``'s ceiling rows); PNG is there for services that refuse WebP.
IMAGE_FORMATS: dict[str, str] = {"webp": "image/webp", "png": "image/png"}


def encode_rgba(crop: Crop, image_format: str = "webp") -> bytes:
    """Lossless bytes of a crop as RGBA, alpha 255 inside the mask and 0 outside.

    ``webp``: lossless at the fastest method; the encoder may change the colour of fully transparent
    pixels, which the service whitens anyway, so the service prepares the very tensor it prepares from
    the PNG (tested). ``png``: compression level 1. Raises ``ValueError`` for any other format.
    """
    if image_format not in IMAGE_FORMATS:
        raise ValueError(f"image_format must be one of {', '.join(IMAGE_FORMATS)}, got {image_format!r}")
    image, mask = as_image_and_mask(crop)
    rgba = Image.fromarray(np.dstack([image, np.where(mask, 255, 0).astype(np.uint8)]), "RGBA")
    buf = io.BytesIO()
    if image_format == "webp":
        rgba.save(buf, format="WEBP", lossless=True, method=0, quality=0)
    else:
        rgba.save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _checksum(version: str, key: str, dims: Sequence[float | None]) -> str:
    """sha256 (hex) of one cache row: version, key and the three values (``None`` for NaN/NULL).

    The values enter as their shortest round-trip ``repr`` (what ``json`` writes), which sqlite's
    REAL columns return bit for bit, so a row reads back with the checksum it was written with.
    """
    text = json.dumps([version, key, list(dims)], separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _stored_values(dims: np.ndarray) -> list[float | None]:
    """The three values as sqlite gives them back: float, ``None`` (SQL NULL) where not finite, and
    -0.0 as 0.0 (a REAL column stores integral values as integers, losing the sign of zero)."""
    values = [float(v) for v in np.asarray(dims, np.float64).reshape(3)]
    return [(v + 0.0 if v else 0.0) if math.isfinite(v) else None for v in values]


def _is_corruption(exc: sqlite3.DatabaseError) -> bool:
    """True if sqlite says the file is damaged (SQLITE_CORRUPT, SQLITE_NOTADB), not e.g. locked."""
    code = getattr(exc, "sqlite_errorcode", None)  # Python >= 3.11
    if code is not None:
        return code & 0xFF in (11, 26)
    return type(exc) is sqlite3.DatabaseError


class PredictionCache:
    """On-disk cache of dimensions, keyed by (model version, crop key): one sqlite file.

    Every row carries a sha256 checksum of (version, key, values); a row whose checksum does not
    match (a bit flip, a NULLed value) is logged, deleted and reported missing, so it is recomputed
    and never returned. A file sqlite calls damaged (garbage, truncated, malformed pages), found by
    ``PRAGMA quick_check`` at open or by any later query, is moved aside as
    ``lsp_cache.sqlite.corrupt-<UTC time>-<pid>[-n]`` and a fresh cache is started; when that is not
    possible (the path is not a regular file, the folder is not writable) ``LSPCacheError`` names
    the file. A cache of the old layout (rows without checksum) is emptied once.

    Safe for repeated runs and for several processes (sqlite locking; writes are idempotent; the
    open-and-repair step holds an advisory lock on ``lsp_cache.sqlite.lock``).
    ``None`` as directory keeps the cache in memory only.
    """

    def __init__(self, cache_dir: Path | None) -> None:
        self.path = None if cache_dir is None else Path(cache_dir) / CACHE_FILE
        self.damaged_rows = 0
        self.rebuilds = 0
        self._lock = threading.Lock()
        self._conn = self._open()

    # -- opening and repair ------------------------------------------------------------------

    def _error(self, why: str) -> LSPCacheError:
        return LSPCacheError(
            f"LSP cache {self.path} cannot be used: {why}; move it away or pick another cache folder"
        )

    def _connect(self) -> sqlite3.Connection:
        """A connection whose file passed ``quick_check`` and holds the current table layout."""
        conn = sqlite3.connect(
            ":memory:" if self.path is None else str(self.path), timeout=60, check_same_thread=False
        )
        try:
            result = [row[0] for row in conn.execute("PRAGMA quick_check").fetchall()]
            if result != ["ok"]:
                raise sqlite3.DatabaseError(f"quick_check: {'; '.join(map(str, result[:3]))}")
            columns = [row[1] for row in conn.execute("PRAGMA table_info(dims)").fetchall()]
            if columns and "checksum" not in columns:
                log.warning("LSP cache %s has rows without checksums (old layout): emptied once", self.path)
                conn.execute("DROP TABLE dims")
            conn.execute(
                "CREATE TABLE IF NOT EXISTS dims (version TEXT NOT NULL, key TEXT NOT NULL, "
                "height_m REAL, width_m REAL, length_m REAL, checksum TEXT NOT NULL, "
                "PRIMARY KEY (version, key))"
            )
            conn.commit()
        except BaseException:
            conn.close()
            raise
        return conn

    def _move_aside(self) -> Path:
        """Rename the damaged file (and its journal, if any) out of the way; returns the new name."""
        assert self.path is not None
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        aside = self.path.with_name(f"{self.path.name}.corrupt-{stamp}-{os.getpid()}")
        n = 1
        while aside.exists():
            aside = self.path.with_name(f"{self.path.name}.corrupt-{stamp}-{os.getpid()}-{n}")
            n += 1
        os.replace(self.path, aside)
        for suffix in ("-journal", "-wal", "-shm"):
            side = self.path.with_name(self.path.name + suffix)
            if side.exists():
                os.replace(side, aside.with_name(aside.name + suffix))
        return aside

    def _open(self) -> sqlite3.Connection:
        """Open (creating, or rebuilding a damaged file) under the cross-process repair lock."""
        if self.path is None:
            return self._connect()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            lock_file = open(self.path.with_name(self.path.name + ".lock"), "a+b")  # noqa: SIM115
        except OSError as exc:
            raise self._error(f"{type(exc).__name__}: {exc}") from exc
        with lock_file:
            if fcntl is not None:
                fcntl.flock(lock_file.fileno(), fcntl.LOCK_EX)
            if self.path.exists() and not self.path.is_file():
                raise self._error("it is not a regular file")
            try:
                return self._connect()
            except sqlite3.DatabaseError as exc:
                if not _is_corruption(exc):
                    raise self._error(f"sqlite: {exc}") from exc
                reason = str(exc)
            try:
                aside = self._move_aside()
                conn = self._connect()
            except (OSError, sqlite3.DatabaseError) as exc:
                raise self._error(f"it is damaged ({reason}) and could not be rebuilt: {exc}") from exc
            self.rebuilds += 1
            log.warning(
                "LSP cache %s was damaged (%s): moved aside to %s, starting afresh",
                self.path,
                reason,
                aside.name,
            )
            return conn

    def _recover(self, exc: sqlite3.DatabaseError) -> None:
        """After a query failed on a damaged file: reopen (rebuilding it); other errors are raised."""
        if not _is_corruption(exc):
            raise self._error(f"sqlite: {exc}") from exc
        log.warning("LSP cache %s: %s during a query; reopening", self.path, exc)
        self._conn.close()
        self._conn = self._open()

    # -- rows ----------------------------------------------------------------------------------

    def _select(self, version: str, keys: Sequence[str]) -> tuple[dict[str, np.ndarray], list[tuple]]:
        found: dict[str, np.ndarray] = {}
        bad: list[tuple] = []
        wanted = set(keys)
        for start in range(0, len(keys), 500):
            chunk = keys[start : start + 500]
            marks = ",".join("?" * len(chunk))
            rows = self._conn.execute(
                "SELECT version, key, height_m, width_m, length_m, checksum FROM dims "
                f"WHERE version = ? AND key IN ({marks})",
                [version, *chunk],
            ).fetchall()
            for row_version, key, h, w, length, checksum in rows:
                dims = (h, w, length)
                ok = (
                    row_version == version
                    and key in wanted
                    and all(d is None or (isinstance(d, float) and math.isfinite(d)) for d in dims)
                    and checksum == _checksum(row_version, key, dims)
                )
                if ok:
                    found[key] = np.array([np.nan if d is None else d for d in dims], np.float64)
                else:
                    bad.append((row_version, key, checksum))
        return found, bad

    def get_many(self, version: str, keys: Sequence[str]) -> dict[str, np.ndarray]:
        """Cached dims (3,) in metres for those of ``keys`` whose rows are present and intact.

        Damaged rows (checksum mismatch) are logged and deleted: the caller sees them as missing.
        """
        unique = list(dict.fromkeys(keys))
        with self._lock:
            try:
                found, bad = self._select(version, unique)
                if bad:
                    self._conn.executemany(
                        "DELETE FROM dims WHERE version IS ? AND key IS ? AND checksum IS ?", bad
                    )
                    self._conn.commit()
            except sqlite3.DatabaseError as exc:
                self._recover(exc)
                return {}
            if bad:
                self.damaged_rows += len(bad)
                log.warning(
                    "LSP cache %s: %d damaged row(s) (checksum mismatch) dropped, to be recomputed",
                    self.path,
                    len(bad),
                )
        return found

    def put_many(self, version: str, items: Mapping[str, np.ndarray]) -> None:
        """Store dims (3,) in metres per key, with their checksum (NaN stored as NULL)."""
        rows = []
        for key, dims in items.items():
            values = _stored_values(dims)
            rows.append((version, key, *values, _checksum(version, key, values)))
        with self._lock:
            for attempt in range(2):
                try:
                    self._conn.executemany("INSERT OR REPLACE INTO dims VALUES (?, ?, ?, ?, ?, ?)", rows)
                    self._conn.commit()
                    return
                except sqlite3.DatabaseError as exc:
                    if attempt:
                        raise self._error(f"sqlite: {exc}") from exc
                    self._recover(exc)

    def close(self) -> None:
        with self._lock:
            self._conn.close()


@dataclass
class ClientStats:
    """Counters of one predictor: HTTP requests sent (retries included; ``predict_requests`` only
    those to the predict route, the rest fetch ``/v1/model``), retries, cache hits/misses, damaged
    cache rows dropped (``cache_damaged``), damaged cache files rebuilt (``cache_rebuilds``), crops
    below the model's shortest side, skipped with NaN (``crops_too_small``), retries after an
    overload answer (``overload_retries``, counted in ``retries`` too) and the smallest number of
    requests the client allowed in flight after them (``lowest_window``; None: never lowered)."""

    requests_sent: int = 0
    predict_requests: int = 0
    retries: int = 0
    cache_hits: int = 0
    cache_misses: int = 0
    crops_predicted: int = 0
    cache_damaged: int = 0
    cache_rebuilds: int = 0
    crops_too_small: int = 0
    overload_retries: int = 0
    lowest_window: int | None = None
    status_counts: dict[int, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            "requests_sent": self.requests_sent,
            "predict_requests": self.predict_requests,
            "retries": self.retries,
            "cache_hits": self.cache_hits,
            "cache_misses": self.cache_misses,
            "crops_predicted": self.crops_predicted,
            "cache_damaged": self.cache_damaged,
            "cache_rebuilds": self.cache_rebuilds,
            "crops_too_small": self.crops_too_small,
            "overload_retries": self.overload_retries,
            "lowest_window": self.lowest_window,
            "status_counts": dict(self.status_counts),
        }


class _CachedPredictor:
    """Cache lookup around a ``_predict_uncached`` of the subclass."""

    cache: PredictionCache
    stats: ClientStats

    @property
    def model_version(self) -> str:
        raise NotImplementedError

    def _predict_uncached(self, crops: Sequence[Crop]) -> np.ndarray:
        raise NotImplementedError

    @property
    def min_crop_px(self) -> int:
        """Shortest crop side the model answers for; smaller crops get NaN and are never sent."""
        return MIN_CROP_PX

    def _keys(self, crops: Sequence[Crop], min_px: int) -> list[str | None]:
        """Cache keys of ``crops``; None for a crop with a side below ``min_px`` (kept NaN, never sent).

        The service refuses such crops (422 ``crop_too_small``, the whole request for one tiny car),
        and a car a few pixels tall has no readable size: it gets no height, like a car without a crop.
        """
        keys: list[str | None] = []
        for crop in crops:
            keys.append(crop_key(crop) if min(_crop_side_px(crop)) >= min_px else None)
        self.stats.crops_too_small += keys.count(None)
        return keys

    def _lookup(self, version: str, keys: Sequence[str | None]) -> tuple[np.ndarray, dict[str, list[int]]]:
        """(N, 3) filled from the cache (NaN elsewhere), and key -> positions of what is missing."""
        cached = self.cache.get_many(version, [k for k in keys if k is not None])
        self.stats.cache_damaged = self.cache.damaged_rows
        self.stats.cache_rebuilds = self.cache.rebuilds
        out = np.full((len(keys), 3), np.nan, np.float64)
        todo: dict[str, list[int]] = {}
        for i, key in enumerate(keys):
            if key is None:
                continue
            if key in cached:
                out[i] = cached[key]
                self.stats.cache_hits += 1
            else:
                todo.setdefault(key, []).append(i)
        self.stats.cache_misses += len(todo)
        return out, todo

    def _store(self, version: str, new: Mapping[str, np.ndarray]) -> None:
        self.cache.put_many(version, new)
        self.stats.crops_predicted += len(new)
        self.stats.cache_rebuilds = self.cache.rebuilds

    def predict(self, crops: Sequence[Crop]) -> np.ndarray:
        """Dimensions (N, 3) in metres of ``crops`` in order; cached crops are not asked again."""
        if len(crops) == 0:
            return np.zeros((0, 3), np.float64)
        version = self.model_version
        out, todo = self._lookup(version, self._keys(crops, self.min_crop_px))
        if todo:
            fresh = self._predict_uncached([crops[pos[0]] for pos in todo.values()])
            new = dict(zip(todo.keys(), fresh, strict=True))
            self._store(version, new)
            for key, positions in todo.items():
                out[positions] = new[key]
        return out


def _crop_side_px(crop: Crop) -> tuple[int, int]:
    """(height, width) in pixels of a crop (an RGBA array or an (RGB, mask) pair)."""
    image = crop[0] if isinstance(crop, tuple) else crop
    return int(image.shape[0]), int(image.shape[1])


def _dims_from_prediction(pred: Mapping[str, Any]) -> np.ndarray:
    return np.array([float(pred[name]) if pred.get(name) is not None else np.nan for name in DIM_NAMES])


def _retry_after_s(value: str | None) -> float | None:
    """Seconds a ``Retry-After`` header asks for (delta-seconds or an HTTP date), None if absent/bad."""
    if not value:
        return None
    value = value.strip()
    if value.isdigit():
        return float(value)
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=datetime.timezone.utc)
    return max(0.0, (when - datetime.datetime.now(datetime.timezone.utc)).total_seconds())


OVERLOAD_STATUSES = (429, 503)  # the service's "not now, come back": the request was not served


class _RetryableHTTPError(Exception):
    """A 5xx or 429 answer: worth another try (after ``retry_after_s`` if the service said so)."""

    def __init__(self, message: str, retry_after_s: float | None, status: int = 500) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s
        self.status = status

    @property
    def overload(self) -> bool:
        return self.status in OVERLOAD_STATUSES


def _run_sync(coro: Coroutine[Any, Any, T]) -> T:
    """Run a coroutine to completion from synchronous code, with or without a running event loop.

    Inside a running loop (Jupyter, an async application) the coroutine runs on its own loop in a
    worker thread while the caller waits; the calling loop is blocked for that time. Async callers
    that must not block should ``await`` the ``a``-methods instead.
    """
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(coro)
    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="lsp-client") as pool:
        return pool.submit(asyncio.run, coro).result()


class _AdaptiveWindow:
    """How many requests a client allows in flight, adapted like TCP's congestion window (AIMD).

    An overload answer (503/429: the service refused to queue the request) halves the window, to
    at least 1; each answer served grows it by 1/window, up to ``limit``. A client that starts more
    requests than a busy service will queue so backs off to what it serves, instead of collecting
    a refusal on every request, and grows back once the refusals stop. Kept across passes (the
    passes' gates live on their own event loops).
    """

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.size = float(limit)

    @property
    def allowed(self) -> int:
        return max(1, int(self.size))

    def overloaded(self) -> int:
        """Halve the window (an overload answer); returns the requests now allowed."""
        self.size = max(1.0, self.size / 2)
        return self.allowed

    def served(self) -> None:
        self.size = min(float(self.limit), self.size + 1.0 / self.size)


class LSPClient(_CachedPredictor):
    """HTTP client of the LSP service (``POST /v1/predict_dims``, ``GET /v1/model``).

    The model version is read once from ``GET /v1/model`` (``model_version``) and keys the cache;
    every predict answer names the version that produced it (``model.version``) and is checked
    against it: an answer of another model is cached under its own version, never under this one,
    and the pass stops with ``LSPModelChangedError``. Answers are cached batch by batch as they
    arrive, so a pass that fails keeps what it got and a retry asks only for the rest.

    Args:
        base_url: service root, e.g. ``http://127.0.0.1:8000``.
        token: bearer token, if the service requires one.
        batch_size: crops per request.
        max_concurrency: requests in flight at once, at most: an overload answer (503/429) halves
            what the client allows, each answer served grows it back by one over as many answers
            (AIMD, ``_AdaptiveWindow``), so a busy service is not asked faster than it serves.
        retries: extra attempts after a 5xx answer or a connection error (tenacity).
        backoff_s: first retry delay, seconds; doubled each attempt up to 30 s (a ``Retry-After``
            header, capped at 30 s, wins when longer), times a random 1-1.5 so that concurrent
            requests refused together do not come back together.
        overload_patience_s: how long one request keeps retrying while the service answers 503 or
            429 (overloaded, draining, not ready: the request was not served), whatever ``retries``
            says; a busy service then slows a pass down instead of failing it.
        timeout_s: per-request timeout, seconds.
        cache_dir: folder of the on-disk cache (``None``: in memory for this object only).
        show_progress: tqdm bar over requests.
        transport: an ``httpx.AsyncBaseTransport`` (tests), else real networking.
        request_format: ``multipart`` (repeated RGBA ``image`` parts) or ``json`` (base64 RGBA images).
        image_format: how each crop is encoded, ``webp`` (lossless; the default) or ``png``
            (``IMAGE_FORMATS``).
    """

    def __init__(
        self,
        base_url: str,
        token: str | None = None,
        batch_size: int = 32,
        max_concurrency: int = 4,
        retries: int = 4,
        backoff_s: float = 0.2,
        timeout_s: float = 30.0,
        cache_dir: Path | None = None,
        show_progress: bool = False,
        transport: httpx.AsyncBaseTransport | None = None,
        request_format: str = "multipart",
        overload_patience_s: float = 300.0,
        image_format: str = "webp",
    ) -> None:
        if request_format not in ("multipart", "json"):
            raise ValueError(f"request_format must be multipart or json, got {request_format!r}")
        if image_format not in IMAGE_FORMATS:
            raise ValueError(f"image_format must be one of {', '.join(IMAGE_FORMATS)}, got {image_format!r}")
        if batch_size < 1 or max_concurrency < 1 or retries < 0 or overload_patience_s < 0:
            raise ValueError(
                "batch_size and max_concurrency must be >= 1, retries and overload_patience_s >= 0"
            )
        self.overload_patience_s = overload_patience_s
        self.base_url = base_url.rstrip("/")
        self.token = token
        self.batch_size = batch_size
        self.max_concurrency = max_concurrency
        self.retries = retries
        self.backoff_s = backoff_s
        self.timeout_s = timeout_s
        self.show_progress = show_progress
        self.cache = PredictionCache(cache_dir)
        self.stats = ClientStats(cache_rebuilds=self.cache.rebuilds)
        self._transport = transport
        self.request_format = request_format
        self.image_format = image_format
        self._model_info: dict[str, Any] | None = None
        self._backoff = tenacity.wait_exponential(multiplier=backoff_s, max=MAX_DELAY_S)
        self._window = _AdaptiveWindow(max_concurrency)

    def _headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def _client(self) -> httpx.AsyncClient:
        return httpx.AsyncClient(
            base_url=self.base_url, headers=self._headers(), timeout=self.timeout_s, transport=self._transport
        )

    # -- the model -----------------------------------------------------------------------------

    async def amodel_info(self) -> dict[str, Any]:
        """``GET /v1/model`` (fetched once per client, with the same retry policy)."""
        if self._model_info is None:
            async with self._client() as client:
                response = await self._send(client, "GET", "/v1/model")
            self._model_info = _json_body(response, "GET /v1/model")
        return self._model_info

    @property
    def model_info(self) -> dict[str, Any]:
        """``GET /v1/model`` (fetched once per client, with the same retry policy)."""
        if self._model_info is None:
            self._model_info = _run_sync(self.amodel_info())
        return self._model_info

    @staticmethod
    def _version_of(info: Mapping[str, Any]) -> str:
        version = info.get("version") or (info.get("model") or {}).get("version")
        if not version:
            raise LSPRequestError(200, f"GET /v1/model answered without a version: {info}")
        return str(version)

    async def amodel_version(self) -> str:
        """The version this client's answers are cached under (read once, see ``model_version``)."""
        return self._version_of(await self.amodel_info())

    @property
    def model_version(self) -> str:
        """The served model's version when this client first asked; every answer is checked against it."""
        return self._version_of(self.model_info)

    # -- HTTP ----------------------------------------------------------------------------------

    async def _send_once(
        self, client: httpx.AsyncClient, method: str, url: str, **kwargs: Any
    ) -> httpx.Response:
        self.stats.requests_sent += 1
        if url.endswith(("predict_dims", "/infer")):
            self.stats.predict_requests += 1
        response = await client.request(method, url, **kwargs)
        code = response.status_code
        self.stats.status_counts[code] = self.stats.status_counts.get(code, 0) + 1
        if code < 400:
            return response
        if code < 500 and code != 429:  # 429: this client has too many requests in flight; retry
            try:
                problem: dict[str, Any] | str = response.json()
            except ValueError:
                problem = response.text
            raise LSPRequestError(code, problem)
        raise _RetryableHTTPError(
            f"HTTP {code}: {response.text[:200]}", _retry_after_s(response.headers.get("Retry-After")), code
        )

    def _wait_s(self, state: tenacity.RetryCallState) -> float:
        """Exponential backoff, or the service's ``Retry-After`` (capped at 30 s) when longer, jittered."""
        delay = self._backoff(state)
        exc = state.outcome.exception() if state.outcome is not None else None
        if isinstance(exc, _RetryableHTTPError) and exc.retry_after_s is not None:
            delay = max(delay, min(exc.retry_after_s, MAX_DELAY_S))
        return delay * random.uniform(1.0, 1.5)

    async def _send(self, client: httpx.AsyncClient, method: str, url: str, **kwargs: Any) -> httpx.Response:
        """One request with retries on 5xx, 429 and connection errors; raises on other 4xx at once."""

        def before_sleep(state: tenacity.RetryCallState) -> None:
            self.stats.retries += 1
            exc = state.outcome.exception() if state.outcome is not None else None
            if isinstance(exc, _RetryableHTTPError) and exc.overload:
                # The service said "not now" and served nothing: expected under load, so one line
                # when the window shrinks and a summary per pass, not a warning per request.
                self.stats.overload_retries += 1
                before, after = self._window.allowed, self._window.overloaded()
                if after < before:
                    self.stats.lowest_window = min(after, self.stats.lowest_window or after)
                    log.info("LSP service busy (HTTP %d): %d request(s) in flight at most", exc.status, after)
                log.debug("LSP %s %s: %s; retry %d in %.2fs", method, url, _describe(exc),
                          state.attempt_number, state.upcoming_sleep)  # fmt: skip
                return
            log.warning(
                "LSP %s %s failed (%s); retry %d in %.2fs",
                method,
                url,
                _describe(exc),
                state.attempt_number,
                state.upcoming_sleep,
            )

        failures = 0  # attempts that were not an overload answer: bounded by ``retries``

        def stop(state: tenacity.RetryCallState) -> bool:
            nonlocal failures
            exc = state.outcome.exception() if state.outcome is not None else None
            if isinstance(exc, _RetryableHTTPError) and exc.overload:
                return state.seconds_since_start >= self.overload_patience_s
            failures += 1
            return failures >= self.retries + 1

        retrying = tenacity.AsyncRetrying(
            stop=stop,
            wait=self._wait_s,
            retry=tenacity.retry_if_exception_type((_RetryableHTTPError, httpx.TransportError)),
            before_sleep=before_sleep,
        )
        started = time.monotonic()
        try:
            return await retrying(self._send_once, client, method, url, **kwargs)
        except tenacity.RetryError as exc:
            last = exc.last_attempt.exception()
            tries, spent = exc.last_attempt.attempt_number, time.monotonic() - started
            where = f"{method} {self.base_url}{url}"
            raise LSPUnavailableError(
                f"LSP {where} failed after {tries} tries in {spent:.1f} s: {_describe(last)}"
            ) from last

    async def _predict_batch(
        self, client: httpx.AsyncClient, crops: Sequence[Crop]
    ) -> tuple[np.ndarray, str]:
        """Dimensions (n, 3) in metres of one request's crops, and the model version that answered."""
        if self.request_format == "json":
            body = encode_json_instances(crops, self.image_format)
            response = await self._send(client, "POST", "/v1/predict_dims", json=body)
        else:
            mime = IMAGE_FORMATS[self.image_format]
            files = [
                ("image", (f"{i}.{self.image_format}", encode_rgba(c, self.image_format), mime))
                for i, c in enumerate(crops)
            ]
            response = await self._send(client, "POST", "/v1/predict_dims", files=files)
        body = _json_body(response, "POST /v1/predict_dims")
        version = (body.get("model") or {}).get("version") if isinstance(body.get("model"), dict) else None
        if not version:
            raise LSPRequestError(
                response.status_code, "the predict answer names no model version (model.version)"
            )
        preds = body.get("predictions", [])
        if len(preds) != len(crops):
            raise LSPRequestError(response.status_code, f"{len(preds)} predictions for {len(crops)} crops")
        return np.stack([_dims_from_prediction(p) for p in preds]), str(version)

    def _changed(self, expected: str, got: str) -> LSPModelChangedError:
        return LSPModelChangedError(
            f"the LSP at {self.base_url} now serves model version {got}, but this run started with "
            f"{expected}: answers are never mixed, so the pass stops (the answers it got are cached under "
            f"their own versions); run again to use {got} throughout",
            expected=expected,
            got=got,
        )

    async def _gather_batches(self, batches: Sequence[Any], work: Callable[[Any], Awaitable[None]]) -> None:
        """Run ``work`` on every batch, at most ``self._window.allowed`` at once; on the first failure
        cancel the rest (what finished stays done) and raise it."""
        window, gate, in_flight = self._window, asyncio.Condition(), 0
        overloads_before = self.stats.overload_retries
        bar = tqdm(total=len(batches), desc="LSP requests", unit="req", disable=not self.show_progress)

        async def one(batch: Any) -> None:
            nonlocal in_flight
            async with gate:
                await gate.wait_for(lambda: in_flight < window.allowed)
                in_flight += 1
            try:
                await work(batch)
                window.served()
            finally:
                async with gate:
                    in_flight -= 1
                    gate.notify_all()
            bar.update(1)

        tasks = [asyncio.ensure_future(one(b)) for b in batches]
        try:
            _, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_EXCEPTION)
            for task in pending:
                task.cancel()
            await asyncio.gather(*pending, return_exceptions=True)
            for task in tasks:
                if task.done() and not task.cancelled() and task.exception() is not None:
                    raise task.exception()  # type: ignore[misc]
        finally:
            for task in tasks:
                task.cancel()
            bar.close()
            if (overloads := self.stats.overload_retries - overloads_before) > 0:
                log.info(
                    "LSP %s: %d request(s) retried after the service said it was busy (503/429); "
                    "%d in flight at most by the end (of %d)",
                    self.base_url, overloads, window.allowed, window.limit,
                )  # fmt: skip

    # -- predictions ---------------------------------------------------------------------------

    async def apredict(self, crops: Sequence[Crop]) -> np.ndarray:
        """Dimensions (N, 3) in metres of ``crops`` in order, through the cache (the async ``predict``).

        Misses go out in ceil(misses / batch_size) requests with bounded concurrency; each answer
        is checked for the client's model version and cached as soon as it arrives.

        Raises:
            LSPModelChangedError: an answer came from another model version than ``model_version``.
            LSPRequestError: the service refused a request (4xx).
            LSPUnavailableError: a request kept failing (5xx, 429, connection errors) after every retry.
        """
        if len(crops) == 0:
            return np.zeros((0, 3), np.float64)
        version = await self.amodel_version()
        keys = self._keys(crops, int((await self.amodel_info()).get("min_crop_px") or 1))
        out, todo = await asyncio.to_thread(self._lookup, version, keys)
        if not todo:
            return out
        missing = list(todo)
        batches = [missing[i : i + self.batch_size] for i in range(0, len(missing), self.batch_size)]
        async with self._client() as client:

            async def work(batch_keys: list[str]) -> None:
                dims, got = await self._predict_batch(client, [crops[todo[k][0]] for k in batch_keys])
                new = dict(zip(batch_keys, dims, strict=True))
                if got != version:
                    await asyncio.to_thread(self.cache.put_many, got, new)
                    raise self._changed(version, got)
                await asyncio.to_thread(self._store, version, new)
                for key in batch_keys:
                    out[todo[key]] = new[key]

            await self._gather_batches(batches, work)
        return out

    def predict(self, crops: Sequence[Crop]) -> np.ndarray:
        """Dimensions (N, 3) in metres of ``crops`` in order; cached crops are not asked again.

        Works with or without a running event loop (in a notebook it runs on a worker thread).
        """
        return _run_sync(self.apredict(crops))

    async def apredict_uncached(self, crops: Sequence[Crop]) -> np.ndarray:
        """Ask the service for every crop (no cache): ceil(N / batch_size) requests, bounded concurrency.

        Every answer must come from ``model_version`` (else ``LSPModelChangedError``).
        """
        version = await self.amodel_version()
        batches = [
            list(range(i, min(i + self.batch_size, len(crops))))
            for i in range(0, len(crops), self.batch_size)
        ]
        out = np.full((len(crops), 3), np.nan, np.float64)
        async with self._client() as client:

            async def work(idx: list[int]) -> None:
                dims, got = await self._predict_batch(client, [crops[i] for i in idx])
                if got != version:
                    raise self._changed(version, got)
                out[idx] = dims

            await self._gather_batches(batches, work)
        return out

    def _predict_uncached(self, crops: Sequence[Crop]) -> np.ndarray:
        return _run_sync(self.apredict_uncached(crops))


def _json_body(response: httpx.Response, what: str) -> dict[str, Any]:
    try:
        body = response.json()
    except ValueError as exc:
        raise LSPRequestError(response.status_code, f"{what} answered with a body that is not JSON") from exc
    if not isinstance(body, dict):
        raise LSPRequestError(response.status_code, f"{what} answered with JSON that is not an object")
    return body


def _describe(exc: BaseException | None) -> str:
    if isinstance(exc, httpx.TransportError):
        return f"{type(exc).__name__}: {exc}"
    return str(exc)


class LocalLSP(_CachedPredictor):
    """The LSP in process (``lsp.runtime.SizePrior`` on an ONNX model), same interface as ``LSPClient``.

    Args:
        onnx_path: a model written by ``lsp-export``.
        threads: ONNX Runtime intra-op threads.
        cache_dir: folder of the on-disk cache (``None``: in memory).
    """

    def __init__(self, onnx_path: Path, threads: int | None = None, cache_dir: Path | None = None) -> None:
        from lsp.runtime import SizePrior

        self.prior = SizePrior(onnx_path, threads=threads)
        self.cache = PredictionCache(cache_dir)
        self.stats = ClientStats(cache_rebuilds=self.cache.rebuilds)

    @property
    def model_version(self) -> str:
        return self.prior.version

    def _predict_uncached(self, crops: Sequence[Crop]) -> np.ndarray:
        dims = np.asarray(self.prior.predict(list(crops)), np.float64)
        names = tuple(getattr(self.prior, "dims", ("height", "width", "length")))
        out = np.full((len(crops), 3), np.nan, np.float64)
        for col, name in enumerate(names):
            out[:, ("height", "width", "length").index(name)] = dims[:, col]
        return out


V2_SCHEMES = ("v2+http://", "v2+https://")
V2_HEADER_LENGTH = "Inference-Header-Content-Length"


def _v2_params(raw: Any) -> dict[str, str]:
    """Model parameters as strings: ``lsp-serve``'s (``{"k": "v"}``) or a Triton config's
    (``{"k": {"string_value": "v"}}``); other values are dropped."""
    out: dict[str, str] = {}
    for key, value in raw.items() if isinstance(raw, dict) else ():
        if isinstance(value, dict):
            value = value.get("string_value")
        if isinstance(value, str):
            out[str(key)] = value
    return out


def _json_param(params: Mapping[str, str], key: str) -> Any:
    try:
        return json.loads(params[key])
    except (KeyError, ValueError):
        return None


class V2Client(LSPClient):
    """Client of any Open Inference Protocol (KServe v2) server serving the LSP: ``lsp-serve`` (``/v2``),
    NVIDIA Triton on an ``lsp-export --triton-repo`` repository, or KServe.

    Crops are prepared here, by ``lsp.preprocess`` (whitened, letterboxed, resized, normalised: the one
    crop preparation), and sent as the FP32 tensor [n, 3, S, S] in binary form; the answer is ``dims_m``
    FP32 [n, D] metres. Batching, the concurrency bound, retries (5xx, 429, connection errors,
    ``Retry-After``), the per-answer version check and the on-disk cache are ``LSPClient``'s, unchanged.

    What the client needs to prepare crops (input size, mean, std, dims, version) is read once from
    ``GET /v2/models/<name>`` (``lsp-serve`` lists it in ``parameters``) or, where that has no
    parameters (Triton), from ``GET /v2/models/<name>/config`` (``config.pbtxt``'s parameters). The
    cache is keyed by the weights' hash (the ``version`` parameter); every answer's ``model_version``
    must be the served version of the metadata (``versions``: the hash for ``lsp-serve``, the
    repository's version folder for Triton), else ``LSPModelChangedError``.

    Args:
        base_url: the server root (``http://host:port``, or below a path prefix).
        model_name: the model's name on the server (``lsp`` for ``lsp-serve`` and ``--triton-repo``).
        Others as ``LSPClient``.
    """

    def __init__(self, base_url: str, model_name: str = "lsp", **kwargs: Any) -> None:
        super().__init__(base_url, **kwargs)
        if not model_name or "/" in model_name:
            raise ValueError(f"bad v2 model name {model_name!r}")
        self.model_name = model_name
        self._spec: CropSpec | None = None

    @classmethod
    def from_url(cls, url: str, **kwargs: Any) -> V2Client:
        """From the ``--lsp`` spelling ``v2+http://host:port/<model>`` (the model name is the last part)."""
        if not url.startswith(V2_SCHEMES):
            raise ValueError(f"a v2 LSP URL starts with v2+http:// or v2+https://, got {url!r}")
        base, _, name = url.removeprefix("v2+").rstrip("/").rpartition("/")
        if base.endswith(":/") or not name:
            raise ValueError(
                f"the v2 LSP URL must end with the model name (v2+http://host:port/lsp), got {url!r}"
            )
        return cls(base, model_name=name, **kwargs)

    @property
    def _model_path(self) -> str:
        return f"/v2/models/{self.model_name}"

    async def amodel_info(self) -> dict[str, Any]:
        """The model as this client uses it (fetched once): name, version (the cache key), served_version,
        input_name, output_name, input_size, mean, std, dims, min_crop_px."""
        if self._model_info is not None:
            return self._model_info
        where = f"GET {self._model_path}"
        async with self._client() as client:
            meta = _json_body(await self._send(client, "GET", self._model_path), where)
            params = _v2_params(meta.get("parameters"))
            if not {"version", "mean", "std"} <= set(params):  # Triton: the parameters are in the config
                config_path = f"{self._model_path}/config"
                config = _json_body(await self._send(client, "GET", config_path), f"GET {config_path}")
                params = {**_v2_params(config.get("parameters")), **params}
        try:
            tin, tout = meta["inputs"][0], meta["outputs"][0]
            shape = [int(d) for d in tin["shape"]]
            versions = [str(v) for v in meta.get("versions") or []]
        except (KeyError, IndexError, TypeError, ValueError):
            raise LSPRequestError(200, f"{where} answered without inputs/outputs: {meta}") from None
        mean, std, dims = _json_param(params, "mean"), _json_param(params, "std"), _json_param(params, "dims")
        if not (isinstance(mean, list) and isinstance(std, list)):
            raise LSPRequestError(
                200, f"{where} (and its config) name no mean/std parameters: is this an lsp-export model?"
            )
        served = versions[-1] if versions else None
        if not isinstance(dims, list):  # no dims parameter: the full LSP (3 columns) or height only (1)
            dims = ["height"] if int(tout.get("shape", [-1, 3])[-1]) == 1 else list(ALL_DIMS)
        if any(d not in ALL_DIMS for d in dims):
            raise LSPRequestError(200, f"{where}: dims parameter {dims} names unknown dimensions")
        self._model_info = {
            "name": self.model_name,
            "version": params.get("version") or f"{self.model_name}/{served}",
            "served_version": served,
            "input_name": str(tin["name"]),
            "output_name": str(tout["name"]),
            "input_size": int(_json_param(params, "input_size") or shape[-1]),
            "mean": mean,
            "std": std,
            "dims": dims,
            "min_crop_px": int(_json_param(params, "min_crop_px") or MIN_CROP_PX),
        }
        self._spec = CropSpec(int(self._model_info["input_size"]), tuple(mean), tuple(std))
        return self._model_info

    async def _predict_batch(
        self, client: httpx.AsyncClient, crops: Sequence[Crop]
    ) -> tuple[np.ndarray, str]:
        """Dimensions (n, 3) in metres of one ``infer`` request's crops, and the version that answered."""
        info = await self.amodel_info()
        assert self._spec is not None
        batch = await asyncio.to_thread(prepare_batch, list(crops), self._spec)
        raw = np.ascontiguousarray(batch, "<f4").tobytes()
        header = json.dumps(
            {
                "inputs": [
                    {
                        "name": info["input_name"],
                        "shape": list(batch.shape),
                        "datatype": "FP32",
                        "parameters": {"binary_data_size": len(raw)},
                    }
                ],
                "outputs": [{"name": info["output_name"], "parameters": {"binary_data": True}}],
            }
        ).encode()
        path = f"{self._model_path}/infer"
        response = await self._send(
            client,
            "POST",
            path,
            content=header + raw,
            headers={V2_HEADER_LENGTH: str(len(header)), "Content-Type": "application/octet-stream"},
        )
        values, served = _v2_output(response, str(info["output_name"]), len(crops), f"POST {path}")
        if not served:
            raise LSPRequestError(response.status_code, f"the infer answer of {path} names no model_version")
        got = str(info["version"]) if served == info["served_version"] else served
        names = list(info["dims"])
        if values.shape[1] != len(names):
            raise LSPRequestError(response.status_code, f"{values.shape[1]} output columns for dims {names}")
        out = np.full((len(crops), 3), np.nan, np.float64)
        for col, name in enumerate(names):
            out[:, ALL_DIMS.index(name)] = values[:, col]
        return out, got


def _v2_output(response: httpx.Response, name: str, n: int, what: str) -> tuple[np.ndarray, str | None]:
    """Output ``name`` (n, D) float32 of an infer answer (JSON or binary data) and its model_version."""
    content = response.content
    length = response.headers.get(V2_HEADER_LENGTH)
    try:
        split = int(length) if length is not None else len(content)
        body = json.loads(content[:split])
        offset = split
        for out in body["outputs"]:
            size = (out.get("parameters") or {}).get("binary_data_size")
            if out["name"] == name:
                if out.get("datatype") != "FP32":
                    raise ValueError(f"output {name} is {out.get('datatype')}, not FP32")
                if size is not None:
                    values = np.frombuffer(content[offset : offset + int(size)], "<f4")
                else:
                    values = np.asarray(out["data"], np.float32)
                values = values.reshape([int(d) for d in out["shape"]])
                break
            offset += int(size or 0)
        else:
            raise ValueError(f"no output {name!r}")
    except (ValueError, KeyError, TypeError) as exc:
        raise LSPRequestError(response.status_code, f"{what} answered an unreadable output: {exc}") from None
    if values.ndim != 2 or values.shape[0] != n:
        raise LSPRequestError(
            response.status_code, f"{what} answered shape {list(values.shape)} for {n} crops"
        )
    version = body.get("model_version")
    return values.astype(np.float32, copy=False), None if version is None else str(version)


def make_predictor(
    source: str,
    cache_dir: Path | None = None,
    token: str | None = None,
    **client_kwargs: Any,
) -> SizePredictor | None:
    """The predictor a ``--lsp`` value names: ``http(s)://`` URL (``/v1/predict_dims``, server-side
    decoding), ``v2+http(s)://host:port/<model>`` (Open Inference Protocol, client-side preprocessing),
    an ``.onnx`` file (in process), or ``npz`` (None: the official heights)."""
    if source == "npz":
        return None
    if source.startswith(V2_SCHEMES):
        return V2Client.from_url(source, token=token, cache_dir=cache_dir, **client_kwargs)
    if source.startswith(("http://", "https://")):
        return LSPClient(source, token=token, cache_dir=cache_dir, **client_kwargs)
    if source.endswith(".onnx"):
        return LocalLSP(Path(source), cache_dir=cache_dir)
    raise ValueError(
        "--lsp must be an http(s) URL, a v2+http(s)://host:port/<model> URL, a .onnx model or 'npz', "
        f"got {source!r}"
    )


# --- the pre-training pass --------------------------------------------------------------------


def frame_car_crops(
    image: np.ndarray, segms: np.ndarray
) -> tuple[list[int], list[tuple[np.ndarray, np.ndarray]]]:
    """Every car of a frame as (RGB crop, visible mask) cut to the mask's box, at image resolution.

    Args:
        image: full-resolution RGB uint8 (H, W, 3).
        segms: label map (h, w) at any size (0 background, 1..99 cars, 100 road); resized nearest.

    Returns:
        (car ids ascending, crops in the same order). Ids whose mask vanishes at full size are skipped.
    """
    from fumet.data.masks import car_ids, resize_labels

    labels = resize_labels(segms, image.shape[1], image.shape[0])
    ids, crops = [], []
    for car_id in car_ids(segms):
        mask = labels == car_id
        if not mask.any():
            continue
        y0, y1, x0, x1 = mask_bbox(mask)
        ids.append(int(car_id))
        crops.append((np.ascontiguousarray(image[y0:y1, x0:x1]), mask[y0:y1, x0:x1]))
    return ids, crops


def collect_car_heights(
    dataset: Any,
    predictor: SizePredictor,
    indices: Iterable[int] | None = None,
    frames_per_chunk: int = 256,
    show_progress: bool = True,
) -> dict[str, np.ndarray]:
    """LSP heights of every car of the dataset's frames (the pre-training pass).

    Args:
        dataset: a ``fumet.data.MonoFrameDataset`` (records, ``load_image``, ``load_masks``).
        predictor: ``LSPClient`` or ``LocalLSP``; its cache makes a second run send nothing.
        indices: frames to visit (default all).
        frames_per_chunk: frames whose crops go to the predictor together (bounds memory).

    Returns:
        frame key -> float32 (99,) heights in metres indexed by car id - 1, NaN where no car.
    """
    from fumet.data.masks import MAX_CARS

    order = list(range(len(dataset))) if indices is None else list(indices)
    table: dict[str, np.ndarray] = {}
    bar = tqdm(total=len(order), desc="car crops -> LSP", unit="frame", disable=not show_progress)
    for start in range(0, len(order), frames_per_chunk):
        chunk = order[start : start + frames_per_chunk]
        owners: list[tuple[str, int]] = []
        crops: list[tuple[np.ndarray, np.ndarray]] = []
        for i in chunk:
            record = dataset.records[i]
            if record.key in table:
                continue
            segms, _ = dataset.load_masks(record)
            image = np.asarray(dataset.load_image(record, 0), np.uint8)
            ids, frame_crops = frame_car_crops(image, segms)
            table[record.key] = np.full(MAX_CARS, np.nan, np.float32)
            owners.extend((record.key, car_id) for car_id in ids)
            crops.extend(frame_crops)
        if crops:
            dims = predictor.predict(crops)
            for (key, car_id), d in zip(owners, dims, strict=True):
                table[key][car_id - 1] = d[0]
        bar.update(len(chunk))
    bar.close()
    return table


def official_car_heights(dataset: Any, indices: Iterable[int] | None = None) -> dict[str, np.ndarray]:
    """The official precomputed ``heights`` of each frame's mask file, as ``collect_car_heights`` returns."""
    order = list(range(len(dataset))) if indices is None else list(indices)
    return {dataset.records[i].key: dataset.official_heights_table(dataset.records[i]) for i in order}


def encode_json_instances(crops: Sequence[Crop], image_format: str = "webp") -> dict[str, Any]:
    """The JSON form of a request body (``{"instances": [{"image": base64 RGBA image, "id"}]}``)."""
    return {
        "instances": [
            {"image": base64.b64encode(encode_rgba(c, image_format)).decode("ascii"), "id": str(i)}
            for i, c in enumerate(crops)
        ]
    }
