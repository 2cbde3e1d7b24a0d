"""Exactness of the synthetic world: the road is a plane at the camera height, cars reach their heights."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from synth.camera import Camera, kitti_intrinsics
from synth.carshape import build_solids
from synth.catalogue import (
    BODY_TYPES,
    EDITIONS,
    LATEST_EDITION,
    PARTS,
    catalogue,
    catalogue_part,
    get_model,
    model_part,
)
from synth.scene import LANE_HALF_M, ROAD_HALF_M, PlacedCar, make_world, render_scene


def backproject(depth: np.ndarray, K: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) of the masked pixels: P = D * K^-1 [u, v, 1]."""
    v, u = np.nonzero(mask)
    rays = np.linalg.inv(K) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64)
    return (rays * depth[v, u]).T


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane: unit normal pointing up (camera y is down) and the origin's distance to it."""
    c = points.mean(0)
    n = np.linalg.svd(points - c, full_matrices=False)[2][-1]
    if n[1] > 0:
        n = -n
    return n, float(-n @ c)  # height of the camera above the plane


def read_p_rect_02(calib: Path) -> np.ndarray:
    for line in calib.read_text().splitlines():
        if line.startswith("P_rect_02:"):
            return np.array([float(v) for v in line.split()[1:]]).reshape(3, 4)[:, :3]
    raise AssertionError(f"no P_rect_02 in {calib}")


def test_catalogue_is_large_varied_and_plausible() -> None:
    models = catalogue()
    assert len(models) >= 150
    assert {m.body_type for m in models} == set(BODY_TYPES)
    assert [m.model_id for m in models] == list(range(1, len(models) + 1))
    assert len({m.genmodel_id for m in models}) == len(models)
    for m in models:
        assert 1.2 <= m.height_m <= 2.0 and 1.6 <= m.width_m <= 2.1 and 3.0 <= m.length_m <= 5.5, m
        assert 0.30 <= m.wheel_radius_m <= 0.38, m
        assert m.clearance_m < m.beltline_m < m.height_m
    assert catalogue() == models  # deterministic
    with pytest.raises(KeyError, match="not in the catalogue"):
        get_model(len(models) + 1)


def test_catalogue_parts_hold_out_models_of_every_body_type() -> None:
    train, test, everything = (catalogue_part(p) for p in PARTS)
    assert everything == catalogue()
    assert {m.model_id for m in train} | {m.model_id for m in test} == {m.model_id for m in everything}
    assert not {m.model_id for m in train} & {m.model_id for m in test}
    assert len(test) >= 0.2 * len(everything) and len(train) >= 0.6 * len(everything)
    for body in BODY_TYPES:
        assert any(m.body_type == body for m in train) and any(m.body_type == body for m in test), body
    assert all(model_part(m.maker, m.model) == "test" for m in test)
    # The first twelve makers' models (ids 1..46) keep their ids and dimensions.
    assert (get_model(1).model, get_model(1).dims_m) == ("Piccola", (1.52, 1.69, 3.4))
    assert (get_model(46).model, get_model(46).dims_m) == ("Halo", (1.75, 1.8, 4.81))
    with pytest.raises(ValueError, match="one of train, test, all"):
        catalogue_part("val")


def test_each_edition_extends_the_last_without_moving_a_model() -> None:
    first, latest = catalogue(1), catalogue()
    assert len(first) == 154 and latest == catalogue(LATEST_EDITION) and len(latest) == 3 * len(first)
    assert latest[: len(first)] == first  # ids, dimensions, shapes and parts of edition 1 unchanged
    for part in ("train", "test"):
        assert catalogue_part(part, 1) == tuple(m for m in catalogue_part(part) if m.model_id <= 154)
    later = latest[len(first) :]
    assert {m.model.rsplit(" ", 1)[1] for m in later} == {"II", "III"}
    for m in later:  # a later generation keeps its body type; its size is drawn afresh
        base = next(b for b in first if (b.maker, b.model) == (m.maker, m.model.rsplit(" ", 1)[0]))
        assert m.body_type == base.body_type and m.dims_m != base.dims_m
    train = catalogue_part("train")
    # Many models per body type in training, so that an LSP cannot remember them one by one.
    assert min(sum(m.body_type == b for m in train) for b in BODY_TYPES) >= 30
    assert EDITIONS == (1, 2)
    with pytest.raises(ValueError, match="edition must be one of 1, 2, got 3"):
        catalogue(3)
    with pytest.raises(ValueError, match="edition must be one of"):
        catalogue_part("train", 0)


