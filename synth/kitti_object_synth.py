"""A KITTI-object-format evaluation set rendered from synthetic street scenes (exact labels).

Written under ``DIR`` (``fumet-synth --kitti-object N`` puts it at ``<out>/kitti_object``)::

    DIR/training/image_2/<frame:06d>.png     rendered RGB frames (default 1242 x 375, KITTI's size)
    DIR/training/label_2/<frame:06d>.txt     one KITTI label line per visible car (15 fields)
    DIR/training/calib/<frame:06d>.txt       P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo; P2 = [K | 0]
    DIR/training/instance_2/<frame:06d>.png  uint16 label map: value i + 1 = visible mask of label line i
    DIR/meta.json                            the catalogue part, the cars per difficulty level and per
                                             frame: camera height, model id / track / levels of each line

Label fields (see ``lsp.data.kitti_object``), computed from the render:
- type ``Car`` for every visible car (at least one visible pixel; no DontCare lines);
- truncated = 1 - area(amodal box clipped to the image) / area(amodal box), the amodal box being
  the 2-D extent of the projected 3-D box corners (1.0 when a corner lies behind the camera);
- occluded from the hidden fraction f = 1 - visible / amodal pixels inside the image (amodal =
  the car rendered ignoring the other cars): 0 if f <= 0.05, 1 if f <= 0.40, 2 if f <= 0.80, else 3;
- bbox = the visible mask's extent in the image (x1 = leftmost, x2 = rightmost pixel column, y1/y2
  likewise; KITTI's boxes are the visible extent clipped to the image);
- h w l = the catalogue dimensions; x y z = bottom centre of the box in the camera frame;
  rotation_y and alpha as KITTI defines them. The camera has no pitch or roll here, so the box is
  exactly a KITTI box (a rotation about the camera y axis).

Cars come from one part of one edition of the catalogue (``synth.catalogue.catalogue_part``;
``fumet-synth`` defaults to ``test`` of the latest edition, the models held out of ``lsp-synth``'s
default training set).

Difficulty is KITTI's rule (``lsp.data.kitti_object.difficulty_levels``, the same function the LSP
table uses), applied to these labels: Easy needs a box of at least 40 px, occlusion level 0 and
truncation <= 0.15; Moderate 25 px, level <= 1, <= 0.30; Hard 25 px, level <= 2, <= 0.50 (cumulative).

Scenes are denser than the driving sequences (parked rows seen obliquely, lane traffic, cars at the
image edge close to the camera), so Easy, Moderate and Hard are all populated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from tqdm import tqdm

from lsp.data.kitti_object import (
    DIFFICULTIES,
    KittiObject,
    difficulty_levels,
    format_label_line,
    observation_angle,
    parse_label_line,
    write_calib,
    write_instance_map,
    write_label,
)
from synth.camera import Camera, kitti_intrinsics
from synth.carshape import box_corners
from synth.catalogue import LATEST_EDITION, catalogue_part
from synth.io import save_json
from synth.scene import LANE_HALF_M, ROAD_HALF_M, PlacedCar, SceneRender, make_world, render_scene

OCCLUSION_LEVELS = (0.05, 0.40, 0.80)


@dataclass(frozen=True)
class LabelledCar:
    """One label_2 line and the car it describes."""

    obj: KittiObject
    car: PlacedCar
    visible: np.ndarray


def occlusion_level(visible_px: int, amodal_px: int) -> int:
    """KITTI-style occlusion level 0..3 from the hidden fraction of the car's in-image pixels."""
    if amodal_px <= 0:
        return 3
    hidden = 1.0 - visible_px / amodal_px
    for level, limit in enumerate(OCCLUSION_LEVELS):
        if hidden <= limit:
            return level
    return 3


