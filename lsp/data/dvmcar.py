"""DVM-CAR reader: images of the release joined to manufacturer dimensions (metres), a grouped split,
and torch datasets for training the size prior.

On disk (the unzipped release, or its Kaggle mirror)::

    ROOT/
      resized_DVM/ or resized_DVM_clean/   <Maker>/<Genmodel>/<Year>/<Color>/<Image_name>  (300x300 JPEG)
      Ad_table (extra).csv, Image_table.csv, ...   (at ROOT or in ROOT/tables/)

``Image_name`` is ``Maker$$Genmodel$$Year$$Color$$Genmodel_ID$$AdvIndex$$image_K.jpg`` and the advert id
``Adv_ID`` is ``Genmodel_ID$$AdvIndex``. ``Ad_table (extra).csv`` carries ``Height``, ``Width`` and
``Length`` in millimetres per advert; some headers start with a space. ``Image_table.csv`` carries the
``Predicted_viewpoint`` of each image.

Entry points:

- ``load_dvmcar(root) -> DvmLoadResult`` with ``.records`` and ``.summary`` (kept / repaired / dropped
  with reasons); the summary is also logged.
- ``load_records(root) -> list[DvmRecord]``: the records only (summary logged).
- ``split_records(records)``: deterministic 80/20 split grouped by ``Adv_ID`` (hash based, stable when
  the dataset grows).
- ``DvmCarDataset``: yields raw ``(image uint8 (H, W, 3), visible mask bool (H, W), target float32 (D,) m)``.
- ``TrainingView``: wraps a ``DvmCarDataset``, applies augmentations, then ``lsp.preprocess.prepare_crop``
  and returns tensors ``(float32 (3, S, S), float32 (D,) metres)``.
"""

from __future__ import annotations

import csv
import hashlib
import logging
import math
import os
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from PIL import Image
from torch.utils.data import Dataset

from lsp.augment import reseed
from lsp.preprocess import CropSpec, prepare_crop

log = logging.getLogger(__name__)

DIMS: tuple[str, str, str] = ("height", "width", "length")
IMAGE_DIR_NAMES: tuple[str, ...] = ("resized_DVM", "resized_DVM_clean")
TABLE_DIR_NAMES: tuple[str, ...] = (".", "tables")
AD_EXTRA_TABLE_NAMES: tuple[str, ...] = ("Ad_table (extra).csv", "Ad_table_extra.csv", "Ad_table(extra).csv")
IMAGE_TABLE_NAME = "Image_table.csv"
IMAGE_SUFFIXES: frozenset[str] = frozenset({".jpg", ".jpeg", ".png"})
NAME_SEP = "$$"


class DvmCarLayoutError(FileNotFoundError):
    """The root is not an unzipped DVM-CAR release; the message names what is missing and where."""


@dataclass(frozen=True)
class PlausibleRange:
    """Plausible manufacturer dimensions of a road car, millimetres (inclusive bounds).

    The ranges cover city cars (Smart ForTwo, 2.7 m long) to large vans (Transit, 2.8 m high); a value
    outside them (e.g. an 805 mm height typed for 1805) is treated as a typo.
    """

    height_mm: tuple[float, float] = (1000.0, 3000.0)
    width_mm: tuple[float, float] = (1300.0, 2600.0)
    length_mm: tuple[float, float] = (2300.0, 7000.0)

    def contains(self, dim: str, value_mm: float) -> bool:
        lo, hi = getattr(self, f"{dim}_mm")
        return lo <= value_mm <= hi


@dataclass(frozen=True)
class DvmRecord:
    """One DVM-CAR image with its car's dimensions in metres."""

    image_path: Path
    height_m: float
    width_m: float
    length_m: float
    genmodel_id: str
    adv_id: str
    viewpoint: int | None  # Predicted_viewpoint in degrees (0, 45, ..., 315); None when unknown
    maker: str = ""
    genmodel: str = ""
    year: str = ""
    color: str = ""

    def dims_m(self, dims: Sequence[str] = DIMS) -> np.ndarray:
        """The requested dimensions (order of ``dims``) as float32 (D,) metres."""
        return np.asarray([getattr(self, f"{d}_m") for d in dims], dtype=np.float32)


