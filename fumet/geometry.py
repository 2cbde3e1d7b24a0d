"""Pinhole geometry for FUMET: back-projection, surface normals, camera height, horizon, warping.

Every function is pure, batch-first, and device/dtype agnostic (it works on whatever device and
floating dtype its tensor arguments carry).

Conventions used throughout ``fumet``:

- Camera frame: x right, y down, z forward (OpenCV / KITTI). Depth is the z coordinate.
- Pixel coordinates: ``u`` is the column, ``v`` the row; pixel centres sit at integer coordinates
  ``u = 0..W-1``, ``v = 0..H-1`` (the Monodepth2 convention, ``K`` in pixels at the depth's size).
- Lengths are in the depth's unit: metres for metric depth, an arbitrary but consistent unit for
  the unscaled depth of a self-supervised network.
- Normals are unit vectors oriented *up*, i.e. with a non-positive camera-y component.
- The camera height of a ground plane with upward unit normal ``n`` is ``h = -n . P`` for any
  point ``P`` on the plane (positive when the camera is above the plane).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "axis_angle_to_matrix",
    "backproject",
    "fit_road_plane",
    "frame_camera_height",
    "horizon_line",
    "interior_mask",
    "mask_row_extent",
    "masked_median",
    "pixel_camera_height",
    "pixel_grid",
    "pixels_to_sample_grid",
    "project",
    "road_normal",
    "signed_distance_to_line",
    "surface_normals",
    "transform_points",
    "transformation_from_parameters",
    "translation_matrix",
    "warp_image",
]

_UP = (0.0, -1.0, 0.0)


def _batched_matrix(matrix: Tensor, batch: int, name: str) -> Tensor:
    """Return ``matrix`` as (B, 3, 3), broadcasting a single (3, 3) matrix over the batch."""
    if matrix.dim() == 2:
        matrix = matrix.unsqueeze(0)
    if matrix.dim() != 3 or matrix.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (B, 3, 3) or (3, 3), got {tuple(matrix.shape)}")
    if matrix.shape[0] not in (1, batch):
        raise ValueError(f"{name} has batch {matrix.shape[0]}, expected 1 or {batch}")
    return matrix.expand(batch, 3, 3)


def _check_points(points: Tensor, name: str = "points") -> None:
    if points.dim() != 4 or points.shape[1] != 3:
        raise ValueError(f"{name} must have shape (B, 3, H, W), got {tuple(points.shape)}")


def _check_mask(mask: Tensor, like: Tensor, name: str) -> Tensor:
    """Return ``mask`` as a bool (B, 1, H, W) tensor matching ``like`` (B, C, H, W)."""
    if mask.dim() == 3:
        mask = mask.unsqueeze(1)
    B, _, H, W = like.shape
    if mask.shape != (B, 1, H, W):
        raise ValueError(f"{name} must have shape ({B}, 1, {H}, {W}), got {tuple(mask.shape)}")
    return mask.bool()


def pixel_grid(
    H: int, W: int, device: torch.device | str | None = None, dtype: torch.dtype | None = None
) -> Tensor:
    """Homogeneous pixel coordinates ``[u, v, 1]`` of an H x W image.

    Args:
        H, W: image size in pixels.
        device, dtype: of the result (default: torch defaults).

    Returns:
        (3, H, W): channel 0 is the column ``u`` (0..W-1), channel 1 the row ``v`` (0..H-1),
        channel 2 ones.
    """
    v, u = torch.meshgrid(
        torch.arange(H, device=device, dtype=dtype),
        torch.arange(W, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([u, v, torch.ones_like(u)], dim=0)


def backproject(depth: Tensor, inv_K: Tensor) -> Tensor:
    """Lift a depth map to camera-frame 3D points, ``P = D(p) K^-1 [u, v, 1]^T``.

    Args:
        depth: (B, 1, H, W) z-depth, any unit (metres or unscaled).
        inv_K: (B, 3, 3) or (3, 3) inverse pixel intrinsics at the depth's resolution.

    Returns:
        (B, 3, H, W) points (x right, y down, z forward) in the depth's unit.
    """
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must have shape (B, 1, H, W), got {tuple(depth.shape)}")
    B, _, H, W = depth.shape
    inv_K = _batched_matrix(inv_K, B, "inv_K").to(depth.dtype)
    grid = pixel_grid(H, W, depth.device, depth.dtype).reshape(3, H * W)
    rays = inv_K @ grid  # (B, 3, HW)
    return rays.reshape(B, 3, H, W) * depth


# The eight perpendicular neighbour pairs of the 8-neighbourhood, as (row, column) offsets.
# Each pair (a, b) has b a quarter turn counter-clockwise (as seen in the image) from a, so for a
# surface facing the camera (a, b) -> (P_a - P) x (P_b - P) points towards the camera; on a road
# seen from above that is up. Four axis-aligned pairs (E,N), (N,W), (W,S), (S,E) and four diagonal
# pairs (NE,NW), (NW,SW), (SW,SE), (SE,NE).
_E, _N, _W, _S = (0, 1), (-1, 0), (0, -1), (1, 0)
_NE, _NW, _SW, _SE = (-1, 1), (-1, -1), (1, -1), (1, 1)


def _cross_channels(a: Tensor, b: Tensor) -> Tensor:
    """``a x b`` over dim 1 of (B, 3, H, W) tensors, written out: on CPU ``torch.linalg.cross``
    takes ~10x longer on these strided views (4.7 ms against 0.5 ms at 4x3x96x320)."""
    a0, a1, a2 = a[:, 0:1], a[:, 1:2], a[:, 2:3]
    b0, b1, b2 = b[:, 0:1], b[:, 1:2], b[:, 2:3]
    return torch.cat([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=1)


def surface_normals(points: Tensor, eps: float = 1e-12) -> Tensor:
    """Per-pixel unit surface normals from the eight perpendicular neighbour pairs.

    For every pixel ``p`` with 3D point ``P`` the normal is the normalised sum over the eight
    perpendicular neighbour pairs ``(a, b)`` of the 8-neighbourhood (four axis-aligned, four
    diagonal) of ``(P_a - P) x (P_b - P)``. Borders use edge (replicate) padding, so a missing
    neighbour contributes a zero or an in-plane difference vector; nothing wraps around the image.
    The result is oriented up (camera y component <= 0): normals with a positive y component are
    negated.

    The cross product is bilinear and ``P`` cancels, so the four axis-aligned pairs sum to
    ``(P_E - P_W) x (P_N - P_S)`` and the four diagonal ones to ``(P_NE - P_SW) x (P_NW - P_SE)``:
    two cross products of central differences, the same sum with a quarter of the work (this runs
    on every scale of every FUMET step, with its backward).

    Args:
        points: (B, 3, H, W) camera-frame points (see :func:`backproject`).
        eps: floor of the norm before normalising (a degenerate neighbourhood gives a zero vector,
            never NaN).

    Returns:
        (B, 3, H, W) unit normals (zero only where all eight cross products vanish).
    """
    _check_points(points)
    H, W = points.shape[-2:]
    padded = F.pad(points, (1, 1, 1, 1), mode="replicate")

    def at(offset: tuple[int, int]) -> Tensor:
        dr, dc = offset
        return padded[:, :, 1 + dr : 1 + dr + H, 1 + dc : 1 + dc + W]

    axial = _cross_channels(at(_E) - at(_W), at(_N) - at(_S))
    normal = axial + _cross_channels(at(_NE) - at(_SW), at(_NW) - at(_SE))
    # sqrt of a channel sum, not Tensor.norm(dim=1): the latter reduces across NCHW's strided
    # channel axis ~100x slower on CPU (37 ms against 0.2 ms at 4x3x96x320).
    length = torch.sqrt((normal * normal).sum(dim=1, keepdim=True))
    normal = normal / length.clamp_min(eps)
    sign = torch.where(normal[:, 1:2] > 0, -1.0, 1.0).to(normal.dtype)
    return normal * sign


def pixel_camera_height(points: Tensor, normals: Tensor) -> Tensor:
    """Per-pixel camera height ``h_p = -n_p . P_p`` (distance of the camera to the local plane).

    Args:
        points: (B, 3, H, W) camera-frame points.
        normals: (B, 3, H, W) upward unit normals (see :func:`surface_normals`).

    Returns:
        (B, 1, H, W) heights in the points' unit (positive for ground below the camera).
    """
    _check_points(points)
    _check_points(normals, "normals")
    return -(normals * points).sum(dim=1, keepdim=True)


def masked_median(values: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Median of ``values`` over ``mask`` along the last dimension (the NumPy median).

    For an even count the two middle values are averaged. Rows with an empty mask give 0.
    Gradients flow to the (one or two) middle elements.

    Args:
        values: (..., M) floats.
        mask: (..., M) bool.

    Returns:
        (median (...), count (...) int64).
    """
    if values.shape != mask.shape:
        raise ValueError(f"values {tuple(values.shape)} and mask {tuple(mask.shape)} must match")
    mask = mask.bool()
    count = mask.sum(dim=-1)
    if values.shape[-1] == 0:
        return values.new_zeros(values.shape[:-1]), count
    big = torch.finfo(values.dtype).max
    ordered, _ = torch.where(mask, values, torch.full_like(values, big)).sort(dim=-1)
    lo = ((count - 1).clamp_min(0) // 2).unsqueeze(-1)
    hi = (count // 2).clamp_max(values.shape[-1] - 1).unsqueeze(-1)
    median = 0.5 * (ordered.gather(-1, lo) + ordered.gather(-1, hi)).squeeze(-1)
    return torch.where(count > 0, median, torch.zeros_like(median)), count


def frame_camera_height(
    pixel_heights: Tensor, road_mask: Tensor, min_road_fraction: float = 0.01
) -> tuple[Tensor, Tensor]:
    """Per-frame camera height: median of the per-pixel heights over road pixels.

    Args:
        pixel_heights: (B, 1, H, W) per-pixel camera heights (see :func:`pixel_camera_height`).
        road_mask: (B, 1, H, W) or (B, H, W) bool road pixels.
        min_road_fraction: a frame is valid only with strictly more than this fraction of road
            pixels (the paper's 1 %).

    Returns:
        heights: (B,) median height over road pixels (0 for invalid frames, never NaN). Not
            detached: callers that use it as a pseudo label detach it.
        valid: (B,) bool, road fraction > ``min_road_fraction``.
    """
    road_mask = _check_mask(road_mask, pixel_heights, "road_mask")
    B = pixel_heights.shape[0]
    flat_h = pixel_heights.reshape(B, -1)
    flat_m = road_mask.reshape(B, -1) & torch.isfinite(flat_h)
    heights, count = masked_median(flat_h, flat_m)
    valid = count > min_road_fraction * flat_h.shape[1]
    return torch.where(valid, heights, torch.zeros_like(heights)), valid


def mask_row_extent(masks: Tensor) -> Tensor:
    """Pixel height of each mask: the rows it spans, inclusive (0 for an empty mask).

    Args:
        masks: (B, N, H, W) bool.

    Returns:
        (B, N) int64 row counts; a mask covering rows 10..19 has extent 10.
    """
    H = masks.shape[2]
    rows = masks.bool().any(dim=3)  # (B, N, H)
    idx = torch.arange(H, device=masks.device).expand_as(rows)
    top = torch.where(rows, idx, torch.full_like(idx, H)).amin(dim=2)
    bottom = torch.where(rows, idx, torch.full_like(idx, -1)).amax(dim=2)
    return (bottom - top + 1).clamp_min(0)


def interior_mask(mask: Tensor) -> Tensor:
    """Pixels of ``mask`` whose whole 3x3 normal stencil lies in ``mask`` (a 3x3 erosion).

    Outside the image counts as inside the mask, matching the replicate padding of
    :func:`surface_normals`.

    Args:
        mask: (B, 1, H, W) or (B, H, W) bool.

    Returns:
        bool tensor of the same shape.
    """
    m = mask.unsqueeze(1) if mask.dim() == 3 else mask
    padded = F.pad(m.to(torch.float32), (1, 1, 1, 1), mode="replicate")
    out = -F.max_pool2d(-padded, 3, stride=1) > 0.5
    return out.squeeze(1) if mask.dim() == 3 else out


def road_normal(normals: Tensor, road_mask: Tensor, interior_only: bool = True, eps: float = 1e-12) -> Tensor:
    """Road normal of each frame: the normalised sum of the road pixels' unit normals.

    With ``interior_only`` (our default) only road pixels whose 3x3 stencil is all road are summed
    (:func:`interior_mask`): a road pixel next to a car or the sky mixes their points into its
    normal and tilts the sum (about 1 % of a sideways car's silhouette height at 96x320). Frames
    whose road has no interior pixel fall back to all road pixels. ``interior_only=False`` is the
    paper's plain sum.

    Args:
        normals: (B, 3, H, W) upward unit normals.
        road_mask: (B, 1, H, W) or (B, H, W) bool.
        interior_only: sum only road pixels whose whole stencil is road.
        eps: norm floor.

    Returns:
        (B, 3) unit normals; a frame without road pixels gets the level-camera up vector
        ``(0, -1, 0)`` (callers mark such frames invalid through :func:`frame_camera_height`).
    """
    _check_points(normals, "normals")
    road_mask = _check_mask(road_mask, normals, "road_mask")
    if interior_only:
        inner = interior_mask(road_mask)
        has_inner = inner.flatten(1).any(dim=1).reshape(-1, 1, 1, 1)
        road_mask = torch.where(has_inner, inner, road_mask)
    total = (normals * road_mask.to(normals.dtype)).sum(dim=(2, 3))
    norm = total.norm(dim=1, keepdim=True)
    up = torch.tensor(_UP, device=normals.device, dtype=normals.dtype).expand_as(total)
    return torch.where(norm > eps, total / norm.clamp_min(eps), up)


def fit_road_plane(points: Tensor, road_mask: Tensor, eps: float = 1e-12) -> tuple[Tensor, Tensor]:
    """Least-squares (total least squares) plane through the road points of each frame.

    Minimises the sum of squared orthogonal distances: the normal is the eigenvector of the
    smallest eigenvalue of the road points' covariance, oriented up; the height is ``-n . c`` for
    the centroid ``c``. Used for the horizon (the outlier filter), where only the direction
    matters, so the inputs are detached (no gradient, and no NaN from degenerate eigenvalues).

    Args:
        points: (B, 3, H, W) camera-frame points.
        road_mask: (B, 1, H, W) or (B, H, W) bool.
        eps: count floor.

    Returns:
        normal: (B, 3) upward unit normal; ``(0, -1, 0)`` for frames with fewer than 3 road pixels.
        height: (B,) camera height above the plane in the points' unit; 0 for those frames.
    """
    _check_points(points)
    road_mask = _check_mask(road_mask, points, "road_mask")
    B = points.shape[0]
    pts = points.detach().reshape(B, 3, -1).to(torch.float64)  # 3x3 statistics in double precision
    w = (road_mask.reshape(B, 1, -1) & torch.isfinite(pts).all(dim=1, keepdim=True)).to(pts.dtype)
    pts = torch.where(w > 0, pts, torch.zeros_like(pts))
    count = w.sum(dim=2)  # (B, 1)
    centroid = (pts * w).sum(dim=2) / count.clamp_min(eps)  # (B, 3)
    centred = (pts - centroid.unsqueeze(2)) * w
    cov = centred @ centred.transpose(1, 2) / count.clamp_min(eps).unsqueeze(2)
    # Normalise the covariance so that eigh behaves for any unit; add a tiny ridge for empty rows.
    scale = cov.diagonal(dim1=1, dim2=2).sum(dim=1).clamp_min(eps).reshape(B, 1, 1)
    eye = torch.eye(3, device=pts.device, dtype=pts.dtype)
    _, vecs = torch.linalg.eigh(cov / scale + 1e-12 * eye)
    normal = vecs[:, :, 0]
    normal = torch.where(normal[:, 1:2] > 0, -normal, normal)
    height = -(normal * centroid).sum(dim=1)
    ok = count.squeeze(1) >= 3
    up = torch.tensor(_UP, device=pts.device, dtype=pts.dtype).expand(B, 3)
    normal = torch.where(ok.unsqueeze(1), normal, up).to(points.dtype)
    return normal, torch.where(ok, height, torch.zeros_like(height)).to(points.dtype)


def horizon_line(K: Tensor, normal: Tensor) -> Tensor:
    """Horizon (vanishing line) of the ground plane with upward normal ``n``: ``l = K^-T n``.

    A pixel ``x = [u, v, 1]`` lies on the horizon when ``l . x = 0``; ``l . x = n . (K^-1 x)`` is
    negative for pixels whose ray goes down to the ground (below the horizon).

    Args:
        K: (B, 3, 3) or (3, 3) pixel intrinsics.
        normal: (B, 3) upward unit ground normal in the camera frame.

    Returns:
        (B, 3) line coefficients ``(a, b, c)`` of ``a u + b v + c = 0`` (not normalised).
    """
    if normal.dim() != 2 or normal.shape[1] != 3:
        raise ValueError(f"normal must have shape (B, 3), got {tuple(normal.shape)}")
    K = _batched_matrix(K, normal.shape[0], "K").to(normal.dtype)
    inv_K_T = torch.linalg.inv(K).transpose(1, 2)
    return (inv_K_T @ normal.unsqueeze(2)).squeeze(2)


def signed_distance_to_line(line: Tensor, H: int, W: int, eps: float = 1e-12) -> Tensor:
    """Signed pixel distance of every pixel centre to a horizon line, positive *below* it.

    ``d(u, v) = -(a u + b v + c) / sqrt(a^2 + b^2)``. With ``line`` from :func:`horizon_line` and an
    upward normal, pixels whose rays hit the ground in front of the camera have ``d > 0``; for a
    level camera ``d = v - c_y``.

    Args:
        line: (B, 3) coefficients ``(a, b, c)`` (from :func:`horizon_line`).
        H, W: image size in pixels.
        eps: floor of ``sqrt(a^2 + b^2)``.

    Returns:
        (B, H, W) distances in pixels.
    """
    if line.dim() != 2 or line.shape[1] != 3:
        raise ValueError(f"line must have shape (B, 3), got {tuple(line.shape)}")
    grid = pixel_grid(H, W, line.device, line.dtype)  # (3, H, W)
    value = torch.einsum("bc,chw->bhw", line, grid)
    return -value / line[:, :2].norm(dim=1).clamp_min(eps).reshape(-1, 1, 1)


# ----------------------------------------------------------------------------------------------
# Rigid motion and warping (the Monodepth2 BackprojectDepth / Project3D equivalents).


def axis_angle_to_matrix(axis_angle: Tensor, eps: float = 1e-7) -> Tensor:
    """Rotation matrices from axis-angle vectors (Rodrigues), as 4x4 homogeneous transforms.

    Args:
        axis_angle: (B, 3) or (B, 1, 3) axis times angle in radians.

    Returns:
        (B, 4, 4) rotations (the Monodepth2 ``rot_from_axisangle``).
    """
    vec = axis_angle.reshape(-1, 3)
    angle = vec.norm(dim=1, keepdim=True)
    axis = vec / angle.clamp_min(eps)
    ca, sa = torch.cos(angle), torch.sin(angle)
    C = 1 - ca
    x, y, z = axis[:, 0:1], axis[:, 1:2], axis[:, 2:3]
    xs, ys, zs = x * sa, y * sa, z * sa
    xC, yC, zC = x * C, y * C, z * C
    xyC, yzC, zxC = x * yC, y * zC, z * xC
    rot = torch.zeros(vec.shape[0], 4, 4, device=vec.device, dtype=vec.dtype)
    rot[:, 0, 0] = (x * xC + ca).squeeze(1)
    rot[:, 0, 1] = (xyC - zs).squeeze(1)
    rot[:, 0, 2] = (zxC + ys).squeeze(1)
    rot[:, 1, 0] = (xyC + zs).squeeze(1)
    rot[:, 1, 1] = (y * yC + ca).squeeze(1)
    rot[:, 1, 2] = (yzC - xs).squeeze(1)
    rot[:, 2, 0] = (zxC - ys).squeeze(1)
    rot[:, 2, 1] = (yzC + xs).squeeze(1)
    rot[:, 2, 2] = (z * zC + ca).squeeze(1)
    rot[:, 3, 3] = 1
    return rot


def translation_matrix(translation: Tensor) -> Tensor:
    """(B, 3) or (B, 1, 3) translations -> (B, 4, 4) homogeneous translation transforms."""
    t = translation.reshape(-1, 3)
    T = torch.eye(4, device=t.device, dtype=t.dtype).repeat(t.shape[0], 1, 1)
    T[:, :3, 3] = t
    return T


def transformation_from_parameters(axis_angle: Tensor, translation: Tensor, invert: bool = False) -> Tensor:
    """The pose network's 6-DoF output as a 4x4 transform ``T = [R | t]`` (Monodepth2 convention).

    Args:
        axis_angle: (B, 3) or (B, 1, 3) rotation, radians.
        translation: (B, 3) or (B, 1, 3) translation, depth units.
        invert: return the inverse ``[R^T | -R^T t]``.

    Returns:
        (B, 4, 4) transform mapping target-camera points to source-camera points.
    """
    R = axis_angle_to_matrix(axis_angle)
    t = translation.reshape(-1, 3)
    if invert:
        R = R.transpose(1, 2)
        t = -t
    T = translation_matrix(t)
    return R @ T if invert else T @ R


def transform_points(T: Tensor, points: Tensor) -> Tensor:
    """Apply (B, 4, 4) rigid transforms to (B, 3, H, W) points; returns (B, 3, H, W)."""
    _check_points(points)
    B, _, H, W = points.shape
    if T.shape != (B, 4, 4):
        raise ValueError(f"T must have shape ({B}, 4, 4), got {tuple(T.shape)}")
    flat = points.reshape(B, 3, -1)
    out = T[:, :3, :3].to(points.dtype) @ flat + T[:, :3, 3:].to(points.dtype)
    return out.reshape(B, 3, H, W)


def project(points: Tensor, K: Tensor, T: Tensor | None = None, eps: float = 1e-7) -> Tensor:
    """Project camera points (optionally moved by ``T`` first) to pixel coordinates.

    Args:
        points: (B, 3, H, W) points in the target camera frame.
        K: (B, 3, 3) or (3, 3) intrinsics of the camera projected into.
        T: optional (B, 4, 4) transform target camera -> that camera.
        eps: depth floor (points behind the camera land far outside the image).

    Returns:
        (B, 2, H, W) pixel coordinates ``(u, v)`` in that camera.
    """
    _check_points(points)
    if T is not None:
        points = transform_points(T, points)
    B, _, H, W = points.shape
    K = _batched_matrix(K, B, "K").to(points.dtype)
    cam = (K @ points.reshape(B, 3, -1)).reshape(B, 3, H, W)
    return cam[:, :2] / (cam[:, 2:3] + eps)


def pixels_to_sample_grid(pixels: Tensor) -> Tensor:
    """(B, 2, H, W) pixel coordinates -> (B, H, W, 2) ``grid_sample`` grid (align_corners=True).

    The source image is assumed to have the same H x W as the pixel map.
    """
    H, W = pixels.shape[-2:]
    u = pixels[:, 0] / max(W - 1, 1) * 2 - 1
    v = pixels[:, 1] / max(H - 1, 1) * 2 - 1
    return torch.stack([u, v], dim=-1)


def warp_image(source: Tensor, depth: Tensor, K: Tensor, inv_K: Tensor, T: Tensor) -> Tensor:
    """Synthesise the target view from a source image (inverse warping, bilinear, border padding).

    Args:
        source: (B, C, H, W) source image.
        depth: (B, 1, H, W) target depth.
        K, inv_K: (B, 3, 3) or (3, 3) intrinsics at H x W (shared by both views).
        T: (B, 4, 4) transform target camera -> source camera.

    Returns:
        (B, C, H, W) the source image resampled at the target pixels' projections.
    """
    pixels = project(backproject(depth, inv_K), K, T)
    grid = pixels_to_sample_grid(pixels).to(source.dtype)
    return F.grid_sample(source, grid, mode="bilinear", padding_mode="border", align_corners=True)
