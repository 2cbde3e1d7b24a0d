"""KITTI object format: label_2 lines, calib files, instance maps, difficulty (standalone, numpy + PIL).

label_2 (one object per line, 15 space-separated fields, a 16th ``score`` for detections):
    type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y
- type: ``Car``, ... ; truncated: float 0..1, fraction of the object outside the image;
- occluded: int 0 = fully visible, 1 = partly occluded, 2 = largely occluded, 3 = unknown / mostly hidden;
- alpha: observation angle in [-pi, pi] (rotation_y - atan2(x, z), wrapped);
- x1 y1 x2 y2: 2-D box in pixels (left, top, right, bottom);
- h w l: height, width, length in metres; x y z: bottom centre of the 3-D box in the camera frame;
- rotation_y: rotation about the camera y axis in [-pi, pi]; the car's length axis in the
  camera frame is (cos ry, 0, -sin ry).

calib/<frame>.txt: lines ``P0: ...`` to ``P3:`` (3x4), ``R0_rect:`` (3x3), ``Tr_velo_to_cam:`` and
``Tr_imu_to_velo:`` (3x4), each row-major, space separated.

instance_2/<frame>.png (this project's documented addition): a uint16 label map at image size
where value i + 1 marks the visible pixels of the object on line i of label_2, 0 elsewhere.

Difficulty (KITTI's official thresholds): Easy = 2-D box height >= 40 px, occluded <= 0,
truncated <= 0.15; Moderate = >= 25 px, <= 1, <= 0.30; Hard = >= 25 px, <= 2, <= 0.50.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

DIFFICULTIES: dict[str, tuple[float, int, float]] = {
    # name: (min box height px, max occlusion level, max truncation)
    "easy": (40.0, 0, 0.15),
    "moderate": (25.0, 1, 0.30),
    "hard": (25.0, 2, 0.50),
}


@dataclass(frozen=True)
class KittiObject:
    """One label_2 line (units: pixels, metres, radians)."""

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: tuple[float, float, float, float]
    dimensions: tuple[float, float, float]  # h, w, l
    location: tuple[float, float, float]  # x, y, z (bottom centre, camera frame)
    rotation_y: float
    score: float | None = None

    @property
    def bbox_height_px(self) -> float:
        return self.bbox[3] - self.bbox[1]


def wrap_angle(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle_rad + math.pi) % (2 * math.pi) - math.pi


def observation_angle(rotation_y: float, x_m: float, z_m: float) -> float:
    """KITTI alpha from rotation_y and the object's camera-frame position."""
    return wrap_angle(rotation_y - math.atan2(x_m, z_m))


def format_label_line(obj: KittiObject) -> str:
    """One label_2 line with KITTI's usual precision (2 decimals; occlusion as an integer)."""
    fields = [
        obj.type,
        f"{obj.truncated:.2f}",
        str(int(obj.occluded)),
        f"{obj.alpha:.2f}",
        *(f"{v:.2f}" for v in obj.bbox),
        *(f"{v:.2f}" for v in obj.dimensions),
        *(f"{v:.2f}" for v in obj.location),
        f"{obj.rotation_y:.2f}",
    ]
    if obj.score is not None:
        fields.append(f"{obj.score:.4f}")
    return " ".join(fields)


def parse_label_line(line: str) -> KittiObject:
    """Parse one label_2 line (15 fields, or 16 with a score); raises ValueError naming the problem."""
    parts = line.split()
    if len(parts) not in (15, 16):
        raise ValueError(f"a KITTI label line has 15 or 16 fields, got {len(parts)}: {line!r}")
    try:
        v = [float(p) for p in parts[1:]]
    except ValueError as exc:
        raise ValueError(f"non-numeric field in KITTI label line {line!r}") from exc
    return KittiObject(
        type=parts[0],
        truncated=v[0],
        occluded=round(v[1]),
        alpha=v[2],
        bbox=(v[3], v[4], v[5], v[6]),
        dimensions=(v[7], v[8], v[9]),
        location=(v[10], v[11], v[12]),
        rotation_y=v[13],
        score=v[14] if len(v) == 15 else None,
    )


