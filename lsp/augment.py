"""Augmentations of the size prior: the paper's colour jitter and blur plus three robustness transforms
that teach the network the occluded and truncated cars of driving scenes.

All three are albumentations ``DualTransform`` s on ``(image, mask)`` (mask uint8 or bool, (H, W)):

- ``BeamOcclusion``: one or more bars (poles, trees, traffic lights) of random width and angle across
  the car, splitting its mask into two or more connected regions;
- ``InstanceOcclusion``: a region shaped like another vehicle or a person removed from the mask;
- ``Truncation``: the car translated in a random direction so that part of it leaves the frame.

Occluded and truncated pixels become background: the mask is False there and the image is white,
exactly what ``lsp.preprocess`` makes of pixels outside a real instance mask. Training applies these
first and then ``lsp.preprocess.prepare_crop``.

``build_augmentations(AugmentConfig(...))`` returns the pipeline with a switch per augmentation.
"""

from __future__ import annotations

import math
import random
from dataclasses import asdict, dataclass
from typing import Any

import albumentations as A
import cv2
import numpy as np
from albumentations.core.transforms_interface import BaseTransformInitSchema
from pydantic import Field

WHITE = 255


# ---------------------------------------------------------------------------------------------- helpers


def count_regions(mask: np.ndarray) -> int:
    """Number of 8-connected foreground regions of a mask (H, W)."""
    n, _ = cv2.connectedComponents(np.asarray(mask, np.uint8), connectivity=8)
    return int(n - 1)


def _shift(array: np.ndarray, dy: int, dx: int, fill: int) -> np.ndarray:
    """Translate by (dy, dx) pixels (positive = down/right); uncovered pixels get ``fill``."""
    h, w = array.shape[:2]
    out = np.full_like(array, fill)
    ys, yd = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
    xs, xd = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
    if abs(dy) < h and abs(dx) < w:
        out[yd, xd] = array[ys, xs]
    return out


def bar_mask(
    shape: tuple[int, int], centre_yx: tuple[float, float], angle_deg: float, width_px: float
) -> np.ndarray:
    """bool (H, W): pixels within ``width_px / 2`` of the line through ``centre_yx`` at ``angle_deg``.

    The angle is measured from the vertical image axis (0 = an upright pole), counter-clockwise.
    """
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    t = math.radians(angle_deg)
    # Unit normal of the bar's axis (axis direction = (sin t, cos t) in (x, y)).
    nx, ny = math.cos(t), -math.sin(t)
    dist = (xx - centre_yx[1]) * nx + (yy - centre_yx[0]) * ny
    return np.abs(dist) <= width_px / 2.0


def vehicle_silhouette(h: int, w: int) -> np.ndarray:
    """bool (h, w): side view of a car-like vehicle (body, cabin, wheels) filling the box."""
    out = np.zeros((h, w), np.uint8)
    body_top = int(0.45 * h)
    cv2.rectangle(out, (0, body_top), (w - 1, int(0.85 * h)), 1, -1)
    cabin = np.array(
        [[int(0.18 * w), body_top], [int(0.32 * w), 0], [int(0.72 * w), 0], [int(0.88 * w), body_top]],
        np.int32,
    )
    cv2.fillPoly(out, [cabin], 1)
    r = max(1, int(0.16 * h))
    for cx in (int(0.22 * w), int(0.78 * w)):
        cv2.circle(out, (cx, h - 1 - r), r, 1, -1)
    return out.astype(bool)


