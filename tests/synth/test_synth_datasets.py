"""lsp-synth (DVM-CAR layout) and fumet-synth (KITTI raw layout, KITTI object set) outputs."""

from __future__ import annotations

import csv
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lsp.data.dvmcar import load_records
from lsp.data.kitti_object import (
    KittiObject,
    difficulty,
    difficulty_levels,
    format_label_line,
    parse_label_line,
    read_calib,
    read_instance_map,
    read_label,
    write_label,
)
from synth import fumet_synth, lsp_synth
from synth.camera import Camera, kitti_intrinsics
from synth.catalogue import catalogue, catalogue_part
from synth.kitti_object_synth import label_render, occlusion_level, truncation
from synth.scene import PlacedCar, make_world, render_scene

from .conftest import FUMET_ARGS, LSP_ARGS, tree_bytes


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        header = [h.strip() for h in next(reader)]
        return [dict(zip(header, r, strict=True)) for r in reader]


def test_lsp_synth_tables_have_the_dvm_car_columns(lsp_dir: Path) -> None:
    for name, n_cols in [("Basic_table.csv", 4), ("Ad_table.csv", 16), ("Ad_table (extra).csv", 24),
                         ("Image_table.csv", 5)]:  # fmt: skip
        header = (lsp_dir / name).read_text().splitlines()[0].split(",")
        assert len(header) == n_cols, name
    extra = (lsp_dir / "Ad_table (extra).csv").read_text().splitlines()[0].split(",")
    assert [h.strip() for h in extra[14:22]] == lsp_synth.AD_EXTRA_HEADER[14:22]
    assert {"Height", "Width", "Length"} <= {h.strip() for h in extra}


def test_lsp_synth_images_parse_and_join_to_their_dimensions(lsp_dir: Path) -> None:
    by_gid = {m.genmodel_id: m for m in catalogue()}
    ads = {r["Adv_ID"]: r for r in _rows(lsp_dir / "Ad_table (extra).csv")}
    image_rows = {r["Image_name"]: r for r in _rows(lsp_dir / "Image_table.csv")}
    files = sorted((lsp_dir / "resized_DVM").rglob("*.jpg"))
    assert len(files) == 30 == len(image_rows)
    for f in files:
        maker, genmodel, year, colour, gid, adv_index, image_k = f.name.split("$$")
        assert f.parent.relative_to(lsp_dir / "resized_DVM").parts == (maker, genmodel, year, colour)
        assert image_k.startswith("image_") and image_k.endswith(".jpg")
        ad = ads[f"{gid}$${adv_index}"]
        m = by_gid[gid]
        assert (ad["Maker"], ad["Genmodel"], ad["Reg_year"], ad["Color"]) == (maker, genmodel, year, colour)
        assert [int(ad[k]) for k in ("Height", "Width", "Length")] == [
            round(1000 * m.height_m), round(1000 * m.width_m), round(1000 * m.length_m)]  # fmt: skip
        row = image_rows[f.name]
        assert row["Genmodel_ID"] == gid and row["Image_ID"].rsplit("$$", 1)[0] == f"{gid}$${adv_index}"
        assert int(row["Predicted_viewpoint"]) in range(0, 360, 45)
    img = np.asarray(Image.open(files[0]))
    assert img.shape == (300, 300, 3)
    assert (img[:3, :3] > 245).all() or (img[-3:, -3:] > 245).all()  # white letterbox corners


def test_lsp_synth_loads_through_the_dvm_car_reader(lsp_dir: Path) -> None:
    records = load_records(lsp_dir)
    assert len(records) == 30
    by_gid = {m.genmodel_id: m for m in catalogue()}
    for r in records:
        m = by_gid[r.genmodel_id]
        assert (r.height_m, r.width_m, r.length_m) == pytest.approx(m.dims_m, abs=1e-9)
        assert r.viewpoint is not None


