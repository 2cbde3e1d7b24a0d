"""KITTI 3D object benchmark reader for the LSP benchmark: labels, P2, images, car masks.

Layout (``<root>`` is the folder holding ``image_2/``, ``label_2/``, ``calib/``, e.g. ``training/``;
the dataset root above it is accepted too)::

    <root>/image_2/<id>.png      left colour image
    <root>/label_2/<id>.txt      15 fields per line (see ``KittiObject``)
    <root>/calib/<id>.txt        P0..P3, R0_rect, ... (we read P2)
    <root>/instance_2/<id>.png   optional uint16 label map: value i+1 = visible mask of line i

This module is the project's one implementation of the format: it reads it for the benchmark and
writes it for the synthetic KITTI-format set (``synth.kitti_object_synth``).

label_2 fields: type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y [score]; alpha is
the observation angle (rotation_y - atan2(x, z), wrapped); the car's length axis in the camera frame
is (cos ry, 0, -sin ry).

Difficulty follows the KITTI object benchmark and is cumulative, as KITTI evaluates it: a car counts
for a level when it passes that level's thresholds (minimum 2D box height in pixels, maximum
occlusion level, maximum truncation), and since the thresholds only loosen from Easy to Hard,
Moderate includes every Easy car and Hard every Moderate car. "All" is every labelled Car.

Car masks, in order of preference: KINS (COCO-style json, ``i_segm`` visible polygons; instances of
the same class matched one-to-one to label lines by IoU >= 0.5 of the KINS amodal box and the label
box), then ``instance_2`` label maps (our synthetic KITTI-format set: value i+1 = line i), then the 2D
box itself. A car without a match or with an empty mask falls back to the next source. Every sample
records which source gave its mask (``MaskSource``).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from lsp.preprocess import mask_bbox

log = logging.getLogger(__name__)

DIFFICULTIES: tuple[str, ...] = ("easy", "moderate", "hard")


class MaskSource(str, Enum):
    """Where a car's visible mask came from."""

    KINS = "kins"
    INSTANCE_MAP = "instance_map"
    BOX = "box"


@dataclass(frozen=True)
class DifficultyRule:
    """KITTI-style thresholds: a car passes when all three hold."""

    min_box_height_px: float
    max_occlusion: int
    max_truncation: float


#: KITTI object benchmark thresholds (DESIGN.md section 3).
KITTI_DIFFICULTY: dict[str, DifficultyRule] = {
    "easy": DifficultyRule(40.0, 0, 0.15),
    "moderate": DifficultyRule(25.0, 1, 0.30),
    "hard": DifficultyRule(25.0, 2, 0.50),
}


@dataclass(frozen=True)
class KittiObject:
    """One ``label_2`` line.

    Fields: type; truncated in [0, 1]; occluded 0..3 (0 fully visible, 1 partly, 2 largely, 3 unknown);
    alpha (rad); bbox (x1, y1, x2, y2) px; dims_hwl_m (height, width, length) metres; location_m
    (x, y, z) of the box's bottom centre in the camera frame; rotation_y (rad).
    """

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: tuple[float, float, float, float]
    dims_hwl_m: tuple[float, float, float]
    location_m: tuple[float, float, float]
    rotation_y: float
    score: float | None = None  # detections' 16th field; None for ground truth

    @property
    def box_height_px(self) -> float:
        return self.bbox[3] - self.bbox[1]


def parse_label_line(line: str) -> KittiObject:
    """Parse one ``label_2`` line (15 fields, or 16 with a detection score); errors name the problem."""
    parts = line.split()
    if len(parts) not in (15, 16):
        raise ValueError(f"a KITTI label line has 15 or 16 fields, got {len(parts)}: {line!r}")
    try:
        v = [float(x) for x in parts[1:]]
    except ValueError as exc:
        raise ValueError(f"non-numeric field in KITTI label line {line!r}") from exc
    return KittiObject(
        type=parts[0],
        truncated=v[0],
        occluded=round(v[1]),
        alpha=v[2],
        bbox=(v[3], v[4], v[5], v[6]),
        dims_hwl_m=(v[7], v[8], v[9]),
        location_m=(v[10], v[11], v[12]),
        rotation_y=v[13],
        score=v[14] if len(v) == 15 else None,
    )


def format_label_line(obj: KittiObject) -> str:
    """One ``label_2`` line with KITTI's usual precision (2 decimals; occlusion as an integer)."""
    fields = [
        obj.type,
        f"{obj.truncated:.2f}",
        str(int(obj.occluded)),
        f"{obj.alpha:.2f}",
        *(f"{v:.2f}" for v in (*obj.bbox, *obj.dims_hwl_m, *obj.location_m)),
        f"{obj.rotation_y:.2f}",
    ]
    if obj.score is not None:
        fields.append(f"{obj.score:.4f}")
    return " ".join(fields)


