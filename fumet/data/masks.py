"""The official FUMET frame-mask files: one ``.npz`` per frame at training size.

Layout (as released with the official code, so those files load unchanged)::

    <sequence dir>/heights_segms_with_road_<W>x<H>_0{2,3}/<frame:010d>.npz

Keys:

- ``segms``: uint8 (H, W) label map: 0 background, 1..99 car instances, 100 road.
- ``heights`` (optional): float (N,), the official offline LSP car heights in metres, one per car id
  present in ``segms`` in ascending id order.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

ROAD_LABEL = 100
MAX_CARS = 99
BACKGROUND_LABEL = 0


def mask_dir_name(width_px: int, height_px: int, camera: str | None = "02") -> str:
    """Folder name of the official masks at a training size, e.g. ``heights_segms_with_road_640x192_02``."""
    base = f"heights_segms_with_road_{width_px}x{height_px}"
    return f"{base}_{camera}" if camera else base


def car_ids(segms: np.ndarray) -> np.ndarray:
    """Car instance ids (1..99) present in a label map (H, W), ascending, int64 (N,)."""
    ids = np.unique(segms)
    return ids[(ids >= 1) & (ids <= MAX_CARS)].astype(np.int64)


def load_mask_file(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read one mask file: (segms uint8 (H, W), heights float32 (N,) or None).

    Raises ``ValueError`` naming the file when ``segms`` is missing or not 2-D, or when ``heights``
    does not have one value per car id present.
    """
    with np.load(path) as npz:
        if "segms" not in npz.files:
            raise ValueError(f"{path}: no 'segms' key (keys: {npz.files})")
        segms = np.asarray(npz["segms"])
        heights = np.asarray(npz["heights"], dtype=np.float32).reshape(-1) if "heights" in npz.files else None
    if segms.ndim == 3 and segms.shape[0] == 1:
        segms = segms[0]
    if segms.ndim != 2:
        raise ValueError(f"{path}: 'segms' must be a 2-D label map, got shape {segms.shape}")
    segms = segms.astype(np.uint8, copy=False)
    if heights is not None:
        n_cars = len(car_ids(segms))
        if heights.size != n_cars:
            raise ValueError(
                f"{path}: 'heights' has {heights.size} values but 'segms' holds {n_cars} car ids"
            )
    return segms, heights


def heights_by_id(segms: np.ndarray, heights_m: np.ndarray) -> np.ndarray:
    """Spread per-car heights (N,), ordered by ascending car id, into a table (99,) indexed by id - 1.

    Entries of ids absent from ``segms`` are NaN.
    """
    table = np.full(MAX_CARS, np.nan, dtype=np.float32)
    ids = car_ids(segms)
    if len(ids) != len(heights_m):
        raise ValueError(f"{len(heights_m)} heights for {len(ids)} car ids")
    table[ids - 1] = heights_m
    return table


def resize_labels(segms: np.ndarray, width_px: int, height_px: int) -> np.ndarray:
    """Nearest-neighbour resize of a uint8 label map (H, W) to (height_px, width_px)."""
    if segms.shape == (height_px, width_px):
        return segms
    return np.asarray(Image.fromarray(segms).resize((width_px, height_px), Image.Resampling.NEAREST))


def save_mask_file(path: Path, segms: np.ndarray, heights_m: np.ndarray | None = None) -> None:
    """Write one mask file in the official layout (used by fixtures and the synthetic world)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {"segms": segms.astype(np.uint8)}
    if heights_m is not None:
        arrays["heights"] = np.asarray(heights_m, dtype=np.float32)
    np.savez_compressed(path, **arrays)
