"""Cityscapes 3D reader for the LSP benchmark: car boxes with true dimensions and instance masks.

Layout (``<root>`` holds the Cityscapes folders)::

    <root>/gtBbox3d/<split>/<city>/<city>_<seq>_<frame>_gtBbox3d.json
    <root>/leftImg8bit/<split>/<city>/<city>_<seq>_<frame>_leftImg8bit.png
    <root>/gtFine/<split>/<city>/<city>_<seq>_<frame>_gtFine_instanceIds.png   (optional)

Each json object has ``label``, ``instanceId``, ``2d.modal`` ([x, y, w, h] px), ``3d.dimensions``
([length, width, height] m) and, in the release, ``occlusion`` and ``truncation`` fractions. The mask
of a car is ``instanceIds == instanceId`` (ids are classId * 1000 + k; car = 26); without gtFine the
modal 2D box is the mask, and each sample says which.

Difficulty, following the paper's use of the KITTI rules on Cityscapes by 2D box height in pixels:
the modal box height must reach KITTI's thresholds (Easy >= 40 px, Moderate >= 25 px, Hard >= 25 px),
and where the json carries them, the ``truncation`` fraction must stay within KITTI's limits
(0.15 / 0.30 / 0.50) and the ``occlusion`` fraction within 0.10 / 0.40 / 0.70, our mapping of
KITTI's occlusion levels 0 (fully visible) / 1 (partly) / 2 (largely occluded) to visible fractions.
Levels are cumulative as on KITTI; "All" is every car.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from lsp.data.kitti_object import CarSample, MaskSource, box_mask, cut_to_mask

log = logging.getLogger(__name__)

CAR_CLASS_ID = 26


@dataclass(frozen=True)
class CityscapesRule:
    """Thresholds for one difficulty level on Cityscapes (see the module docstring)."""

    min_box_height_px: float
    max_occlusion: float
    max_truncation: float


CITYSCAPES_DIFFICULTY: dict[str, CityscapesRule] = {
    "easy": CityscapesRule(40.0, 0.10, 0.15),
    "moderate": CityscapesRule(25.0, 0.40, 0.30),
    "hard": CityscapesRule(25.0, 0.70, 0.50),
}


def difficulty_levels(
    box_height_px: float,
    occlusion: float | None,
    truncation: float | None,
    rules: dict[str, CityscapesRule] = CITYSCAPES_DIFFICULTY,
) -> tuple[str, ...]:
    """Cumulative levels a car counts for; missing occlusion/truncation fields are not checked."""
    out = []
    for name, rule in rules.items():
        ok = box_height_px >= rule.min_box_height_px
        ok &= occlusion is None or occlusion <= rule.max_occlusion
        ok &= truncation is None or truncation <= rule.max_truncation
        if ok:
            out.append(name)
    return tuple(out)


def box_files(root: str | Path, split: str) -> list[Path]:
    """Sorted ``*_gtBbox3d.json`` files of a split; raises naming the folder when there are none."""
    folder = Path(root) / "gtBbox3d" / split
    files = sorted(folder.glob("*/*_gtBbox3d.json"))
    if not files:
        raise FileNotFoundError(f"{folder}: no <city>/*_gtBbox3d.json files (Cityscapes 3D layout)")
    return files


def _sibling(root: Path, split: str, box_file: Path, folder: str, suffix: str) -> Path:
    base = box_file.name.removesuffix("_gtBbox3d.json")
    return root / folder / split / box_file.parent.name / f"{base}{suffix}"


def iter_car_samples(
    root: str | Path,
    split: str = "val",
    labels: Sequence[str] = ("car",),
    rules: dict[str, CityscapesRule] = CITYSCAPES_DIFFICULTY,
) -> Iterator[CarSample]:
    """Yield every car of a Cityscapes 3D split with its mask (instanceIds, else the modal box)."""
    root = Path(root)
    keep = set(labels)
    for box_file in box_files(root, split):
        data = json.loads(box_file.read_text())
        cars = [o for o in data.get("objects", []) if o.get("label") in keep]
        if not cars:
            continue
        img_path = _sibling(root, split, box_file, "leftImg8bit", "_leftImg8bit.png")
        if not img_path.is_file():
            raise FileNotFoundError(f"{img_path}: image for {box_file.name} missing")
        with Image.open(img_path) as im:
            image = np.asarray(im.convert("RGB"))
        h, w = image.shape[:2]
        ids_path = _sibling(root, split, box_file, "gtFine", "_gtFine_instanceIds.png")
        ids: np.ndarray | None = None
        if ids_path.is_file():
            with Image.open(ids_path) as im:
                ids = np.asarray(im).astype(np.int64)
        frame = box_file.name.removesuffix("_gtBbox3d.json")
        for k, obj in enumerate(cars):
            x, y, bw, bh = (float(v) for v in obj["2d"]["modal"])
            length_m, width_m, height_m = (float(v) for v in obj["3d"]["dimensions"])
            mask, source = None, MaskSource.BOX
            if ids is not None and "instanceId" in obj:
                mask = ids == int(obj["instanceId"])
                source = MaskSource.INSTANCE_MAP
            if mask is None or not mask.any():
                mask, source = box_mask((x, y, x + bw, y + bh), h, w), MaskSource.BOX
            if not mask.any():
                log.warning("%s object %d: empty box; skipped", box_file.name, k)
                continue
            crop_image, crop_mask = cut_to_mask(image, mask)
            yield CarSample(
                frame_id=frame,
                line_index=k,
                dims_hwl_m=(height_m, width_m, length_m),
                levels=difficulty_levels(bh, obj.get("occlusion"), obj.get("truncation"), rules),
                mask_source=source,
                image=crop_image,
                mask=crop_mask,
                box_height_px=bh,
            )
