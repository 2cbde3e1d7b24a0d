"""A catalogue model as a small set of convex solids (half-space intersections) in the car frame.

Car frame: x right, y down, z forward (the camera convention), origin at the centre of the car's
footprint on the road, so the car occupies -W/2 <= x <= W/2, -H <= y <= 0, -L/2 <= z <= L/2 and
really reaches its catalogue height, width and length:

- four lower-body blocks (in front of, between and behind the wheel arches) from the ground
  clearance to just above the wheels, with an undercut at the bumpers;
- an upper-body slab over the whole length, from the arch tops to the beltline, with a sloped
  bonnet (nose), a sloped boot edge and rounded shoulders;
- the cabin: a tapered prism from the beltline to the roof (windscreen, rear window and side
  windows sloped inwards), whose flat roof is at exactly ``height_m``;
- four wheels: 12-sided prisms with inradius ``wheel_radius_m`` touching the road (y = 0).

Each solid is the set {p : n_i . p <= d_i} of its planes. ``CarSolids`` stacks all solids of a
car into arrays padded to the same plane count (padding planes are 0 . p <= 1, always true).
Each plane carries a face code so the shader can tell glass from paint, lights from grille.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth.catalogue import CarModel

# Part kinds.
BODY, CABIN, WHEEL = 0, 1, 2
# Face codes (per plane).
FACE_SIDE, FACE_FRONT, FACE_REAR, FACE_TOP, FACE_BOTTOM, FACE_NOSE, FACE_TAIL, FACE_CAP = range(8)

WHEEL_SIDES = 12
ARCH_MARGIN_M = 0.04
WHEEL_INSET_M = 0.03
WHEEL_WIDTH_M = 0.21
MAX_PLANES = WHEEL_SIDES + 2


@dataclass(frozen=True)
class CarSolids:
    """All convex solids of one car, in the car frame.

    normals: float32 (K, P, 3) outward unit normals (zeros for padding planes).
    offsets: float32 (K, P) plane offsets d (n . p <= d inside).
    faces: int8 (K, P) face code per plane.
    kinds: int8 (K,) part kind per solid (BODY, CABIN, WHEEL).
    wheel_centres: float32 (K, 3) wheel centre per solid (zeros for non-wheels).
    bounds: float64 (K, 2, 3) axis-aligned bounds (min, max) of each solid in the car frame.
    """

    normals: np.ndarray
    offsets: np.ndarray
    faces: np.ndarray
    kinds: np.ndarray
    wheel_centres: np.ndarray
    bounds: np.ndarray


def _plane_through(
    a_hz: tuple[float, float], b_hz: tuple[float, float], inside_hz: tuple[float, float]
) -> tuple[np.ndarray, float]:
    """Plane containing the x axis direction and two points given as (height, z); outward normal.

    Heights are metres above the road (car frame y = -height).
    """
    a = np.array([0.0, -a_hz[0], a_hz[1]])
    b = np.array([0.0, -b_hz[0], b_hz[1]])
    inside = np.array([0.0, -inside_hz[0], inside_hz[1]])
    n = np.cross(b - a, np.array([1.0, 0.0, 0.0]))
    n /= np.linalg.norm(n)
    d = float(n @ a)
    if n @ inside > d:
        n, d = -n, -d
    return n, d


def _plane_through_xh(
    a_xh: tuple[float, float], b_xh: tuple[float, float], inside_xh: tuple[float, float]
) -> tuple[np.ndarray, float]:
    """Plane containing the z axis direction and two points given as (x, height); outward normal."""
    a = np.array([a_xh[0], -a_xh[1], 0.0])
    b = np.array([b_xh[0], -b_xh[1], 0.0])
    inside = np.array([inside_xh[0], -inside_xh[1], 0.0])
    n = np.cross(b - a, np.array([0.0, 0.0, 1.0]))
    n /= np.linalg.norm(n)
    d = float(n @ a)
    if n @ inside > d:
        n, d = -n, -d
    return n, d


class _Solid:
    def __init__(self, kind: int, centre: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        self.kind = kind
        self.centre = centre
        self.planes: list[tuple[np.ndarray, float, int]] = []
        self.lo = np.zeros(3)
        self.hi = np.zeros(3)

    def bound(self, x: tuple[float, float], h: tuple[float, float], z: tuple[float, float]) -> _Solid:
        """Record the solid's bounds as (x range, height range, z range)."""
        self.lo = np.array([x[0], -h[1], z[0]])
        self.hi = np.array([x[1], -h[0], z[1]])
        return self

    def add(self, n: np.ndarray | tuple[float, float, float], d: float, face: int) -> _Solid:
        self.planes.append((np.asarray(n, np.float64), float(d), face))
        return self

    def box(self, half_w: float, h0: float, h1: float, z0: float, z1: float) -> _Solid:
        """Axis-aligned box |x| <= half_w, h0 <= height <= h1, z0 <= z <= z1."""
        self.add((1, 0, 0), half_w, FACE_SIDE).add((-1, 0, 0), half_w, FACE_SIDE)
        self.add((0, 1, 0), -h0, FACE_BOTTOM).add((0, -1, 0), h1, FACE_TOP)
        self.add((0, 0, 1), z1, FACE_FRONT).add((0, 0, -1), -z0, FACE_REAR)
        return self.bound((-half_w, half_w), (h0, h1), (z0, z1))