def test_lsp_synth_shows_only_its_catalogue_part(lsp_dir: Path) -> None:
    train_ids = {m.genmodel_id for m in catalogue_part("train")}
    ads = _rows(lsp_dir / "Ad_table.csv")
    assert ads and {a["Genmodel_ID"] for a in ads} <= train_ids
    assert len(_rows(lsp_dir / "Basic_table.csv")) == len(catalogue())  # every model is listed
    assert json.loads((lsp_dir / "lsp_synth_config.json").read_text())["catalogue_part"] == "train"
    test_ids = {m.model_id for m in catalogue_part("test")}
    adverts = lsp_synth.plan_adverts(60, seed=1, part="test")
    assert {a.model_id for a in adverts} <= test_ids and len({a.model_id for a in adverts}) > 5
    assert {a.model_id for a in lsp_synth.plan_adverts(600, seed=1, part="all")} - test_ids
    first = {m.model_id for m in catalogue_part("train", 1)}
    assert {a.model_id for a in lsp_synth.plan_adverts(1000, seed=1, edition=1)} == first


def test_lsp_synth_edition_1_replays_the_first_catalogue(tmp_path: Path) -> None:
    args = ["--out", str(tmp_path), "--images", "3", "--size", "32", "--catalogue-edition", "1"]
    assert lsp_synth.main(args) == 0
    assert len(_rows(tmp_path / "Basic_table.csv")) == len(catalogue(1)) == 154
    assert json.loads((tmp_path / "lsp_synth_config.json").read_text())["catalogue_edition"] == 1
    with pytest.raises(SystemExit):
        lsp_synth.main(["--out", str(tmp_path / "x"), "--catalogue-edition", "9"])


def test_lsp_synth_is_byte_reproducible(lsp_dir: Path, tmp_path: Path) -> None:
    assert lsp_synth.main(["--out", str(tmp_path), *LSP_ARGS]) == 0
    assert tree_bytes(tmp_path) == tree_bytes(lsp_dir)


def test_fumet_synth_is_byte_reproducible(fumet_dir: Path, tmp_path: Path) -> None:
    assert fumet_synth.main(["--out", str(tmp_path), *FUMET_ARGS]) == 0
    a, b = tree_bytes(tmp_path), tree_bytes(fumet_dir)
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []


def test_fumet_synth_layout_and_splits(fumet_dir: Path) -> None:
    # Two camera heights -> two rigs (dates); sequences 0 and 2 share the first.
    assert sorted(p.name for p in fumet_dir.glob("2030_*")) == ["2030_01_01", "2030_01_02"]
    assert (
        fumet_dir / "2030_01_01/2030_01_01_drive_0002_sync/camera_height.txt"
    ).read_text().strip() == "1.250000"
    calib = (fumet_dir / "2030_01_01/calib_cam_to_cam.txt").read_text()
    for key in ("K_02:", "S_rect_02:", "R_rect_02:", "P_rect_02:", "P_rect_03:"):
        assert key in calib
    drive = fumet_dir / "2030_01_02/2030_01_02_drive_0001_sync"
    assert len(list((drive / "image_02/data").glob("*.jpg"))) == 12
    img = np.asarray(Image.open(drive / "image_02/data/0000000000.jpg"))
    assert img.shape == (96, 320, 3)
    f = np.load(drive / "heights_segms_with_road_320x96_02/0000000003.npz")
    assert f["segms"].dtype == np.uint8 and f["segms"].shape == (96, 320)
    ids = sorted(set(np.unique(f["segms"])) - {0, 100})
    assert ids == list(range(1, len(f["heights"]) + 1))
    depth = np.load(drive / "depth_gt_02/0000000003.npy")
    assert depth.dtype == np.float32 and depth.shape == (96, 320) and (depth == 0).any() and depth.max() > 20
    splits = {
        s: (fumet_dir / f"splits/synth/{s}_files.txt").read_text().splitlines()
        for s in ("train", "val", "test")
    }
    assert all(splits.values())
    frames_of: dict[str, set[int]] = {}
    for s, lines in splits.items():
        for line in lines:
            folder, frame, side = line.split()
            assert side == "l" and (fumet_dir / folder / "image_02/data" / f"{int(frame):010d}.jpg").is_file()
            frames_of.setdefault(s + folder, set()).add(int(frame))
    for key, frames in frames_of.items():
        if key.startswith("train"):
            assert all(0 < f < 11 for f in frames)  # both neighbours exist