@dataclass
class DvmLoadSummary:
    """What happened to each image found on disk.

    ``kept`` images joined cleanly to their advert row; ``repaired`` ones had at least one dimension
    replaced by the per-``Genmodel_ID`` mode (reasons: ``<dim>_<missing|zero|implausible|outlier>`` or
    ``no_ad_row``); ``dropped`` ones are left out (reasons counted).
    """

    images_found: int = 0
    kept: int = 0
    repaired: int = 0
    dropped: int = 0
    repaired_reasons: Counter = field(default_factory=Counter)
    dropped_reasons: Counter = field(default_factory=Counter)
    ad_rows: int = 0
    genmodels_with_mode: int = 0
    viewpoint_missing: int = 0

    @property
    def records(self) -> int:
        return self.kept + self.repaired

    def to_dict(self) -> dict[str, Any]:
        return {
            "images_found": self.images_found,
            "records": self.records,
            "kept": self.kept,
            "repaired": self.repaired,
            "dropped": self.dropped,
            "repaired_reasons": dict(sorted(self.repaired_reasons.items())),
            "dropped_reasons": dict(sorted(self.dropped_reasons.items())),
            "ad_rows": self.ad_rows,
            "genmodels_with_mode": self.genmodels_with_mode,
            "viewpoint_missing": self.viewpoint_missing,
        }

    def __str__(self) -> str:
        d = self.to_dict()
        rep = ", ".join(f"{k}={v}" for k, v in d["repaired_reasons"].items()) or "-"
        drop = ", ".join(f"{k}={v}" for k, v in d["dropped_reasons"].items()) or "-"
        return (
            f"DVM-CAR: {self.images_found} images found, {self.records} records "
            f"({self.kept} kept, {self.repaired} repaired [{rep}]), {self.dropped} dropped [{drop}]; "
            f"{self.viewpoint_missing} without viewpoint"
        )


@dataclass
class DvmLoadResult:
    records: list[DvmRecord]
    summary: DvmLoadSummary


@dataclass(frozen=True)
class DvmLayout:
    """Where the pieces of a release sit under the root."""

    root: Path
    image_dir: Path
    ad_extra_table: Path
    image_table: Path


# ---------------------------------------------------------------------------------------------- layout


def find_layout(root: str | Path) -> DvmLayout:
    """Locate the image tree and the two tables the reader needs; raise ``DvmCarLayoutError`` otherwise."""
    root = Path(root)
    if not root.is_dir():
        raise DvmCarLayoutError(f"DVM-CAR root {root} is not a directory")
    image_dir = next((root / n for n in IMAGE_DIR_NAMES if (root / n).is_dir()), None)
    table_dirs = [root / d for d in TABLE_DIR_NAMES]
    ad_extra = next((d / n for d in table_dirs for n in AD_EXTRA_TABLE_NAMES if (d / n).is_file()), None)
    image_table = next((d / IMAGE_TABLE_NAME for d in table_dirs if (d / IMAGE_TABLE_NAME).is_file()), None)
    missing: list[str] = []
    if image_dir is None:
        missing.append(f"an image tree ({' or '.join(n + '/' for n in IMAGE_DIR_NAMES)})")
    if ad_extra is None:
        hint = ""
        if any((d / "Ad_table.csv").is_file() for d in table_dirs):
            hint = " (Ad_table.csv is present but has no Height/Width/Length columns)"
        missing.append(f"the dimensions table 'Ad_table (extra).csv'{hint}")
    if image_table is None:
        missing.append(f"the viewpoint table '{IMAGE_TABLE_NAME}'")
    if missing:
        raise DvmCarLayoutError(
            f"{root} is not an unzipped DVM-CAR release: missing {'; '.join(missing)}. "
            f"Tables are looked for in {root} and {root / 'tables'}."
        )
    assert image_dir is not None and ad_extra is not None and image_table is not None
    return DvmLayout(root=root, image_dir=image_dir, ad_extra_table=ad_extra, image_table=image_table)