def read_label(path: str | Path) -> list[KittiObject]:
    """All objects of one ``label_2`` file, in file order (the order ``instance_2`` ids refer to)."""
    lines = Path(path).read_text().splitlines()
    return [parse_label_line(ln) for ln in lines if ln.strip()]


def write_label(path: str | Path, objects: Iterable[KittiObject]) -> None:
    """Write a ``label_2`` file (one line per object, trailing newline)."""
    Path(path).write_text("".join(format_label_line(o) + "\n" for o in objects))


def wrap_angle(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle_rad + math.pi) % (2 * math.pi) - math.pi


def observation_angle(rotation_y: float, x_m: float, z_m: float) -> float:
    """KITTI alpha from rotation_y and the object's camera-frame position (x, z in metres)."""
    return wrap_angle(rotation_y - math.atan2(x_m, z_m))


def read_calib_entries(path: str | Path) -> dict[str, np.ndarray]:
    """Any KITTI calibration text file (``KEY: v1 v2 ...`` lines) as {key: flat float64 array}.

    Serves the object benchmark's ``calib/<id>.txt`` and the raw data's ``calib_cam_to_cam.txt`` /
    ``calib_velo_to_cam.txt`` alike; non-numeric entries (``calib_time``) are skipped.
    """
    out: dict[str, np.ndarray] = {}
    for line in Path(path).read_text().splitlines():
        if ":" not in line:
            continue
        key, _, rest = line.partition(":")
        try:
            out[key.strip()] = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            continue
    return out


def read_calib(path: str | Path) -> dict[str, np.ndarray]:
    """A KITTI object calib file as {key: array}: P0..P3 and Tr_* (3, 4), R0_rect (3, 3), float64."""
    shapes = {12: (3, 4), 9: (3, 3)}
    return {
        key: values.reshape(shapes[values.size]) if values.size in shapes else values
        for key, values in read_calib_entries(path).items()
    }


def read_calib_p2(path: str | Path) -> np.ndarray:
    """The left colour camera's projection matrix P2, float64 (3, 4), from a KITTI calib file."""
    p2 = read_calib(path).get("P2")
    if p2 is None:
        raise ValueError(f"{path}: no P2 line in calibration file")
    if p2.shape != (3, 4):
        raise ValueError(f"{path}: P2 needs 12 values, got {p2.size}")
    return p2


def _calib_values(values: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(values, np.float64).ravel())


