"""``fumet-synth``: driving sequences with exact ground truth in the KITTI raw layout.

Layout written under ``--out DIR`` (W x H = ``--width`` x ``--height``, default 640 x 192)::

    DIR/<date>/calib_cam_to_cam.txt          KITTI format; P_rect_02 holds the rendered K
    DIR/<date>/<date>_drive_<XXXX>_sync/
        image_02/data/<frame:010d>.jpg        rendered frames (camera 2 = the rendered camera)
        heights_segms_with_road_<W>x<H>_02/<frame:010d>.npz
                                              segms: uint8 (H, W), 0 background, 1..99 visible cars
                                              (id 1 = nearest), 100 road; heights: float32 (n,) true
                                              height in metres of car ids 1..n
        depth_gt_02/<frame:010d>.npy          float32 (H, W) z-depth in metres, 0 where no surface
        camera_height.txt                     camera height above the road in metres
        cars.json                             per frame: camera pose and pitch, and each car's segms id,
                                              track id, model, dimensions, 3-D box (bottom centre in
                                              the camera frame, rotation_y, R_cam_car), pixel counts
    DIR/splits/synth/{train,val,test}_files.txt   lines "<date>/<drive> <frame> l" (Monodepth2 style)
    DIR/fumet_synth_config.json               the arguments and the rig of every sequence

Each distinct camera height is one rig: its sequences share a date folder (2030_01_01, 2030_01_02,
... in the order of ``--camera-heights``), one drive per sequence. Sequence k uses camera height
``heights[k % len(heights)]``. The camera drives in the right lane at about 1 m per frame along a
gently curving road (radius >= ~250 m), with a small pitch that varies slowly; cars are parked on both
sides, oncoming cars pass and a lead car may pull away. Sequences of 10 frames or more end with a
stretch (the last 15 %, at least 2 frames) where no car is in view: by then every parked car has been
passed and every oncoming car has gone by, so some frames show no car. Cars farther than 100 m are
not rendered.

Splits (``split_lines``): a sequence of 20 frames or more is cut into consecutive chunks of
``chunk_frames(F)`` frames (F // 10, clamped to 2..12); chunk c goes to test when c % 5 == 3, to val
when c % 10 == 1, else to train. So test frames are spread over the whole length of every sequence
and every rig. Shorter sequences are split in order: the first 70 % train, the next 15 % test, the
rest val. Train frames need both neighbours -1 and +1 in the sequence and neither may be a test
frame (no training step sees a test frame, even as a source); val frames need both neighbours; test
lists its frames that show at least one car (``--test-without-cars`` lists them all; a sequence
whose test frames all show no car lists them all too, rather than none).

Colour is anti-aliased by default: ``--supersample S`` casts S x S rays per pixel and box-filters
them (``synth.scene.render_scene``); depth and masks are exact at the pixel centres.

``--kitti-object N`` also writes N frames of a KITTI-object-format evaluation set (see
``synth.kitti_object_synth``) whose cars come from ``--catalogue-part`` (default ``test``: the car
models ``lsp-synth`` holds out of its default training set) of ``--catalogue-edition`` (default the
latest). The driving sequences always draw from every model of edition 1 (``SEQUENCE_EDITION``: the
worlds of every FUMET report stay as they were when the catalogue grew); the config JSON records
parts and editions. Same arguments and seed give
byte-identical files.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from lsp.cli import HelpFormatter, configure_logging
from synth.camera import Camera, kitti_intrinsics
from synth.catalogue import EDITIONS, LATEST_EDITION, PARTS, catalogue, check_edition, get_model
from synth.io import rounded, save_jpeg, save_json, save_npz
from synth.scene import (
    LANE_HALF_M,
    MAX_CAR_DISTANCE_M,
    ROAD_HALF_M,
    PlacedCar,
    SceneRender,
    World,
    make_world,
    render_scene,
)

LOG = logging.getLogger("fumet-synth")
DEFAULT_SUPERSAMPLE = 2  # rays per pixel side of a colour frame (--supersample)
ROAD_ID = 100
MAX_CARS = 99
STEREO_BASELINE_M = 0.54
CAM2_OFFSET_M = 0.06
CLEAR_MIN_FRAMES = 10


@dataclass(frozen=True)
class CarTrack:
    """A car's motion: at frame f it is at along-road z = z0 + v f, lateral offset d, heading offset."""

    model_id: int
    colour: str
    z0_m: float
    speed_m_per_frame: float
    lateral_m: float
    flipped: bool
    yaw_jitter_rad: float
    track_id: int

    def at(self, world: World, frame: int) -> PlacedCar:
        z = self.z0_m + self.speed_m_per_frame * frame
        x, zz = world.road.point(z, self.lateral_m)
        yaw = float(world.road.heading(z)) + (math.pi if self.flipped else 0.0) + self.yaw_jitter_rad
        return PlacedCar(get_model(self.model_id), self.colour, x, zz, yaw, self.track_id)


