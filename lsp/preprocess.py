"""The one crop preparation of the project.

A car crop is an RGB image plus a boolean instance mask of the same size (or one RGBA image whose
alpha is the mask). The network sees it exactly as DVM-CAR images were made: pixels outside the mask
set to white, cropped to the mask's bounding box, letterboxed to a square with white (aspect kept),
resized to the model's input size and normalised with the backbone's mean/std. The box is resized
before it is whitened and letterboxed (``whiten_and_letterbox``), so a large crop costs one resize.

Training (on DVM-CAR images after augmentation), export parity checks, the in-process ONNX predictor,
the HTTP service and the FUMET client all call these functions, so train/serve skew cannot happen.

This module depends on numpy and Pillow only: the serving path must run without torch.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from PIL import Image

IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)
DEFAULT_INPUT_SIZE = 300
WHITE = 255
#: Shortest crop side (pixels) the LSP answers for: below it a car is a few pixels of blur and its
#: size cannot be read. The service refuses smaller crops (422); clients skip them (NaN heights).
MIN_CROP_PX = 8
#: ``whiten_and_letterbox`` shrinks a box more than 2x this factor by an integer factor first, keeping
#: at least this multiple of the output size (Pillow's ``reducing_gap``; 3 is visually exact).
REDUCING_GAP = 3.0

# A crop as callers hand it over: (RGB uint8 (H, W, 3), bool mask (H, W)) or RGBA uint8 (H, W, 4).
Crop = tuple[np.ndarray, np.ndarray] | np.ndarray


class CropError(ValueError):
    """A crop that cannot be prepared; ``reason`` is a short machine-readable tag."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class CropSpec:
    """What the network expects: square input side in pixels and per-channel mean/std in [0, 1]."""

    input_size: int = DEFAULT_INPUT_SIZE
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD

    def __post_init__(self) -> None:
        if self.input_size < 8:
            raise ValueError(f"input_size must be >= 8 px, got {self.input_size}")
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            raise ValueError(f"mean/std must be 3 values with std > 0, got {self.mean}, {self.std}")