def test_solids_span_exactly_the_catalogue_box() -> None:
    for m in catalogue():
        s = build_solids(m)
        lo, hi = s.bounds[:, 0].min(0), s.bounds[:, 1].max(0)
        assert hi[0] - lo[0] == pytest.approx(m.width_m, abs=1e-9)
        assert -lo[1] == pytest.approx(m.height_m, abs=1e-9) and hi[1] == pytest.approx(0.0, abs=1e-9)
        assert hi[2] - lo[2] >= m.length_m - 1e-9 and lo[2] >= -m.length_m / 2 - 1e-9


@pytest.mark.parametrize("body", ["sedan", "van", "SUV", "sports"])
def test_fully_visible_car_top_is_its_catalogue_height(body: str) -> None:
    model = next(m for m in catalogue() if m.body_type == body)
    rng = np.random.default_rng(3)
    world = make_world(rng, -20.0, 120.0, seed=9)
    K = kitti_intrinsics(640, 192)
    z_cam = 0.0
    x, z = world.road.point(z_cam, LANE_HALF_M)
    cam = Camera.on_road(K, 640, 192, x, z, 1.65, float(world.road.heading(z_cam)), pitch_rad=0.01)
    cx, cz = world.road.point(9.0, LANE_HALF_M)
    car = PlacedCar(model, model.palette[0], cx, cz, float(world.road.heading(9.0)) + 0.5, 1)
    r = render_scene(world, [car], cam)
    vis = r.visible[0]
    assert vis.sum() == r.amodal[0].sum() > 500  # nothing hides it
    assert not (vis[0].any() or vis[-1].any() or vis[:, 0].any() or vis[:, -1].any())  # not truncated
    n, cam_height = fit_plane(backproject(r.depth, K, r.road_mask))
    assert cam_height == pytest.approx(1.65, rel=1e-4)
    heights = backproject(r.depth, K, vis) @ n + cam_height
    assert heights.max() == pytest.approx(model.height_m, rel=0.02)
    assert heights.min() >= -1e-3  # nothing below the road


def test_road_pixels_back_project_to_a_plane_at_the_camera_height(fumet_dir: Path) -> None:
    drives = sorted(fumet_dir.glob("2030_*/*_sync"))
    assert len(drives) == 3
    for drive in drives:
        K = read_p_rect_02(drive.parent / "calib_cam_to_cam.txt")
        cam_h = float((drive / "camera_height.txt").read_text())
        for npz in sorted((drive / "heights_segms_with_road_320x96_02").glob("*.npz"))[::4]:
            segms = np.load(npz)["segms"]
            depth = np.load(drive / "depth_gt_02" / (npz.stem + ".npy"))
            road = segms == 100
            assert road.mean() > 0.05
            pts = backproject(depth, K, road)
            n, h = fit_plane(pts)
            assert h == pytest.approx(cam_h, rel=0.005), (npz, h, cam_h)
            assert np.abs(pts @ n + h).max() < 0.01 * cam_h  # every road pixel on the plane


