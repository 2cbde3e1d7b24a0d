"""DVM-CAR reader on a release written in the real layout: joins, repairs, drops, errors, split, masks."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from lsp.data.dvmcar import (
    DvmCarDataset,
    DvmCarLayoutError,
    TrainingView,
    foreground_mask,
    load_dvmcar,
    load_records,
    parse_image_name,
    parse_mm,
    split_records,
)
from lsp.preprocess import CropSpec


def test_reader_joins_repairs_and_drops_with_a_summary(make_dvm) -> None:
    fx = make_dvm()
    result = load_dvmcar(fx.root)
    by_name = {r.image_path.name: r for r in result.records}
    expected_kept = {n: mm for n, mm in fx.expected_mm.items() if mm is not None}
    assert set(by_name) == set(expected_kept)
    for name, dims_mm in expected_kept.items():
        rec = by_name[name]
        assert (rec.height_m, rec.width_m, rec.length_m) == pytest.approx(tuple(v / 1000 for v in dims_mm))
    s = result.summary
    assert s.images_found == fx.n_images
    assert s.kept + s.repaired == len(result.records) and s.dropped == fx.n_images - len(result.records)
    # Two images per bad advert, and one no-row advert (2 images) per model (4 models).
    assert s.repaired_reasons == {
        "height_missing": 2,
        "width_zero": 2,
        "height_implausible": 2,
        "no_ad_row": 8,
    }
    assert s.dropped_reasons == {"height_implausible_no_genmodel_mode": 2, "bad_image_name": 1}
    assert "repaired" in str(s) and s.to_dict()["records"] == len(result.records)


def test_record_fields_adv_id_and_viewpoint(make_dvm) -> None:
    fx = make_dvm(anomalies=False)
    rec = next(
        r for r in load_records(fx.root) if r.image_path.name.startswith("Ford$$Focus$$2018$$Red$$29_20$$1$$")
    )
    assert rec.genmodel_id == "29_20" and rec.adv_id == "29_20$$1"
    assert rec.viewpoint in (0, 90) and rec.maker == "Ford"
    assert rec.image_path.parent.parts[-4:] == ("Ford", "Focus", "2018", "Red")


def test_tables_subfolder_and_kaggle_image_dir(make_dvm) -> None:
    fx = make_dvm(tables_subdir=True, image_dir_name="resized_DVM_clean", anomalies=False)
    assert not (fx.root / "Image_table.csv").exists()
    assert len(load_records(fx.root)) == fx.n_images


def test_missing_pieces_are_named(make_dvm, tmp_path) -> None:
    fx = make_dvm(anomalies=False)
    (fx.root / "Ad_table (extra).csv").rename(fx.root / "Ad_table.csv")
    with pytest.raises(DvmCarLayoutError, match=r"Ad_table \(extra\)\.csv.*Ad_table\.csv is present"):
        load_dvmcar(fx.root)
    (fx.root / "Image_table.csv").unlink()
    shutil.rmtree(fx.root / "resized_DVM")
    with pytest.raises(DvmCarLayoutError, match=r"resized_DVM/ or resized_DVM_clean/.*Image_table\.csv"):
        load_dvmcar(fx.root)
    with pytest.raises(DvmCarLayoutError, match="not a directory"):
        load_dvmcar(tmp_path / "nowhere")


def test_missing_column_is_named(make_dvm) -> None:
    fx = make_dvm(anomalies=False)
    table = fx.root / "Ad_table (extra).csv"
    table.write_text(table.read_text().replace(" Height", " Heigth", 1))
    with pytest.raises(ValueError, match="Height"):
        load_dvmcar(fx.root)


def test_parsers() -> None:
    assert parse_mm(" 1,805 ") == 1805.0 and parse_mm("1805mm") == 1805.0
    assert parse_mm("") is None and parse_mm("nan") is None and parse_mm("abc") is None
    meta = parse_image_name("Abarth$$124 Spider$$2017$$Blue$$2_1$$7$$image_3.jpg")
    assert meta is not None and meta["adv_id"] == "2_1$$7" and meta["genmodel"] == "124 Spider"
    assert parse_image_name("not_a_dvm_name.jpg") is None


def test_split_is_grouped_by_advert_deterministic_and_stable(make_dvm) -> None:
    records = load_records(make_dvm(adverts_per_model=10, images_per_advert=3, anomalies=False).root)
    train, val = split_records(records, 0.2, seed=0)
    assert train and val and len(train) + len(val) == len(records)
    assert not {r.adv_id for r in train} & {r.adv_id for r in val}
    assert split_records(records, 0.2, seed=0) == (train, val)
    # Dropping records never moves the remaining adverts across the split.
    train2, val2 = split_records(records[::2], 0.2, seed=0)
    assert {r.adv_id for r in val2} <= {r.adv_id for r in val}
    assert {r.adv_id for r in train2} <= {r.adv_id for r in train}


def test_foreground_mask_of_white_background() -> None:
    img = np.full((60, 80, 3), 255, np.uint8)
    img[20:40, 10:70] = (250, 250, 250)  # near-white JPEG noise stays background
    img[15:45, 20:60] = (30, 30, 200)  # the car
    img[25:30, 30:40] = 255  # white paint inside the car: a hole to fill
    img[2, 2] = 0  # a speck
    mask = foreground_mask(img)
    assert mask[15:45, 20:60].all() and mask.sum() == 30 * 40


def test_datasets_yield_raw_and_network_ready_samples(make_dvm) -> None:
    records = load_records(make_dvm(anomalies=False).root)
    raw = DvmCarDataset(records, dims=("height",))
    image, mask, target = raw[0]
    assert image.dtype == np.uint8 and image.shape == (64, 64, 3)
    assert mask.dtype == bool and mask.shape == (64, 64) and 0.1 < mask.mean() < 0.9
    assert (
        target.shape == (1,)
        and target.dtype == np.float32
        and target[0] == pytest.approx(records[0].height_m)
    )
    x, y = TrainingView(raw, CropSpec(input_size=32))[0]
    assert tuple(x.shape) == (3, 32, 32) and tuple(y.shape) == (1,)
    with pytest.raises(ValueError, match="dims"):
        DvmCarDataset(records, dims=("weight",))
