"""KITTI raw in the Monodepth2 layout (also the layout of our synthetic sequences).

::

    <data>/<date>/calib_cam_to_cam.txt                          P_rect_02/03, S_rect_02/03
    <data>/<date>/<date>_drive_XXXX_sync/image_0{2,3}/data/<frame:010d>.jpg   (or .png)
    <data>/<date>/<date>_drive_XXXX_sync/heights_segms_with_road_<W>x<H>_0{2,3}/<frame:010d>.npz
    <data>/<date>/<date>_drive_XXXX_sync/depth_gt_02/<frame:010d>.npy     (synthetic only: z metres)
    <data>/splits/<NAME>/{train,val,test}_files.txt   lines "<date>/<drive> <frame> <l|r>"

Side ``l`` is camera 02 (left colour), ``r`` camera 03. Intrinsics come from ``P_rect_0X`` of the
date's calibration, at the size ``S_rect_0X`` (the rectified image size), scaled to training size.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from fumet.data.base import AugmentConfig, MonoFrameDataset
from fumet.data.masks import mask_dir_name
from fumet.data.splits import FrameRecord, RigMode, SplitPart, read_split_lines, rig_id_for
from lsp.data.kitti_object import read_calib_entries

SIDE_TO_CAMERA = {"l": "02", "r": "03"}
IMAGE_EXTENSIONS = (".jpg", ".png")


def camera_intrinsics(
    calib: Mapping[str, np.ndarray], camera: str
) -> tuple[np.ndarray, tuple[int, int] | None]:
    """Pixel intrinsics (3, 3) from ``P_rect_<camera>`` and the rectified size (W, H) from ``S_rect``.

    The size is ``None`` when the file has no ``S_rect_<camera>`` line.
    """
    key = f"P_rect_{camera}"
    if key not in calib:
        raise KeyError(f"calibration has no {key} (keys: {sorted(calib)})")
    P = calib[key].reshape(3, 4)
    K = P[:, :3].copy()
    size_key = f"S_rect_{camera}"
    size = (round(float(calib[size_key][0])), round(float(calib[size_key][1]))) if size_key in calib else None
    return K, size


def parse_kitti_split(
    rows: Sequence[Sequence[str]],
    rig_mode: RigMode = "sequence",
    rig_map: Mapping[str, str] | None = None,
) -> list[FrameRecord]:
    """Split rows ``<date>/<drive> <frame> [l|r]`` to frame records with rig ids."""
    records = []
    for row in rows:
        if len(row) < 2:
            raise ValueError(f"split line {' '.join(row)!r}: expected '<date>/<drive> <frame> <l|r>'")
        folder = row[0].strip("/")
        side = row[2] if len(row) > 2 else "l"
        if side not in SIDE_TO_CAMERA:
            raise ValueError(f"split line {' '.join(row)!r}: side must be 'l' or 'r', got {side!r}")
        records.append(FrameRecord(folder, int(row[1]), side, rig_id_for(folder, rig_mode, rig_map)))
    return records


class KittiRawDataset(MonoFrameDataset):
    """KITTI raw (Monodepth2 layout) frames with the official FUMET masks; see ``MonoFrameDataset``."""

    def __init__(self, data_path: Path, records: Sequence[FrameRecord], **kwargs) -> None:
        super().__init__(data_path, records, **kwargs)
        self._calib_cache: dict[tuple[str, str], tuple[np.ndarray, tuple[int, int] | None]] = {}

    @classmethod
    def from_split(
        cls,
        data_path: Path,
        split_dir: Path,
        part: SplitPart,
        rig_mode: RigMode = "sequence",
        rig_map: Mapping[str, str] | None = None,
        size: tuple[int, int] = (640, 192),
        augment: AugmentConfig | None = None,
        **kwargs,
    ) -> KittiRawDataset:
        """Dataset of one part (train/val/test) of a split folder."""
        records = parse_kitti_split(read_split_lines(split_dir, part), rig_mode, rig_map)
        return cls(data_path, records, size=size, augment=augment, **kwargs)

    def image_path(self, record: FrameRecord, offset: int = 0) -> Path:
        """Path of the frame image at ``offset`` (jpg preferred, png accepted)."""
        camera = SIDE_TO_CAMERA[record.side]
        stem = (
            self.data_path
            / record.folder
            / f"image_{camera}"
            / "data"
            / f"{record.frame_index + offset:010d}"
        )
        for ext in IMAGE_EXTENSIONS:
            path = stem.with_suffix(ext)
            if path.is_file():
                return path
        raise FileNotFoundError(f"image missing for frame {record.key!r} offset {offset}: {stem}.jpg/.png")

    def load_image(self, record: FrameRecord, offset: int = 0) -> Image.Image:
        with Image.open(self.image_path(record, offset)) as img:
            return img.convert("RGB")

    def mask_path(self, record: FrameRecord) -> Path:
        name = mask_dir_name(self.mask_size[0], self.mask_size[1], SIDE_TO_CAMERA[record.side])
        return self.data_path / record.folder / name / f"{record.frame_index:010d}.npz"

    def depth_gt_path(self, record: FrameRecord) -> Path:
        """Path of the synthetic ground-truth depth (float32 z metres, 0 = none) of a frame."""
        camera = SIDE_TO_CAMERA[record.side]
        return self.data_path / record.folder / f"depth_gt_{camera}" / f"{record.frame_index:010d}.npy"

    def _calib(self, date: str, camera: str) -> tuple[np.ndarray, tuple[int, int] | None]:
        if (date, camera) in self._calib_cache:
            return self._calib_cache[date, camera]
        path = self.data_path / date / "calib_cam_to_cam.txt"
        if not path.is_file():
            raise FileNotFoundError(f"calibration missing: {path}")
        self._calib_cache[date, camera] = camera_intrinsics(read_calib_entries(path), camera)
        return self._calib_cache[date, camera]

    def full_intrinsics(self, record: FrameRecord) -> tuple[np.ndarray, tuple[int, int]]:
        date = record.folder.split("/", 1)[0]
        K, size = self._calib(date, SIDE_TO_CAMERA[record.side])
        if size is None:
            with Image.open(self.image_path(record)) as img:
                size = img.size
        return K, size