def write_calib(path: str | Path, P2: np.ndarray, baseline_m: float = 0.54) -> None:
    """Write a KITTI object calib file with P2 = ``P2`` (3x4, or the 3x3 K).

    P0/P1 are the grayscale pair and P3 the right colour camera (x shifts of ``-fx * baseline_m``, as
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
    lines = [f"P{i}: {_calib_values(P)}" for i, P in enumerate((P0, P1, P2, P3))]
    lines += [
        f"R0_rect: {_calib_values(np.eye(3))}",
        f"Tr_velo_to_cam: {_calib_values(tr_velo)}",
        f"Tr_imu_to_velo: {_calib_values(tr_imu)}",
    ]
    Path(path).write_text("\n".join(lines) + "\n")


def read_instance_map(path: str | Path) -> np.ndarray:
    """An ``instance_2`` PNG as a uint16 (H, W) label map (value i + 1 = line i of label_2)."""
    with Image.open(path) as im:
        return np.asarray(im).astype(np.uint16)


def write_instance_map(path: str | Path, masks: Sequence[np.ndarray], shape_hw: tuple[int, int]) -> None:
    """Write the uint16 PNG label map of size ``shape_hw``: value i + 1 where ``masks[i]`` (bool) is set.

    Masks must not overlap (visible masks never do); raises ValueError otherwise.
    """
    label = np.zeros(shape_hw, np.uint16)
    for i, m in enumerate(masks):
        if (label[m] != 0).any():
            raise ValueError(f"instance mask {i} overlaps an earlier one")
        label[m] = i + 1
    Image.fromarray(label).save(path)


def passes(obj: KittiObject, rule: DifficultyRule) -> bool:
    """True when the object meets a difficulty rule (box height, occlusion and truncation)."""
    return (
        obj.box_height_px >= rule.min_box_height_px
        and 0 <= obj.occluded <= rule.max_occlusion
        and obj.truncated <= rule.max_truncation
    )


def difficulty_levels(
    obj: KittiObject, rules: dict[str, DifficultyRule] = KITTI_DIFFICULTY
) -> tuple[str, ...]:
    """The cumulative levels a car counts for, e.g. ``("moderate", "hard")``; empty if none."""
    return tuple(name for name, rule in rules.items() if passes(obj, rule))


def difficulty(obj: KittiObject, rules: dict[str, DifficultyRule] = KITTI_DIFFICULTY) -> str | None:
    """The easiest level the object counts for (``"easy"``, ``"moderate"``, ``"hard"``), or None."""
    levels = difficulty_levels(obj, rules)
    return levels[0] if levels else None


def box_mask(bbox: Sequence[float], height: int, width: int) -> np.ndarray:
    """Bool (height, width) mask of the pixels covered by a float box (x1, y1, x2, y2), clipped."""
    x1, y1, x2, y2 = bbox
    c0, c1 = max(0, math.floor(x1)), min(width, math.ceil(x2))
    r0, r1 = max(0, math.floor(y1)), min(height, math.ceil(y2))
    mask = np.zeros((height, width), dtype=bool)
    if c1 > c0 and r1 > r0:
        mask[r0:r1, c0:c1] = True
    return mask


def polygons_mask(polygons: Sequence[Sequence[float]], height: int, width: int) -> np.ndarray:
    """Rasterise COCO polygons (each a flat [x1, y1, x2, y2, ...] list, pixels) to a bool mask."""
    canvas = Image.new("1", (width, height), 0)
    draw = ImageDraw.Draw(canvas)
    for poly in polygons:
        if len(poly) >= 6:
            draw.polygon([(float(poly[i]), float(poly[i + 1])) for i in range(0, len(poly) - 1, 2)], fill=1)
    return np.asarray(canvas, dtype=bool)


def _iou_xyxy(a: Sequence[float], b: Sequence[float]) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


@dataclass(frozen=True)
class KinsInstance:
    """One KINS annotation: amodal box (x1, y1, x2, y2) px and visible polygons."""

    category: str
    amodal_bbox: tuple[float, float, float, float]
    visible_polygons: tuple[tuple[float, ...], ...]


def load_kins(path: str | Path) -> dict[str, list[KinsInstance]]:
    """Read a KINS COCO-style json into {frame id (file stem): instances}.

    Uses ``images`` (``id``, ``file_name``), ``categories`` (``id``, ``name``) and ``annotations``
    (``image_id``, ``category_id``, ``a_bbox`` or ``bbox`` as COCO [x, y, w, h], ``i_segm`` polygons).
    """
    data = json.loads(Path(path).read_text())
    for key in ("images", "annotations"):
        if key not in data:
            raise ValueError(f"{path}: not a KINS/COCO json (no {key!r} key)")
    stems = {img["id"]: Path(img["file_name"]).stem for img in data["images"]}
    names = {c["id"]: str(c.get("name", c["id"])) for c in data.get("categories", [])}
    out: dict[str, list[KinsInstance]] = {}
    for ann in data["annotations"]:
        segm = ann.get("i_segm")
        if not isinstance(segm, list):
            raise ValueError(f"{path}: annotation {ann.get('id')} has non-polygon i_segm (RLE unsupported)")
        x, y, w, h = ann.get("a_bbox") or ann["bbox"]
        inst = KinsInstance(
            category=names.get(ann["category_id"], str(ann["category_id"])),
            amodal_bbox=(float(x), float(y), float(x + w), float(y + h)),
            visible_polygons=tuple(tuple(float(v) for v in p) for p in segm),
        )
        out.setdefault(stems[ann["image_id"]], []).append(inst)
    return out


def match_kins(
    objects: Sequence[KittiObject], instances: Sequence[KinsInstance], min_iou: float = 0.5
) -> dict[int, KinsInstance]:
    """Greedy one-to-one match of label lines to KINS instances by 2D box IoU (highest first).

    Returns {label line index: instance}; lines without a match above ``min_iou`` are absent.
    """
    pairs = sorted(
        (
            (_iou_xyxy(obj.bbox, inst.amodal_bbox), i, j)
            for i, obj in enumerate(objects)
            for j, inst in enumerate(instances)
        ),
        reverse=True,
    )
    used_i: set[int] = set()
    used_j: set[int] = set()
    matches: dict[int, KinsInstance] = {}
    for iou, i, j in pairs:
        if iou < min_iou:
            break
        if i in used_i or j in used_j:
            continue
        used_i.add(i)
        used_j.add(j)
        matches[i] = instances[j]
    return matches


@dataclass(frozen=True)
class CarSample:
    """One labelled car ready for a size predictor.

    ``image`` is RGB uint8 (h, w, 3) and ``mask`` bool (h, w), cut to the mask's bounding box from the
    full frame (``lsp.preprocess`` does all further preparation). ``dims_hwl_m`` is the ground truth.
    """

    frame_id: str
    line_index: int
    dims_hwl_m: tuple[float, float, float]
    levels: tuple[str, ...]
    mask_source: MaskSource
    image: np.ndarray
    mask: np.ndarray
    box_height_px: float

    @property
    def crop(self) -> tuple[np.ndarray, np.ndarray]:
        return self.image, self.mask


def cut_to_mask(image: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cut a full-frame (image (H, W, 3), mask (H, W)) pair to the mask's bounding box (copies)."""
    r0, r1, c0, c1 = mask_bbox(mask)
    return image[r0:r1, c0:c1].copy(), mask[r0:r1, c0:c1].copy()


