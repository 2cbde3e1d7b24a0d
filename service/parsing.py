"""HTTP body to ``RawItem``s: bounded reading, JSON or multipart/form-data, item-count limits.

Nothing here decodes an image; it only finds the encoded bytes of each item, refusing malformed
bodies (400: bad JSON, too deep, numbers too long, broken or unterminated multipart, too many parts),
unknown content types (415), too many items or bytes (413), a body that stalls (408) and empty batches
or overlong ids (422). Parsing cannot hold the event loop: a large JSON body is parsed in a thread and
multipart is fed to the parser in slices with the part counts capped far below what would hurt.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import json
from collections.abc import AsyncGenerator

from fastapi import Request
from pydantic import ValidationError
from python_multipart.multipart import parse_options_header
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import ClientDisconnect

from service.admission import ByteBudget, ClientDisconnectedError
from service.decoding import RawItem
from service.errors import ItemError, ProblemError
from service.schemas import MAX_ID_CHARS, PredictRequest

# Non-file multipart fields (ids and ignored extras) beyond one per item; larger fields are refused.
EXTRA_FIELDS = 8
MAX_FIELD_BYTES = 4 * MAX_ID_CHARS
# Multipart bodies are fed to the parser in slices of this size, yielding to the event loop between.
PARSE_SLICE_BYTES = 256 * 1024
# JSON bodies larger than this are parsed in a worker thread, off the event loop.
JSON_IN_THREAD_BYTES = 64 * 1024


def _hold(request: Request, n: int) -> None:
    """Count ``n`` more body bytes against the app's ``ByteBudget`` (``request.state.body_bytes``
    records them; the route gives them back when the request ends), or refuse with 503."""
    budget: ByteBudget = request.app.state.body_budget
    if not budget.take(n):
        raise ProblemError(
            503,
            "queue-full",
            f"request bodies in memory would exceed {budget.capacity} bytes; try again later",
            headers={"Retry-After": str(request.app.state.settings.retry_after_s), "Connection": "close"},
        )
    request.state.body_bytes = getattr(request.state, "body_bytes", 0) + n


async def read_body(request: Request, max_bytes: int, timeout_s: float = 30.0) -> bytes:
    """The request body, refused with 413 as soon as it exceeds ``max_bytes`` (header or stream), with
    408 after ``timeout_s`` without a byte, with 503 when all bodies held would exceed the app's
    ``max_inflight_bytes``; cancelled (503) when the service starts draining meanwhile."""
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            size = int(declared)
        except ValueError:
            raise ProblemError(
                400, "bad-content-length", f"Content-Length {declared!r} is not a number"
            ) from None
        if size > max_bytes:
            raise ProblemError(
                413,
                "too-many-bytes",
                f"body of {size} bytes exceeds the limit of {max_bytes} bytes; split the request",
            )
    chunks: list[bytes] = []
    total = 0
    stream = request.stream().__aiter__()
    readers: set[asyncio.Task[object]] = request.app.state.body_readers
    task = asyncio.current_task()
    if task is not None:
        readers.add(task)  # a draining service cancels it: answered 503 by CutoffMiddleware
    try:
        while True:
            try:
                chunk = await asyncio.wait_for(stream.__anext__(), timeout_s)
            except StopAsyncIteration:
                break
            total += len(chunk)
            if total > max_bytes:
                detail = f"body exceeds the limit of {max_bytes} bytes; split the request"
                raise ProblemError(413, "too-many-bytes", detail)
            _hold(request, len(chunk))
            chunks.append(chunk)
    except ClientDisconnect:
        raise ClientDisconnectedError(f"the client disconnected after {total} body bytes") from None
    except asyncio.TimeoutError:
        raise ProblemError(
            408,
            "body-timeout",
            f"no body byte for {timeout_s:g} s ({total} bytes read)",
            headers={"Connection": "close"},
        ) from None
    finally:
        readers.discard(task)  # type: ignore[arg-type]
    return b"".join(chunks)


def _check_count(n: int, max_items: int) -> None:
    if n == 0:
        raise ProblemError(422, "no-items", "the request holds no crop; send image parts or JSON instances")
    if n > max_items:
        detail = f"{n} crops exceed the limit of {max_items} per request; split the request"
        raise ProblemError(413, "too-many-items", detail)


def _b64(value: str, index: int, what: str) -> bytes:
    try:
        return base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise _ItemB64Error(ItemError(index, f"bad_base64_{what}", f"{what}: {exc}", 422)) from exc


class _ItemB64Error(Exception):
    def __init__(self, error: ItemError) -> None:
        super().__init__(error.detail)
        self.error = error


def _load_json(body: bytes) -> object:
    """``json.loads`` with every failure a 400: bad syntax or encoding, nesting too deep (RecursionError),
    an integer beyond Python's int-str digit limit (ValueError)."""
    try:
        return json.loads(body)
    except RecursionError:
        raise ProblemError(400, "malformed-json", "body is not valid JSON: nested too deeply") from None
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, int digit limit
        raise ProblemError(400, "malformed-json", f"body is not valid JSON: {exc}") from None


