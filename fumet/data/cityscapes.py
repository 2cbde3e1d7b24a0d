"""Cityscapes, preprocessed SfMLearner/ManyDepth style (the layout FUMET's Cityscapes runs use).

Expected layout::

    <data>/<city>/<name>.jpg        one triplet image 3*W wide: previous | centre | next frame
                                    (bottom 25 % already cropped to remove the ego car; 512x192 each)
    <data>/<city>/<name>_cam.txt    optional: "fx,0,cx,0,fy,cy,0,0,1" at one frame's stored size
    <data>/<city>/heights_segms_with_road_512x192/<name>.npz   official mask scheme (segms, heights),
                                    read at 512x192 and resized (nearest) to the training size
    <data>/splits/<NAME>/{train,val,test}_files.txt            lines "<city> <name>"

Without ``_cam.txt`` the intrinsics are ``focal_px`` (587.5 at 512x192 by default) with the
principal point at the image centre, scaled to the training size. The full-resolution image of a
frame is its third of the triplet (there is no larger one in this layout).

Rig ids: Cityscapes was recorded with one car, so ``rig`` mode gives every frame the id
``cityscapes``; ``sequence`` mode keys them per city.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from fumet.data.base import AugmentConfig, MonoFrameDataset
from fumet.data.masks import mask_dir_name
from fumet.data.splits import FrameRecord, RigMode, SplitPart, read_split_lines

CITYSCAPES_FRAME_SIZE = (512, 192)
CITYSCAPES_FOCAL_PX = 587.5
TRIPLET_OFFSETS = (-1, 0, 1)


def parse_cityscapes_split(
    rows: Sequence[Sequence[str]], rig_mode: RigMode = "rig", rig_map: Mapping[str, str] | None = None
) -> list[FrameRecord]:
    """Split rows ``<city> <name>`` (or ``<city>/<name>``) to records; ``folder`` is ``<city>/<name>``."""
    records = []
    for row in rows:
        parts = row[0].split("/") if len(row) == 1 else [row[0], row[1]]
        if len(parts) != 2:
            raise ValueError(f"split line {' '.join(row)!r}: expected '<city> <name>'")
        city, name = parts
        if rig_map:
            rig = rig_map.get(city) or rig_map.get("cityscapes")
            if rig is None:
                raise KeyError(f"no rig id for city {city!r} in the rig mapping")
        else:
            rig = "cityscapes" if rig_mode == "rig" else city
        records.append(FrameRecord(f"{city}/{name}", 0, "l", rig))
    return records


class CityscapesPreprocessedDataset(MonoFrameDataset):
    """Cityscapes triplet images with the official FUMET masks; see ``MonoFrameDataset``.

    Args:
        focal_px: focal length at ``CITYSCAPES_FRAME_SIZE`` used when a frame has no ``_cam.txt``.
    """

    def __init__(
        self,
        data_path: Path,
        records: Sequence[FrameRecord],
        focal_px: float = CITYSCAPES_FOCAL_PX,
        **kwargs,
    ) -> None:
        kwargs.setdefault("size", CITYSCAPES_FRAME_SIZE)
        kwargs.setdefault("mask_size", CITYSCAPES_FRAME_SIZE)  # masks are made at the preprocessed size
        super().__init__(data_path, records, **kwargs)
        bad = [o for o in self.frame_offsets if o not in TRIPLET_OFFSETS]
        if bad:
            raise ValueError(f"Cityscapes triplets hold offsets -1, 0, +1 only; got {bad}")
        self.focal_px = float(focal_px)

    @classmethod
    def from_split(
        cls,
        data_path: Path,
        split_dir: Path,
        part: SplitPart,
        rig_mode: RigMode = "rig",
        rig_map: Mapping[str, str] | None = None,
        size: tuple[int, int] = CITYSCAPES_FRAME_SIZE,
        augment: AugmentConfig | None = None,
        **kwargs,
    ) -> CityscapesPreprocessedDataset:
        """Dataset of one part (train/val/test) of a split folder."""
        records = parse_cityscapes_split(read_split_lines(split_dir, part), rig_mode, rig_map)
        return cls(data_path, records, size=size, augment=augment, **kwargs)

    def triplet_path(self, record: FrameRecord) -> Path:
        """Path of the record's triplet image (jpg preferred, png accepted)."""
        stem = self.data_path / record.folder
        for ext in (".jpg", ".png"):
            if stem.with_suffix(ext).is_file():
                return stem.with_suffix(ext)
        raise FileNotFoundError(f"triplet image missing for frame {record.key!r}: {stem}.jpg/.png")

    def load_image(self, record: FrameRecord, offset: int = 0) -> Image.Image:
        with Image.open(self.triplet_path(record)) as img:
            triplet = img.convert("RGB")
        width = triplet.width // 3
        col = TRIPLET_OFFSETS.index(offset)
        return triplet.crop((col * width, 0, (col + 1) * width, triplet.height))

    def mask_path(self, record: FrameRecord) -> Path:
        city, name = record.folder.split("/", 1)
        folder = mask_dir_name(self.mask_size[0], self.mask_size[1], camera=None)
        return self.data_path / city / folder / f"{name}.npz"

    def full_intrinsics(self, record: FrameRecord) -> tuple[np.ndarray, tuple[int, int]]:
        triplet = self.triplet_path(record)
        with Image.open(triplet) as img:
            size = (img.width // 3, img.height)
        cam = triplet.with_name(triplet.stem + "_cam.txt")
        if cam.is_file():
            values = [float(v) for v in cam.read_text().replace(",", " ").split()]
            if len(values) != 9:
                raise ValueError(f"{cam}: expected 9 intrinsics values, got {len(values)}")
            return np.array(values, dtype=np.float64).reshape(3, 3), size
        sx = size[0] / CITYSCAPES_FRAME_SIZE[0]
        sy = size[1] / CITYSCAPES_FRAME_SIZE[1]
        K = np.array(
            [[self.focal_px * sx, 0.0, size[0] / 2.0], [0.0, self.focal_px * sy, size[1] / 2.0], [0, 0, 1.0]]
        )
        return K, size
