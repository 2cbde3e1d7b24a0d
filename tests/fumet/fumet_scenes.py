"""Analytic driving scenes for FUMET tests: a pinhole camera over a flat road with box cars.

Exact depth maps by ray casting (torch, float64 by default): the ground plane and boxes
(yawed about the vertical axis) are intersected analytically per pixel, so every quantity FUMET
measures (camera height, road normal, car heights, horizon) has a closed-form answer.

World frame: centred at the camera, level, x right, y down, z forward; the ground is the plane
``y = camera_height_m``. The camera may pitch down by ``pitch_rad`` about its x axis.

Import from tests with ``from fumet_scenes import ...`` (``tests/fumet/conftest.py`` puts this
folder on ``sys.path``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

SKY_DEPTH = 1.0e3  # depth given to pixels that hit nothing (finite, so geometry stays finite)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera ``camera_height_m`` above the ground, pitched down by ``pitch_rad``."""

    H: int = 96
    W: int = 320
    fx: float = 185.0
    fy: float = 185.0
    cx: float = 160.0
    cy: float = 48.0
    camera_height_m: float = 1.65
    pitch_rad: float = 0.0

    def intrinsics(self, dtype: torch.dtype = torch.float64) -> Tensor:
        """(3, 3) pixel intrinsics."""
        return torch.tensor([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=dtype)

    def rotation_cam_to_world(self, dtype: torch.dtype = torch.float64) -> Tensor:
        """(3, 3) camera-to-world rotation (columns: the camera axes in the world frame)."""
        c, s = math.cos(self.pitch_rad), math.sin(self.pitch_rad)
        return torch.tensor([[1, 0, 0], [0, c, s], [0, -s, c]], dtype=dtype)

    def up_normal(self, dtype: torch.dtype = torch.float64) -> Tensor:
        """(3,) the ground's upward unit normal in the camera frame."""
        return self.rotation_cam_to_world(dtype).T @ torch.tensor([0.0, -1.0, 0.0], dtype=dtype)

    def horizon_row(self) -> float:
        """Row of the horizon at the principal column (above ``cy`` when pitched down)."""
        return self.cy - self.fy * math.tan(self.pitch_rad)


@dataclass(frozen=True)
class Box:
    """A box standing on the ground (or lifted by ``lift_m``), yawed by ``yaw_rad`` about y.

    ``x_m``, ``z_m``: world position of the footprint centre; ``height_m``, ``width_m``
    (along local x), ``length_m`` (along local z).
    """

    x_m: float
    z_m: float
    height_m: float = 1.5
    width_m: float = 1.8
    length_m: float = 4.5
    yaw_rad: float = 0.0
    lift_m: float = 0.0


@dataclass
class Scene:
    """A rendered scene: depth, masks and the ground truth they came from."""

    camera: Camera
    depth: Tensor  # (H, W) z-depth, metres (SKY_DEPTH where nothing is hit)
    road_mask: Tensor  # (H, W) bool, the ground is the first hit
    car_masks: Tensor  # (N, H, W) bool, visible pixels of each car (occluders excluded)
    car_heights_m: Tensor  # (N,)
    sky_mask: Tensor = field(repr=False)  # (H, W) bool

    @property
    def intrinsics(self) -> Tensor:
        """(3, 3) pixel intrinsics in the depth's dtype."""
        return self.camera.intrinsics(self.depth.dtype)


def camera_rays(camera: Camera, dtype: torch.dtype = torch.float64) -> tuple[Tensor, Tensor]:
    """Per-pixel rays: (camera frame with z = 1, world frame), each (H, W, 3)."""
    v, u = torch.meshgrid(
        torch.arange(camera.H, dtype=dtype), torch.arange(camera.W, dtype=dtype), indexing="ij"
    )
    rays_c = torch.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, torch.ones_like(u)], -1)
    return rays_c, rays_c @ camera.rotation_cam_to_world(dtype).T