@dataclass(frozen=True)
class SequencePlan:
    """Everything that defines one rendered sequence (derived from the seed, identical in every worker)."""

    index: int
    date: str
    drive: str
    camera_height_m: float
    frames: int
    world: World
    tracks: tuple[CarTrack, ...]
    cam_speed_m_per_frame: float
    pitch0_rad: float
    clear_frames: tuple[int, int]  # [start, end) with no car in view; (0, 0) when none


def _rig_dates(heights: Sequence[float]) -> dict[float, str]:
    distinct: list[float] = []
    for h in heights:
        if h not in distinct:
            distinct.append(h)
    return {h: f"2030_01_{i + 1:02d}" for i, h in enumerate(distinct)}


#: The catalogue edition the driving sequences' traffic comes from. Pinned to the first: a grown
#: catalogue would redraw every world, and with it every FUMET figure measured on them.
SEQUENCE_EDITION = 1


def _add_track(
    tracks: list[CarTrack],
    rng: np.random.Generator,
    z0_m: float,
    speed: float,
    lateral_m: float,
    flipped: bool,
    jitter_rad: float,
) -> None:
    """Append a track of a random catalogue model in a random colour of its palette."""
    models = catalogue(SEQUENCE_EDITION)
    m = models[int(rng.integers(len(models)))]
    colour = m.palette[int(rng.integers(len(m.palette)))]
    tracks.append(CarTrack(m.model_id, colour, z0_m, speed, lateral_m, flipped, jitter_rad, len(tracks) + 1))


def plan_sequences(n_sequences: int, frames: int, seed: int, heights: Sequence[float]) -> list[SequencePlan]:
    """Plan every sequence: rig, road, buildings and car tracks (pure function of the arguments)."""
    dates = _rig_dates(heights)
    drive_count: dict[str, int] = {}
    plans = []
    for k in range(n_sequences):
        h = heights[k % len(heights)]
        date = dates[h]
        drive_count[date] = drive_count.get(date, 0) + 1
        drive = f"{date}_drive_{drive_count[date]:04d}_sync"
        rng = np.random.default_rng([seed, k])
        speed = float(rng.uniform(0.9, 1.1))
        z_end = speed * frames
        world = make_world(rng, -20.0, z_end + 140.0, seed=int(rng.integers(1 << 30)))
        if frames >= CLEAR_MIN_FRAMES:
            n_clear = max(2, round(0.15 * frames))
            clear = (frames - n_clear, frames)
        else:
            clear = (0, 0)
        has_clear = clear[1] > clear[0]
        tracks: list[CarTrack] = []

        # Parked cars on both sides; with a clear stretch, only where the camera has passed them by then
        # (a parked car whose centre is behind the camera is out of the field of view).
        z_limit = speed * clear[0] - 2.5 if has_clear else z_end + MAX_CAR_DISTANCE_M
        for side in (-1.0, 1.0):
            z = -8.0 + float(rng.uniform(0, 6))
            while z < z_limit:
                gap = float(rng.uniform(5.5, 9.0))
                if rng.random() < 0.7:
                    d = side * (ROAD_HALF_M - float(rng.uniform(1.15, 1.45)))
                    flipped = bool(rng.random() < (0.5 if side < 0 else 0.15))
                    _add_track(tracks, rng, z, 0.0, d, flipped, float(rng.normal(0, 0.04)))
                z += gap + float(rng.uniform(0, 12.0)) * (rng.random() < 0.4)
        # Oncoming cars pass the camera at frame f_pass (and are out of view after it).
        for _ in range(int(rng.integers(1, 4))):
            v = float(rng.uniform(0.6, 1.3))
            window = MAX_CAR_DISTANCE_M / (v + speed)
            f_pass = float(rng.uniform(0, (clear[0] if has_clear else frames + window)))
            z0 = speed * f_pass + v * f_pass
            _add_track(tracks, rng, z0, -v, -LANE_HALF_M + float(rng.normal(0, 0.15)), True, 0.0)
        # A lead car pulling away, if it is out of range before the clear stretch.
        if rng.random() < 0.6:
            gap0 = float(rng.uniform(9.0, 25.0))
            rel = float(rng.uniform(0.25, 0.7))
            if not has_clear or (MAX_CAR_DISTANCE_M - gap0) / rel < clear[0]:
                _add_track(
                    tracks, rng, gap0, speed + rel, LANE_HALF_M + float(rng.normal(0, 0.1)), False, 0.0
                )
        plans.append(
            SequencePlan(
                k,
                date,
                drive,
                h,
                frames,
                world,
                tuple(tracks),
                speed,
                float(rng.uniform(-0.01, 0.015)),
                clear,
            )
        )
    return plans


