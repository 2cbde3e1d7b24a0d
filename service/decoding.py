"""Request bytes to crops: image/mask decoding with limits, then ``lsp.preprocess`` (never reimplemented).

Every check runs before the expensive step it guards: the pixel count is read from the image header
(Pillow opens lazily) before any pixel is decoded, so a decompression bomb costs a few hundred bytes of
parsing. Each failure is an ``ItemError`` naming the item's index and a reason tag.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from PIL import Image, UnidentifiedImageError

from lsp.preprocess import Crop, CropError, CropSpec, as_image_and_mask, prepare_crop
from service.errors import ItemError, ProblemError

ALLOWED_FORMATS: frozenset[str] = frozenset({"PNG", "JPEG", "WEBP"})
MASK_THRESHOLD = 128


@dataclass(frozen=True)
class RawItem:
    """One crop as it came over the wire: encoded image bytes, optional encoded mask, id."""

    image: bytes
    mask: bytes | None
    id: str


class ItemRefusedError(Exception):
    def __init__(self, status: int, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.status, self.reason, self.detail = status, reason, detail


def open_image(data: bytes, max_pixels: int, what: str = "image") -> Image.Image:
    """Open encoded PNG/JPEG/WebP bytes lazily and check type and pixel count from the header.

    Raises ``ItemRefusedError``: 415 unsupported_<what> (not PNG/JPEG/WebP), 413 too_many_pixels,
    422 empty_<what> or undecodable_<what>.
    """
    if not data:
        raise ItemRefusedError(422, f"empty_{what}", f"the {what} part is empty")
    try:
        # Pillow's own bomb guard (Image.MAX_IMAGE_PIXELS, a process-wide setting we leave alone) only
        # fires far above ``max_pixels``; the explicit header check below is the limit that matters.
        img = Image.open(io.BytesIO(data), formats=sorted(ALLOWED_FORMATS))
    except Image.DecompressionBombError as exc:
        raise ItemRefusedError(413, "too_many_pixels", f"{what}: {exc}") from exc
    except UnidentifiedImageError as exc:
        raise ItemRefusedError(
            415, f"unsupported_{what}", f"{what} is not a PNG, JPEG or WebP image ({len(data)} bytes)"
        ) from exc
    except (OSError, SyntaxError, ValueError) as exc:
        raise ItemRefusedError(422, f"undecodable_{what}", f"{what} header cannot be read: {exc}") from exc
    w, h = img.size
    if w * h > max_pixels:
        raise ItemRefusedError(
            413, "too_many_pixels", f"{what} is {w}x{h} = {w * h} px > limit {max_pixels} px"
        )
    if w == 0 or h == 0:
        raise ItemRefusedError(422, f"empty_{what}", f"{what} is {w}x{h} px")
    return img


def _load(img: Image.Image, mode: str, what: str) -> np.ndarray:
    try:
        img.load()
        return np.asarray(img.convert(mode))
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        raise ItemRefusedError(422, f"undecodable_{what}", f"{what} cannot be decoded: {exc}") from exc


def decode_item(item: RawItem, max_pixels: int) -> Crop:
    """Encoded item to a crop for ``lsp.preprocess``: RGBA (alpha = mask) or (RGB, bool mask).

    A mask image is read as grayscale; its pixels >= 128 are the car (a 0/1 mask: pixels == 1).
    """
    img = open_image(item.image, max_pixels, "image")
    mask_img = open_image(item.mask, max_pixels, "mask") if item.mask is not None else None
    has_alpha = img.mode in ("RGBA", "LA", "PA") or (img.mode == "P" and "transparency" in img.info)
    if mask_img is None:
        if not has_alpha:
            raise ItemRefusedError(
                422, "no_mask", "image has no alpha channel and no mask part was given for it"
            )
        return _load(img, "RGBA", "image")
    rgb = _load(img, "RGB", "image")
    gray = _load(mask_img, "L", "mask")
    mask = gray >= MASK_THRESHOLD if gray.max(initial=0) > 1 else gray == 1
    return rgb, mask


def prepare_items(items: Sequence[RawItem], spec: CropSpec, max_pixels: int) -> np.ndarray:
    """Decode and prepare every item: float32 (N, 3, S, S) in request order.

    Raises ``ProblemError`` naming every bad item (the whole batch is refused when any item is bad).
    """
    out = np.empty((len(items), 3, spec.input_size, spec.input_size), np.float32)
    errors: list[ItemError] = []
    for i, item in enumerate(items):
        try:
            image, mask = as_image_and_mask(decode_item(item, max_pixels))
            out[i] = prepare_crop(image, mask, spec)
        except ItemRefusedError as exc:
            errors.append(ItemError(i, exc.reason, exc.detail, exc.status))
        except CropError as exc:
            errors.append(ItemError(i, exc.reason, str(exc), 422))
    if errors:
        raise ProblemError.from_items(errors, len(items))
    return out