def resolve_root(root: str | Path) -> Path:
    """Accept the split folder (holding ``label_2/``) or a dataset root with ``training/`` under it."""
    root = Path(root)
    for cand in (root, root / "training", root / "kitti_object" / "training"):
        if (cand / "label_2").is_dir() and (cand / "image_2").is_dir():
            return cand
    raise FileNotFoundError(
        f"{root}: no KITTI object layout (expected label_2/ and image_2/ in it or training/)"
    )


def frame_ids(root: Path) -> list[str]:
    """Sorted frame ids that have a label file."""
    return sorted(p.stem for p in (root / "label_2").glob("*.txt"))


def _load_image(root: Path, frame: str) -> np.ndarray:
    for ext in (".png", ".jpg", ".jpeg"):
        p = root / "image_2" / f"{frame}{ext}"
        if p.is_file():
            with Image.open(p) as im:
                return np.asarray(im.convert("RGB"))
    raise FileNotFoundError(f"{root / 'image_2'}: no image for frame {frame}")


def iter_car_samples(
    root: str | Path,
    kins: str | Path | dict[str, list[KinsInstance]] | None = None,
    classes: Sequence[str] = ("Car",),
    rules: dict[str, DifficultyRule] = KITTI_DIFFICULTY,
    use_instance_maps: bool = True,
) -> Iterator[CarSample]:
    """Yield every labelled car of the set, frame by frame, with its mask and its source.

    Args:
        root: split folder or dataset root (see ``resolve_root``).
        kins: KINS json path (or its parsed form from ``load_kins``); None to skip KINS.
        classes: label types to keep (the benchmark uses Car only; KITTI's Van is another class).
        rules: difficulty thresholds (KITTI's by default).
        use_instance_maps: read ``instance_2/<id>.png`` when present.
    """
    root = resolve_root(root)
    kins_index = load_kins(kins) if isinstance(kins, str | Path) else kins
    keep = set(classes)
    keep_lower = {c.lower() for c in classes}
    for frame in frame_ids(root):
        objects = read_label(root / "label_2" / f"{frame}.txt")
        wanted = [i for i, o in enumerate(objects) if o.type in keep]
        if not wanted:
            continue
        image = _load_image(root, frame)
        h, w = image.shape[:2]
        kins_matches = {}
        if kins_index:
            # Match only KINS instances of the wanted classes (KINS names them "car", "van", ...).
            frame_kins = [k for k in kins_index.get(frame, []) if k.category.lower() in keep_lower]
            kins_matches = match_kins([objects[i] for i in wanted], frame_kins)
            kins_matches = {wanted[j]: inst for j, inst in kins_matches.items()}
        inst_path = root / "instance_2" / f"{frame}.png"
        inst_map: np.ndarray | None = None
        if use_instance_maps and inst_path.is_file():
            inst_map = read_instance_map(inst_path)
            if inst_map.shape != (h, w):
                raise ValueError(f"{inst_path}: label map is {inst_map.shape}, image is {(h, w)}")
        for i in wanted:
            obj = objects[i]
            mask: np.ndarray | None = None
            source = MaskSource.BOX
            if i in kins_matches:
                mask = polygons_mask(kins_matches[i].visible_polygons, h, w)
                source = MaskSource.KINS
            elif inst_map is not None:
                mask = inst_map == i + 1
                source = MaskSource.INSTANCE_MAP
            if mask is None or not mask.any():
                mask = box_mask(obj.bbox, h, w)
                source = MaskSource.BOX
            if not mask.any():
                log.warning("frame %s line %d: box %s lies outside the image; skipped", frame, i, obj.bbox)
                continue
            crop_image, crop_mask = cut_to_mask(image, mask)
            yield CarSample(
                frame_id=frame,
                line_index=i,
                dims_hwl_m=obj.dims_hwl_m,
                levels=difficulty_levels(obj, rules),
                mask_source=source,
                image=crop_image,
                mask=crop_mask,
                box_height_px=obj.box_height_px,
            )
