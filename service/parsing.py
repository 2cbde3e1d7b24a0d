"""HTTP body to ``RawItem``s: bounded reading, JSON or multipart/form-data, item-count limits.

Nothing here decodes an image; it only finds the encoded bytes of each item, refusing malformed
bodies (400), unknown content types (415), too many items or bytes (413) and empty batches (422).
"""

from __future__ import annotations

import base64
import binascii
import json
from collections.abc import AsyncGenerator

from fastapi import Request
from pydantic import ValidationError
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser

from service.decoding import RawItem
from service.errors import ItemError, ProblemError
from service.schemas import PredictRequest

# Multipart parts per request are bounded by max_bytes already; this only caps parser bookkeeping.
MAX_PARTS = 100_000


async def read_body(request: Request, max_bytes: int) -> bytes:
    """The request body, refused with 413 as soon as it exceeds ``max_bytes`` (header or stream)."""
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
                413, "too-many-bytes", f"body of {size} bytes exceeds the limit of {max_bytes} bytes"
            )
    chunks: list[bytes] = []
    total = 0
    async for chunk in request.stream():
        total += len(chunk)
        if total > max_bytes:
            raise ProblemError(413, "too-many-bytes", f"body exceeds the limit of {max_bytes} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


def _check_count(n: int, max_items: int) -> None:
    if n == 0:
        raise ProblemError(422, "no-items", "the request holds no crop")
    if n > max_items:
        raise ProblemError(413, "too-many-items", f"{n} crops exceed the limit of {max_items} per request")


def _b64(value: str, index: int, what: str) -> bytes:
    try:
        return base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise _ItemB64Error(ItemError(index, f"bad_base64_{what}", f"{what}: {exc}", 422)) from exc


class _ItemB64Error(Exception):
    def __init__(self, error: ItemError) -> None:
        super().__init__(error.detail)
        self.error = error


def parse_json(body: bytes, max_items: int) -> list[RawItem]:
    """``{"instances": [{"image": b64, "mask": b64?, "id": str?}]}`` to items (400/413/422 problems)."""
    try:
        payload = json.loads(body)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ProblemError(400, "malformed-json", f"body is not valid JSON: {exc}") from exc
    if isinstance(payload, dict) and isinstance(payload.get("instances"), list):
        _check_count(len(payload["instances"]), max_items)  # before validating thousands of items
    try:
        request = PredictRequest.model_validate(payload)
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


async def _once(body: bytes) -> AsyncGenerator[bytes, None]:
    yield body


async def parse_multipart(request: Request, body: bytes, max_items: int) -> list[RawItem]:
    """Repeated ``image`` file parts, optional ``mask`` parts (one per image, same order), optional
    ``id`` fields; other parts are ignored."""
    parser = MultiPartParser(request.headers, _once(body), max_files=MAX_PARTS, max_fields=MAX_PARTS)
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
            item_id = ids[i] if ids else str(i)
            items.append(RawItem(image, mask, item_id if isinstance(item_id, str) else str(i)))
        if bad:
            raise ProblemError.from_items(bad, len(images))
        return items
    finally:
        await form.close()


async def parse_items(request: Request, max_items: int, max_bytes: int) -> list[RawItem]:
    """Dispatch on Content-Type; 415 for anything but JSON or multipart/form-data."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "application/json" or ctype.endswith("+json"):
        return parse_json(await read_body(request, max_bytes), max_items)
    if ctype == "multipart/form-data":
        return await parse_multipart(request, await read_body(request, max_bytes), max_items)
    raise ProblemError(
        415,
        "unsupported-media-type",
        f"Content-Type {ctype or '(none)'!r} is not application/json or multipart/form-data",
    )
