"""Vectorised ray casting of catalogue cars (numpy only, no OpenGL).

A car is a handful of convex solids (``synth.carshape``); a ray enters a convex solid at the
largest entering-plane parameter and leaves at the smallest exiting one, so one matrix product of
the ray directions with all plane normals intersects every ray with every solid exactly. Depths
are exact z-depths (rays are K^-1 [u, v, 1], so the ray parameter is z).

``raster_car`` casts a posed car into a camera image, solid by solid over the pixel window of
each solid's projected bounding box; ``shade_car`` colours the hits. ``render_car_crop`` renders
one car alone (the DVM-CAR photo look once whitened and letterboxed); ``synth.scene.render_scene``
uses ``raster_car`` and ``shade_car`` for whole street scenes.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from synth.camera import Camera, rot_x, rot_y
from synth.carshape import (
    ARCH_MARGIN_M,
    BODY,
    CABIN,
    FACE_CAP,
    FACE_FRONT,
    FACE_NOSE,
    FACE_REAR,
    FACE_SIDE,
    FACE_TAIL,
    FACE_TOP,
    WHEEL,
    CarSolids,
    box_corners,
    build_solids,
)
from synth.catalogue import COLOURS, CarModel

# Towards the sun, world frame (y down): high, from the front left.
SUN_DIR_WORLD = np.array([-0.35, -0.85, 0.40]) / np.linalg.norm([-0.35, -0.85, 0.40])
AMBIENT = 0.38
RUGGED_BODIES = frozenset({"SUV", "van", "pickup"})


@lru_cache(maxsize=1024)
def solids_for(model: CarModel) -> CarSolids:
    """Cached ``build_solids`` (models are frozen dataclasses, hence hashable)."""
    return build_solids(model)


@dataclass
class CarHits:
    """Intersections of rays with one car (car frame), over a pixel window or a flat list of rays.

    t: float (...) ray parameter = z-depth in metres, inf where the ray misses.
    solid: int (...) index of the solid hit (undefined where missed).
    plane: int (...) index of the entry plane within that solid.
    """

    t: np.ndarray
    solid: np.ndarray
    plane: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.t)


def intersect_convex(
    normals: np.ndarray, offsets: np.ndarray, origin: np.ndarray, dirs: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Entry parameter of rays o + t d (one common origin o outside the solid) into one convex solid.

    The solid is {p : n_i . p <= d_i}. With b_i = d_i - n_i . o, planes with b_i < 0 have the origin
    outside: a ray enters the solid only if it enters all of them (n_i . d < 0), at the largest
    b_i / (n_i . d). Planes with b_i >= 0 can only be exited, and the entry point is inside all of them
    iff (n_i . d) t_enter <= b_i.

    Args:
        normals: (P, 3) outward plane normals; offsets: (P,) plane offsets.
        origin: (3,) common ray origin; dirs: (M, 3) ray directions.

    Returns:
        t (M,) float32 entry parameter (inf where the ray misses; also inf for every ray when the
        origin is inside the solid) and the index (M,) of the entry plane.
    """
    b = (offsets - normals @ origin).astype(dirs.dtype)  # (P,)
    normals = normals.astype(dirs.dtype)
    entry = np.flatnonzero(b < 0)
    if entry.size == 0:  # the origin is inside the solid: no entry point
        return np.full(len(dirs), np.inf, np.float32), np.zeros(len(dirs), np.int64)
    exit_ = np.flatnonzero(b >= 0)
    a_entry = dirs @ normals[entry].T  # (M, E)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_all = np.where(a_entry < 0, b[entry] / a_entry, np.inf)  # inf: never enters that half-space
    k = (
        np.argmax(np.where(np.isinf(t_all), -np.inf, t_all), axis=1)
        if entry.size > 1
        else np.zeros(len(dirs), int)
    )
    t_enter = t_all.max(axis=1)
    ok = np.isfinite(t_enter) & (t_enter > 1e-6)
    if exit_.size:
        a_exit = dirs @ normals[exit_].T  # (M, X)
        ok &= (a_exit * np.where(ok, t_enter, 0.0)[:, None] <= b[exit_]).all(axis=1)
    return np.where(ok, t_enter, np.inf).astype(np.float32), entry[k]


