"""FUMET data: KITTI raw (also the synthetic sequences) and Cityscapes loaders, masks, splits."""

from fumet.data.base import NO_AUGMENT, AugmentConfig, MonoFrameDataset
from fumet.data.cityscapes import CityscapesPreprocessedDataset
from fumet.data.kitti_raw import KittiRawDataset
from fumet.data.splits import FrameRecord, read_rig_map, resolve_split_dir, rig_id_for

__all__ = [
    "NO_AUGMENT",
    "AugmentConfig",
    "CityscapesPreprocessedDataset",
    "FrameRecord",
    "KittiRawDataset",
    "MonoFrameDataset",
    "read_rig_map",
    "resolve_split_dir",
    "rig_id_for",
]