def frame_camera(plan: SequencePlan, frame: int, K: np.ndarray, width: int, height: int) -> Camera:
    """The camera of one frame: right lane, road heading plus a small sway, slowly varying pitch."""
    z = plan.cam_speed_m_per_frame * frame
    d = LANE_HALF_M + 0.15 * math.sin(frame / 23.0 + plan.index)
    x, zz = plan.world.road.point(z, d)
    heading = float(plan.world.road.heading(z)) + 0.01 * math.sin(frame / 17.0 + 2 * plan.index)
    pitch = plan.pitch0_rad + 0.004 * math.sin(frame / 11.0 + plan.index)
    return Camera.on_road(K, width, height, x, zz, plan.camera_height_m, heading, pitch)


def car_record(car: PlacedCar, cam: Camera, seg_id: int, render: SceneRender, index: int) -> dict[str, Any]:
    """The JSON record of one car in one frame (3-D box in the camera frame)."""
    R_cam_car = cam.R_world_cam.T @ car.R_world_car
    bottom = cam.to_camera(car.t_world_car[None])[0]
    fwd = R_cam_car[:, 2]
    rotation_y = math.atan2(-fwd[2], fwd[0])  # KITTI: length axis (cos ry, 0, -sin ry)
    m = car.model
    return {
        "id": seg_id,
        "track_id": car.track_id,
        "model_id": m.model_id,
        "genmodel_id": m.genmodel_id,
        "maker": m.maker,
        "model": m.model,
        "body_type": m.body_type,
        "colour": car.colour,
        "h": m.height_m,
        "w": m.width_m,
        "l": m.length_m,
        "bottom_centre_cam_m": rounded(bottom),
        "rotation_y": round(rotation_y, 6),
        "R_cam_car": rounded(R_cam_car),
        "visible_px": int(render.visible[index].sum()),
        "amodal_px": int(render.amodal[index].sum()),
    }


def label_cars(render: SceneRender, cam: Camera) -> list[tuple[int, int]]:
    """(car index, segms id) of visible cars, ids 1.. by increasing camera distance (at most 99)."""
    vis = [i for i in range(len(render.cars)) if render.visible[i].any()]
    dist = [float(np.linalg.norm(cam.to_camera(render.cars[i].t_world_car[None])[0])) for i in vis]
    order = [vis[j] for j in np.argsort(dist, kind="stable")][:MAX_CARS]
    return [(i, n + 1) for n, i in enumerate(order)]