def test_kitti_object_labels_round_trip_and_match_instance_maps(fumet_dir: Path, tmp_path: Path) -> None:
    root = fumet_dir / "kitti_object/training"
    names = sorted(p.stem for p in (root / "label_2").glob("*.txt"))
    assert names == ["000000", "000001", "000002"]
    meta = json.loads((fumet_dir / "kitti_object/meta.json").read_text())
    seen_difficulties = set()
    for name, fmeta in zip(names, meta["frames"], strict=True):
        lines = (root / "label_2" / f"{name}.txt").read_text().splitlines()
        objs = read_label(root / "label_2" / f"{name}.txt")
        assert all(len(line.split()) == 15 for line in lines)
        assert [format_label_line(o) for o in objs] == lines  # parse -> format reproduces the file
        write_label(tmp_path / "x.txt", objs)
        assert read_label(tmp_path / "x.txt") == objs
        inst = read_instance_map(root / "instance_2" / f"{name}.png")
        img = np.asarray(Image.open(root / "image_2" / f"{name}.png"))
        assert inst.dtype == np.uint16 and inst.shape == img.shape[:2] == (188, 621)
        assert int(inst.max()) == len(objs)
        for i, (o, om) in enumerate(zip(objs, fmeta["objects"], strict=True)):
            m = inst == i + 1
            assert int(m.sum()) == om["visible_px"]
            v, u = np.nonzero(m)
            assert o.bbox == (float(u.min()), float(v.min()), float(u.max()), float(v.max()))
            assert o.type == "Car" and 0 <= o.occluded <= 3 and 0.0 <= o.truncated <= 1.0
            seen_difficulties.add(difficulty(o))
        calib = read_calib(root / "calib" / f"{name}.txt")
        assert set(calib) == {"P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"}
        assert calib["P2"][0, 0] == pytest.approx(721.5377 * 621 / 1242)
    assert {"easy", "moderate"} <= seen_difficulties


def test_kitti_object_set_uses_test_models_and_counts_levels(fumet_dir: Path) -> None:
    meta = json.loads((fumet_dir / "kitti_object/meta.json").read_text())
    config = json.loads((fumet_dir / "fumet_synth_config.json").read_text())
    assert meta["catalogue_part"] == config["catalogue_part"] == "test"
    assert config["sequences_catalogue_part"] == "all"
    assert meta["catalogue_edition"] == config["catalogue_edition"] == 2
    assert config["sequences_catalogue_edition"] == fumet_synth.SEQUENCE_EDITION == 1
    test_ids = {m.model_id for m in catalogue_part("test")}
    objects = [o for f in meta["frames"] for o in f["objects"]]
    assert objects and {o["model_id"] for o in objects} <= test_ids
    # Levels in meta.json are the benchmark's rule applied to the written labels.
    root = fumet_dir / "kitti_object/training/label_2"
    for f in meta["frames"]:
        labels = read_label(root / f"{f['frame']}.txt")
        assert [tuple(o["levels"]) for o in f["objects"]] == [difficulty_levels(o) for o in labels]
    counts = meta["cars_by_level"]
    assert counts == config["kitti_object_cars_by_level"] and counts["all"] == len(objects)
    assert counts["easy"] <= counts["moderate"] <= counts["hard"] <= counts["all"]
    with pytest.raises(SystemExit):
        fumet_synth.main(["--out", str(fumet_dir / "x"), "--catalogue-part", "val"])