_BOX_EDGES = np.array([(i, i ^ b) for i in range(8) for b in (1, 2, 4) if i < i ^ b])
NEAR_M = 0.05


def _box_window(
    corners_world: np.ndarray, cam: Camera, window: tuple[int, int, int, int]
) -> tuple[int, int, int, int] | None:
    """Pixel window (v0, v1, u0, u1) covering the projection of a box, clipped to ``window``.

    ``corners_world`` are the 8 corners (8, 3) in ``_corners`` order; the box is clipped at the near
    plane z = ``NEAR_M`` first, so boxes reaching behind the camera get a tight window too.
    """
    p = cam.to_camera(corners_world)
    z = p[:, 2]
    front = z > NEAR_M
    if not front.any():
        return None
    pts = [p[front]]
    a, b = p[_BOX_EDGES[:, 0]], p[_BOX_EDGES[:, 1]]
    crossing = (a[:, 2] > NEAR_M) != (b[:, 2] > NEAR_M)
    if crossing.any():
        a, b = a[crossing], b[crossing]
        s = (NEAR_M - a[:, 2]) / (b[:, 2] - a[:, 2])
        pts.append(a + s[:, None] * (b - a))
    q = np.concatenate(pts) @ cam.K.T
    uv = q[:, :2] / q[:, 2:3]
    v0, v1, u0, u1 = window
    lo = np.floor(uv.min(0)) - 1
    hi = np.ceil(uv.max(0)) + 2
    w = (int(max(v0, lo[1])), int(min(v1, hi[1])), int(max(u0, lo[0])), int(min(u1, hi[0])))
    if w[0] >= w[1] or w[2] >= w[3]:
        return None
    return w


def _corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    idx = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)])
    return np.where(idx == 1, hi, lo)


@dataclass
class CarRaster:
    """One car ray-cast over a pixel window of a camera image.

    window: (v0, v1, u0, u1) pixel window (end-exclusive) in the image.
    hits: ``CarHits`` with arrays of the window's shape (h, w).
    origin_car: (3,) camera centre in the car frame; dirs_car: (h, w, 3) ray directions there.
    """

    window: tuple[int, int, int, int]
    hits: CarHits
    origin_car: np.ndarray
    dirs_car: np.ndarray


def raster_car(
    model: CarModel, cam: Camera, R_world_car: np.ndarray, t_world_car: np.ndarray
) -> CarRaster | None:
    """Ray-cast a posed car in a camera's image, solid by solid over each solid's projected box.

    Returns None when the car projects outside the image or lies behind the camera.
    """
    solids = solids_for(model)
    full = (0, cam.height_px, 0, cam.width_px)
    lo_all, hi_all = solids.bounds[:, 0].min(0), solids.bounds[:, 1].max(0)
    win = _box_window(_corners(lo_all, hi_all) @ R_world_car.T + t_world_car, cam, full)
    if win is None:
        return None
    v0, v1, u0, u1 = win
    R_car_cam = R_world_car.T @ cam.R_world_cam
    dirs_car = cam.pixel_rays(u0, v0, u1, v1) @ R_car_cam.T
    origin_car = R_world_car.T @ (cam.t_world_cam - t_world_car)
    dirs32 = dirs_car.astype(np.float32)  # intersection in float32: depth error ~1e-7 relative
    h, w = v1 - v0, u1 - u0
    t_best = np.full((h, w), np.inf, np.float32)
    solid = np.zeros((h, w), np.int16)
    plane = np.zeros((h, w), np.int16)
    for k in range(len(solids.kinds)):
        corners = _corners(solids.bounds[k, 0], solids.bounds[k, 1]) @ R_world_car.T + t_world_car
        sub = _box_window(corners, cam, win)
        if sub is None:
            continue
        sv0, sv1, su0, su1 = sub[0] - v0, sub[1] - v0, sub[2] - u0, sub[3] - u0
        d = dirs32[sv0:sv1, su0:su1].reshape(-1, 3)
        t, pl = intersect_convex(
            solids.normals[k].astype(np.float64), solids.offsets[k].astype(np.float64), origin_car, d
        )
        t = t.reshape(sv1 - sv0, su1 - su0)
        cur = t_best[sv0:sv1, su0:su1]
        closer = t < cur
        cur[closer] = t[closer]
        solid[sv0:sv1, su0:su1][closer] = k
        plane[sv0:sv1, su0:su1][closer] = pl.reshape(t.shape)[closer]
    return CarRaster(win, CarHits(t_best, solid, plane), origin_car, dirs_car)


