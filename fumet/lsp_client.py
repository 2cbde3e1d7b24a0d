"""Car dimensions for the FUMET trainer: the LSP service over HTTP, or the ONNX model in process.

Both predictors have one interface::

    predictor.predict(crops) -> np.ndarray (N, 3)   # metres: height, width, length (NaN if not served)
    predictor.model_version  -> str                  # changes whenever the model does

``LSPClient`` sends batches of crops asynchronously (``httpx.AsyncClient``) with bounded concurrency,
retries with exponential backoff on 5xx answers and connection errors (honouring ``Retry-After``),
never on 4xx (``LSPRequestError`` carries the RFC 9457 problem detail), and caches answers on disk
keyed by (sha256 of the crop's pixels and mask, model version), so a second run asks for nothing.
``LocalLSP`` wraps ``lsp.runtime.SizePrior`` and shares the cache.

``collect_car_heights`` is the pre-training pass: every car of the training frames, cut from the
full-resolution image with its visible mask (the frame's ``segms`` resized nearest to image size),
goes through a predictor once; the result is a per-frame table of car heights.
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import io
import logging
import math
import sqlite3
import threading
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import httpx
import numpy as np
from PIL import Image
from tqdm.auto import tqdm

from lsp.preprocess import Crop, as_image_and_mask, mask_bbox

log = logging.getLogger(__name__)

DIM_NAMES = ("height_m", "width_m", "length_m")
CACHE_FILE = "lsp_cache.sqlite"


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
            detail = problem.get("detail") or problem.get("title") or ""
            items = problem.get("errors") or problem.get("items") or []
            text = f"{detail} {items}" if items else str(detail)
        else:
            text = problem
        super().__init__(f"LSP service refused the request with HTTP {status_code}: {text}")


class LSPUnavailableError(RuntimeError):
    """The service kept failing (5xx or connection errors) after every retry."""


def crop_key(crop: Crop) -> str:
    """sha256 (hex) of a crop's RGB pixels, mask and shape: the cache key, independent of encoding."""
    image, mask = as_image_and_mask(crop)
    digest = hashlib.sha256()
    digest.update(np.asarray(image.shape, np.int64).tobytes())
    digest.update(np.ascontiguousarray(image).tobytes())
    digest.update(np.packbits(mask).tobytes())
    return digest.hexdigest()


def encode_png_rgba(crop: Crop) -> bytes:
    """PNG bytes of a crop as RGBA, alpha 255 inside the mask and 0 outside."""
    image, mask = as_image_and_mask(crop)
    rgba = np.dstack([image, np.where(mask, 255, 0).astype(np.uint8)])
    buf = io.BytesIO()
    Image.fromarray(rgba, "RGBA").save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


class PredictionCache:
    """On-disk cache of dimensions, keyed by (model version, crop key): one sqlite file.

    Safe for repeated runs and for several processes (sqlite locking; writes are idempotent).
    ``None`` as directory keeps the cache in memory only.
    """

    def __init__(self, cache_dir: Path | None) -> None:
        self.path = None if cache_dir is None else Path(cache_dir) / CACHE_FILE
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._conn = sqlite3.connect(
            ":memory:" if self.path is None else str(self.path), timeout=60, check_same_thread=False
        )
        self._conn.execute(
            "CREATE TABLE IF NOT EXISTS dims (version TEXT NOT NULL, key TEXT NOT NULL, "
            "height_m REAL, width_m REAL, length_m REAL, PRIMARY KEY (version, key))"
        )
        self._conn.commit()

    def get_many(self, version: str, keys: Sequence[str]) -> dict[str, np.ndarray]:
        """Cached dims (3,) for those of ``keys`` that are present."""
        found: dict[str, np.ndarray] = {}
        unique = list(dict.fromkeys(keys))
        with self._lock:
            for start in range(0, len(unique), 500):
                chunk = unique[start : start + 500]
                marks = ",".join("?" * len(chunk))
                rows = self._conn.execute(
                    "SELECT key, height_m, width_m, length_m FROM dims "
                    f"WHERE version = ? AND key IN ({marks})",
                    [version, *chunk],
                ).fetchall()
                for key, *dims in rows:
                    found[key] = np.array([np.nan if d is None else d for d in dims], np.float64)
        return found

    def put_many(self, version: str, items: Mapping[str, np.ndarray]) -> None:
        """Store dims (3,) per key (NaN stored as NULL)."""
        rows = [
            (version, key, *[None if not math.isfinite(float(v)) else float(v) for v in dims])
            for key, dims in items.items()
        ]
        with self._lock:
            self._conn.executemany("INSERT OR REPLACE INTO dims VALUES (?, ?, ?, ?, ?)", rows)
            self._conn.commit()

    def close(self) -> None:
        with self._lock:
            self._conn.close()