# ---------------------------------------------------------------------------------------------- tables


def read_table(path: Path, required: Iterable[str]) -> list[dict[str, str]]:
    """Read a CSV with stripped header names and values; raise naming any missing required column."""
    with path.open(newline="", encoding="utf-8-sig", errors="replace") as f:
        reader = csv.reader(f)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise ValueError(f"{path} is empty") from None
        missing = [c for c in required if c not in header]
        if missing:
            raise ValueError(f"{path} lacks column(s) {missing}; it has {header}")
        return [
            {h: v.strip() for h, v in zip(header, row, strict=False)}
            for row in reader
            if any(v.strip() for v in row)
        ]


def parse_mm(text: str | None) -> float | None:
    """A dimension cell as millimetres; None when empty or not a number (``'1,805'`` and ``'1805mm'`` ok)."""
    if text is None:
        return None
    t = text.strip().lower().replace(",", "").removesuffix("mm").strip()
    if not t or t in {"nan", "na", "n/a", "none", "null", "-"}:
        return None
    try:
        v = float(t)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def parse_image_name(name: str) -> dict[str, str] | None:
    """Split ``Maker$$Genmodel$$Year$$Color$$Genmodel_ID$$AdvIndex$$image_K.jpg``; None if it is not one."""
    parts = Path(name).stem.split(NAME_SEP)
    if len(parts) != 7 or not parts[4] or not parts[5]:
        return None
    maker, genmodel, year, color, genmodel_id, adv_index, _ = parts
    return {
        "maker": maker,
        "genmodel": genmodel,
        "year": year,
        "color": color,
        "genmodel_id": genmodel_id,
        "adv_id": f"{genmodel_id}{NAME_SEP}{adv_index}",
    }


def _value_reason(dim: str, value_mm: float | None, ranges: PlausibleRange) -> str | None:
    if value_mm is None:
        return f"{dim}_missing"
    if value_mm == 0:
        return f"{dim}_zero"
    if not ranges.contains(dim, value_mm):
        return f"{dim}_implausible"
    return None


def _mode(values: Sequence[float]) -> float | None:
    """Most common value; ties broken by the smaller value so the result is deterministic."""
    if not values:
        return None
    counts = Counter(values)
    best = max(counts.values())
    return min(v for v, c in counts.items() if c == best)


def genmodel_modes(
    ad_rows: Sequence[dict[str, str]], ranges: PlausibleRange
) -> dict[str, dict[str, float | None]]:
    """Per ``Genmodel_ID`` and dimension, the mode (mm) of the plausible values of its adverts."""
    values: dict[str, dict[str, list[float]]] = defaultdict(lambda: {d: [] for d in DIMS})
    for row in ad_rows:
        gid = row.get("Genmodel_ID", "")
        for d in DIMS:
            v = parse_mm(row.get(d.capitalize()))
            if _value_reason(d, v, ranges) is None:
                values[gid][d].append(float(v))  # type: ignore[arg-type]
    return {gid: {d: _mode(vs[d]) for d in DIMS} for gid, vs in values.items()}