def parse_json(body: bytes, max_items: int) -> list[RawItem]:
    """``{"instances": [{"image": b64, "mask": b64?, "id": str?}]}`` to items (400/413/422 problems)."""
    payload = _load_json(body)
    if isinstance(payload, dict) and isinstance(payload.get("instances"), list):
        _check_count(len(payload["instances"]), max_items)  # before validating thousands of items
    try:
        request = PredictRequest.model_validate(payload)
    except RecursionError:
        raise ProblemError(400, "malformed-json", "the JSON body is nested too deeply") from None
    except ValidationError as exc:
        errors = [
            {"loc": [str(p) for p in e["loc"]], "reason": e["type"], "detail": e["msg"]} for e in exc.errors()
        ]
        raise ProblemError(
            422, "invalid-request", "the JSON body does not match the PredictRequest schema", errors=errors
        ) from exc
    _check_count(len(request.instances), max_items)
    items: list[RawItem] = []
    bad: list[ItemError] = []
    for i, inst in enumerate(request.instances):
        try:
            image = _b64(inst.image, i, "image")
            mask = _b64(inst.mask, i, "mask") if inst.mask is not None else None
        except _ItemB64Error as exc:
            bad.append(exc.error)
            continue
        items.append(RawItem(image, mask, inst.id if inst.id is not None else str(i)))
    if bad:
        raise ProblemError.from_items(bad, len(request.instances))
    return items


async def _slices(body: bytes) -> AsyncGenerator[bytes, None]:
    for start in range(0, len(body), PARSE_SLICE_BYTES):
        yield body[start : start + PARSE_SLICE_BYTES]
        await asyncio.sleep(0)  # let other requests (and /healthz) run between slices


def _check_terminated(request: Request, body: bytes) -> None:
    """A multipart body must end with its closing boundary (``--BOUNDARY--``); a truncated one is a 400."""
    _, params = parse_options_header(request.headers.get("content-type", ""))
    boundary = params.get(b"boundary")
    if not boundary:
        raise ProblemError(400, "malformed-multipart", "multipart Content-Type has no boundary parameter")
    if b"--" + boundary + b"--" not in body:
        raise ProblemError(
            400, "malformed-multipart", "multipart body is truncated: no closing boundary (--BOUNDARY--)"
        )


def _item_id(value: object, index: int) -> str:
    if not isinstance(value, str):
        raise ProblemError(422, "invalid-request", f"id {index} must be a plain form field, not a file")
    if len(value) > MAX_ID_CHARS:
        raise ProblemError(
            422, "invalid-request", f"id {index} has {len(value)} characters; at most {MAX_ID_CHARS}"
        )
    return value


async def parse_multipart(request: Request, body: bytes, max_items: int) -> list[RawItem]:
    """Repeated ``image`` file parts, optional ``mask`` parts (one per image, same order), optional
    ``id`` fields (at most 256 characters, as in JSON); other parts are ignored. At most
    ``2 * max_items + 1`` file parts and ``max_items + 8`` fields (of <= 1 KiB) are parsed."""
    _check_terminated(request, body)
    parser = MultiPartParser(
        request.headers,
        _slices(body),
        max_files=2 * max_items + 1,
        max_fields=max_items + EXTRA_FIELDS,
        max_part_size=MAX_FIELD_BYTES,
    )
    try:
        form = await parser.parse()
    except MultiPartException as exc:
        raise ProblemError(
            400, "malformed-multipart", f"multipart body cannot be parsed: {exc.message}"
        ) from exc
    try:
        images, masks, ids = form.getlist("image"), form.getlist("mask"), form.getlist("id")
        _check_count(len(images), max_items)
        for what, parts in (("mask", masks), ("id", ids)):
            if parts and len(parts) != len(images):
                raise ProblemError(
                    422, f"{what}-count-mismatch", f"{len(parts)} {what} parts for {len(images)} image parts"
                )
        item_ids = (
            [_item_id(v, i) for i, v in enumerate(ids)] if ids else [str(i) for i in range(len(images))]
        )
        bad: list[ItemError] = []
        items: list[RawItem] = []
        for i, part in enumerate(images):
            mask_part = masks[i] if masks else None
            if not isinstance(part, UploadFile) or (
                mask_part is not None and not isinstance(mask_part, UploadFile)
            ):
                bad.append(
                    ItemError(i, "not_a_file", "image and mask parts must be file parts (with a filename)")
                )
                continue
            image = await part.read()
            mask = await mask_part.read() if isinstance(mask_part, UploadFile) else None
            items.append(RawItem(image, mask, item_ids[i]))
        if bad:
            raise ProblemError.from_items(bad, len(images))
        return items
    finally:
        await form.close()


async def parse_items(
    request: Request, max_items: int, max_bytes: int, body_timeout_s: float = 30.0
) -> list[RawItem]:
    """Dispatch on Content-Type; 415 for anything but JSON or multipart/form-data."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "application/json" or ctype.endswith("+json"):
        body = await read_body(request, max_bytes, body_timeout_s)
        if len(body) > JSON_IN_THREAD_BYTES:
            return await asyncio.to_thread(parse_json, body, max_items)
        return parse_json(body, max_items)
    if ctype == "multipart/form-data":
        return await parse_multipart(request, await read_body(request, max_bytes, body_timeout_s), max_items)
    raise ProblemError(
        415,
        "unsupported-media-type",
        f"Content-Type {ctype or '(none)'!r} is not application/json or multipart/form-data; send "
        "multipart 'image' parts or JSON {'instances': [{'image': <base64>}]}",
    )
