"""A tiny ray-cast driving world in the KITTI-raw layout, for tests, docs and smoke runs.

``write_toy_dataset`` writes the same layout as ``fumet-synth`` (and KITTI raw): a camera at a known
height drives forward over a textured flat road past box cars of known height. Every file the
FUMET loaders and ``fumet-eval`` read is there::

    DIR/<date>/calib_cam_to_cam.txt
    DIR/<date>/<date>_drive_XXXX_sync/image_02/data/<frame:010d>.png
    DIR/<date>/<date>_drive_XXXX_sync/heights_segms_with_road_<W>x<H>_02/<frame:010d>.npz
    DIR/<date>/<date>_drive_XXXX_sync/depth_gt_02/<frame:010d>.npy    (z metres, 0 = sky)
    DIR/<date>/<date>_drive_XXXX_sync/camera_height.txt, cars.json
    DIR/splits/<split>/{train,val,test}_files.txt

It is not the synthetic world of ``synth`` (no car shapes, no lighting): just enough geometry for
the scale estimation to have a true answer.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from fumet.data.masks import ROAD_LABEL, save_mask_file


@dataclass(frozen=True)
class ToyCar:
    """An axis-aligned box car: lateral centre x (m, right +), forward z (m), width/height/length."""

    x_m: float
    z_m: float
    width_m: float = 1.8
    height_m: float = 1.5
    length_m: float = 4.2


def _texture(a: np.ndarray, b: np.ndarray, seed: int) -> np.ndarray:
    """Colourful procedural texture of two world coordinates (metres) -> uint8 (..., 3)."""
    rng = np.random.default_rng(seed)
    freqs = rng.uniform(1.0, 6.0, size=(3, 3))
    phases = rng.uniform(0, 2 * np.pi, size=(3, 3))
    channels = []
    for c in range(3):
        value = (
            np.sin(freqs[c, 0] * a + phases[c, 0])
            + np.sin(freqs[c, 1] * b + phases[c, 1])
            + np.sin(freqs[c, 2] * (a + b) + phases[c, 2])
        )
        channels.append(127 + 40 * value)
    return np.clip(np.stack(channels, -1), 0, 255).astype(np.uint8)


def render_frame(
    K: np.ndarray,
    size: tuple[int, int],
    camera_height_m: float,
    camera_z_m: float,
    cars: list[ToyCar],
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast one frame of a level camera (y down, z forward) at ``camera_z_m`` along the road.

    Returns:
        image uint8 (H, W, 3), depth float32 (H, W) z metres (0 = sky), segms uint8 (H, W)
        (1..N cars in list order, 100 road, 0 elsewhere).
    """
    width, height = size
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # (H, W, 3), z = 1
    depth = np.zeros((height, width))
    segms = np.zeros((height, width), np.uint8)
    image = np.full((height, width, 3), (170, 200, 235), np.uint8)
    # Road (y = camera_height in camera coordinates).
    with np.errstate(divide="ignore", invalid="ignore"):
        t_road = np.where(rays[..., 1] > 1e-6, camera_height_m / rays[..., 1], np.inf)
    road = np.isfinite(t_road) & (t_road < 200)
    depth[road] = t_road[road]
    segms[road] = ROAD_LABEL
    t_safe = np.where(road, t_road, 0.0)
    xw = rays[..., 0] * t_safe
    zw = t_safe + camera_z_m
    tex = _texture(xw * 0.5, zw * 0.5, seed)
    image[road] = tex[road]
    # Cars: the rear face (z = car.z - length/2) facing the camera, nearest wins.
    for idx, car in enumerate(cars, start=1):
        z_face = car.z_m - car.length_m / 2 - camera_z_m
        if z_face <= 0.5:
            continue
        x = rays[..., 0] * z_face
        y = rays[..., 1] * z_face
        hit = (
            (np.abs(x - car.x_m) <= car.width_m / 2)
            & (y <= camera_height_m)
            & (y >= camera_height_m - car.height_m)
        )
        hit &= (depth == 0) | (z_face < depth)
        depth[hit] = z_face
        segms[hit] = idx
        car_tex = _texture((x - car.x_m) * 3, y * 3, seed + 100 + idx)
        image[hit] = car_tex[hit]
    return image, depth.astype(np.float32), segms


def write_toy_dataset(
    root: Path,
    n_sequences: int = 2,
    n_frames: int = 8,
    size: tuple[int, int] = (320, 96),
    camera_height_m: float = 1.65,
    step_m: float = 0.6,
    date: str = "2011_01_01",
    split: str = "toy",
) -> Path:
    """Write the toy world under ``root``; returns ``root``. Frames 1..n-2 of each drive form the split.

    Train and val hold alternate frames of every drive; test holds them all.
    """
    root = Path(root)
    width, height = size
    fx = 0.58 * width
    fy = 1.92 * height
    K = np.array([[fx, 0, width / 2 - 0.5], [0, fy, height / 2 - 0.5], [0, 0, 1.0]])
    date_dir = root / date
    date_dir.mkdir(parents=True, exist_ok=True)
    P = np.concatenate([K, np.zeros((3, 1))], axis=1)
    calib = [
        "calib_time: 01-Jan-2011 00:00:00",
        f"S_rect_02: {width:.6e} {height:.6e}",
        "R_rect_00: " + " ".join(f"{v:.6e}" for v in np.eye(3).ravel()),
        "P_rect_02: " + " ".join(f"{v:.6e}" for v in P.ravel()),
        "P_rect_03: " + " ".join(f"{v:.6e}" for v in P.ravel()),
    ]
    (date_dir / "calib_cam_to_cam.txt").write_text("\n".join(calib) + "\n")
    lines: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for s in range(n_sequences):
        drive = f"{date}_drive_{s + 1:04d}_sync"
        seq = date_dir / drive
        rng = np.random.default_rng(1000 + s)
        cars = [
            ToyCar(x_m=float(rng.uniform(-3.5, -2.0)), z_m=float(rng.uniform(8, 12)), height_m=1.45),
            ToyCar(x_m=float(rng.uniform(2.0, 3.5)), z_m=float(rng.uniform(14, 20)), height_m=1.6),
        ]
        for f in range(n_frames):
            image, depth, segms = render_frame(K, size, camera_height_m, f * step_m, cars, seed=s)
            frame = f"{f:010d}"
            (seq / "image_02" / "data").mkdir(parents=True, exist_ok=True)
            Image.fromarray(image).save(seq / "image_02" / "data" / f"{frame}.png")
            (seq / "depth_gt_02").mkdir(parents=True, exist_ok=True)
            np.save(seq / "depth_gt_02" / f"{frame}.npy", depth)
            present = [i for i in range(1, len(cars) + 1) if (segms == i).any()]
            heights = np.array([cars[i - 1].height_m for i in present], np.float32)
            save_mask_file(
                seq / f"heights_segms_with_road_{width}x{height}_02" / f"{frame}.npz", segms, heights
            )
            if 1 <= f <= n_frames - 2:
                line = f"{date}/{drive} {f} l"
                lines["train" if f % 2 else "val"].append(line)
                lines["test"].append(line)
        (seq / "camera_height.txt").write_text(f"{camera_height_m}\n")
        (seq / "cars.json").write_text(json.dumps([c.__dict__ for c in cars], indent=1))
    split_dir = root / "splits" / split
    split_dir.mkdir(parents=True, exist_ok=True)
    for part, rows in lines.items():
        (split_dir / f"{part}_files.txt").write_text("\n".join(rows) + "\n")
    return root
