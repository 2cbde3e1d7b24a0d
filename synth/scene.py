"""Street scenes: a gently curving road with lane markings, kerbs, sidewalks, facades and hedges, and
posed catalogue cars, ray-cast exactly (see ``synth.camera`` for the frame conventions).

Geometry (world frame x right, y down, z forward; the road surface is the plane y = 0):
- road centreline x_c(z) = sum_i a_i sin(w_i z + phi_i); a point's lateral offset is d = x - x_c(z);
- asphalt |d| < ``ROAD_HALF_M`` (two 3.5 m driving lanes and two parking strips), kerb stones, a
  sidewalk, then on each side a vertical wall surface d = +-offset whose height varies block by
  block (buildings with windows, or low hedges with ground behind them);
- cars are convex-solid models (``synth.carshape``) standing on the road.

Every surface texture is a pure function of surface coordinates (``synth.textures``), so views
from different poses agree (what a photometric loss needs). Depth is exact z-depth: planes and
car solids are intersected in closed form, the curved walls by Newton iterations to 1e-4 m.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from synth.camera import Camera, rot_y
from synth.catalogue import CarModel
from synth.render import (
    AMBIENT,
    SUN_DIR_WORLD,
    CarHits,
    paint_colour,
    raster_car,
    shade_car,
    solids_for,
    to_uint8,
)
from synth.textures import fractal_noise, hash_unit, value_noise

LANE_HALF_M = 1.75
DRIVING_HALF_M = 3.5
ROAD_HALF_M = 5.5
KERB_M = 0.15
MAX_T_M = 400.0
MAX_CAR_DISTANCE_M = 100.0
SKY_HORIZON = np.array([0.78, 0.84, 0.90])
SKY_ZENITH = np.array([0.36, 0.55, 0.86])


@dataclass(frozen=True)
class Road:
    """Centreline x_c(z) = sum a_i sin(w_i z + phi_i) (metres, radians per metre, radians)."""

    amplitudes_m: tuple[float, ...] = ()
    omegas_rad_per_m: tuple[float, ...] = ()
    phases_rad: tuple[float, ...] = ()

    def centre_x(self, z: np.ndarray | float) -> np.ndarray:
        z = np.asarray(z, np.float64)
        out = np.zeros_like(z)
        for a, w, p in zip(self.amplitudes_m, self.omegas_rad_per_m, self.phases_rad, strict=True):
            out = out + a * np.sin(w * z + p)
        return out

    def slope(self, z: np.ndarray | float) -> np.ndarray:
        """dx_c/dz (tangent of the road heading)."""
        z = np.asarray(z, np.float64)
        out = np.zeros_like(z)
        for a, w, p in zip(self.amplitudes_m, self.omegas_rad_per_m, self.phases_rad, strict=True):
            out = out + a * w * np.cos(w * z + p)
        return out

    def centre_and_slope(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x_c(z), dx_c/dz) sharing the trigonometry."""
        z = np.asarray(z, np.float64)
        x = np.zeros_like(z)
        dx = np.zeros_like(z)
        for a, w, p in zip(self.amplitudes_m, self.omegas_rad_per_m, self.phases_rad, strict=True):
            arg = w * z + p
            x = x + a * np.sin(arg)
            dx = dx + a * w * np.cos(arg)
        return x, dx

    def heading(self, z: np.ndarray | float) -> np.ndarray:
        """Road heading at z in radians (0 = +z, > 0 = turning right)."""
        return np.arctan(self.slope(z))

    def point(self, z: float, d: float) -> tuple[float, float]:
        """World (x, z) of the road point at along-road z with lateral offset d."""
        return float(self.centre_x(z) + d), float(z)


@dataclass(frozen=True)
class Side:
    """One roadside: wall offset from the centreline and its blocks along z.

    starts_m: (n,) ascending z where each block starts; tops_m: (n,) wall height of each block;
    hedge: (n,) bool, True for a hedge (else a building facade); colours: (n, 3) in [0, 1].
    """

    offset_m: float
    starts_m: np.ndarray
    tops_m: np.ndarray
    hedge: np.ndarray
    colours: np.ndarray

    def block(self, z: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(self.starts_m, z, side="right") - 1, 0, len(self.starts_m) - 1)