def resolve_dims_mm(
    row: dict[str, str] | None,
    modes: dict[str, float | None] | None,
    ranges: PlausibleRange,
    max_rel_dev_from_mode: float,
) -> tuple[dict[str, float] | None, list[str], str | None]:
    """Dimensions (mm) of one advert after repair.

    Returns (dims or None, repair reasons, drop reason or None). A missing, zero or implausible value,
    or one further than ``max_rel_dev_from_mode`` from its Genmodel's mode, is replaced by that mode;
    without a plausible mode the image is dropped.
    """
    modes = modes or {}
    if row is None:
        if all(modes.get(d) is not None for d in DIMS):
            return {d: float(modes[d]) for d in DIMS}, ["no_ad_row"], None  # type: ignore[arg-type]
        return None, [], "no_ad_row_no_genmodel_mode"
    out: dict[str, float] = {}
    repairs: list[str] = []
    for d in DIMS:
        v = parse_mm(row.get(d.capitalize()))
        reason = _value_reason(d, v, ranges)
        mode = modes.get(d)
        if reason is None and mode is not None and abs(v - mode) > max_rel_dev_from_mode * mode:  # type: ignore[operator]
            reason = f"{d}_outlier"
        if reason is None:
            out[d] = float(v)  # type: ignore[arg-type]
        elif mode is not None:
            out[d] = float(mode)
            repairs.append(reason)
        else:
            return None, [], f"{reason}_no_genmodel_mode"
    return out, repairs, None


def _parse_viewpoint(text: str | None) -> int | None:
    v = parse_mm(text)  # same numeric parsing; degrees
    return None if v is None else round(v) % 360


def iter_image_files(image_dir: Path) -> list[Path]:
    """All image files under the tree, sorted (deterministic order)."""
    found: list[Path] = []
    for dirpath, dirnames, filenames in os.walk(image_dir):
        dirnames.sort()
        found.extend(Path(dirpath) / f for f in filenames if Path(f).suffix.lower() in IMAGE_SUFFIXES)
    return sorted(found)


# ---------------------------------------------------------------------------------------------- load


def load_dvmcar(
    root: str | Path,
    *,
    ranges: PlausibleRange | None = None,
    max_rel_dev_from_mode: float = 0.3,
) -> DvmLoadResult:
    """Read a DVM-CAR release under ``root``: one ``DvmRecord`` per usable image plus a summary.

    Every image file in the image tree is joined by ``Adv_ID`` to its row of ``Ad_table (extra).csv``
    (millimetres converted to metres); images without a row take their ``Genmodel_ID``'s mode. Bad
    values are repaired with that mode or the image dropped (see ``resolve_dims_mm``). Viewpoints come
    from ``Image_table.csv`` joined by ``Image_name``.

    Raises:
        DvmCarLayoutError: the image tree or a table is missing (the message names which).
        ValueError: a table lacks a needed column, or no usable image was found.
    """
    ranges = ranges or PlausibleRange()
    layout = find_layout(root)
    ad_rows = read_table(layout.ad_extra_table, ["Genmodel_ID", "Adv_ID", "Height", "Width", "Length"])
    img_rows = read_table(layout.image_table, ["Image_name", "Predicted_viewpoint"])
    ad_by_id = {r["Adv_ID"]: r for r in ad_rows}
    modes = genmodel_modes(ad_rows, ranges)
    viewpoints = {r["Image_name"]: _parse_viewpoint(r.get("Predicted_viewpoint")) for r in img_rows}

    summary = DvmLoadSummary(
        ad_rows=len(ad_rows),
        genmodels_with_mode=sum(all(m[d] is not None for d in DIMS) for m in modes.values()),
    )
    records: list[DvmRecord] = []
    for path in iter_image_files(layout.image_dir):
        summary.images_found += 1
        meta = parse_image_name(path.name)
        if meta is None:
            summary.dropped += 1
            summary.dropped_reasons["bad_image_name"] += 1
            continue
        dims_mm, repairs, drop = resolve_dims_mm(
            ad_by_id.get(meta["adv_id"]), modes.get(meta["genmodel_id"]), ranges, max_rel_dev_from_mode
        )
        if dims_mm is None:
            summary.dropped += 1
            summary.dropped_reasons[drop or "unknown"] += 1
            continue
        if repairs:
            summary.repaired += 1
            summary.repaired_reasons.update(repairs)
        else:
            summary.kept += 1
        viewpoint = viewpoints.get(path.name)
        summary.viewpoint_missing += viewpoint is None
        records.append(
            DvmRecord(
                image_path=path,
                height_m=dims_mm["height"] / 1000.0,
                width_m=dims_mm["width"] / 1000.0,
                length_m=dims_mm["length"] / 1000.0,
                genmodel_id=meta["genmodel_id"],
                adv_id=meta["adv_id"],
                viewpoint=viewpoint,
                maker=meta["maker"],
                genmodel=meta["genmodel"],
                year=meta["year"],
                color=meta["color"],
            )
        )
    log.info("%s", summary)
    if not records:
        raise ValueError(f"no usable DVM-CAR image under {layout.image_dir}: {summary}")
    return DvmLoadResult(records=records, summary=summary)