def truncation(car: PlacedCar, cam: Camera) -> float:
    """Fraction of the projected 3-D box's 2-D extent that lies outside the image."""
    corners = box_corners(car.model) @ car.R_world_car.T + car.t_world_car
    uv, z = cam.project(corners)
    if (z <= 0.1).any():
        return 1.0
    x0, y0 = uv.min(0)
    x1, y1 = uv.max(0)
    area = (x1 - x0) * (y1 - y0)
    cx0, cy0 = max(x0, 0.0), max(y0, 0.0)
    cx1, cy1 = min(x1, float(cam.width_px)), min(y1, float(cam.height_px))
    inside = max(cx1 - cx0, 0.0) * max(cy1 - cy0, 0.0)
    return float(np.clip(1.0 - inside / max(area, 1e-9), 0.0, 1.0))


def label_render(render: SceneRender, cam: Camera) -> list[LabelledCar]:
    """KITTI labels of every visible car, nearest first (camera must have no pitch/roll)."""
    out = []
    for i, car in enumerate(render.cars):
        vis = render.visible[i]
        if not vis.any():
            continue
        rows = np.flatnonzero(vis.any(axis=1))
        cols = np.flatnonzero(vis.any(axis=0))
        bottom = cam.to_camera(car.t_world_car[None])[0]
        fwd = (cam.R_world_cam.T @ car.R_world_car)[:, 2]
        ry = math.atan2(-fwd[2], fwd[0])
        m = car.model
        obj = KittiObject(
            type="Car",
            truncated=truncation(car, cam),
            occluded=occlusion_level(int(vis.sum()), int(render.amodal[i].sum())),
            alpha=observation_angle(ry, float(bottom[0]), float(bottom[2])),
            bbox=(float(cols[0]), float(rows[0]), float(cols[-1]), float(rows[-1])),
            dims_hwl_m=(m.height_m, m.width_m, m.length_m),
            location_m=(float(bottom[0]), float(bottom[1]), float(bottom[2])),
            rotation_y=ry,
        )
        out.append(LabelledCar(obj, car, vis))
    out.sort(key=lambda lc: lc.obj.location_m[2])
    return out


def plan_frame(
    index: int, seed: int, part: str = "test", edition: int = LATEST_EDITION
) -> tuple[Any, list[PlacedCar], float, float, float]:
    """(world, cars, camera height m, camera lateral offset m, camera z m) of evaluation frame ``index``.

    Cars are models of the catalogue part ``part`` (``train``, ``test`` or ``all``) of ``edition``.
    """
    rng = np.random.default_rng([seed, 1_000_003, index])
    world = make_world(rng, -30.0, 120.0, seed=int(rng.integers(1 << 30)))
    models = catalogue_part(part, edition)
    cam_h = float(rng.uniform(1.50, 1.85))
    cam_d = LANE_HALF_M + float(rng.normal(0, 0.15))
    cars: list[PlacedCar] = []

    def add(z: float, d: float, flipped: bool) -> None:
        m = models[int(rng.integers(len(models)))]
        x, zz = world.road.point(z, d)
        yaw = float(world.road.heading(z)) + (math.pi if flipped else 0.0) + float(rng.normal(0, 0.05))
        cars.append(PlacedCar(m, m.palette[int(rng.integers(len(m.palette)))], x, zz, yaw, len(cars) + 1))

    for side in (-1.0, 1.0):  # parked rows, tight spacing: occlusion seen obliquely
        z = float(rng.uniform(2.0, 6.0))
        while z < 65.0:
            if rng.random() < 0.75:
                add(z, side * (ROAD_HALF_M - float(rng.uniform(1.15, 1.4))), bool(rng.random() < 0.3))
            z += float(rng.uniform(5.2, 8.0))
    for _ in range(int(rng.integers(0, 3))):  # lane traffic ahead, same and opposite direction
        lane = LANE_HALF_M if rng.random() < 0.5 else -LANE_HALF_M
        add(float(rng.uniform(7.0, 45.0)), lane + float(rng.normal(0, 0.2)), lane < 0)
    # Drop lane cars that overlap another car's footprint.
    kept: list[PlacedCar] = []
    for c in cars:
        if all(
            np.hypot(c.x_m - k.x_m, c.z_m - k.z_m) > 0.55 * (c.model.length_m + k.model.length_m)
            for k in kept
        ):
            kept.append(c)
    return world, kept, cam_h, cam_d, 0.0