def ground_depth(camera: Camera, rays_w: Tensor) -> Tensor:
    """(H, W) ray parameter (= z-depth, as camera rays have z = 1) of the ground; inf if missed."""
    dy = rays_w[..., 1]
    t = camera.camera_height_m / torch.where(dy > 0, dy, torch.ones_like(dy))
    return torch.where(dy > 1e-12, t, torch.full_like(t, math.inf))


def box_depth(camera: Camera, box: Box, rays_w: Tensor) -> Tensor:
    """(H, W) ray parameter of the nearest hit of ``box`` (slab method); inf where missed."""
    dtype = rays_w.dtype
    c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
    R_y = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=dtype)  # local -> world
    centre = torch.tensor(
        [box.x_m, camera.camera_height_m - box.lift_m - box.height_m / 2, box.z_m], dtype=dtype
    )
    half = torch.tensor([box.width_m / 2, box.height_m / 2, box.length_m / 2], dtype=dtype)
    origin = R_y.T @ (-centre)  # camera centre in box coordinates
    d = rays_w @ R_y  # rays in box coordinates (R_y^T d for each ray)
    tiny = 1e-15
    d = torch.where(d.abs() < tiny, torch.full_like(d, tiny), d)
    t1 = (-half - origin) / d
    t2 = (half - origin) / d
    t_near = torch.minimum(t1, t2).amax(dim=-1)
    t_far = torch.maximum(t1, t2).amin(dim=-1)
    hit = (t_near <= t_far) & (t_far > 0) & (t_near > 0)
    return torch.where(hit, t_near, torch.full_like(t_near, math.inf))


def render(
    camera: Camera,
    cars: list[Box] | tuple[Box, ...] = (),
    occluders: list[Box] | tuple[Box, ...] = (),
    dtype: torch.dtype = torch.float64,
) -> Scene:
    """Ray-cast the ground, the cars and the occluders (boxes without a mask)."""
    _, rays_w = camera_rays(camera, dtype)
    layers = [ground_depth(camera, rays_w)]
    layers += [box_depth(camera, b, rays_w) for b in cars]
    layers += [box_depth(camera, b, rays_w) for b in occluders]
    stack = torch.stack(layers)  # (1 + N + M, H, W)
    nearest, which = stack.min(dim=0)
    sky = torch.isinf(nearest)
    depth = torch.where(sky, torch.full_like(nearest, SKY_DEPTH), nearest)
    road = (which == 0) & ~sky
    masks = torch.stack([(which == 1 + i) & ~sky for i in range(len(cars))]) if cars else None
    if masks is None:
        masks = torch.zeros(0, camera.H, camera.W, dtype=torch.bool)
    heights = torch.tensor([b.height_m for b in cars], dtype=dtype)
    return Scene(camera, depth, road, masks, heights, sky)


def plane_depth(camera: Camera, dtype: torch.dtype = torch.float64) -> Tensor:
    """(H, W) depth of the bare ground (SKY_DEPTH above the horizon)."""
    return render(camera, dtype=dtype).depth


def write_world(
    out: Path,
    sequences: int = 2,
    frames: int = 6,
    size: tuple[int, int] = (320, 96),
    heights: str = "1.65",
    seed: int = 0,
) -> Path:
    """A tiny ``fumet-synth`` world (the project's one renderer) in the KITTI raw layout, split ``synth``.

    Sequences of one camera height share the date folder ``2030_01_01`` (one rig); a 6-frame
    sequence has training frames 1 and 2 (both neighbours exist, neither is a test frame).
    """
    from synth import fumet_synth

    argv = ["--out", str(out), "--sequences", str(sequences), "--frames", str(frames), "--seed", str(seed)]
    argv += ["--width", str(size[0]), "--height", str(size[1]), "--camera-heights", heights]
    assert fumet_synth.main(argv) == 0
    return out