def build_solids(model: CarModel) -> CarSolids:
    """The convex solids of ``model`` (see module docstring)."""
    H, W, L = model.height_m, model.width_m, model.length_m
    r = model.wheel_radius_m
    clr = model.clearance_m
    belt = model.beltline_m
    hw = W / 2
    z_front_axle = L / 2 - model.front_overhang_frac * L
    z_rear_axle = z_front_axle - model.wheelbase_frac * L
    arch_top = 2 * r + ARCH_MARGIN_M
    arch_half = r + ARCH_MARGIN_M
    solids: list[_Solid] = []

    # Lower body blocks around the arches; bumper undercuts on the end blocks.
    spans = [
        (z_front_axle + arch_half, L / 2),
        (z_rear_axle + arch_half, z_front_axle - arch_half),
        (-L / 2, z_rear_axle - arch_half),
    ]
    for i, (z0, z1) in enumerate(spans):
        if z1 - z0 < 0.02:
            continue
        s = _Solid(BODY).box(hw, clr, arch_top + 0.01, z0, z1)
        if i == 0:
            n, d = _plane_through((clr + 0.14, L / 2), (clr, L / 2 - 0.16), (arch_top, 0.0))
            s.add(n, d, FACE_FRONT)
        if i == 2:
            n, d = _plane_through((clr + 0.12, -L / 2), (clr, -L / 2 + 0.14), (arch_top, 0.0))
            s.add(n, d, FACE_REAR)
        solids.append(s)

    # Upper body slab: bonnet slope, boot edge slope, rounded shoulders.
    slab = _Solid(BODY).box(hw, arch_top, belt, -L / 2, L / 2)
    hood_len = max(model.hood_frac * L, 0.25)
    n, d = _plane_through((belt - model.nose_drop_m, L / 2), (belt, L / 2 - hood_len), (arch_top, 0.0))
    slab.add(n, d, FACE_NOSE)
    # Boot edge; a pickup's load bed stays flat up to a short tailgate bevel.
    tail_len = 0.2 if model.body_type == "pickup" else max(model.boot_frac * L, 0.18)
    n, d = _plane_through((belt - 0.06, -L / 2), (belt, -L / 2 + tail_len), (arch_top, 0.0))
    slab.add(n, d, FACE_TAIL)
    for sgn in (1.0, -1.0):
        n, d = _plane_through_xh((sgn * hw, belt - 0.07), (sgn * (hw - 0.05), belt), (0.0, arch_top))
        slab.add(n, d, FACE_SIDE)
    solids.append(slab)

    # Cabin: tapered prism; the roof plane is at exactly H.
    cabin = _Solid(CABIN)
    cabin.add((0, 1, 0), -(belt - 0.01), FACE_BOTTOM).add((0, -1, 0), H, FACE_TOP)
    base_half = model.cabin_width_frac * hw
    roof_half = model.roof_width_frac * hw
    for sgn in (1.0, -1.0):
        n, d = _plane_through_xh((sgn * base_half, belt), (sgn * roof_half, H), (0.0, (belt + H) / 2))
        cabin.add(n, d, FACE_SIDE)
    z_ws = L / 2 - model.hood_frac * L
    z_roof_f = L / 2 - model.roof_front_frac * L
    z_rw = -L / 2 + model.boot_frac * L
    z_roof_r = L / 2 - model.roof_rear_frac * L
    mid = ((belt + H) / 2, (z_roof_f + z_roof_r) / 2)
    n, d = _plane_through((belt, z_ws), (H, z_roof_f), mid)
    cabin.add(n, d, FACE_FRONT)
    n, d = _plane_through((belt, z_rw), (H, z_roof_r), mid)
    cabin.add(n, d, FACE_REAR)
    cabin.bound((-base_half, base_half), (belt - 0.01, H), (min(z_rw, z_roof_r), max(z_ws, z_roof_f)))
    solids.append(cabin)

    # Wheels: 12-gon prisms around the x axis with inradius r; the bottom face lies on the road.
    for z_axle in (z_front_axle, z_rear_axle):
        for sgn in (1.0, -1.0):
            x_out = sgn * (hw - WHEEL_INSET_M)
            x_in = sgn * (hw - WHEEL_INSET_M - WHEEL_WIDTH_M)
            centre = np.array([(x_out + x_in) / 2, -r, z_axle])
            wheel = _Solid(WHEEL, tuple(centre))
            for k in range(WHEEL_SIDES):
                theta = 2 * np.pi * k / WHEEL_SIDES + np.pi / 2  # k = 0: straight down (y+)
                n = np.array([0.0, np.sin(theta), np.cos(theta)])
                wheel.add(n, float(n @ centre) + r, FACE_SIDE)
            wheel.add((sgn, 0, 0), sgn * x_out, FACE_CAP)
            wheel.add((-sgn, 0, 0), -sgn * x_in, FACE_SIDE)
            rc = r / np.cos(np.pi / WHEEL_SIDES)  # circumradius
            xs = sorted((x_out, x_in))
            wheel.bound((xs[0], xs[1]), (0.0, r + rc), (z_axle - rc, z_axle + rc))
            solids.append(wheel)

    K = len(solids)
    normals = np.zeros((K, MAX_PLANES, 3), np.float32)
    offsets = np.ones((K, MAX_PLANES), np.float32)
    faces = np.zeros((K, MAX_PLANES), np.int8)
    kinds = np.zeros(K, np.int8)
    centres = np.zeros((K, 3), np.float32)
    bounds = np.zeros((K, 2, 3), np.float64)
    for i, s in enumerate(solids):
        if len(s.planes) > MAX_PLANES:
            raise AssertionError(f"solid {i} has {len(s.planes)} planes > {MAX_PLANES}")
        for j, (n, d, f) in enumerate(s.planes):
            normals[i, j] = n
            offsets[i, j] = d
            faces[i, j] = f
        kinds[i] = s.kind
        centres[i] = s.centre
        bounds[i] = (s.lo, s.hi)
    return CarSolids(normals, offsets, faces, kinds, centres, bounds)


def box_corners(model: CarModel) -> np.ndarray:
    """The 8 corners (8, 3) of the car's 3-D box in the car frame (metres)."""
    hw, H, hl = model.width_m / 2, model.height_m, model.length_m / 2
    xs = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * hw
    ys = np.array([0, 0, 0, 0, -1, -1, -1, -1]) * H
    zs = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * hl
    return np.stack([xs, ys, zs], axis=1).astype(np.float64)