def person_silhouette(h: int, w: int) -> np.ndarray:
    """bool (h, w): a standing person (head, torso, legs) filling the box."""
    out = np.zeros((h, w), np.uint8)
    cx = w // 2
    head_r = max(1, int(min(0.09 * h, 0.4 * w)))
    cv2.circle(out, (cx, head_r), head_r, 1, -1)
    cv2.ellipse(out, (cx, int(0.4 * h)), (max(1, int(0.45 * w)), max(1, int(0.2 * h))), 0, 0, 360, 1, -1)
    leg_w = max(1, int(0.18 * w))
    for lx in (cx - int(0.2 * w), cx + int(0.2 * w)):
        cv2.rectangle(out, (lx - leg_w // 2, int(0.5 * h)), (lx + leg_w // 2, h - 1), 1, -1)
    return out.astype(bool)


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return None
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


# ---------------------------------------------------------------------------------------------- transforms


class BeamOcclusion(A.DualTransform):
    """Bars across the car (poles, trunks, traffic lights) that split its mask into >= 2 regions.

    Args:
        num_beams: inclusive range of the number of bars.
        width_fraction: bar width as a fraction of the car's bounding-box width.
        angle_deg: bar angle range from the vertical (0 = upright).
        split_quantiles: each bar crosses the mask between these quantiles of its pixels along the
            bar's normal, so both sides keep part of the car.
        max_tries: redraws when a draw does not split the mask (then the last draw is kept).
        p: probability of applying.
    """

    class InitSchema(BaseTransformInitSchema):
        num_beams: tuple[int, int] = (1, 2)
        width_fraction: tuple[float, float] = (0.04, 0.15)
        angle_deg: tuple[float, float] = (-30.0, 30.0)
        split_quantiles: tuple[float, float] = (0.2, 0.8)
        max_tries: int = Field(ge=1)

    def __init__(
        self,
        num_beams: tuple[int, int] = (1, 2),
        width_fraction: tuple[float, float] = (0.04, 0.15),
        angle_deg: tuple[float, float] = (-30.0, 30.0),
        split_quantiles: tuple[float, float] = (0.2, 0.8),
        max_tries: int = 10,
        p: float = 0.5,
    ) -> None:
        super().__init__(p=p)
        self.num_beams = num_beams
        self.width_fraction = width_fraction
        self.angle_deg = angle_deg
        self.split_quantiles = split_quantiles
        self.max_tries = max_tries

    @property
    def targets_as_params(self) -> list[str]:
        return ["mask"]

    def _draw(self, mask: np.ndarray) -> np.ndarray:
        h, w = mask.shape
        y0, y1, x0, x1 = _bbox(mask)  # type: ignore[misc]
        ys, xs = np.nonzero(mask)
        removed = np.zeros((h, w), bool)
        for _ in range(self.py_random.randint(*self.num_beams)):
            angle = self.py_random.uniform(*self.angle_deg)
            width = max(1.0, self.py_random.uniform(*self.width_fraction) * (x1 - x0))
            t = math.radians(angle)
            proj = xs * math.cos(t) - ys * math.sin(t)
            q = self.py_random.uniform(*self.split_quantiles)
            offset = float(np.quantile(proj, q))
            # A point on the bar's axis at that offset along the normal, near the box centre.
            cy, cx = (y0 + y1) / 2.0, (x0 + x1) / 2.0
            c_off = cx * math.cos(t) - cy * math.sin(t)
            d = offset - c_off
            removed |= bar_mask((h, w), (cy - d * math.sin(t), cx + d * math.cos(t)), angle, width)
        return removed

    def get_params_dependent_on_data(self, params: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
        mask = np.asarray(data["mask"]).astype(bool)
        if not mask.any():
            return {"removed": np.zeros_like(mask)}
        removed = np.zeros_like(mask)
        for _ in range(self.max_tries):
            removed = self._draw(mask)
            if count_regions(mask & ~removed) >= 2:
                break
        return {"removed": removed}

    def apply(self, img: np.ndarray, removed: np.ndarray, **params: Any) -> np.ndarray:
        img = img.copy()
        img[removed] = WHITE
        return img

    def apply_to_mask(self, mask: np.ndarray, removed: np.ndarray, **params: Any) -> np.ndarray:
        mask = mask.copy()
        mask[removed] = 0
        return mask


class InstanceOcclusion(A.DualTransform):
    """A vehicle- or person-shaped occluder in front of the car: its region leaves the mask.

    The occluder stands on the car's ground line (its bottom at or below the car's bottom) and enters
    from the left or right part of the car.

    Args:
        person_probability: chance the occluder is a person (else a vehicle).
        height_fraction: occluder height as a fraction of the car's bounding-box height.
        removed_area: accepted fraction of the car's visible area removed; draws outside are redone.
        max_tries: redraws before keeping the last draw.
        p: probability of applying.
    """

    class InitSchema(BaseTransformInitSchema):
        person_probability: float = Field(ge=0, le=1)
        height_fraction: tuple[float, float] = (0.5, 1.1)
        removed_area: tuple[float, float] = (0.1, 0.6)
        max_tries: int = Field(ge=1)

    def __init__(
        self,
        person_probability: float = 0.4,
        height_fraction: tuple[float, float] = (0.5, 1.1),
        removed_area: tuple[float, float] = (0.1, 0.6),
        max_tries: int = 10,
        p: float = 0.5,
    ) -> None:
        super().__init__(p=p)
        self.person_probability = person_probability
        self.height_fraction = height_fraction
        self.removed_area = removed_area
        self.max_tries = max_tries

    @property
    def targets_as_params(self) -> list[str]:
        return ["mask"]

    def _draw(self, mask: np.ndarray) -> np.ndarray:
        h, w = mask.shape
        y0, y1, x0, x1 = _bbox(mask)  # type: ignore[misc]
        bh, bw = y1 - y0, x1 - x0
        person = self.py_random.random() < self.person_probability
        oh = max(2, int(self.py_random.uniform(*self.height_fraction) * bh))
        ow = max(
            2, int(oh * (self.py_random.uniform(0.3, 0.45) if person else self.py_random.uniform(1.6, 2.6)))
        )
        shape = person_silhouette(oh, ow) if person else vehicle_silhouette(oh, ow)
        bottom = y1 + int(self.py_random.uniform(0.0, 0.15) * bh)
        left = x0 + int(self.py_random.uniform(-0.5, 1.0) * bw) - ow // 2
        removed = np.zeros((h, w), bool)
        ty0, tx0 = bottom - oh, left
        sy0, sx0 = max(0, -ty0), max(0, -tx0)
        ty0c, tx0c = max(0, ty0), max(0, tx0)
        ty1, tx1 = min(h, bottom), min(w, left + ow)
        if ty1 > ty0c and tx1 > tx0c:
            removed[ty0c:ty1, tx0c:tx1] = shape[sy0 : sy0 + ty1 - ty0c, sx0 : sx0 + tx1 - tx0c]
        return removed & mask

    def get_params_dependent_on_data(self, params: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
        mask = np.asarray(data["mask"]).astype(bool)
        area = int(mask.sum())
        removed = np.zeros_like(mask)
        if area == 0:
            return {"removed": removed}
        lo, hi = self.removed_area
        for _ in range(self.max_tries):
            removed = self._draw(mask)
            if lo <= removed.sum() / area <= hi:
                break
        if removed.sum() >= area:  # never remove the whole car
            removed = np.zeros_like(mask)
        return {"removed": removed}

    def apply(self, img: np.ndarray, removed: np.ndarray, **params: Any) -> np.ndarray:
        img = img.copy()
        img[removed] = WHITE
        return img

    def apply_to_mask(self, mask: np.ndarray, removed: np.ndarray, **params: Any) -> np.ndarray:
        mask = mask.copy()
        mask[removed] = 0
        return mask


class Truncation(A.DualTransform):
    """The car translated in a random direction so that a fraction of its visible area leaves the frame.

    Args:
        lost_area: inclusive range of the fraction of mask pixels pushed out of the frame.
        p: probability of applying.
    """

    class InitSchema(BaseTransformInitSchema):
        lost_area: tuple[float, float] = (0.1, 0.5)

    def __init__(self, lost_area: tuple[float, float] = (0.1, 0.5), p: float = 0.5) -> None:
        super().__init__(p=p)
        self.lost_area = lost_area

    @property
    def targets_as_params(self) -> list[str]:
        return ["mask"]

    @staticmethod
    def shift_for_lost_fraction(
        mask: np.ndarray, direction_xy: tuple[float, float], fraction: float
    ) -> tuple[int, int]:
        """The smallest integer shift (dy, dx) along ``direction_xy`` that pushes ``fraction`` of the
        mask's pixels out of the frame (bisection on the shift length)."""
        h, w = mask.shape
        ys, xs = np.nonzero(mask)
        ux, uy = direction_xy

        def lost(t: float) -> tuple[float, int, int]:
            dx, dy = round(t * ux), round(t * uy)
            ny, nx = ys + dy, xs + dx
            inside = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
            return 1.0 - inside.mean(), dy, dx

        lo, hi = 0.0, float(h + w)
        for _ in range(24):
            mid = (lo + hi) / 2
            if lost(mid)[0] >= fraction:
                hi = mid
            else:
                lo = mid
        _, dy, dx = lost(hi)
        return dy, dx

    def get_params_dependent_on_data(self, params: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
        mask = np.asarray(data["mask"]).astype(bool)
        if not mask.any():
            return {"dy": 0, "dx": 0}
        angle = self.py_random.uniform(0.0, 2 * math.pi)
        fraction = self.py_random.uniform(*self.lost_area)
        dy, dx = self.shift_for_lost_fraction(mask, (math.cos(angle), math.sin(angle)), fraction)
        return {"dy": dy, "dx": dx}

    def apply(self, img: np.ndarray, dy: int, dx: int, **params: Any) -> np.ndarray:
        return _shift(img, dy, dx, WHITE)

    def apply_to_mask(self, mask: np.ndarray, dy: int, dx: int, **params: Any) -> np.ndarray:
        return _shift(mask, dy, dx, 0)


# ---------------------------------------------------------------------------------------------- pipeline


@dataclass
class AugmentConfig:
    """Switches and probabilities of the LSP training augmentations (the ablation toggles ``*_enabled``)."""

    color: bool = True
    blur: bool = True
    beam: bool = True
    instance: bool = True
    truncation: bool = True
    color_p: float = 0.8
    blur_p: float = 0.3
    beam_p: float = 0.3
    instance_p: float = 0.3
    truncation_p: float = 0.3
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    hue: float = 0.05
    blur_limit: tuple[int, int] = (3, 7)
    # Ours, off by default: down- then up-sampling (albumentations' Downscale), so the LSP sees the
    # resolution of the cars FUMET asks it about (29-60 px tall in the 320x96 proof world).
    lowres: bool = False
    lowres_p: float = 0.5
    lowres_scale: tuple[float, float] = (0.1, 0.4)
    # Share of the car's visible area that Truncation pushes out of the frame and InstanceOcclusion
    # covers. The defaults stop at KITTI's Hard (truncation <= 0.5; occlusion level 2: up to 80 %
    # hidden); a KITTI-format set also holds the cars beyond it (truncated up to ~1, level 3).
    truncation_area: tuple[float, float] = (0.1, 0.5)
    occlusion_area: tuple[float, float] = (0.1, 0.6)

    _TUPLES = ("blur_limit", "lowres_scale", "truncation_area", "occlusion_area")

    def __post_init__(self) -> None:
        for name in ("truncation_area", "occlusion_area"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi < 1.0:
                raise ValueError(f"augment {name} must be 0 <= low <= high < 1, got ({lo}, {hi})")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for key in self._TUPLES:
            d[key] = list(d[key])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AugmentConfig:
        kw = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        for key in cls._TUPLES:
            if key in kw:
                kw[key] = tuple(kw[key])
        return cls(**kw)


ABLATIONS: dict[str, AugmentConfig] = {
    "none": AugmentConfig(beam=False, instance=False, truncation=False),
    "no_beam": AugmentConfig(beam=False),
    "no_instance": AugmentConfig(instance=False),
    "no_truncation": AugmentConfig(truncation=False),
    "all": AugmentConfig(),
}
"""The five rows of the augmentation ablation (colour and blur on in each, as in the paper)."""


def reseed(pipeline: A.Compose, seed: int) -> None:
    """Seed a pipeline so that its transforms share one (numpy, python) generator pair.

    ``Compose.set_random_seed`` seeds every child with the same seed, which makes their draws, and
    hence their apply decisions, identical; one shared stream keeps them independent.
    """
    pipeline.set_random_state(np.random.default_rng(seed), random.Random(seed))


def build_augmentations(config: AugmentConfig | None = None, seed: int | None = None) -> A.Compose | None:
    """The training pipeline on ``(image, mask)``; None when every switch is off.

    Order: colour jitter, blur and low resolution (``lowres``, off by default; image only),
    truncation, instance occlusion, beam occlusion (last, so its split of the mask into >= 2
    regions holds in the output). Use ``reseed`` (not ``set_random_seed``) to replay a draw.
    """
    cfg = config or AugmentConfig()
    transforms: list[A.BasicTransform] = []
    if cfg.color:
        transforms.append(
            A.ColorJitter(
                brightness=cfg.brightness,
                contrast=cfg.contrast,
                saturation=cfg.saturation,
                hue=cfg.hue,
                p=cfg.color_p,
            )
        )
    if cfg.blur:
        transforms.append(A.GaussianBlur(blur_limit=cfg.blur_limit, p=cfg.blur_p))
    if cfg.lowres:
        transforms.append(
            A.Downscale(
                scale_range=cfg.lowres_scale,
                interpolation_pair={"downscale": cv2.INTER_AREA, "upscale": cv2.INTER_LINEAR},
                p=cfg.lowres_p,
            )
        )
    if cfg.truncation:
        transforms.append(Truncation(lost_area=cfg.truncation_area, p=cfg.truncation_p))
    if cfg.instance:
        transforms.append(InstanceOcclusion(removed_area=cfg.occlusion_area, p=cfg.instance_p))
    if cfg.beam:
        transforms.append(BeamOcclusion(p=cfg.beam_p))
    if not transforms:
        return None
    pipeline = A.Compose(transforms)
    if seed is not None:
        reseed(pipeline, seed)
    return pipeline
