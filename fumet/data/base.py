"""The dataset interface every FUMET loader implements, and the shared item assembly.

A loader knows where its files lie (``load_image``, ``load_segms``, ``load_official_heights``,
``full_intrinsics``); ``MonoFrameDataset.__getitem__`` turns them into one training item:

==================  =======================  ================================================
key                 shape / dtype            meaning
==================  =======================  ================================================
``image``           (F, 3, H, W) float32     frames at ``frame_offsets`` (0, -1, +1), [0, 1],
                                             colour-jittered: the networks' input
``image_raw``       (F, 3, H, W) float32     the same frames without jitter: the loss target
``K``               (3, 3) float32           pixel intrinsics at (H, W), flip applied
``inv_K``           (3, 3) float32           its inverse
``segms``           (H, W) uint8             0 background, 1..99 cars, 100 road, flip applied
``car_heights_m``   (99,) float32            LSP height of car id i at [i - 1], NaN if none
``rig_index``       () int64                 index into ``dataset.rig_ids``
``index``           () int64                 dataset index of the frame
``flipped``         () bool                  whether the item was mirrored
==================  =======================  ================================================

Augmentation is deterministic given (seed, epoch, index): each item draws from its own generator,
so a resumed run and any number of DataLoader workers see exactly the same items.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torchvision.transforms.functional as TF
from PIL import Image
from torch.utils.data import Dataset

from fumet.data.masks import MAX_CARS, heights_by_id, load_mask_file, resize_labels
from fumet.data.splits import FrameRecord


@dataclass(frozen=True)
class AugmentConfig:
    """Training augmentation (Monodepth2 / FUMET defaults): flips and colour jitter, each with p 0.5."""

    flip_prob: float = 0.5
    jitter_prob: float = 0.5
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.1


NO_AUGMENT = AugmentConfig(flip_prob=0.0, jitter_prob=0.0)


def scale_intrinsics(K: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]) -> np.ndarray:
    """Rescale pixel intrinsics (3, 3) from image size (W, H) ``from_size`` to ``to_size``."""
    sx = to_size[0] / from_size[0]
    sy = to_size[1] / from_size[1]
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, :] *= sx
    out[1, :] *= sy
    out[2] = (0.0, 0.0, 1.0)
    return out


def flip_intrinsics(K: np.ndarray, width_px: int) -> np.ndarray:
    """Intrinsics of the horizontally mirrored image: pixel u becomes W - 1 - u, so cx -> W - 1 - cx."""
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 2] = (width_px - 1) - out[0, 2]
    return out


def to_tensor(image: Image.Image) -> torch.Tensor:
    """PIL RGB image to float32 (3, H, W) in [0, 1]."""
    arr = np.asarray(image, dtype=np.uint8)
    return torch.from_numpy(arr.copy()).permute(2, 0, 1).float().div_(255.0)


def colour_jitter(frames: torch.Tensor, rng: np.random.Generator, cfg: AugmentConfig) -> torch.Tensor:
    """The same random brightness/contrast/saturation/hue change on every frame (F, 3, H, W) in [0, 1]."""
    b = rng.uniform(max(0.0, 1 - cfg.brightness), 1 + cfg.brightness)
    c = rng.uniform(max(0.0, 1 - cfg.contrast), 1 + cfg.contrast)
    s = rng.uniform(max(0.0, 1 - cfg.saturation), 1 + cfg.saturation)
    h = rng.uniform(-cfg.hue, cfg.hue)
    order = rng.permutation(4)
    out = frames
    for op in order:
        if op == 0:
            out = TF.adjust_brightness(out, b)
        elif op == 1:
            out = TF.adjust_contrast(out, c)
        elif op == 2:
            out = TF.adjust_saturation(out, s)
        else:
            out = TF.adjust_hue(out, h)
    return out.clamp_(0.0, 1.0)


class MonoFrameDataset(Dataset):
    """Base of the FUMET loaders: frames of monocular sequences with road/car masks and car heights.

    Args:
        data_path: dataset root.
        records: the frames (from a split file).
        size: training size (W, H) in pixels, e.g. (640, 192).
        frame_offsets: temporal offsets of the frames in an item; the first must be 0.
        augment: augmentation settings, or ``None`` for none (validation / estimation passes).
        seed: base seed of the per-item augmentation generators.
        mask_size: size (W, H) of the mask files to read; defaults to ``size`` (resized if different).
        require_masks: raise when a frame's mask file is missing (else the frame has no road and cars).
    """

    def __init__(
        self,
        data_path: Path,
        records: Sequence[FrameRecord],
        size: tuple[int, int] = (640, 192),
        frame_offsets: Sequence[int] = (0, -1, 1),
        augment: AugmentConfig | None = None,
        seed: int = 0,
        mask_size: tuple[int, int] | None = None,
        require_masks: bool = True,
    ) -> None:
        if not frame_offsets or frame_offsets[0] != 0:
            raise ValueError(f"frame_offsets must start with 0 (the target frame), got {frame_offsets}")
        self.data_path = Path(data_path)
        self.records = list(records)
        self.size = (int(size[0]), int(size[1]))
        self.frame_offsets = tuple(int(o) for o in frame_offsets)
        self.augment = augment
        self.seed = int(seed)
        self.mask_size = tuple(mask_size) if mask_size else self.size
        self.require_masks = require_masks
        self.epoch = 0
        self.rig_ids: list[str] = sorted({r.rig_id for r in self.records})
        self._rig_index = {rig: i for i, rig in enumerate(self.rig_ids)}
        self._car_heights: Mapping[str, np.ndarray] | None = None

    # --- what a concrete loader provides -------------------------------------------------------
    def load_image(self, record: FrameRecord, offset: int = 0) -> Image.Image:
        """Full-resolution RGB image of the frame at ``offset`` from the record's frame."""
        raise NotImplementedError

    def mask_path(self, record: FrameRecord) -> Path:
        """Path of the record's official mask ``.npz``."""
        raise NotImplementedError

    def full_intrinsics(self, record: FrameRecord) -> tuple[np.ndarray, tuple[int, int]]:
        """Pixel intrinsics (3, 3) of the full-resolution image and that image's size (W, H)."""
        raise NotImplementedError

    # --- shared --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.records)

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose augmentation draws the items use."""
        self.epoch = int(epoch)

    def set_car_heights(self, table: Mapping[str, np.ndarray] | None) -> None:
        """Car heights per frame key: arrays (99,) metres indexed by car id - 1, NaN where none."""
        self._car_heights = table

    @property
    def car_heights_table(self) -> Mapping[str, np.ndarray] | None:
        """The table set by ``set_car_heights`` (None before)."""
        return self._car_heights

    def rig_index(self, rig_id: str) -> int:
        """Index of ``rig_id`` in ``self.rig_ids``."""
        return self._rig_index[rig_id]

    def load_masks(self, record: FrameRecord) -> tuple[np.ndarray, np.ndarray | None]:
        """(segms uint8 at ``mask_size`` (H, W), official heights (N,) or None) of a frame."""
        path = self.mask_path(record)
        if not path.is_file():
            if self.require_masks:
                raise FileNotFoundError(f"mask file missing for frame {record.key!r}: {path}")
            return np.zeros(self.mask_size[::-1], np.uint8), None
        return load_mask_file(path)

    def car_heights_for(self, record: FrameRecord, segms: np.ndarray) -> np.ndarray:
        """Heights (99,) of the frame's cars from the table set by ``set_car_heights`` (NaN if unset)."""
        if self._car_heights is None:
            return np.full(MAX_CARS, np.nan, np.float32)
        table = self._car_heights.get(record.key)
        if table is None:
            return np.full(MAX_CARS, np.nan, np.float32)
        return np.asarray(table, np.float32)

    def official_heights_table(self, record: FrameRecord) -> np.ndarray:
        """The official precomputed ``heights`` of the frame spread to a (99,) table (NaN if absent)."""
        segms, heights = self.load_masks(record)
        if heights is None:
            return np.full(MAX_CARS, np.nan, np.float32)
        return heights_by_id(segms, heights)

    def _rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch, int(index)])

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        record = self.records[index]
        rng = self._rng(index)
        aug = self.augment
        do_flip = aug is not None and rng.random() < aug.flip_prob
        do_jitter = aug is not None and rng.random() < aug.jitter_prob
        width, height = self.size

        frames = []
        for off in self.frame_offsets:
            img = self.load_image(record, off).resize((width, height), Image.Resampling.LANCZOS)
            frames.append(to_tensor(img))
        raw = torch.stack(frames)
        segms, _ = self.load_masks(record)
        segms = resize_labels(segms, width, height)
        K_full, full_size = self.full_intrinsics(record)
        K = scale_intrinsics(K_full, full_size, self.size)
        if do_flip:
            raw = raw.flip(-1)
            segms = segms[:, ::-1]
            K = flip_intrinsics(K, width)
        image = colour_jitter(raw.clone(), rng, aug) if (do_jitter and aug is not None) else raw
        return {
            "image": image,
            "image_raw": raw,
            "K": torch.from_numpy(K.astype(np.float32)),
            "inv_K": torch.from_numpy(np.linalg.inv(K).astype(np.float32)),
            "segms": torch.from_numpy(np.array(segms, dtype=np.uint8, copy=True)),
            "car_heights_m": torch.from_numpy(self.car_heights_for(record, segms)),
            "rig_index": torch.tensor(self.rig_index(record.rig_id), dtype=torch.int64),
            "index": torch.tensor(index, dtype=torch.int64),
            "flipped": torch.tensor(do_flip),
        }
