"""Request bytes to crops: image/mask decoding with limits, then ``lsp.preprocess`` (never reimplemented).

Every check runs before the expensive step it guards. First every item's header is read (Pillow opens
lazily): format, mode, pixel count per item (``max_pixels``) and per request (``max_request_pixels``,
images and masks summed), the minimum crop side and the mask size. Only then is any pixel decoded, so
a decompression bomb costs a few hundred bytes of parsing. An image far larger than the network needs
is decoded small (JPEG DCT scaling through ``Image.draft``) and box-reduced before the crop is whitened
and letterboxed. EXIF orientation is applied; 16-bit greyscale is scaled to 8 bits. Each failure is an
``ItemError`` naming the item's index and a reason tag.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from PIL import ExifTags, Image, ImageOps, PngImagePlugin, UnidentifiedImageError

from lsp.preprocess import MIN_CROP_PX, Crop, CropError, CropSpec, as_image_and_mask, prepare_crop
from service.errors import ItemError, ProblemError

ALLOWED_FORMATS: frozenset[str] = frozenset({"PNG", "JPEG", "WEBP"})
# Modes Pillow converts to RGB/L faithfully; 16-bit greyscale is scaled to 8 bits first.
EIGHT_BIT_MODES: frozenset[str] = frozenset({"1", "L", "LA", "P", "PA", "RGB", "RGBA", "CMYK", "YCbCr"})
SIXTEEN_BIT_MODES: frozenset[str] = frozenset({"I;16", "I;16B", "I;16L", "I;16N"})
ALPHA_MODES: frozenset[str] = frozenset({"RGBA", "LA", "PA"})
MASK_THRESHOLD = 128
# An image whose longer side exceeds this many network input sides is reduced to about that size.
REDUCE_ABOVE_INPUT_SIDES = 4
# Pillow inflates a PNG's text and ICC chunks as it opens the file (a 1 kB zTXt chunk can hold 1 MB, 64
# of them per image by default): these caps keep a header check cheap. Beyond them: 422.
PNG_TEXT_CHUNK_BYTES = 64 * 1024
PNG_TEXT_MEMORY_BYTES = 256 * 1024
# EXIF orientations that swap width and height.
_TRANSPOSING_ORIENTATIONS = frozenset({5, 6, 7, 8})


def limit_png_text() -> None:
    """Lower Pillow's PNG text limits (process-wide module settings) to ``PNG_TEXT_*_BYTES``; never
    raises them. Called by ``service.app.create_app``."""
    PngImagePlugin.MAX_TEXT_CHUNK = min(PngImagePlugin.MAX_TEXT_CHUNK, PNG_TEXT_CHUNK_BYTES)
    PngImagePlugin.MAX_TEXT_MEMORY = min(PngImagePlugin.MAX_TEXT_MEMORY, PNG_TEXT_MEMORY_BYTES)


@dataclass(frozen=True)
class RawItem:
    """One crop as it came over the wire: encoded image bytes, optional encoded mask, id."""

    image: bytes
    mask: bytes | None
    id: str


@dataclass(frozen=True)
class DecodeLimits:
    """What one request may cost: pixels per item and per request, and the shortest crop side."""

    max_pixels: int
    max_request_pixels: int
    min_crop_px: int = MIN_CROP_PX


class ItemRefusedError(Exception):
    def __init__(self, status: int, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.status, self.reason, self.detail = status, reason, detail


@dataclass
class Opened:
    """An item whose headers passed every check; nothing decoded yet. ``pixels``: image + mask."""

    image: Image.Image
    mask: Image.Image | None
    size: tuple[int, int]  # after EXIF orientation
    # Which pixels are the car: a mask part, the image's alpha, or the whole crop ("box": an RGB
    # crop with no mask, as a 2D detector's box gives; the KITTI table's masks are such boxes).
    mask_source: str = "mask"

    @property
    def pixels(self) -> int:
        w, h = self.size
        return w * h * (1 if self.mask is None else 2)


def _orientation(img: Image.Image) -> int:
    """The EXIF orientation (1 when absent), read without decoding a pixel.

    Pillow's ``PngImageFile.getexif`` decodes the whole image to look for an eXIf chunk after the
    pixels; only the chunk before them (``info["exif"]``, where writers put it) is read here.
    """
    try:
        if img.format == "PNG":
            raw = img.info.get("exif")
            if not raw:
                return 1
            exif = Image.Exif()
            exif.load(raw)
        else:
            exif = img.getexif()
        return int(exif.get(ExifTags.Base.Orientation, 1))
    except (OSError, SyntaxError, ValueError, TypeError):  # a broken EXIF block: ignore it
        return 1


def oriented_size(img: Image.Image) -> tuple[int, int]:
    """The image's size as displayed: width and height swapped by a transposing EXIF orientation."""
    w, h = img.size
    return (h, w) if _orientation(img) in _TRANSPOSING_ORIENTATIONS else (w, h)


