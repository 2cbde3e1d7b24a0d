"""FUMET data loaders: KITTI-raw layout (a tiny fumet-synth world), masks, flips, jitter, rigs, Cityscapes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from fumet_scenes import write_world
from PIL import Image

from fumet.data import (
    NO_AUGMENT,
    AugmentConfig,
    CityscapesPreprocessedDataset,
    KittiRawDataset,
    read_rig_map,
    resolve_split_dir,
    rig_id_for,
)
from fumet.data.kitti_raw import camera_intrinsics
from fumet.data.masks import ROAD_LABEL, car_ids, heights_by_id, load_mask_file, save_mask_file
from lsp.data.kitti_object import read_calib_entries

FULL_SIZE = (320, 96)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_world(tmp_path_factory.mktemp("world"), sequences=2, frames=6, size=FULL_SIZE)


def make(root: Path, part: str = "train", size=(160, 64), augment=None, **kw) -> KittiRawDataset:
    # Masks are stored at the full world size; the loader resizes them (nearest) to the training size.
    return KittiRawDataset.from_split(
        root, resolve_split_dir(root, "synth"), part, size=size, augment=augment, mask_size=FULL_SIZE, **kw
    )


def test_calibration_gives_scaled_intrinsics(world: Path) -> None:
    calib = read_calib_entries(world / "2030_01_01" / "calib_cam_to_cam.txt")
    K_full, size = camera_intrinsics(calib, "02")
    assert size == FULL_SIZE
    ds = make(world, size=(160, 64))
    item = ds[0]
    K = item["K"].numpy()
    np.testing.assert_allclose(K[0], K_full[0] * 0.5, rtol=1e-6)
    np.testing.assert_allclose(K[1], K_full[1] * (64 / 96), rtol=1e-6)
    np.testing.assert_allclose(item["inv_K"].numpy() @ K, np.eye(3), atol=1e-5)


def test_item_shapes_and_contents(world: Path) -> None:
    ds = make(world)
    assert len(ds) == 4  # frames 1 and 2 of each of two drives
    assert ds.rig_ids == ["2030_01_01/2030_01_01_drive_0001_sync", "2030_01_01/2030_01_01_drive_0002_sync"]
    item = ds[1]
    assert item["image"].shape == (3, 3, 64, 160) and item["image"].dtype == torch.float32
    assert item["image_raw"].shape == (3, 3, 64, 160)
    assert float(item["image"].min()) >= 0.0 and float(item["image"].max()) <= 1.0
    assert item["segms"].shape == (64, 160) and item["segms"].dtype == torch.uint8
    labels = set(np.unique(item["segms"].numpy()).tolist())
    assert ROAD_LABEL in labels and {1, 2} <= labels
    assert item["car_heights_m"].shape == (99,)
    assert int(item["rig_index"]) == 0 and int(item["index"]) == 1
    # The three frames differ (the camera moves).
    assert float((item["image_raw"][0] - item["image_raw"][1]).abs().mean()) > 1e-3


def test_official_heights_follow_ascending_car_ids(world: Path) -> None:
    ds = make(world)
    doc = json.loads((world / ds.records[0].folder / "cars.json").read_text())
    cars = sorted(doc["frames"][ds.records[0].frame_index]["cars"], key=lambda c: c["id"])
    n = len(cars)
    assert n >= 2 and [c["id"] for c in cars] == list(range(1, n + 1))
    table = ds.official_heights_table(ds.records[0])
    np.testing.assert_allclose(table[:n], [c["h"] for c in cars], rtol=1e-6)
    assert np.isnan(table[n:]).all()
    ds.set_car_heights({ds.records[0].key: table})
    assert torch.allclose(ds[0]["car_heights_m"][:n], torch.tensor(table[:n]))
    assert torch.isnan(ds[1]["car_heights_m"]).all()  # frame without a table entry


def test_flip_mirrors_images_masks_and_principal_point(world: Path) -> None:
    plain = make(world, augment=NO_AUGMENT)[0]
    flipped = make(world, augment=AugmentConfig(flip_prob=1.0, jitter_prob=0.0))[0]
    assert bool(flipped["flipped"]) and not bool(plain["flipped"])
    assert torch.equal(flipped["image_raw"], plain["image_raw"].flip(-1))
    assert torch.equal(flipped["segms"], plain["segms"].flip(-1))
    W = 160
    assert float(flipped["K"][0, 2]) == pytest.approx(W - 1 - float(plain["K"][0, 2]))
    # A pixel u and its mirror W-1-u see the same ray up to the sign of x.
    ray = plain["inv_K"] @ torch.tensor([10.0, 40.0, 1.0])
    ray_f = flipped["inv_K"] @ torch.tensor([W - 1 - 10.0, 40.0, 1.0])
    assert torch.allclose(ray_f, ray * torch.tensor([-1.0, 1.0, 1.0]), atol=1e-5)


def test_jitter_changes_only_the_network_input_and_is_deterministic(world: Path) -> None:
    aug = AugmentConfig(flip_prob=0.0, jitter_prob=1.0)
    a, b = make(world, augment=aug, seed=3), make(world, augment=aug, seed=3)
    item_a, item_b = a[2], b[2]
    assert torch.equal(item_a["image"], item_b["image"])  # same (seed, epoch, index)
    plain = make(world, augment=NO_AUGMENT)[2]
    assert torch.equal(item_a["image_raw"], plain["image_raw"])
    assert not torch.equal(item_a["image"], item_a["image_raw"])
    a.set_epoch(1)
    assert not torch.equal(a[2]["image"], item_b["image"])


def test_rig_ids_per_sequence_rig_or_mapping(world: Path, tmp_path: Path) -> None:
    folder = "2011_09_26/2011_09_26_drive_0001_sync"
    assert rig_id_for(folder, "sequence") == folder
    assert rig_id_for(folder, "rig") == "2011_09_26"
    mapping_file = tmp_path / "rigs.txt"
    mapping_file.write_text(
        "2011_09_26 kitti_a  # a comment\n2011_09_26/2011_09_26_drive_0001_sync special\n"
    )
    mapping = read_rig_map(mapping_file)
    assert rig_id_for(folder, mapping=mapping) == "special"  # longest prefix wins
    assert rig_id_for("2011_09_26/2011_09_26_drive_0002_sync", mapping=mapping) == "kitti_a"
    with pytest.raises(KeyError, match="2011_10_03"):
        rig_id_for("2011_10_03/x", mapping=mapping)
    assert make(world, rig_mode="rig").rig_ids == ["2030_01_01"]


def test_missing_files_are_named(world: Path, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nowhere"):
        resolve_split_dir(tmp_path, "nowhere")
    ds = make(world, size=(160, 64))
    ds.mask_size = (640, 192)  # no masks at that size
    with pytest.raises(FileNotFoundError, match="heights_segms_with_road_640x192_02"):
        ds[0]


def test_mask_file_round_trip_and_validation(tmp_path: Path) -> None:
    segms = np.zeros((4, 6), np.uint8)
    segms[0, :2], segms[1, 3], segms[3] = 7, 2, ROAD_LABEL
    save_mask_file(tmp_path / "a.npz", segms, np.array([1.5, 1.7]))
    loaded, heights = load_mask_file(tmp_path / "a.npz")
    assert np.array_equal(loaded, segms) and list(car_ids(loaded)) == [2, 7]
    table = heights_by_id(loaded, heights)
    assert table[1] == pytest.approx(1.5) and table[6] == pytest.approx(1.7)
    np.savez(tmp_path / "bad.npz", segms=segms, heights=np.array([1.0]))
    with pytest.raises(ValueError, match=r"1 values but .* 2 car ids"):
        load_mask_file(tmp_path / "bad.npz")


def write_cityscapes_fixture(root: Path) -> np.ndarray:
    """One preprocessed Cityscapes triplet (512x192 per frame) with a road and one car; returns it."""
    rng = np.random.default_rng(0)
    city = root / "aachen"
    city.mkdir(parents=True)
    triplet = rng.integers(0, 255, size=(192, 3 * 512, 3), dtype=np.uint8)
    Image.fromarray(triplet).save(city / "aachen_000000_000019.png")
    segms = np.zeros((192, 512), np.uint8)
    segms[120:, :] = ROAD_LABEL
    segms[90:130, 100:180] = 1
    save_mask_file(
        city / "heights_segms_with_road_512x192" / "aachen_000000_000019.npz", segms, np.array([1.5])
    )
    split = root / "splits" / "cs"
    split.mkdir(parents=True)
    (split / "train_files.txt").write_text("aachen aachen_000000_000019\n")
    return triplet


def test_cityscapes_triplets(tmp_path: Path) -> None:
    triplet = write_cityscapes_fixture(tmp_path)
    ds = CityscapesPreprocessedDataset.from_split(tmp_path, resolve_split_dir(tmp_path, "cs"), "train")
    item = ds[0]
    assert item["image"].shape == (3, 3, 192, 512)
    # Offsets (0, -1, +1) pick the centre, left and right thirds.
    centre = torch.from_numpy(triplet[:, 512:1024]).permute(2, 0, 1).float() / 255
    assert torch.allclose(item["image_raw"][0], centre, atol=1 / 255)
    left = torch.from_numpy(triplet[:, :512]).permute(2, 0, 1).float() / 255
    assert torch.allclose(item["image_raw"][1], left, atol=1 / 255)
    assert float(item["K"][0, 0]) == pytest.approx(587.5) and float(item["K"][0, 2]) == pytest.approx(256)
    assert ds.rig_ids == ["cityscapes"]
    (tmp_path / "aachen" / "aachen_000000_000019_cam.txt").write_text("500,0,250,0,510,95,0,0,1\n")
    K = ds[0]["K"]
    assert float(K[0, 0]) == pytest.approx(500) and float(K[1, 2]) == pytest.approx(95)


def test_fumet_synth_sequences_load_unchanged(tmp_path: Path) -> None:
    synth = pytest.importorskip("synth.fumet_synth")
    synth.main(
        ["--out", str(tmp_path), "--sequences", "2", "--frames", "6", "--width", "192", "--height", "64"]
    )
    split_dir = resolve_split_dir(tmp_path, "synth")
    ds = KittiRawDataset.from_split(tmp_path, split_dir, "train", size=(192, 64), rig_mode="rig")
    assert len(ds) == 4 and len(ds.rig_ids) == 2  # one rig (date) per camera height
    item = ds[0]
    assert item["image"].shape == (3, 3, 64, 192) and item["segms"].shape == (64, 192)
    heights = ds.official_heights_table(ds.records[0])
    n_cars = len(car_ids(item["segms"].numpy()))
    assert np.isfinite(heights).sum() == n_cars
    test = KittiRawDataset.from_split(tmp_path, split_dir, "test", size=(192, 64), frame_offsets=(0,))
    assert all(test.depth_gt_path(r).is_file() for r in test.records)


def test_mixed_kitti_and_cityscapes(world: Path, tmp_path: Path) -> None:
    from fumet.config import TrainConfig
    from fumet.data.mixed import MixedFrameDataset
    from fumet.lsp_client import official_car_heights
    from fumet.train import make_dataset

    write_cityscapes_fixture(tmp_path / "cs")
    cfg = TrainConfig(data_path=str(world), split="synth", out=str(tmp_path), lsp="npz", width=192, height=64,
                      mix=[f"cityscapes:{tmp_path / 'cs'}:cs"])  # fmt: skip
    ds = make_dataset(cfg, "train", NO_AUGMENT)
    assert isinstance(ds, MixedFrameDataset) and len(ds) == 5
    assert ds.rig_ids == [*make(world).rig_ids, "cityscapes"]
    ds.parts[0].mask_size = FULL_SIZE  # the world's masks are stored at full size; Cityscapes' at 512x192
    ds.set_car_heights(official_car_heights(ds))
    last = ds[4]
    assert last["image"].shape == (3, 3, 64, 192) and int(last["index"]) == 4
    assert ds.rig_ids[int(last["rig_index"])] == "cityscapes"
    assert float(last["car_heights_m"][0]) == pytest.approx(1.5)
    assert ds.rig_ids[int(ds[0]["rig_index"])] == "2030_01_01/2030_01_01_drive_0001_sync"
    with pytest.raises(ValueError, match="KIND:DATA_PATH:SPLIT"):
        TrainConfig(data_path="d", split="s", out="o", lsp="npz", mix=["lidar:x:y"]).validate()