def test_fully_visible_cars_in_sequences_reach_their_heights(fumet_dir: Path) -> None:
    checked = 0
    for drive in sorted(fumet_dir.glob("2030_*/*_sync")):
        K = read_p_rect_02(drive.parent / "calib_cam_to_cam.txt")
        doc = json.loads((drive / "cars.json").read_text())
        for fr in doc["frames"]:
            name = f"{fr['frame']:010d}"
            f = np.load(drive / "heights_segms_with_road_320x96_02" / f"{name}.npz")
            segms, heights = f["segms"], f["heights"]
            assert heights.dtype == np.float32 and len(heights) == len(fr["cars"])
            depth = np.load(drive / "depth_gt_02" / f"{name}.npy")
            n, h = fit_plane(backproject(depth, K, segms == 100))
            for car, true_h in zip(fr["cars"], heights, strict=True):
                assert car["h"] == pytest.approx(float(true_h))
                mask = segms == car["id"]
                border = mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any()
                if car["visible_px"] != car["amodal_px"] or border or car["visible_px"] < 300:
                    continue
                top = (backproject(depth, K, mask) @ n + h).max()
                # Pixel centres sample the roof: the top may sit up to one pixel (z / fy metres) low.
                pixel_m = float(depth[mask].max()) / K[1, 1]
                assert top <= car["h"] * 1.02, (drive, name, car)
                assert top >= car["h"] - max(0.02 * car["h"], pixel_m), (drive, name, car, pixel_m)
                checked += 1
    assert checked >= 3


def test_depth_is_z_depth_of_the_box(fumet_dir: Path) -> None:
    """Car pixels lie inside the car's 3-D box given in cars.json (camera frame)."""
    drive = sorted(fumet_dir.glob("2030_*/*_sync"))[0]
    K = read_p_rect_02(drive.parent / "calib_cam_to_cam.txt")
    doc = json.loads((drive / "cars.json").read_text())
    fr = next(fr for fr in doc["frames"] if fr["cars"])
    name = f"{fr['frame']:010d}"
    segms = np.load(drive / "heights_segms_with_road_320x96_02" / f"{name}.npz")["segms"]
    depth = np.load(drive / "depth_gt_02" / f"{name}.npy")
    for car in fr["cars"]:
        pts = backproject(depth, K, segms == car["id"])
        R = np.array(car["R_cam_car"])
        local = (pts - np.array(car["bottom_centre_cam_m"])) @ R  # car frame: x right, y down, z forward
        tol = 1e-3
        assert np.abs(local[:, 0]).max() <= car["w"] / 2 + tol
        assert np.abs(local[:, 2]).max() <= car["l"] / 2 + tol
        assert local[:, 1].min() >= -car["h"] - tol and local[:, 1].max() <= tol
        fwd = R[:, 2]
        assert math.atan2(-fwd[2], fwd[0]) == pytest.approx(car["rotation_y"], abs=1e-5)


def test_sequences_have_parked_cars_and_frames_without_cars(fumet_dir: Path) -> None:
    counts = []
    for drive in sorted(fumet_dir.glob("2030_*/*_sync")):
        doc = json.loads((drive / "cars.json").read_text())
        a, b = doc["clear_frames"]
        assert b > a
        for fr in doc["frames"]:
            counts.append(len(fr["cars"]))
            if a <= fr["frame"] < b:
                assert fr["cars"] == []
    assert max(counts) >= 2 and min(counts) == 0
    assert ROAD_HALF_M > LANE_HALF_M


@pytest.mark.parametrize("factor", [2, 3])
def test_supersampled_camera_tiles_each_pixel_with_its_sub_rays(factor: int) -> None:
    from synth.scene import supersampled_camera

    K = kitti_intrinsics(64, 32)
    cam = Camera.on_road(K, 64, 32, 0.0, 0.0, 1.5, 0.1, 0.02)
    fine = supersampled_camera(cam, factor)
    assert (fine.width_px, fine.height_px) == (64 * factor, 32 * factor)
    coarse_rays = cam.pixel_rays()
    sub = fine.pixel_rays().reshape(32, factor, 64, factor, 3)
    # Rays are affine in (u, v): the mean of a block's sub-rays is the pixel-centre ray, and the
    # block spans exactly one pixel (corner sub-rays half a sub-pixel inside the pixel's edges).
    np.testing.assert_allclose(sub.mean(axis=(1, 3)), coarse_rays, atol=1e-12)
    du_px = (sub[:, 0, :, -1, 0] - sub[:, 0, :, 0, 0]) * K[0, 0]
    np.testing.assert_allclose(du_px, (factor - 1) / factor, atol=1e-9)
    with pytest.raises(ValueError, match="factor"):
        supersampled_camera(cam, 0)