def split_rgba(rgba: np.ndarray, alpha_threshold: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """Split an RGBA uint8 image (H, W, 4) into RGB (H, W, 3) and a bool mask (alpha >= threshold)."""
    if rgba.ndim != 3 or rgba.shape[2] != 4:
        raise CropError("not_rgba", f"expected an RGBA image of shape (H, W, 4), got {rgba.shape}")
    return np.ascontiguousarray(rgba[..., :3]), rgba[..., 3] >= alpha_threshold


def as_image_and_mask(crop: Crop) -> tuple[np.ndarray, np.ndarray]:
    """Validate a crop and return (RGB uint8 (H, W, 3), bool mask (H, W)).

    Raises ``CropError`` naming what is wrong: wrong dtype or shape, mask of another size, empty mask.
    """
    if isinstance(crop, np.ndarray):
        image, mask = split_rgba(crop)
    else:
        try:
            image, mask = crop
        except (TypeError, ValueError) as exc:
            raise CropError("bad_crop", "a crop is (image, mask) or an RGBA array") from exc
        image = np.asarray(image)
        mask = np.asarray(mask)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] != 3:
        raise CropError("bad_image_shape", f"image must be (H, W, 3) RGB, got shape {image.shape}")
    if image.dtype != np.uint8:
        raise CropError("bad_image_dtype", f"image must be uint8, got {image.dtype}")
    if mask.ndim == 3 and mask.shape[2] == 1:
        mask = mask[..., 0]
    if mask.shape != image.shape[:2]:
        raise CropError(
            "mask_size_mismatch", f"mask is {mask.shape[::-1]} (WxH) but image is {image.shape[1::-1]}"
        )
    mask = mask.astype(bool, copy=False)
    if not mask.any():
        raise CropError("empty_mask", "mask selects no pixel; the car's pixels must be non-zero")
    return image, mask


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    """Tight bounding box of a non-empty bool mask (H, W) as (y0, y1, x0, x1), end-exclusive."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        raise CropError("empty_mask", "mask selects no pixel; the car's pixels must be non-zero")
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def _whitened_padded(box: np.ndarray, box_mask: np.ndarray, pads: tuple[int, int, int, int]) -> Image.Image:
    """``box`` (H, W, 3) white outside ``box_mask`` (H, W), with (top, bottom, left, right) white rows and
    columns around it, as one Pillow paste through a 1-bit mask (a numpy ``where`` over the box costs
    about ten times as much on a photo-sized crop)."""
    top, bottom, left, right = pads
    h, w = box_mask.shape
    out = Image.new("RGB", (w + left + right, h + top + bottom), (WHITE, WHITE, WHITE))
    out.paste(Image.fromarray(np.ascontiguousarray(box)), (left, top), Image.fromarray(box_mask))
    return out


def whiten_and_letterbox(image: np.ndarray, mask: np.ndarray, size: int) -> np.ndarray:
    """The DVM-CAR look: white outside the mask, cropped to its box, padded square, resized.

    The result is that of whitening the box outside the mask, centring it on a white square of its
    longer side and resizing the square (bilinear) to ``size``, but only the whitened box (plus a ring
    of a few white pixels, so its edge pixels blend with white exactly as on the square) is resized and
    pasted on a white square of the output size. The box is whitened at full resolution, before the
    resize: resizing the raw box and whitening afterwards with a resized mask would blend the
    background (road, other cars) into the car's outline and draw grey lines along the box's edges,
    a halo the DVM-CAR photos (shot on white) never show. Differences from resizing the whitened
    square are rounding and, for downscales by more than ``2 * REDUCING_GAP``, an integer pre-shrink
    (a few grey levels); the test keeps that reference and bounds them.

    Args:
        image: RGB uint8 (H, W, 3).
        mask: bool (H, W), non-empty, same size as ``image``.
        size: output side in pixels.

    Returns:
        RGB uint8 (size, size, 3), the masked car centred on white with its aspect ratio kept.
    """
    image, mask = as_image_and_mask((image, mask))
    y0, y1, x0, x1 = mask_bbox(mask)
    box = image[y0:y1, x0:x1]
    box_mask = mask[y0:y1, x0:x1]
    h, w = box_mask.shape
    side = max(h, w)
    top, left = (side - h) // 2, (side - w) // 2  # the box's place on the full-resolution square
    if side == size:
        square = np.full((size, size, 3), WHITE, dtype=np.uint8)
        square[top : top + h, left : left + w] = np.where(box_mask[..., None], box, WHITE)
        return square
    r = side / size  # square pixels per output pixel
    support = max(r, 1.0)  # Pillow's bilinear filter reaches this many square pixels from a centre
    # Output pixels whose filter reaches the box.
    u0 = max(0, int(np.floor((left - support) / r)) - 1)
    u1 = min(size, int(np.ceil((left + w + support) / r)) + 1)
    v0 = max(0, int(np.floor((top - support) / r)) - 1)
    v1 = min(size, int(np.ceil((top + h + support) / r)) + 1)
    # A ring of white around the box, as wide as those pixels' filters reach, but never past the
    # square's edges (where the square's resize renormalises its filter, as the box's resize must too).
    ring = int(np.ceil(3 * support + 2 * r)) + 2
    pads = (min(ring, top), min(ring, side - top - h), min(ring, left), min(ring, side - left - w))
    # The padded box's place on the square, and the source window of output pixels [v0, v1) x [u0, u1).
    oy, ox = top - pads[0], left - pads[2]
    window = (u0 * r - ox, v0 * r - oy, u1 * r - ox, v1 * r - oy)
    out_wh = (u1 - u0, v1 - v0)
    # Large downscales first shrink by an integer factor (box filter) while keeping 3x the output
    # resolution (Pillow's ``reducing_gap``): about twice as fast, within a grey level or two.
    gap = REDUCING_GAP if r >= 2 * REDUCING_GAP else None
    rgb = _whitened_padded(box, box_mask, pads).resize(
        out_wh, Image.Resampling.BILINEAR, box=window, reducing_gap=gap
    )
    square = np.full((size, size, 3), WHITE, dtype=np.uint8)
    square[v0:v1, u0:u1] = np.asarray(rgb)
    return square


def _normalise_reference(image: np.ndarray, spec: CropSpec) -> np.ndarray:
    """``normalise`` as plain float arithmetic over the image (what the lookup tables hold, per value)."""
    x = image.astype(np.float32) * np.float32(1.0 / 255.0)
    x = (x - np.asarray(spec.mean, np.float32)) / np.asarray(spec.std, np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


@functools.lru_cache(maxsize=8)
def _normalise_tables(spec: CropSpec) -> np.ndarray:
    """float32 (3, 256): every channel's normalised value of each uint8 level, computed with the very
    float32 operations of ``_normalise_reference``, so a table lookup returns the same bits."""
    levels = np.arange(256, dtype=np.uint8)[:, None].repeat(3, axis=1)[None]  # (1, 256, 3)
    return _normalise_reference(levels, spec)[:, 0, :]


def normalise(image: np.ndarray, spec: CropSpec, out: np.ndarray | None = None) -> np.ndarray:
    """RGB uint8 (S, S, 3) to float32 (3, S, S), scaled to [0, 1] then standardised by ``spec``.

    One table lookup per channel (about a tenth of the float arithmetic's time on a 300-px crop, and
    bit-identical to it). ``out``: a float32 (3, S, S) array to write into (a batch's row), else a new one.
    """
    tables = _normalise_tables(spec)
    if out is None:
        out = np.empty((3, *image.shape[:2]), np.float32)
    planes = np.ascontiguousarray(image.transpose(2, 0, 1))  # a strided index makes ``take`` 4x slower
    for c in range(3):
        np.take(tables[c], planes[c], out=out[c])
    return out


def prepare_crop(
    image: np.ndarray, mask: np.ndarray, spec: CropSpec | None = None, out: np.ndarray | None = None
) -> np.ndarray:
    """Network input for one crop: float32 (3, S, S) with S = ``spec.input_size``, written into
    ``out`` (a batch's row) when given."""
    spec = spec or CropSpec()
    return normalise(whiten_and_letterbox(image, mask, spec.input_size), spec, out=out)


def prepare_batch(crops: Sequence[Crop], spec: CropSpec | None = None) -> np.ndarray:
    """Network input for a batch: float32 (N, 3, S, S), in the order given.

    Raises ``CropError`` with ``index`` set on the first crop that cannot be prepared.
    """
    spec = spec or CropSpec()
    out = np.empty((len(crops), 3, spec.input_size, spec.input_size), dtype=np.float32)
    for i, crop in enumerate(crops):
        try:
            image, mask = as_image_and_mask(crop)
            prepare_crop(image, mask, spec, out=out[i])
        except CropError as exc:
            exc.index = i  # type: ignore[attr-defined]
            raise
    return out