@dataclass(frozen=True)
class World:
    """Static street: road shape, left (-1) and right (+1) sides, texture seed."""

    road: Road
    left: Side
    right: Side
    seed: int


@dataclass(frozen=True)
class PlacedCar:
    """A car standing on the road: world position of its footprint centre and heading (rot_y)."""

    model: CarModel
    colour: str
    x_m: float
    z_m: float
    yaw_rad: float
    track_id: int = 0

    @property
    def R_world_car(self) -> np.ndarray:  # noqa: N802 (matrix notation, like Camera.R_world_cam)
        """World-from-car rotation (3, 3)."""
        return rot_y(self.yaw_rad)

    @property
    def t_world_car(self) -> np.ndarray:
        return np.array([self.x_m, 0.0, self.z_m])


@dataclass
class SceneRender:
    """A rendered frame.

    image: uint8 (H, W, 3); depth: float32 (H, W) z-depth in metres, 0 where no surface (sky);
    road_mask: bool (H, W) visible asphalt; visible / amodal: bool (n, H, W) per input car, its
    visible pixels and all pixels it covers ignoring other cars (within the image).
    """

    image: np.ndarray
    depth: np.ndarray
    road_mask: np.ndarray
    visible: np.ndarray
    amodal: np.ndarray
    cars: list[PlacedCar] = field(default_factory=list)


def make_world(
    rng: np.random.Generator, z_min_m: float, z_max_m: float, seed: int, curvy: bool = True
) -> World:
    """A random street covering z in [z_min_m, z_max_m]."""
    if curvy:
        road = Road(
            amplitudes_m=(float(rng.uniform(2.0, 6.0)), float(rng.uniform(0.5, 1.5))),
            omegas_rad_per_m=(
                2 * np.pi / float(rng.uniform(180, 320)),
                2 * np.pi / float(rng.uniform(70, 120)),
            ),
            phases_rad=(float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(0, 2 * np.pi))),
        )
    else:
        road = Road()

    def side() -> Side:
        starts, z = [], z_min_m - 60.0
        while z < z_max_m + 60.0:
            starts.append(z)
            z += float(rng.uniform(8.0, 26.0))
        n = len(starts)
        hedge = rng.random(n) < 0.25
        tops = np.where(hedge, rng.uniform(1.2, 2.2, n), rng.uniform(5.0, 18.0, n))
        base = rng.uniform(0.35, 0.85, (n, 1)) * np.array([1.0, 0.92, 0.82]) ** rng.uniform(0.0, 3.0, (n, 1))
        return Side(
            ROAD_HALF_M + KERB_M + float(rng.uniform(2.5, 4.5)),
            np.asarray(starts),
            tops,
            hedge,
            np.clip(base, 0.0, 1.0),
        )

    return World(road, side(), side(), seed)


# ----------------------------------------------------------------------------------------- intersections