def _render_frame(job: tuple[SequencePlan, int, str, int, int, int]) -> tuple[int, int, dict[str, Any]]:
    plan, frame, out_dir, width, height, supersample = job
    K = kitti_intrinsics(width, height)
    cam = frame_camera(plan, frame, K, width, height)
    cam_z = plan.cam_speed_m_per_frame * frame
    cars = [t.at(plan.world, frame) for t in plan.tracks]
    cars = [c for c in cars if -15.0 < c.z_m - cam_z < MAX_CAR_DISTANCE_M + 10.0]
    render = render_scene(plan.world, cars, cam, supersample=supersample)
    seq_dir = Path(out_dir) / plan.date / plan.drive
    name = f"{frame:010d}"
    save_jpeg(seq_dir / "image_02" / "data" / f"{name}.jpg", render.image)
    segms = np.zeros((height, width), np.uint8)
    segms[render.road_mask] = ROAD_ID
    labelled = label_cars(render, cam)
    records = []
    for i, seg_id in labelled:
        segms[render.visible[i]] = seg_id
        records.append(car_record(render.cars[i], cam, seg_id, render, i))
    heights = np.array([r["h"] for r in records], np.float32)
    save_npz(
        seq_dir / f"heights_segms_with_road_{width}x{height}_02" / f"{name}.npz", segms=segms, heights=heights
    )
    np.save(seq_dir / "depth_gt_02" / f"{name}.npy", render.depth)
    frame_rec = {
        "frame": frame,
        "pitch_rad": round(float(np.arcsin(cam.R_world_cam[1, 2])), 6),
        "R_world_cam": rounded(cam.R_world_cam),
        "t_world_cam_m": rounded(cam.t_world_cam),
        "road_px": int(render.road_mask.sum()),
        "cars": records,
    }
    return plan.index, frame, frame_rec


def calib_cam_to_cam_text(K: np.ndarray, width: int, height: int) -> str:
    """KITTI raw ``calib_cam_to_cam.txt`` for a rig rendered with intrinsics K at width x height.

    Cameras 0/1 (grey) and 2/3 (colour) share K; camera 2 is the rendered one, 6 cm left of camera 0,
    camera 3 is 0.54 m right of camera 2 (KITTI's baseline). Rectification is the identity.
    """

    def f(a: np.ndarray) -> str:
        return " ".join(f"{v:.6e}" for v in np.asarray(a, np.float64).ravel())

    lines = ["calib_time: 01-Jan-2030 00:00:00", f"corner_dist: {f(np.array([0.0995]))}"]
    offsets = {
        "00": 0.0,
        "01": -STEREO_BASELINE_M,
        "02": CAM2_OFFSET_M,
        "03": CAM2_OFFSET_M - STEREO_BASELINE_M,
    }
    for cam_id, tx in offsets.items():
        P = np.hstack([K, np.array([[K[0, 0] * tx], [0.0], [0.0]])])
        lines += [
            f"S_{cam_id}: {f(np.array([width, height]))}",
            f"K_{cam_id}: {f(K)}",
            f"D_{cam_id}: {f(np.zeros(5))}",
            f"R_{cam_id}: {f(np.eye(3))}",
            f"T_{cam_id}: {f(np.array([tx, 0.0, 0.0]))}",
            f"S_rect_{cam_id}: {f(np.array([width, height]))}",
            f"R_rect_{cam_id}: {f(np.eye(3))}",
            f"P_rect_{cam_id}: {f(P)}",
        ]
    return "\n".join(lines) + "\n"


CHUNKED_MIN_FRAMES = 20