def _render_one(job: tuple[int, int, str, int, int, str, int]) -> dict[str, Any]:
    index, seed, out_dir, width, height, part, edition = job
    world, cars, cam_h, cam_d, cam_z = plan_frame(index, seed, part, edition)
    K = kitti_intrinsics(width, height)
    x, z = world.road.point(cam_z, cam_d)
    cam = Camera.on_road(K, width, height, x, z, cam_h, float(world.road.heading(cam_z)), 0.0)
    render = render_scene(world, cars, cam)
    labels = label_render(render, cam)
    root = Path(out_dir) / "training"
    name = f"{index:06d}"
    Image.fromarray(render.image).save(root / "image_2" / f"{name}.png", compress_level=6)
    write_label(root / "label_2" / f"{name}.txt", [lc.obj for lc in labels])
    write_calib(root / "calib" / f"{name}.txt", np.hstack([K, np.zeros((3, 1))]))
    write_instance_map(root / "instance_2" / f"{name}.png", [lc.visible for lc in labels], (height, width))
    return {
        "frame": name,
        "camera_height_m": round(cam_h, 6),
        "objects": [
            {
                "line": j,
                "model_id": lc.car.model.model_id,
                "genmodel_id": lc.car.model.genmodel_id,
                "track_id": lc.car.track_id,
                "visible_px": int(lc.visible.sum()),
                "levels": list(written_levels(lc.obj)),
            }
            for j, lc in enumerate(labels)
        ],
    }


def written_levels(obj: KittiObject) -> tuple[str, ...]:
    """KITTI difficulty levels of ``obj`` as its ``label_2`` line stores it (2 decimals): a truncation
    of 0.1504 is written 0.15, which Easy allows, so judging the unrounded value would disagree with
    every reader of the label by a car or two per set."""
    return difficulty_levels(parse_label_line(format_label_line(obj)))


def level_counts(meta_frames: list[dict[str, Any]]) -> dict[str, int]:
    """Cars per difficulty column (cumulative, as the LSP table counts them) and in all."""
    objects = [o for f in meta_frames for o in f["objects"]]
    counts = {level: sum(level in o["levels"] for o in objects) for level in DIFFICULTIES}
    counts["all"] = len(objects)
    return counts


def write_kitti_object(
    out: Path,
    n_frames: int,
    seed: int,
    width: int = 1242,
    height: int = 375,
    workers: int = 1,
    part: str = "test",
    edition: int = LATEST_EDITION,
) -> dict[str, int]:
    """Render ``n_frames`` evaluation frames of catalogue part ``part`` into ``out`` (layout in the
    module docstring); returns the cars per difficulty column (``level_counts``)."""
    catalogue_part(part, edition)  # a bad part or edition fails here, before any rendering
    for sub in ("image_2", "label_2", "calib", "instance_2"):
        (out / "training" / sub).mkdir(parents=True, exist_ok=True)
    jobs = [(i, seed, str(out), width, height, part, edition) for i in range(n_frames)]
    if workers > 1:
        with get_context("spawn").Pool(workers) as pool:
            meta = list(
                tqdm(pool.imap(_render_one, jobs), total=len(jobs), desc="kitti-object", unit="frame")
            )
    else:
        meta = [_render_one(j) for j in tqdm(jobs, desc="kitti-object", unit="frame")]
    counts = level_counts(meta)
    save_json(
        out / "meta.json",
        {
            "image_size_wh": [width, height],
            "catalogue_part": part,
            "catalogue_edition": edition,
            "cars_by_level": counts,
            "frames": meta,
        },
    )
    return counts