def write_label(path: str | Path, objects: Iterable[KittiObject]) -> None:
    """Write a label_2 file (one line per object, trailing newline)."""
    lines = [format_label_line(o) for o in objects]
    Path(path).write_text("".join(line + "\n" for line in lines))


def read_label(path: str | Path) -> list[KittiObject]:
    """Read a label_2 file; blank lines are skipped."""
    return [parse_label_line(line) for line in Path(path).read_text().splitlines() if line.strip()]


def difficulty(obj: KittiObject) -> str | None:
    """The easiest KITTI difficulty the object qualifies for ("easy", "moderate", "hard"), or None."""
    for name, (min_h, max_occ, max_trunc) in DIFFICULTIES.items():
        if obj.bbox_height_px >= min_h and obj.occluded <= max_occ and obj.truncated <= max_trunc:
            return name
    return None


def in_difficulty(obj: KittiObject, name: str) -> bool:
    """Whether the object counts for difficulty ``name`` (cumulative as in KITTI: hard includes easy)."""
    min_h, max_occ, max_trunc = DIFFICULTIES[name]
    return obj.bbox_height_px >= min_h and obj.occluded <= max_occ and obj.truncated <= max_trunc


def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(values, np.float64).ravel())


def write_calib(path: str | Path, P2: np.ndarray, baseline_m: float = 0.54) -> None:
    """Write a KITTI object calib file with P2 = ``P2`` (3x4 or the 3x3 K).

    P0/P1 are the grayscale pair and P3 the right colour camera (P = K [I | -b e_x] style shifts, as
    in KITTI); R0_rect is the identity and the velodyne/IMU transforms are KITTI-like constants.
    """
    P2 = np.asarray(P2, np.float64)
    K = P2[:, :3]
    if P2.shape == (3, 3):
        P2 = np.hstack([K, np.zeros((3, 1))])
    fx = K[0, 0]
    P0 = np.hstack([K, np.zeros((3, 1))])
    P1 = P0.copy()
    P1[0, 3] = -fx * baseline_m
    P3 = P2.copy()
    P3[0, 3] = P2[0, 3] - fx * baseline_m
    tr_velo = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27]])
    tr_imu = np.array([[1.0, 0.0, 0.0, -0.81], [0.0, 1.0, 0.0, 0.32], [0.0, 0.0, 1.0, -0.80]])
    lines = [f"P{i}: {_fmt(P)}" for i, P in enumerate((P0, P1, P2, P3))]
    lines += [
        f"R0_rect: {_fmt(np.eye(3))}",
        f"Tr_velo_to_cam: {_fmt(tr_velo)}",
        f"Tr_imu_to_velo: {_fmt(tr_imu)}",
    ]
    Path(path).write_text("\n".join(lines) + "\n")


def read_calib(path: str | Path) -> dict[str, np.ndarray]:
    """Read a KITTI calib file into {key: array}; P* and Tr_* as (3, 4), R0_rect as (3, 3)."""
    out: dict[str, np.ndarray] = {}
    for line in Path(path).read_text().splitlines():
        if ":" not in line:
            continue
        key, _, rest = line.partition(":")
        values = np.array([float(v) for v in rest.split()])
        if values.size == 12:
            values = values.reshape(3, 4)
        elif values.size == 9:
            values = values.reshape(3, 3)
        out[key.strip()] = values
    return out


def write_instance_map(path: str | Path, masks: Sequence[np.ndarray], shape_hw: tuple[int, int]) -> None:
    """Write the uint16 PNG label map of size ``shape_hw``: value i + 1 where masks[i] (bool) is set.

    Masks must not overlap (visible masks never do); raises ValueError otherwise.
    """
    label = np.zeros(shape_hw, np.uint16)
    for i, m in enumerate(masks):
        if (label[m] != 0).any():
            raise ValueError(f"instance mask {i} overlaps an earlier one")
        label[m] = i + 1
    Image.fromarray(label).save(path)


def read_instance_map(path: str | Path) -> np.ndarray:
    """Read an instance_2 PNG as a uint16 (H, W) label map."""
    return np.asarray(Image.open(path)).astype(np.uint16)