def load_records(root: str | Path, **kwargs: Any) -> list[DvmRecord]:
    """The records of ``load_dvmcar`` (its summary is logged at INFO; call ``load_dvmcar`` to get it)."""
    return load_dvmcar(root, **kwargs).records


# ---------------------------------------------------------------------------------------------- split


def _unit_hash(key: str, seed: int) -> float:
    """A stable pseudo-random number in [0, 1) for ``key`` (sha1; independent of PYTHONHASHSEED)."""
    digest = hashlib.sha1(f"{seed}:{key}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64


def split_records(
    records: Sequence[DvmRecord], val_fraction: float = 0.2, seed: int = 0
) -> tuple[list[DvmRecord], list[DvmRecord]]:
    """Deterministic (train, val) split grouped by ``Adv_ID``: all photos of an advert on one side.

    An advert goes to validation when the hash of (seed, Adv_ID) falls below ``val_fraction``, so the
    assignment of an advert never changes when others are added. With two or more adverts each side
    gets at least one.
    """
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    adv_ids = sorted({r.adv_id for r in records})
    u = {a: _unit_hash(a, seed) for a in adv_ids}
    val_ids = {a for a in adv_ids if u[a] < val_fraction}
    if len(adv_ids) >= 2:
        by_hash = sorted(adv_ids, key=lambda a: u[a])
        if not val_ids:
            val_ids = {by_hash[0]}
        elif len(val_ids) == len(adv_ids):
            val_ids.discard(by_hash[-1])
    train = [r for r in records if r.adv_id not in val_ids]
    val = [r for r in records if r.adv_id in val_ids]
    return train, val


def subset_records(records: Sequence[DvmRecord], max_images: int, seed: int = 0) -> list[DvmRecord]:
    """A deterministic pseudo-random subset of at most ``max_images`` records (for smoke runs)."""
    if max_images <= 0 or max_images >= len(records):
        return list(records)
    ranked = sorted(records, key=lambda r: _unit_hash(r.image_path.name, seed))
    return sorted(ranked[:max_images], key=lambda r: str(r.image_path))


def target_stats(records: Sequence[DvmRecord], dims: Sequence[str]) -> tuple[list[float], list[float]]:
    """Per-dimension mean and std (metres, std floored at 1 mm) of the records' targets."""
    y = np.stack([r.dims_m(dims) for r in records]).astype(np.float64)
    return y.mean(0).tolist(), np.maximum(y.std(0), 1e-3).tolist()


# ---------------------------------------------------------------------------------------------- masks


def foreground_mask(
    image: np.ndarray,
    *,
    white_tolerance: int = 18,
    close_px: int = 5,
    open_px: int = 3,
    min_component_fraction: float = 0.05,
) -> np.ndarray:
    """The car of a DVM-CAR image: the non-white region, cleaned up.

    Steps: a pixel is foreground when some channel is darker than ``255 - white_tolerance`` (JPEG
    noise stays background); a morphological close (``close_px``) bridges thin gaps; holes not
    connected to the image border are filled (white paint, windows); a morphological open
    (``open_px``) removes specks; connected components smaller than ``min_component_fraction`` of
    the largest one are dropped.

    Args:
        image: RGB uint8 (H, W, 3) on a white background.

    Returns:
        bool (H, W); all False for an all-white image.
    """
    fg = (image.min(axis=2) < 255 - white_tolerance).astype(np.uint8)
    if close_px > 1:
        fg = cv2.morphologyEx(
            fg, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close_px,) * 2)
        )
    # Fill holes: background = what the border reaches through non-foreground pixels.
    h, w = fg.shape
    padded = np.zeros((h + 2, w + 2), np.uint8)
    padded[1:-1, 1:-1] = fg
    flood = padded.copy()
    cv2.floodFill(flood, np.zeros((h + 4, w + 4), np.uint8), (0, 0), 2)
    fg = (flood[1:-1, 1:-1] != 2).astype(np.uint8)
    if open_px > 1:
        fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_RECT, (open_px,) * 2))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    if n <= 1:
        return fg.astype(bool)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(areas >= min_component_fraction * areas.max()) + 1
    return np.isin(labels, keep)