def test_supersampling_changes_colour_only() -> None:
    world = make_world(np.random.default_rng(4), -20.0, 120.0, seed=3)
    K = kitti_intrinsics(160, 48)
    x, z = world.road.point(0.0, LANE_HALF_M)
    cam = Camera.on_road(K, 160, 48, x, z, 1.6, float(world.road.heading(0.0)), 0.01)
    cx, cz = world.road.point(12.0, LANE_HALF_M)
    car = PlacedCar(catalogue()[0], catalogue()[0].palette[0], cx, cz, float(world.road.heading(12.0)), 1)
    plain, smooth = render_scene(world, [car], cam), render_scene(world, [car], cam, supersample=2)
    np.testing.assert_array_equal(plain.depth, smooth.depth)
    np.testing.assert_array_equal(plain.road_mask, smooth.road_mask)
    np.testing.assert_array_equal(plain.visible, smooth.visible)
    assert smooth.image.shape == plain.image.shape and not np.array_equal(smooth.image, plain.image)
    diff = np.abs(smooth.image.astype(int) - plain.image.astype(int))
    assert diff.mean() < 8  # the same scene, filtered
    # Fine texture averages out: less pixel-to-pixel variation on the road.
    road = plain.road_mask[:, 1:] & plain.road_mask[:, :-1]

    def grad(img: np.ndarray) -> float:
        return float(np.abs(np.diff(img.astype(float).mean(-1), axis=1))[road].mean())

    assert grad(smooth.image) < grad(plain.image)


def test_test_frames_span_every_sequence_and_never_touch_training() -> None:
    from synth.fumet_synth import frame_parts, plan_sequences, split_lines

    plans = plan_sequences(3, 240, 0, [1.4, 1.9])
    parts = frame_parts(240)
    assert parts.count("test") == 48 and parts.count("val") == 24
    lines = split_lines(plans)
    by_part = {k: {(ln.split()[0], int(ln.split()[1])) for ln in v} for k, v in lines.items()}
    assert not by_part["train"] & by_part["test"]
    for folder, f in by_part["train"]:
        assert (folder, f - 1) not in by_part["test"] and (folder, f + 1) not in by_part["test"]
    for p in plans:
        test_frames = sorted(f for folder, f in by_part["test"] if folder == f"{p.date}/{p.drive}")
        assert test_frames[0] < 60 and test_frames[-1] > 180  # spread over the whole sequence
    no_cars = {p.index: dict.fromkeys(range(240), 0) for p in plans}
    # A sequence none of whose test frames shows a car keeps them all rather than none.
    assert split_lines(plans, no_cars)["test"] == lines["test"]
    assert split_lines(plans, no_cars, test_without_cars=True)["test"] == lines["test"]
    first = sorted(by_part["test"])[0]
    one_car = {p.index: dict.fromkeys(range(240), 0) for p in plans}
    one_car[0][first[1]] = 1  # sequence 0 shows a car in its first test frame only
    test = split_lines(plans, one_car)["test"]
    assert [ln for ln in test if ln.startswith(first[0])] == [f"{first[0]} {first[1]} l"]
    assert len(test) == 1 + 2 * 48
    short = frame_parts(12)
    assert short == ["train"] * 8 + ["test"] * 2 + ["val"] * 2