def chunk_frames(frames: int) -> int:
    """Length of the split chunks of a sequence of ``frames`` frames (F // 10 clamped to 2..12)."""
    return int(min(12, max(2, frames // 10)))


def chunk_part(chunk: int) -> str:
    """The split part of chunk index ``chunk``: test when c % 5 == 3, val when c % 10 == 1, else train."""
    if chunk % 5 == 3:
        return "test"
    return "val" if chunk % 10 == 1 else "train"


def frame_parts(frames: int) -> list[str]:
    """The split part of every frame of a sequence (see the module docstring)."""
    if frames >= CHUNKED_MIN_FRAMES:
        L = chunk_frames(frames)
        return [chunk_part(f // L) for f in range(frames)]
    a, b = round(0.70 * frames), round(0.85 * frames)
    return ["train" if f < a else "test" if f < b else "val" for f in range(frames)]


def split_lines(
    plans: Sequence[SequencePlan],
    cars_in_view: dict[int, dict[int, int]] | None = None,
    test_without_cars: bool = False,
) -> dict[str, list[str]]:
    """Monodepth2-style split lines per part (see the module docstring for the rule).

    Args:
        plans: the sequences.
        cars_in_view: sequence index -> frame -> number of visible cars (test frames without a car
            are left out unless ``test_without_cars``); None keeps every test frame.
        test_without_cars: keep test frames that show no car.
    """
    out: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for p in plans:
        part_of = frame_parts(p.frames)
        test_frames = [f for f, part in enumerate(part_of) if part == "test"]
        # A sequence whose test frames all show no car keeps them all rather than no test frame.
        keep_empty = (
            test_without_cars
            or cars_in_view is None
            or not any(cars_in_view[p.index][f] for f in test_frames)
        )
        for f, part in enumerate(part_of):
            if part == "test":
                if not keep_empty and cars_in_view is not None and cars_in_view[p.index][f] == 0:
                    continue
            elif not 0 < f < p.frames - 1:
                continue  # a source frame -1 or +1 is missing
            elif part == "train" and "test" in (part_of[f - 1], part_of[f + 1]):
                continue  # no training step may see a test frame, not even as a source frame
            out[part].append(f"{p.date}/{p.drive} {f} l")
    return out


def write_sequences(
    out: Path, plans: Sequence[SequencePlan], width: int, height: int, workers: int, supersample: int = 1
) -> dict[int, dict[int, int]]:
    """Render and write every frame; returns sequence index -> frame -> number of visible cars."""
    K = kitti_intrinsics(width, height)
    for p in plans:
        seq = out / p.date / p.drive
        for sub in ("image_02/data", f"heights_segms_with_road_{width}x{height}_02", "depth_gt_02"):
            (seq / sub).mkdir(parents=True, exist_ok=True)
        (seq / "camera_height.txt").write_text(f"{p.camera_height_m:.6f}\n")
        (out / p.date / "calib_cam_to_cam.txt").write_text(calib_cam_to_cam_text(K, width, height))
    jobs = [(p, f, str(out), width, height, supersample) for p in plans for f in range(p.frames)]
    frames: dict[int, dict[int, dict[str, Any]]] = {p.index: {} for p in plans}
    if workers > 1:
        with get_context("spawn").Pool(workers) as pool:
            results = pool.imap_unordered(_render_frame, jobs, chunksize=4)
            for k, f, rec in tqdm(results, total=len(jobs), desc="frames", unit="frame"):
                frames[k][f] = rec
    else:
        for job in tqdm(jobs, desc="frames", unit="frame"):
            k, f, rec = _render_frame(job)
            frames[k][f] = rec
    for p in plans:
        doc = {
            "date": p.date,
            "drive": p.drive,
            "camera_height_m": p.camera_height_m,
            "image_size_wh": [width, height],
            "K": rounded(K),
            "clear_frames": list(p.clear_frames),
            "frames": [frames[p.index][f] for f in range(p.frames)],
        }
        save_json(out / p.date / p.drive / "cars.json", doc)
    return {p.index: {f: len(frames[p.index][f]["cars"]) for f in range(p.frames)} for p in plans}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="fumet-synth",
        description="Render synthetic driving sequences with exact depth, masks and car sizes (KITTI raw).",
        formatter_class=HelpFormatter,
    )
    ap.add_argument("--out", type=Path, required=True, help="output root")
    ap.add_argument("--sequences", type=int, default=3, help="number of sequences (drives)")
    ap.add_argument("--frames", type=int, default=40, help="frames per sequence")
    ap.add_argument("--seed", type=int, default=0, help="random seed (same seed -> identical files)")
    ap.add_argument("--width", type=int, default=640, help="image width in pixels")
    ap.add_argument("--height", type=int, default=192, help="image height in pixels")
    ap.add_argument(
        "--camera-heights",
        type=str,
        default="1.25,1.65,1.95",
        help="comma-separated camera heights in metres; sequence k uses entry k mod count",
    )
    ap.add_argument(
        "--kitti-object",
        type=int,
        default=0,
        metavar="N",
        help="also write N frames of a KITTI-object-format evaluation set under kitti_object/",
    )
    ap.add_argument(
        "--catalogue-part",
        choices=PARTS,
        default="test",
        help="car models of the KITTI-object set (the driving sequences use all models of edition 1)",
    )
    ap.add_argument(
        "--catalogue-edition",
        type=int,
        choices=EDITIONS,
        default=LATEST_EDITION,
        help="catalogue edition of the KITTI-object set's cars (1: the 154 models of the first release)",
    )
    ap.add_argument("--kitti-width", type=int, default=1242, help="KITTI-object image width")
    ap.add_argument("--kitti-height", type=int, default=375, help="KITTI-object image height")
    ap.add_argument(
        "--supersample",
        type=int,
        default=DEFAULT_SUPERSAMPLE,
        help="anti-aliasing: S x S rays per pixel, box-filtered (1: one ray per pixel, aliased)",
    )
    ap.add_argument(
        "--test-without-cars",
        action="store_true",
        help="also list test-chunk frames that show no car (default: test frames all show cars)",
    )
    ap.add_argument("--workers", type=int, default=1, help="worker processes (output does not depend on it)")
    return ap


def parse_heights(text: str) -> list[float]:
    try:
        heights = [float(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise SystemExit(f"--camera-heights must be comma-separated metres, got {text!r}") from exc
    if not heights or any(not 0.5 <= h <= 4.0 for h in heights):
        raise SystemExit(f"--camera-heights must be values in 0.5..4.0 m, got {text!r}")
    return heights


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging()
    heights = parse_heights(args.camera_heights)
    if args.sequences < 0 or args.frames < 1 or args.width < 16 or args.height < 16:
        raise SystemExit("--sequences >= 0, --frames >= 1 and an image of at least 16 x 16 are required")
    if not 1 <= args.supersample <= 8:
        raise SystemExit(f"--supersample must be 1..8, got {args.supersample}")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    plans = plan_sequences(args.sequences, args.frames, args.seed, heights)
    LOG.info(
        "rendering %d sequences x %d frames at %dx%d into %s",
        len(plans),
        args.frames,
        args.width,
        args.height,
        out,
    )
    cars_in_view = write_sequences(out, plans, args.width, args.height, args.workers, args.supersample)
    split_dir = out / "splits" / "synth"
    split_dir.mkdir(parents=True, exist_ok=True)
    for split, lines in split_lines(plans, cars_in_view, args.test_without_cars).items():
        (split_dir / f"{split}_files.txt").write_text("".join(line + "\n" for line in lines))
    config = {
        k: (str(v) if isinstance(v, Path) else v)
        for k, v in vars(args).items()
        if k not in ("out", "workers")
    }
    config["sequences_catalogue_part"] = "all"
    config["sequences_catalogue_edition"] = SEQUENCE_EDITION
    config["rigs"] = [{"date": p.date, "drive": p.drive, "camera_height_m": p.camera_height_m} for p in plans]
    if args.kitti_object > 0:
        from synth.kitti_object_synth import write_kitti_object

        counts = write_kitti_object(
            out / "kitti_object",
            args.kitti_object,
            args.seed,
            args.kitti_width,
            args.kitti_height,
            args.workers,
            args.catalogue_part,
            check_edition(args.catalogue_edition),
        )
        config["kitti_object_cars_by_level"] = counts
        LOG.info("kitti-object cars per level: %s", counts)
    (out / "fumet_synth_config.json").write_text(json.dumps(config, indent=1) + "\n")
    LOG.info("done: %s", out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