def test_kitti_object_occlusion_and_truncation_from_the_render() -> None:
    """A car hidden behind another gets an occlusion level; a car cut by the image edge a truncation."""
    world = make_world(np.random.default_rng(4), -20.0, 120.0, seed=3, curvy=False)
    w, h = 320, 96
    cam = Camera.on_road(kitti_intrinsics(w, h), w, h, 0.0, 0.0, 1.6, 0.0, 0.0)
    m = catalogue()[10]

    def car(z: float, d: float, k: int) -> PlacedCar:
        x, zz = world.road.point(z, d)
        return PlacedCar(m, m.palette[0], x, zz, float(world.road.heading(z)), k)

    # Straight ahead at 12 m and 20 m (the nearer hides most of the farther); one beside the camera.
    cars = [car(12.0, 0.0, 1), car(20.0, 1.3, 2), car(5.0, 4.0, 3)]
    render = render_scene(world, cars, cam)
    labels = {lc.car.track_id: lc.obj for lc in label_render(render, cam)}
    assert labels[1].occluded == 0 and labels[1].truncated == 0.0
    vis, amodal = int(render.visible[1].sum()), int(render.amodal[1].sum())
    assert 0.4 < 1 - vis / amodal <= 0.8  # hidden fraction of its unoccluded mask
    assert labels[2].occluded == 2 and labels[2].truncated == 0.0
    assert 0.15 < labels[3].truncated < 1.0 and labels[3].truncated == truncation(cars[2], cam)
    assert "moderate" not in difficulty_levels(labels[2]) and "easy" not in difficulty_levels(labels[3])
    assert occlusion_level(100, 100) == 0 and occlusion_level(70, 100) == 1 and occlusion_level(0, 100) == 3


def test_kitti_label_parser_rejects_bad_lines_and_rates_difficulty() -> None:
    obj = KittiObject(
        "Car", 0.1, 1, -1.2, (10.0, 20.0, 110.0, 60.0), (1.5, 1.8, 4.2), (1.0, 1.6, 15.0), -1.25
    )
    assert parse_label_line(format_label_line(obj)) == obj
    assert difficulty(obj) == "moderate"
    assert difficulty(KittiObject("Car", 0.0, 0, 0.0, (0, 0, 10, 50), (1, 1, 1), (0, 0, 5), 0.0)) == "easy"
    assert difficulty(KittiObject("Car", 0.6, 0, 0.0, (0, 0, 10, 50), (1, 1, 1), (0, 0, 5), 0.0)) is None
    with pytest.raises(ValueError, match="15 or 16 fields"):
        parse_label_line("Car 0 0 0 1 2 3")
    with pytest.raises(ValueError, match="non-numeric"):
        parse_label_line("Car x 0 0 1 2 3 4 1 1 1 0 0 5 0")


def test_kitti_object_set_reads_through_the_benchmark_reader(fumet_dir: Path) -> None:
    kitti_object = pytest.importorskip("lsp.data.kitti_object")
    samples = list(kitti_object.iter_car_samples(fumet_dir / "kitti_object"))
    n_lines = sum(len(read_label(p)) for p in (fumet_dir / "kitti_object/training/label_2").glob("*.txt"))
    assert len(samples) == n_lines > 0
    dims = {m.dims_m for m in catalogue()}
    for s in samples:
        assert s.mask_source.name == "INSTANCE_MAP"
        assert tuple(s.dims_hwl_m) in dims
        assert s.mask.shape == s.image.shape[:2] and s.mask.any()


@pytest.mark.parametrize("main", [lsp_synth.main, fumet_synth.main])
def test_clis_show_help_with_defaults(
    main: Callable[[list[str]], int], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "--seed" in out and "(default: 0)" in out


def test_levels_are_judged_on_the_label_as_written() -> None:
    from synth.kitti_object_synth import written_levels

    # 39.996 px and 0.1504 are written 40.00 and 0.15: Easy's bounds, inclusive, as a reader sees them.
    obj = KittiObject("Car", 0.1504, 0, 0.0, (10.0, 10.0, 60.0, 49.996), (1.5, 1.7, 4.0), (0, 1.6, 10), 0.0)
    assert "easy" not in difficulty_levels(obj)
    assert written_levels(obj) == difficulty_levels(read_back := parse_label_line(format_label_line(obj)))
    assert "easy" in written_levels(obj) and read_back.truncated == 0.15