def open_image(data: bytes, max_pixels: int, what: str = "image") -> Image.Image:
    """Open encoded PNG/JPEG/WebP bytes lazily and check type, mode and pixel count from the header.

    Raises ``ItemRefusedError``: 415 unsupported_<what> (not PNG/JPEG/WebP) or unsupported_mode,
    413 too_many_pixels, 422 empty_<what> or undecodable_<what>.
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
            415,
            f"unsupported_{what}",
            f"{what} is not a PNG, JPEG or WebP image ({len(data)} bytes); send one of those",
        ) from exc
    except (OSError, SyntaxError, ValueError) as exc:
        raise ItemRefusedError(422, f"undecodable_{what}", f"{what} header cannot be read: {exc}") from exc
    w, h = img.size
    if w * h > max_pixels:
        raise ItemRefusedError(
            413,
            "too_many_pixels",
            f"{what} is {w}x{h} = {w * h} px > limit {max_pixels} px; downscale it (the model sees far less)",
        )
    if w == 0 or h == 0:
        raise ItemRefusedError(422, f"empty_{what}", f"{what} is {w}x{h} px")
    if img.mode not in EIGHT_BIT_MODES | SIXTEEN_BIT_MODES:
        raise ItemRefusedError(
            415,
            "unsupported_mode",
            f"{what} has pixel mode {img.mode!r}, which the service does not read; convert it to RGB or L",
        )
    return img


def open_item(item: RawItem, limits: DecodeLimits) -> Opened:
    """Header checks of one item: image and mask type, mode, pixels, same size, shortest side."""
    img = open_image(item.image, limits.max_pixels, "image")
    size = oriented_size(img)
    mask = None
    if item.mask is not None:
        mask = open_image(item.mask, limits.max_pixels, "mask")
        if oriented_size(mask) != size:
            raise ItemRefusedError(
                422,
                "mask_size_mismatch",
                f"mask is {oriented_size(mask)} (WxH) but image is {size}; send a mask of the image's size",
            )
    if min(size) < limits.min_crop_px:
        raise ItemRefusedError(
            422,
            "crop_too_small",
            f"image is {size[0]}x{size[1]} px; the shortest side must be >= {limits.min_crop_px} px "
            "(a car this small has no readable size: leave it out)",
        )
    source = "mask" if mask is not None else "alpha" if _has_alpha(img) else "box"
    return Opened(img, mask, size, source)


def _has_alpha(img: Image.Image) -> bool:
    return img.mode in ALPHA_MODES or (img.mode == "P" and "transparency" in img.info)


def _target_size(size: tuple[int, int], input_size: int) -> tuple[int, int]:
    """The size to decode at: ``size`` itself, or reduced by an integer factor when it is far larger
    than the network needs (the longer side stays >= REDUCE_ABOVE_INPUT_SIDES input sides)."""
    factor = max(size) // (REDUCE_ABOVE_INPUT_SIDES * input_size)
    if factor < 2:
        return size
    return math.ceil(size[0] / factor), math.ceil(size[1] / factor)


def _to_eight_bit(img: Image.Image, is_mask: bool) -> Image.Image:
    """16-bit greyscale scaled (not clipped) to 8-bit L; a 0/1 mask stays 0/1; other modes unchanged."""
    if img.mode not in SIXTEEN_BIT_MODES:
        return img
    raw = np.asarray(img).astype(np.uint32)
    if is_mask and raw.max(initial=0) <= 1:
        return Image.fromarray(raw.astype(np.uint8))
    return Image.fromarray(((raw * 255 + 32767) // 65535).astype(np.uint8))


def _decode(img: Image.Image, target: tuple[int, int], is_mask: bool, what: str) -> Image.Image:
    """Pixels of ``img`` at ``target`` (displayed orientation): JPEG drafted small (DCT scaling, never
    below the target), EXIF orientation applied, 16-bit scaled to 8, then box-reduced to ``target``."""
    try:
        orientation = _orientation(img)
        stored = (target[1], target[0]) if orientation in _TRANSPOSING_ORIENTATIONS else target
        if img.format == "JPEG" and stored != img.size:
            img.draft(img.mode, stored)
        if orientation != 1:
            img = ImageOps.exif_transpose(img)
        img.load()
        img = _to_eight_bit(img, is_mask)
        if img.size != target:
            img = img.resize(target, Image.Resampling.BOX)
        return img
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        raise ItemRefusedError(422, f"undecodable_{what}", f"{what} cannot be decoded: {exc}") from exc


def _array(img: Image.Image, mode: str, what: str) -> np.ndarray:
    try:
        return np.asarray(img.convert(mode))
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        raise ItemRefusedError(422, f"undecodable_{what}", f"{what} cannot be decoded: {exc}") from exc


def decode_opened(opened: Opened, spec: CropSpec) -> Crop:
    """Decode a checked item to a crop for ``lsp.preprocess``: RGBA (alpha = mask) or (RGB, bool mask).

    A mask image is read as grayscale; its pixels >= 128 are the car (a 0/1 mask: pixels == 1). An
    image without alpha and without a mask part is a box crop: every pixel is the car.
    """
    target = _target_size(opened.size, spec.input_size)
    img = _decode(opened.image, target, False, "image")
    if opened.mask_source == "box":
        rgb = _array(img, "RGB", "image")
        return rgb, np.ones(rgb.shape[:2], bool)
    if opened.mask is None:
        return _array(img, "RGBA", "image")
    rgb = _array(img, "RGB", "image")
    gray = _array(_decode(opened.mask, target, True, "mask"), "L", "mask")
    mask = gray >= MASK_THRESHOLD if gray.max(initial=0) > 1 else gray == 1
    return rgb, mask


def decode_item(item: RawItem, limits: DecodeLimits, spec: CropSpec) -> Crop:
    """One item through every check and decoding (``open_item`` then ``decode_opened``)."""
    return decode_opened(open_item(item, limits), spec)


def open_all(items: Sequence[RawItem], limits: DecodeLimits) -> tuple[list[Opened | None], list[ItemError]]:
    """Every item's headers checked (refused items are None, with their errors), then the request's
    pixel budget (raises ``ProblemError`` 413). Reads a few hundred bytes per item: no pixel decoded."""
    opened: list[Opened | None] = []
    errors: list[ItemError] = []
    for i, item in enumerate(items):
        try:
            opened.append(open_item(item, limits))
        except ItemRefusedError as exc:
            errors.append(ItemError(i, exc.reason, exc.detail, exc.status))
            opened.append(None)
    total = sum(o.pixels for o in opened if o is not None)
    if total > limits.max_request_pixels:
        raise ProblemError(
            413,
            "too-many-pixels",
            f"the request's images and masks hold {total} px > limit {limits.max_request_pixels} px; "
            "split it into smaller requests or downscale the crops",
        )
    return opened, errors


def prepare_opened(opened: Opened, spec: CropSpec, out: np.ndarray | None = None) -> np.ndarray:
    """One checked item decoded and prepared: float32 (3, S, S), written into ``out`` (the request
    batch's row) when given. Raises ``ItemRefusedError`` or ``lsp.preprocess.CropError``."""
    image, mask = as_image_and_mask(decode_opened(opened, spec))
    return prepare_crop(image, mask, spec, out=out)


def item_error(index: int, exc: Exception) -> ItemError:
    """The ``ItemError`` of item ``index`` for an exception of ``prepare_opened``."""
    if isinstance(exc, ItemRefusedError):
        return ItemError(index, exc.reason, exc.detail, exc.status)
    if isinstance(exc, CropError):
        return ItemError(index, exc.reason, str(exc), 422)
    raise exc


def prepare_items(items: Sequence[RawItem], spec: CropSpec, limits: DecodeLimits) -> np.ndarray:
    """Decode and prepare every item in this thread: float32 (N, 3, S, S) in request order.

    Raises ``ProblemError`` naming every bad item (the whole batch is refused when any item is bad).
    The service does the same work item by item in its decode pool (``service.admission``).
    """
    opened, errors = open_all(items, limits)
    out = np.empty((len(items), 3, spec.input_size, spec.input_size), np.float32)
    for i, item in enumerate(opened):
        if item is None:
            continue
        try:
            prepare_opened(item, spec, out=out[i])
        except (ItemRefusedError, CropError) as exc:
            errors.append(item_error(i, exc))
    if errors:
        raise ProblemError.from_items(errors, len(items))
    return out