def read_rgb(path: Path) -> np.ndarray:
    """An image file as RGB uint8 (H, W, 3)."""
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


# ---------------------------------------------------------------------------------------------- datasets


class DvmCarDataset(Dataset):
    """Raw samples: ``(image uint8 (H, W, 3), visible mask bool (H, W), target float32 (D,) metres)``.

    ``dims`` picks and orders the target dimensions (a sub-sequence of height, width, length).
    """

    def __init__(
        self,
        records: Sequence[DvmRecord],
        dims: Sequence[str] = DIMS,
        mask_fn: Callable[[np.ndarray], np.ndarray] = foreground_mask,
    ) -> None:
        unknown = set(dims) - set(DIMS)
        if not dims or unknown:
            raise ValueError(f"dims must be a non-empty subset of {DIMS}, got {tuple(dims)}")
        self.records = list(records)
        self.dims = tuple(dims)
        self.mask_fn = mask_fn

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rec = self.records[index]
        image = read_rgb(rec.image_path)
        return image, self.mask_fn(image), rec.dims_m(self.dims)


def sample_seed(base_seed: int, epoch: int, index: int) -> int:
    """The augmentation seed of one sample in one epoch: independent of workers, ranks and resumes."""
    digest = hashlib.sha1(f"{base_seed}:{epoch}:{index}".encode()).digest()
    return int.from_bytes(digest[:4], "big")


class TrainingView(Dataset):
    """Network-ready samples: augment (image, mask), then the one crop preparation.

    Yields ``(float32 (3, S, S) tensor, float32 (D,) tensor of metres)``. ``augment`` is an
    albumentations ``Compose`` (or None); it is reseeded per sample from (seed, epoch, index), so a
    sample's augmentation does not depend on worker count, rank or resumption. Call ``set_epoch``
    at the start of every epoch. A sample whose mask ends up empty after augmentation falls back to
    its un-augmented crop; one with an empty mask from the start uses the whole image.
    """

    def __init__(
        self, base: DvmCarDataset, spec: CropSpec, augment: Any | None = None, seed: int = 0
    ) -> None:
        self.base = base
        self.spec = spec
        self.augment = augment
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        image, mask, target = self.base[index]
        if not mask.any():
            mask = np.ones_like(mask)
        if self.augment is not None:
            reseed(self.augment, sample_seed(self.seed, self.epoch, index))
            out = self.augment(image=image, mask=mask.astype(np.uint8))
            if out["mask"].any():
                image, mask = out["image"], out["mask"].astype(bool)
        x = prepare_crop(image, mask, self.spec)
        return torch.from_numpy(x), torch.from_numpy(target)