def _ground_t(origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -origin[1] / dirs[:, 1]
    return np.where((dirs[:, 1] > 1e-9) & (t < MAX_T_M), t, np.inf)


def _wall_t(road: Road, side: Side, sign: float, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Ray parameter of the wall d = sign * offset, inf where missed or above the block's top."""
    ox, oz = origin[0], origin[2]
    dx, dz = dirs[:, 0], dirs[:, 2]
    target = sign * side.offset_m
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (target + road.centre_x(oz) - ox) / (dx - road.slope(oz) * dz)
        ok = (t > 0) & (t < MAX_T_M)
        t = np.where(ok, t, 1.0)
        for _ in range(5):
            xc, sl = road.centre_and_slope(oz + t * dz)
            f = ox + t * dx - xc - target
            t = np.clip(t - f / (dx - sl * dz), 1e-3, 2 * MAX_T_M)
        z = oz + t * dz
        f = ox + t * dx - road.centre_x(z) - target
    # Lateral residual below 1 mm; the depth error is at most that over the grazing angle's sine.
    ok &= np.isfinite(t) & (np.abs(f) < 1e-3) & (t < MAX_T_M)
    height = -(origin[1] + t * dirs[:, 1])
    ok &= height <= side.tops_m[side.block(z)]
    return np.where(ok, t, np.inf)


# ----------------------------------------------------------------------------------------------- shading


def _ground_albedo(
    world: World, s: np.ndarray, d: np.ndarray, wall_offset: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Albedo (M, 3) of road-plane points at along-road s and lateral d, and the asphalt mask (M,)."""
    seed = world.seed
    ad = np.abs(d)
    out = np.empty((len(s), 3))
    asphalt = ad < ROAD_HALF_M
    g = (
        0.30
        + 0.16 * (fractal_noise(s, d, 1.5, seed + 1) - 0.5)
        + 0.12 * (value_noise(s, d, 0.06, seed + 2) - 0.5)
    )
    out[:] = g[:, None] * np.array([1.0, 1.0, 1.04])
    wear = 0.75 + 0.25 * value_noise(s, d, 0.3, seed + 3)
    centre = (ad < 0.07) & (np.mod(s, 9.0) < 3.5)
    edge = np.abs(ad - DRIVING_HALF_M) < 0.07
    bays = (ad > DRIVING_HALF_M) & (ad < ROAD_HALF_M - 0.3) & (np.mod(s, 6.0) < 0.12)
    marks = asphalt & (centre | edge | bays)
    out[marks] = (0.88 * wear[marks])[:, None]
    kerb = ~asphalt & (ad < ROAD_HALF_M + KERB_M)
    out[kerb] = (
        (0.60 + 0.1 * value_noise(s[kerb], d[kerb], 0.05, seed + 4)) * (np.mod(s[kerb], 1.0) > 0.02)
    )[:, None]
    walk = ~asphalt & ~kerb & (ad < wall_offset)
    tile_s, tile_d = np.floor(s[walk] / 0.5), np.floor(d[walk] / 0.5)
    joint = (np.abs(np.mod(s[walk], 0.5) - 0.25) > 0.23) | (np.abs(np.mod(d[walk], 0.5) - 0.25) > 0.23)
    tone = 0.50 + 0.12 * hash_unit(tile_s.astype(np.int64), tile_d.astype(np.int64), seed + 5)
    tone += 0.06 * (value_noise(s[walk], d[walk], 0.04, seed + 6) - 0.5)
    out[walk] = (np.where(joint, 0.32, tone))[:, None] * np.array([1.0, 0.97, 0.92])
    grass = ad >= wall_offset
    gv = 0.6 + 0.8 * fractal_noise(s[grass], d[grass], 0.4, seed + 7)
    out[grass] = gv[:, None] * np.array([0.16, 0.30, 0.10])
    return out, asphalt


def _wall_albedo(world: World, side: Side, s: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Albedo (M, 3) of wall points at along-road s and height h."""
    seed = world.seed + (17 if side is world.right else 29)
    blk = side.block(s)
    s_loc = s - side.starts_m[blk]
    colour = side.colours[blk]
    out = colour * (0.85 + 0.35 * (fractal_noise(s, h, 0.6, seed) - 0.5))[:, None]
    out *= (0.92 + 0.08 * value_noise(s, h, 0.05, seed + 1))[:, None]
    hedge = side.hedge[blk]
    leaves = 0.5 + 0.9 * fractal_noise(s[hedge], h[hedge], 0.18, seed + 2, octaves=4)
    out[hedge] = leaves[:, None] * np.array([0.12, 0.28, 0.07])
    bld = ~hedge
    floor_h = np.mod(h, 3.2)
    col = np.mod(s_loc, 2.7)
    window = bld & (h > 3.2) & (floor_h > 0.9) & (floor_h < 2.3) & (col > 0.7) & (col < 2.0)
    shop = bld & (h < 3.2) & (h > 0.4) & (h < 2.6) & (np.mod(s_loc, 6.0) > 0.8) & (np.mod(s_loc, 6.0) < 5.2)
    glass = window | shop
    refl = 0.10 + 0.14 * value_noise(s[glass], h[glass], 1.3, seed + 3)
    out[glass] = refl[:, None] * np.array([0.85, 0.95, 1.15])
    frame = bld & ~glass & (h > 3.2) & (floor_h > 0.8) & (floor_h < 2.4) & (col > 0.6) & (col < 2.1)
    out[frame] *= 0.55
    cornice = bld & (h > side.tops_m[blk] - 0.35)
    out[cornice] *= 0.6
    return np.clip(out, 0.0, 1.0)


def _lambert(normal_world: np.ndarray) -> np.ndarray:
    return AMBIENT + (1 - AMBIENT) * np.clip(normal_world @ SUN_DIR_WORLD, 0.0, None)


# ------------------------------------------------------------------------------------------------ render


def supersampled_camera(cam: Camera, factor: int) -> Camera:
    """The camera whose ``factor`` x ``factor`` pixel blocks tile ``cam``'s pixels exactly.

    Pixel centres sit at integer coordinates (``Camera.pixel_rays``), so output pixel u covers
    [u - 0.5, u + 0.5] and its sub-samples lie at u + (k - (factor - 1) / 2) / factor: the fine
    camera has ``f' = factor f`` and ``c' = factor c + (factor - 1) / 2``.
    """
    if factor < 1:
        raise ValueError(f"supersampling factor must be >= 1, got {factor}")
    scale = np.diag([float(factor), float(factor), 1.0])
    K = scale @ cam.K
    K[0, 2] += (factor - 1) / 2
    K[1, 2] += (factor - 1) / 2
    return Camera(K, cam.width_px * factor, cam.height_px * factor, cam.R_world_cam, cam.t_world_cam)


def render_scene(world: World, cars: list[PlacedCar], cam: Camera, supersample: int = 1) -> SceneRender:
    """Ray-cast the world and the cars for one camera (see ``SceneRender`` for the outputs).

    With ``supersample`` s > 1 the colour image is the box-filtered mean (in linear colour) of an
    s x s grid of rays per pixel, so textures finer than a pixel average out instead of aliasing;
    depth and masks stay exact at the pixel centres (one more ray per pixel).
    """
    linear, render = _cast_scene(world, cars, cam)
    if supersample > 1:
        fine, _ = _cast_scene(world, cars, supersampled_camera(cam, supersample))
        H, W = cam.height_px, cam.width_px
        linear = fine.reshape(H, supersample, W, supersample, 3).mean(axis=(1, 3))
    render.image = to_uint8(linear)
    return render


def _cast_scene(world: World, cars: list[PlacedCar], cam: Camera) -> tuple[np.ndarray, SceneRender]:
    """One ray per pixel: linear RGB (H, W, 3) and the frame (its ``image`` left empty)."""
    H, W = cam.height_px, cam.width_px
    dirs = (cam.pixel_rays().reshape(-1, 3)) @ cam.R_world_cam.T
    o = cam.t_world_cam
    t_ground = _ground_t(o, dirs)
    # Only rays that reach the road plane beyond a wall (or never) can hit that wall first.
    g = np.isfinite(t_ground)
    pg = o + np.where(g, t_ground, 0.0)[:, None] * dirs
    d_ground = pg[:, 0] - world.road.centre_x(pg[:, 2])
    t_walls = []
    for side, sign in ((world.left, -1.0), (world.right, 1.0)):
        t = np.full(len(dirs), np.inf)
        cand = np.flatnonzero(~g | (sign * d_ground > side.offset_m - 1e-3))
        t[cand] = _wall_t(world.road, side, sign, o, dirs[cand])
        t_walls.append(t)
    stack = np.stack([t_ground, *t_walls])
    which = np.argmin(stack, axis=0)
    t_world = stack[which, np.arange(len(dirs))]
    hit_world = np.isfinite(t_world)

    # Sky.
    up = np.clip(-dirs[:, 1] / np.linalg.norm(dirs, axis=1), 0.0, 1.0)[:, None]
    rgb = SKY_HORIZON + (SKY_ZENITH - SKY_HORIZON) * np.sqrt(up)

    p = o + np.where(hit_world, t_world, 0.0)[:, None] * dirs
    road = world.road
    d_lat = p[:, 0] - road.centre_x(p[:, 2])
    ground = hit_world & (which == 0)
    wall_offset = np.where(d_lat < 0, world.left.offset_m, world.right.offset_m)
    alb, asphalt = _ground_albedo(world, p[ground, 2], d_lat[ground], wall_offset[ground])
    shade_g = np.full(int(ground.sum()), _lambert(np.array([[0.0, -1.0, 0.0]]))[0])
    # Soft contact shadows under the cars.
    pg_x, pg_z = p[ground, 0], p[ground, 2]
    for car in cars:
        reach = car.model.length_m / 2 + 0.5
        near = np.flatnonzero((np.abs(pg_x - car.x_m) < reach) & (np.abs(pg_z - car.z_m) < reach))
        if near.size == 0:
            continue
        dx, dz = pg_x[near] - car.x_m, pg_z[near] - car.z_m
        R = car.R_world_car
        qx = dx * R[0, 0] + dz * R[2, 0]  # car-frame x and z of the ground points
        qz = dx * R[0, 2] + dz * R[2, 2]
        ax = np.clip((car.model.width_m / 2 + 0.25 - np.abs(qx)) / 0.5, 0.0, 1.0)
        az = np.clip((car.model.length_m / 2 + 0.25 - np.abs(qz)) / 0.5, 0.0, 1.0)
        shade_g[near] *= 1.0 - 0.6 * ax * az
    rgb[ground] = alb * shade_g[:, None]
    road_mask = np.zeros(len(dirs), bool)
    road_mask[np.flatnonzero(ground)[asphalt]] = True
    for k, (side, sign) in enumerate(((world.left, -1.0), (world.right, 1.0)), start=1):
        sel = hit_world & (which == k)
        if not sel.any():
            continue
        slope = road.slope(p[sel, 2])
        n = np.stack([-sign * np.ones_like(slope), np.zeros_like(slope), sign * slope], axis=1)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        rgb[sel] = _wall_albedo(world, side, p[sel, 2], -p[sel, 1]) * _lambert(n)[:, None]

    depth = np.where(hit_world, t_world, np.inf).reshape(H, W)
    rgb = rgb.reshape(H, W, 3)
    road_mask = road_mask.reshape(H, W)
    visible = np.zeros((len(cars), H, W), bool)
    amodal = np.zeros((len(cars), H, W), bool)
    owner = np.full((H, W), -1, np.int32)
    for i, car in enumerate(cars):
        if np.hypot(car.x_m - o[0], car.z_m - o[2]) > MAX_CAR_DISTANCE_M:
            continue
        ras = raster_car(car.model, cam, car.R_world_car, car.t_world_car)
        if ras is None:
            continue
        v0, v1, u0, u1 = ras.window
        hit = ras.hits.hit
        amodal[i, v0:v1, u0:u1] = hit
        closer = hit & (ras.hits.t < depth[v0:v1, u0:u1])
        if not closer.any():
            continue
        hits_closer = CarHits(np.where(closer, ras.hits.t, np.inf), ras.hits.solid, ras.hits.plane)
        car_rgb = shade_car(
            car.model,
            paint_colour(car.colour),
            solids_for(car.model),
            hits_closer,
            ras.origin_car,
            ras.dirs_car,
            car.R_world_car,
        )
        rgb[v0:v1, u0:u1][closer] = car_rgb
        depth[v0:v1, u0:u1][closer] = ras.hits.t[closer]
        owner[v0:v1, u0:u1][closer] = i
    for i in range(len(cars)):
        visible[i] = owner == i
    road_mask &= owner < 0
    depth_out = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    empty = np.zeros((0, 0, 3), np.uint8)
    return rgb, SceneRender(empty, depth_out, road_mask, visible, amodal, list(cars))
