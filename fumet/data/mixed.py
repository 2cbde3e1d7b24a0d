"""Several datasets as one training set (the paper's mixed KITTI + Cityscapes training).

All parts are read at the same training size, so their items batch together; every part keeps its
own rig ids (a KITTI sequence or date, ``cityscapes``), so each camera keeps its own ``H*``.
"""

from __future__ import annotations

import bisect
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from PIL import Image
from torch.utils.data import Dataset

from fumet.data.base import MonoFrameDataset
from fumet.data.splits import FrameRecord


class MixedFrameDataset(Dataset):
    """Concatenation of ``MonoFrameDataset`` parts with one global list of rig ids.

    Offers what the trainer and ``collect_car_heights`` use of a single dataset: ``records``,
    ``rig_ids``, ``set_epoch``, ``set_car_heights``, ``car_heights_table``, ``load_image``,
    ``load_masks``, ``official_heights_table``; items carry ``rig_index`` into the global list
    and ``index`` into the concatenation.
    """

    def __init__(self, parts: Sequence[MonoFrameDataset]) -> None:
        if not parts:
            raise ValueError("a mixed dataset needs at least one part")
        sizes = {p.size for p in parts}
        if len(sizes) != 1:
            raise ValueError(f"all parts must share one training size, got {sorted(sizes)}")
        self.parts = list(parts)
        self.size = parts[0].size
        self.records: list[FrameRecord] = [r for p in self.parts for r in p.records]
        keys = [r.key for r in self.records]
        if len(set(keys)) != len(keys):
            raise ValueError("frame keys repeat across the parts of a mixed dataset")
        self._part_of_key = {r.key: i for i, p in enumerate(self.parts) for r in p.records}
        self._starts = list(np.cumsum([0] + [len(p) for p in self.parts[:-1]]))
        self.rig_ids: list[str] = sorted({rig for p in self.parts for rig in p.rig_ids})
        self._global_rig = [[self.rig_ids.index(rig) for rig in p.rig_ids] for p in self.parts]

    def __len__(self) -> int:
        return sum(len(p) for p in self.parts)

    def _locate(self, index: int) -> tuple[int, int]:
        part = bisect.bisect_right(self._starts, index) - 1
        return part, index - self._starts[part]

    def _part(self, record: FrameRecord) -> MonoFrameDataset:
        return self.parts[self._part_of_key[record.key]]

    def set_epoch(self, epoch: int) -> None:
        for p in self.parts:
            p.set_epoch(epoch)

    def set_car_heights(self, table: Mapping[str, np.ndarray] | None) -> None:
        for p in self.parts:
            p.set_car_heights(table)

    @property
    def car_heights_table(self) -> Mapping[str, np.ndarray] | None:
        return self.parts[0].car_heights_table

    def load_image(self, record: FrameRecord, offset: int = 0) -> Image.Image:
        return self._part(record).load_image(record, offset)

    def load_masks(self, record: FrameRecord) -> tuple[np.ndarray, np.ndarray | None]:
        return self._part(record).load_masks(record)

    def official_heights_table(self, record: FrameRecord) -> np.ndarray:
        return self._part(record).official_heights_table(record)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        part, local = self._locate(index)
        item = self.parts[part][local]
        item["rig_index"] = torch.tensor(self._global_rig[part][int(item["rig_index"])], dtype=torch.int64)
        item["index"] = torch.tensor(index, dtype=torch.int64)
        return item