@dataclass
class ClientStats:
    """Counters of one predictor: HTTP requests sent (retries included; ``predict_requests`` only
    those to the predict route, the rest fetch ``/v1/model``), retries, cache hits/misses."""

    requests_sent: int = 0
    predict_requests: int = 0
    retries: int = 0
    cache_hits: int = 0
    cache_misses: int = 0
    crops_predicted: int = 0
    status_counts: dict[int, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            "requests_sent": self.requests_sent,
            "predict_requests": self.predict_requests,
            "retries": self.retries,
            "cache_hits": self.cache_hits,
            "cache_misses": self.cache_misses,
            "crops_predicted": self.crops_predicted,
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

    def predict(self, crops: Sequence[Crop]) -> np.ndarray:
        """Dimensions (N, 3) in metres of ``crops`` in order; cached crops are not asked again."""
        if len(crops) == 0:
            return np.zeros((0, 3), np.float64)
        version = self.model_version
        keys = [crop_key(c) for c in crops]
        cached = self.cache.get_many(version, keys)
        out = np.full((len(crops), 3), np.nan, np.float64)
        todo: dict[str, int] = {}
        for i, key in enumerate(keys):
            if key in cached:
                out[i] = cached[key]
                self.stats.cache_hits += 1
            elif key not in todo:
                todo[key] = i
        self.stats.cache_misses += len(todo)
        if todo:
            fresh = self._predict_uncached([crops[i] for i in todo.values()])
            self.stats.crops_predicted += len(todo)
            new = dict(zip(todo.keys(), fresh, strict=True))
            self.cache.put_many(version, new)
            for i, key in enumerate(keys):
                if key in new:
                    out[i] = new[key]
        return out


def _dims_from_prediction(pred: Mapping[str, Any]) -> np.ndarray:
    return np.array([float(pred[name]) if pred.get(name) is not None else np.nan for name in DIM_NAMES])


class LSPClient(_CachedPredictor):
    """HTTP client of the LSP service (``POST /v1/predict_dims``, ``GET /v1/model``).

    Args:
        base_url: service root, e.g. ``http://127.0.0.1:8000``.
        token: bearer token, if the service requires one.
        batch_size: crops per request.
        max_concurrency: requests in flight at once.
        retries: extra attempts after a 5xx answer or a connection error.
        backoff_s: first retry delay; doubled each attempt (a ``Retry-After`` header, capped at 30 s,
            wins when longer).
        timeout_s: per-request timeout.
        cache_dir: folder of the on-disk cache (``None``: in memory for this object only).
        show_progress: tqdm bar over requests.
        transport: an ``httpx.AsyncBaseTransport`` (tests), else real networking.
        request_format: ``multipart`` (repeated PNG RGBA ``image`` parts) or ``json`` (base64 PNG RGBA).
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
    ) -> None:
        if request_format not in ("multipart", "json"):
            raise ValueError(f"request_format must be multipart or json, got {request_format!r}")
        if batch_size < 1 or max_concurrency < 1 or retries < 0:
            raise ValueError("batch_size and max_concurrency must be >= 1 and retries >= 0")
        self.base_url = base_url.rstrip("/")
        self.token = token
        self.batch_size = batch_size
        self.max_concurrency = max_concurrency
        self.retries = retries
        self.backoff_s = backoff_s
        self.timeout_s = timeout_s
        self.show_progress = show_progress
        self.cache = PredictionCache(cache_dir)
        self.stats = ClientStats()
        self._transport = transport
        self.request_format = request_format
        self._model_info: dict[str, Any] | None = None

    def _headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def _client(self) -> httpx.AsyncClient:
        return httpx.AsyncClient(
            base_url=self.base_url, headers=self._headers(), timeout=self.timeout_s, transport=self._transport
        )

    @property
    def model_info(self) -> dict[str, Any]:
        """``GET /v1/model`` (fetched once, with the same retry policy)."""
        if self._model_info is None:

            async def fetch() -> dict[str, Any]:
                async with self._client() as client:
                    return (await self._send(client, "GET", "/v1/model")).json()

            self._model_info = _run(fetch())
        return self._model_info

    @property
    def model_version(self) -> str:
        info = self.model_info
        version = info.get("version") or (info.get("model") or {}).get("version")
        if not version:
            raise LSPRequestError(200, f"GET /v1/model answered without a version: {info}")
        return str(version)

    async def _send(self, client: httpx.AsyncClient, method: str, url: str, **kwargs: Any) -> httpx.Response:
        """One request with retries on 5xx and connection errors; raises on 4xx at once."""
        last_error = ""
        for attempt in range(self.retries + 1):
            if attempt:
                self.stats.retries += 1
            self.stats.requests_sent += 1
            if url.endswith("predict_dims"):
                self.stats.predict_requests += 1
            delay = self.backoff_s * (2**attempt)
            try:
                response = await client.request(method, url, **kwargs)
            except (httpx.TransportError, httpx.TimeoutException) as exc:
                last_error = f"{type(exc).__name__}: {exc}"
            else:
                code = response.status_code
                self.stats.status_counts[code] = self.stats.status_counts.get(code, 0) + 1
                if code < 400:
                    return response
                if code < 500:
                    try:
                        problem: dict[str, Any] | str = response.json()
                    except ValueError:
                        problem = response.text
                    raise LSPRequestError(code, problem)
                last_error = f"HTTP {code}: {response.text[:200]}"
                retry_after = response.headers.get("Retry-After")
                if retry_after and retry_after.isdigit():
                    delay = max(delay, min(float(retry_after), 30.0))
            if attempt < self.retries:
                log.warning(
                    "LSP %s %s failed (%s); retry %d in %.2fs", method, url, last_error, attempt + 1, delay
                )
                await asyncio.sleep(delay)
        raise LSPUnavailableError(
            f"LSP {method} {self.base_url}{url} failed after {self.retries + 1} tries: {last_error}"
        )

    async def _predict_batch(self, client: httpx.AsyncClient, crops: Sequence[Crop]) -> np.ndarray:
        if self.request_format == "json":
            response = await self._send(client, "POST", "/v1/predict_dims", json=encode_json_instances(crops))
        else:
            files = [("image", (f"{i}.png", encode_png_rgba(c), "image/png")) for i, c in enumerate(crops)]
            response = await self._send(client, "POST", "/v1/predict_dims", files=files)
        body = response.json()
        preds = body.get("predictions", [])
        if len(preds) != len(crops):
            raise LSPRequestError(response.status_code, f"{len(preds)} predictions for {len(crops)} crops")
        return np.stack([_dims_from_prediction(p) for p in preds])

    async def apredict_uncached(self, crops: Sequence[Crop]) -> np.ndarray:
        """Ask the service for every crop (no cache): ceil(N / batch_size) requests, bounded concurrency."""
        batches = [crops[i : i + self.batch_size] for i in range(0, len(crops), self.batch_size)]
        semaphore = asyncio.Semaphore(self.max_concurrency)
        bar = tqdm(total=len(batches), desc="LSP requests", unit="req", disable=not self.show_progress)

        async with self._client() as client:

            async def one(batch: Sequence[Crop]) -> np.ndarray:
                async with semaphore:
                    result = await self._predict_batch(client, batch)
                bar.update(1)
                return result

            try:
                results = await asyncio.gather(*(one(b) for b in batches))
            finally:
                bar.close()
        return np.concatenate(results, axis=0)

    def _predict_uncached(self, crops: Sequence[Crop]) -> np.ndarray:
        return _run(self.apredict_uncached(crops))


def _run(coro: Any) -> Any:
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(coro)
    raise RuntimeError("LSPClient.predict is synchronous; inside an event loop await apredict_uncached()")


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
        self.stats = ClientStats()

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


def make_predictor(
    source: str,
    cache_dir: Path | None = None,
    token: str | None = None,
    **client_kwargs: Any,
) -> SizePredictor | None:
    """The predictor a ``--lsp`` value names: ``http(s)://`` URL, an ``.onnx`` file, or ``npz`` (None)."""
    if source == "npz":
        return None
    if source.startswith(("http://", "https://")):
        return LSPClient(source, token=token, cache_dir=cache_dir, **client_kwargs)
    if source.endswith(".onnx"):
        return LocalLSP(Path(source), cache_dir=cache_dir)
    raise ValueError(f"--lsp must be an http(s) URL, a .onnx model or 'npz', got {source!r}")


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


def encode_json_instances(crops: Sequence[Crop]) -> dict[str, Any]:
    """The JSON form of a request body (``{"instances": [{"image": base64 PNG RGBA, "id"}]}``)."""
    return {
        "instances": [
            {"image": base64.b64encode(encode_png_rgba(c)).decode("ascii"), "id": str(i)}
            for i, c in enumerate(crops)
        ]
    }