def _band(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return (x >= lo) & (x <= hi)


def car_albedo(
    model: CarModel,
    paint_rgb: np.ndarray,
    p: np.ndarray,
    kind: np.ndarray,
    face: np.ndarray,
    wheel_centre: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Surface colour of car points before lighting.

    Args:
        model: the car model.
        paint_rgb: (3,) paint colour in [0, 1].
        p: (M, 3) hit points in the car frame (metres); height above the road is -p[:, 1].
        kind: (M,) part kind (BODY, CABIN, WHEEL); face: (M,) face code of the entry plane.
        wheel_centre: (M, 3) centre of the wheel hit (for wheel points).

    Returns:
        albedo (M, 3) in [0, 1] and a bool (M,) flag for glass (gets sky reflection).
    """
    x, hgt, z = p[:, 0], -p[:, 1], p[:, 2]
    hw, H, L = model.width_m / 2, model.height_m, model.length_m
    r, belt, clr = model.wheel_radius_m, model.beltline_m, model.clearance_m
    arch_top = 2 * r + ARCH_MARGIN_M
    out = np.broadcast_to(paint_rgb, (len(p), 3)).copy()
    glass = np.zeros(len(p), bool)
    ax = np.abs(x)
    dark = np.array([0.06, 0.06, 0.07])
    trim = np.array([0.12, 0.12, 0.13])

    body = kind == BODY
    front = body & ((face == FACE_FRONT) | ((face == FACE_NOSE) & (z > L / 2 - 0.05)))
    rear = body & ((face == FACE_REAR) | ((face == FACE_TAIL) & (z < -L / 2 + 0.05)))
    nose_top = belt - model.nose_drop_m
    lights = front & _band(ax, hw - 0.40, hw - 0.05) & _band(hgt, nose_top - 0.17, nose_top - 0.03)
    out[lights] = (0.95, 0.94, 0.86)
    grille = front & (ax < 0.36) & _band(hgt, arch_top - 0.16, nose_top - 0.05)
    out[grille] = dark
    plate_band = _band(hgt, clr + 0.20, clr + 0.31) & (ax < 0.26)
    out[front & plate_band] = (0.92, 0.92, 0.92)
    out[rear & plate_band] = (0.95, 0.80, 0.12)
    tail = rear & _band(ax, hw - 0.36, hw - 0.05) & _band(hgt, belt - 0.22, belt - 0.07)
    out[tail] = (0.70, 0.05, 0.05)
    if model.body_type in RUGGED_BODIES:
        bumper = (front | rear | (body & (face == FACE_SIDE))) & (hgt < clr + 0.13)
        out[bumper] = trim
    if model.body_type == "pickup":  # open load bed: dark liner on the deck behind the cab
        z_cab_rear = -L / 2 + model.boot_frac * L
        deck = body & (face == FACE_TOP) & _band(z, -L / 2 + 0.08, z_cab_rear - 0.05) & (ax < hw - 0.08)
        out[deck] = trim
    side = body & (face == FACE_SIDE)
    sill = side & (hgt < clr + 0.06)
    out[sill] *= 0.55
    z_ws = L / 2 - model.hood_frac * L
    z_rw = -L / 2 + model.boot_frac * L
    seams = [z_ws - 0.03, (z_ws + z_rw) / 2 + 0.05] if model.doors >= 4 else [z_ws - 0.03]
    seams.append(z_rw + 0.02)
    for zs in seams:
        out[side & (np.abs(z - zs) < 0.008) & (hgt > arch_top)] *= 0.45
    handle = side & _band(hgt, belt - 0.12, belt - 0.09)
    for zs in seams[:-1]:
        out[handle & _band(z, zs - 0.25, zs - 0.12)] *= 0.6

    cabin = kind == CABIN
    window = cabin & (face != FACE_TOP) & (hgt > belt + 0.035) & (hgt < H - 0.045)
    z_b = (L / 2 - model.roof_front_frac * L + L / 2 - model.roof_rear_frac * L) / 2
    if model.body_type == "van":  # panel van: side glass only beside the front seats
        window &= (face != FACE_SIDE) | (z > L / 2 - model.roof_front_frac * L - 0.9)
    pillar = window & (face == FACE_SIDE) & (np.abs(z - z_b) < 0.05)
    window &= ~pillar
    out[pillar] = trim
    out[window] = (0.10, 0.12, 0.15)
    glass |= window

    wheel = kind == WHEEL
    out[wheel] = (0.05, 0.05, 0.055)
    cap = wheel & (face == FACE_CAP)
    dy = p[:, 1] - wheel_centre[:, 1]
    dz = p[:, 2] - wheel_centre[:, 2]
    rho = np.hypot(dy, dz)
    phi = np.arctan2(dy, dz)
    rim = cap & (rho < 0.64 * r)
    spokes = rim & ((np.cos(5 * phi) > 0.2) | (rho < 0.16 * r) | (rho > 0.56 * r))
    out[rim] = (0.16, 0.16, 0.17)
    out[spokes] = (0.66, 0.67, 0.70)
    return out, glass


@dataclass(frozen=True)
class Lighting:
    """A sun and sky: ``sun_dir_world`` points towards the sun (unit; world y points down),
    ``ambient`` is the sky's share of the light, ``exposure`` a gain on the whole image."""

    sun_dir_world: tuple[float, float, float] = tuple(float(v) for v in SUN_DIR_WORLD)  # type: ignore[assignment]
    ambient: float = AMBIENT
    exposure: float = 1.0


FIXED_LIGHTING = Lighting()  # the street scenes' sun (fumet-synth): one light for every frame


def random_lighting(rng: np.random.Generator) -> Lighting:
    """A sun anywhere around, 15-75 degrees high, a sky share of 0.2-0.6 and an exposure of 0.75-1.25:
    the spread of daylight photos (overcast to low sun), drawn from ``rng``."""
    azimuth = rng.uniform(0.0, 2 * np.pi)
    elevation = np.deg2rad(rng.uniform(15.0, 75.0))
    direction = (np.cos(elevation) * np.sin(azimuth), -np.sin(elevation), np.cos(elevation) * np.cos(azimuth))
    return Lighting(
        sun_dir_world=tuple(round(float(v), 6) for v in direction),  # type: ignore[arg-type]
        ambient=round(float(rng.uniform(0.2, 0.6)), 4),
        exposure=round(float(rng.uniform(0.75, 1.25)), 4),
    )


def shade(
    albedo: np.ndarray,
    normals_world: np.ndarray,
    glass: np.ndarray | None = None,
    lighting: Lighting = FIXED_LIGHTING,
) -> np.ndarray:
    """Lambert + ambient lighting under ``lighting``'s sun; glass adds a sky reflection. Returns (M, 3)."""
    lam = np.clip(normals_world @ np.asarray(lighting.sun_dir_world), 0.0, None)
    out = albedo * (lighting.ambient + (1 - lighting.ambient) * lam)[:, None]
    if glass is not None and glass.any():
        up = np.clip(-normals_world[glass, 1], 0.0, 1.0)
        out[glass] += (0.20 + 0.25 * up)[:, None] * np.array([0.55, 0.65, 0.80])
    return out * lighting.exposure


def shade_car(
    model: CarModel,
    paint_rgb: np.ndarray,
    solids: CarSolids,
    hits: CarHits,
    origin_car: np.ndarray,
    dirs_car: np.ndarray,
    R_world_car: np.ndarray,
    lighting: Lighting = FIXED_LIGHTING,
) -> np.ndarray:
    """Linear RGB (M, 3) in [0, ~1.2] of the hit rays (``hits.hit``), given a car's pose."""
    sel = hits.hit
    s, pl = hits.solid[sel], hits.plane[sel]
    p = origin_car + hits.t[sel].astype(np.float64)[:, None] * dirs_car[sel]
    normal = solids.normals[s, pl].astype(np.float64)
    albedo, glass = car_albedo(
        model, paint_rgb, p, solids.kinds[s], solids.faces[s, pl], solids.wheel_centres[s]
    )
    return shade(albedo, normal @ R_world_car.T, glass, lighting)


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """Linear-ish [0, 1] colours to uint8 with a mild gamma."""
    return (np.clip(rgb, 0.0, 1.0) ** (1 / 1.15) * 255.0 + 0.5).astype(np.uint8)


def paint_colour(name: str) -> np.ndarray:
    """A DVM-CAR colour name as an RGB paint colour in [0, 1]; raises KeyError naming the valid ones."""
    if name not in COLOURS:
        raise KeyError(f"unknown colour {name!r}; known: {sorted(COLOURS)}")
    return np.asarray(COLOURS[name], np.float64) / 255.0


@dataclass(frozen=True)
class CarView:
    """Where the camera looks at a lone car from.

    azimuth_deg: 0 = in front of the car (sees its front), 90 = at the car's right side, 180 = behind.
    elevation_deg: camera elevation above the car's mid-height, seen from the car centre.
    distance_m: camera distance from the car's centre (at mid-height).
    """

    azimuth_deg: float
    elevation_deg: float
    distance_m: float

    @property
    def viewpoint_bin_deg(self) -> int:
        """The azimuth rounded to DVM-CAR's ``Predicted_viewpoint`` bins (0, 45, ..., 315)."""
        return int(45 * round((self.azimuth_deg % 360.0) / 45.0)) % 360


def car_view_camera(model: CarModel, view: CarView, size_px: int, fill: float = 0.94) -> Camera:
    """A camera looking at the car (at the origin, facing +z) whose image just frames its 3-D box.

    The focal length is set so the box's projection spans ``fill * size_px`` on its longer side,
    and the image window is the projected box plus a 2 px margin (at most ``size_px`` square).
    """
    az, el = np.deg2rad(view.azimuth_deg), np.deg2rad(view.elevation_deg)
    target = np.array([0.0, -model.height_m / 2, 0.0])
    offset = view.distance_m * np.array([np.sin(az) * np.cos(el), -np.sin(el), np.cos(az) * np.cos(el)])
    centre = target + offset
    look = -offset / np.linalg.norm(offset)
    heading = np.arctan2(look[0], look[2])
    pitch = np.arcsin(np.clip(look[1], -1, 1))
    R = rot_y(heading) @ rot_x(pitch)
    corners_cam = (box_corners(model) - centre) @ R
    if (corners_cam[:, 2] <= 0.05).any():
        raise ValueError(f"camera at {view.distance_m} m is inside or too close to the car's box")
    xy = corners_cam[:, :2] / corners_cam[:, 2:3]
    span = (xy.max(0) - xy.min(0)).max()
    f = fill * size_px / span
    uv = xy * f
    lo = np.floor(uv.min(0)) - 2
    hi = np.ceil(uv.max(0)) + 2
    width = int(min(hi[0] - lo[0], size_px))
    height = int(min(hi[1] - lo[1], size_px))
    cx = -lo[0] - ((hi[0] - lo[0]) - width) / 2
    cy = -lo[1] - ((hi[1] - lo[1]) - height) / 2
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    return Camera(K, width, height, R, centre)


def render_car_crop(
    model: CarModel,
    colour: str,
    view: CarView,
    size_px: int = 300,
    background_rgb: tuple[int, int, int] = (255, 255, 255),
    lighting: Lighting = FIXED_LIGHTING,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render one car alone, tightly framed, under ``lighting``.

    Returns:
        image uint8 (h, w, 3) with ``background_rgb`` off the car, bool mask (h, w) of the car, and
        float32 z-depth (h, w) in metres (0 off the car); h, w <= ``size_px``.
    """
    cam = car_view_camera(model, view, size_px)
    image = np.empty((cam.height_px, cam.width_px, 3), np.uint8)
    image[:] = background_rgb
    mask = np.zeros((cam.height_px, cam.width_px), bool)
    depth = np.zeros((cam.height_px, cam.width_px), np.float32)
    ras = raster_car(model, cam, np.eye(3), np.zeros(3))
    if ras is None:
        return image, mask, depth
    v0, v1, u0, u1 = ras.window
    hit = ras.hits.hit
    rgb = shade_car(
        model, paint_colour(colour), solids_for(model), ras.hits, ras.origin_car, ras.dirs_car, np.eye(3),
        lighting,
    )  # fmt: skip
    image[v0:v1, u0:u1][hit] = to_uint8(rgb)
    mask[v0:v1, u0:u1] = hit
    depth[v0:v1, u0:u1][hit] = ras.hits.t[hit]
    return image, mask, depth
