"""Closed-form tests of fumet.geometry on analytic scenes (fumet_scenes)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from fumet_scenes import Box, Camera, render

from fumet import geometry as G


def _points(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    return G.backproject(depth[None, None], torch.linalg.inv(K)[None])


def test_pixel_grid_and_backproject_round_trip() -> None:
    grid = G.pixel_grid(4, 5, dtype=torch.float64)
    assert grid.shape == (3, 4, 5)
    assert grid[0, 2, 3] == 3 and grid[1, 2, 3] == 2 and grid[2].eq(1).all()
    cam = Camera(H=8, W=12, fx=10.0, fy=11.0, cx=5.5, cy=3.5)
    depth = torch.rand(2, 1, 8, 12, dtype=torch.float64) + 1
    K = cam.intrinsics().expand(2, 3, 3)
    points = G.backproject(depth, torch.linalg.inv(K))
    assert torch.allclose(points[:, 2:3], depth)
    pixels = G.project(points, K)
    assert torch.allclose(pixels, G.pixel_grid(8, 12, dtype=torch.float64)[:2].expand(2, 2, 8, 12))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("depth_scale", [0.05, 1.0, 37.0])
def test_flat_road_normals_point_up_and_height_is_exact(dtype: torch.dtype, depth_scale: float) -> None:
    # Pitched down 0.6 rad with a ~29 deg half field of view: every pixel sees the road, so the
    # normals must be exact everywhere, including the image borders (no wrap-around).
    cam = Camera(camera_height_m=1.65, pitch_rad=0.6)
    scene = render(cam, dtype=dtype)
    assert scene.road_mask.all()
    points = _points(scene.depth * depth_scale, cam.intrinsics(dtype))
    normals = G.surface_normals(points)
    expected = cam.up_normal(dtype).reshape(1, 3, 1, 1).expand_as(normals)
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    assert normals.dtype == dtype
    assert torch.allclose(normals.norm(dim=1), torch.ones((), dtype=dtype), atol=tol)
    assert (normals - expected).abs().max() < tol
    assert (normals[:, 1] < 0).all()  # up is negative camera y
    heights = G.pixel_camera_height(points, normals)
    assert torch.allclose(heights, torch.full_like(heights, 1.65 * depth_scale), rtol=tol)
    frame_h, valid = G.frame_camera_height(heights, scene.road_mask[None, None])
    assert valid.item() and math.isclose(frame_h.item(), 1.65 * depth_scale, rel_tol=tol)


def _eight_pair_normals(points: torch.Tensor) -> torch.Tensor:
    """The definition, literally: sum of (P_a - P) x (P_b - P) over the 8 perpendicular pairs."""
    H, W = points.shape[-2:]
    padded = torch.nn.functional.pad(points, (1, 1, 1, 1), mode="replicate")
    E, N, Wst, S, NE, NW, SW, SE = (0, 1), (-1, 0), (0, -1), (1, 0), (-1, 1), (-1, -1), (1, -1), (1, 1)
    pairs = ((E, N), (N, Wst), (Wst, S), (S, E), (NE, NW), (NW, SW), (SW, SE), (SE, NE))

    def diff(o: tuple[int, int]) -> torch.Tensor:
        return padded[:, :, 1 + o[0] : 1 + o[0] + H, 1 + o[1] : 1 + o[1] + W] - points

    total = sum(torch.linalg.cross(diff(a), diff(b), dim=1) for a, b in pairs)
    total = total / torch.linalg.vector_norm(total, dim=1, keepdim=True).clamp_min(1e-12)
    return torch.where(total[:, 1:2] > 0, -total, total)


def test_surface_normals_equal_the_eight_pair_sum() -> None:
    # The implementation sums two cross products of central differences; that must be the same
    # vector as the eight neighbour-pair cross products it stands for, borders included.
    gen = torch.Generator().manual_seed(3)
    depth = torch.rand(2, 1, 7, 9, generator=gen, dtype=torch.float64) * 10 + 1
    K = Camera(H=7, W=9, fx=8.0, fy=8.0, cx=4.0, cy=3.0).intrinsics(torch.float64)
    points = G.backproject(depth, torch.linalg.inv(K).expand(2, 3, 3))
    assert torch.allclose(G.surface_normals(points), _eight_pair_normals(points), atol=1e-12)
    flat = torch.zeros(1, 3, 4, 4, dtype=torch.float64)  # degenerate: zero, never NaN
    assert G.surface_normals(flat).eq(0).all()


def test_level_camera_with_sky_and_cars() -> None:
    cam = Camera(camera_height_m=1.4, pitch_rad=0.0)
    scene = render(cam, cars=[Box(1.0, 9.0, yaw_rad=0.5, height_m=1.3)])
    points = _points(scene.depth, cam.intrinsics())
    normals = G.surface_normals(points)
    road = scene.road_mask[None, None]
    # Interior road pixels (all 8 neighbours road) have the exact normal.
    interior = torch.nn.functional.max_pool2d((~road).double(), 3, 1, 1) == 0
    err = (normals - cam.up_normal().reshape(1, 3, 1, 1)).norm(dim=1, keepdim=True)
    assert err[interior].max() < 1e-9
    height, valid = G.frame_camera_height(G.pixel_camera_height(points, normals), road)
    assert valid.item() and math.isclose(height.item(), 1.4, rel_tol=1e-9)
    n_sum = G.road_normal(normals, road)
    assert torch.allclose(n_sum.norm(dim=1), torch.ones(1, dtype=torch.float64))
    assert (n_sum[0] - cam.up_normal()).norm() < 1e-9  # interior road pixels only
    n_plain = G.road_normal(normals, road, interior_only=False)  # the paper's sum: slightly tilted
    assert 1e-6 < (n_plain[0] - cam.up_normal()).norm() < 5e-3
    n_lsq, h_lsq = G.fit_road_plane(points, road)
    assert (n_lsq[0] - cam.up_normal()).norm() < 1e-9 and math.isclose(h_lsq.item(), 1.4, rel_tol=1e-9)


def test_fit_road_plane_pitched_and_scaled() -> None:
    cam = Camera(camera_height_m=2.0, pitch_rad=0.1)
    scene = render(cam)
    points = _points(scene.depth * 0.3, cam.intrinsics())
    normal, height = G.fit_road_plane(points, scene.road_mask[None, None])
    assert (normal[0] - cam.up_normal()).norm() < 1e-9
    assert math.isclose(height.item(), 0.6, rel_tol=1e-9)


def test_normals_do_not_wrap_around() -> None:
    # Two planes side by side: a wall on the left half, the road on the right. With roll-based
    # wrap-around the road's rightmost column would mix in wall points from the left border.
    H, W = 6, 8
    points = torch.zeros(1, 3, H, W, dtype=torch.float64)
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    points[0, 0], points[0, 1], points[0, 2] = u, torch.full_like(u, 1.5), 5 + (H - v)  # road y = 1.5
    points[0, :, :, :2] = torch.stack([u[:, :2], v[:, :2] - 3, torch.full_like(u[:, :2], 2.0)])  # wall
    normals = G.surface_normals(points)
    assert torch.allclose(normals[0, :, :, -1], torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)[:, None])


def test_frame_height_edge_cases() -> None:
    heights = torch.full((3, 1, 10, 10), 2.0, dtype=torch.float64)
    road = torch.zeros(3, 1, 10, 10, dtype=torch.bool)
    road[0] = True  # a road frame
    road[1, 0, 0, 0] = True  # exactly 1 % road: invalid (needs more than 1 %)
    # frame 2 has no road at all
    h, valid = G.frame_camera_height(heights, road)
    assert valid.tolist() == [True, False, False]
    assert torch.isfinite(h).all() and h[0] == 2 and h[1] == 0 and h[2] == 0
    normal = G.road_normal(torch.zeros(3, 3, 10, 10, dtype=torch.float64), road)
    assert torch.isfinite(normal).all()
    n_lsq, h_lsq = G.fit_road_plane(torch.rand(3, 3, 10, 10, dtype=torch.float64), road)
    assert torch.isfinite(n_lsq).all() and torch.isfinite(h_lsq).all()
    assert n_lsq[2].tolist() == [0.0, -1.0, 0.0] and h_lsq[2] == 0


def test_masked_median_matches_numpy() -> None:
    gen = torch.Generator().manual_seed(0)
    values = torch.randn(5, 17, generator=gen, dtype=torch.float64)
    mask = torch.rand(5, 17, generator=gen) > 0.4
    mask[3] = False
    mask[4] = False
    mask[4, :4] = True  # even count
    med, count = G.masked_median(values, mask)
    for i in range(5):
        expected = np.median(values[i][mask[i]].numpy()) if mask[i].any() else 0.0
        assert math.isclose(med[i].item(), expected, abs_tol=1e-12)
    assert count.tolist() == mask.sum(1).tolist()


def test_horizon_of_level_camera_is_row_cy() -> None:
    cam = Camera(cy=41.0, pitch_rad=0.0)
    line = G.horizon_line(cam.intrinsics()[None], cam.up_normal()[None])
    dist = G.signed_distance_to_line(line, cam.H, cam.W)
    rows = torch.arange(cam.H, dtype=torch.float64).reshape(1, -1, 1).expand(1, cam.H, cam.W)
    assert torch.allclose(dist, rows - 41.0)  # positive below the horizon, zero on row cy


def test_horizon_of_pitched_camera() -> None:
    cam = Camera(pitch_rad=0.1)
    line = G.horizon_line(cam.intrinsics(), cam.up_normal()[None])
    dist = G.signed_distance_to_line(line, cam.H, cam.W)
    v0 = cam.horizon_row()
    col = int(cam.cx)
    assert math.isclose(dist[0, 0, col].item(), 0 - v0, rel_tol=1e-9)
    # Ground pixels are below (positive), in agreement with the rendered road.
    scene = render(cam)
    assert (dist[0][scene.road_mask] > 0).all() and (dist[0][scene.sky_mask] <= 0.5).all()


def test_rigid_transforms() -> None:
    aa = torch.tensor([[0.0, math.pi / 2, 0.0]], dtype=torch.float64)
    R = G.axis_angle_to_matrix(aa)[0, :3, :3]
    expected = torch.tensor([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=torch.float64)
    assert torch.allclose(R, expected, atol=1e-6)
    aa = torch.tensor([[0.1, -0.2, 0.05]], dtype=torch.float64)
    t = torch.tensor([[0.3, 0.0, -1.0]], dtype=torch.float64)
    T = G.transformation_from_parameters(aa, t)
    T_inv = G.transformation_from_parameters(aa, t, invert=True)
    assert torch.allclose(T_inv @ T, torch.eye(4, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(T[0, :3, 3], t[0])


def test_identity_warp_returns_the_source() -> None:
    cam = Camera(H=16, W=24, fx=20.0, fy=20.0, cx=11.5, cy=7.5)
    source = torch.rand(2, 3, 16, 24, dtype=torch.float64)
    depth = torch.rand(2, 1, 16, 24, dtype=torch.float64) + 1
    T = torch.eye(4, dtype=torch.float64).expand(2, 4, 4)
    K = cam.intrinsics()
    warped = G.warp_image(source, depth, K, torch.linalg.inv(K), T)
    assert torch.allclose(warped, source, atol=1e-5)  # project() adds eps = 1e-7 to the depth


def test_shape_errors_name_the_argument() -> None:
    with pytest.raises(ValueError, match="depth"):
        G.backproject(torch.ones(2, 8, 8), torch.eye(3))
    with pytest.raises(ValueError, match="road_mask"):
        G.frame_camera_height(torch.ones(1, 1, 4, 4), torch.ones(1, 1, 4, 5, dtype=torch.bool))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_geometry_runs_on_cuda() -> None:
    cam = Camera(pitch_rad=0.6)
    depth = render(cam).depth.cuda()
    points = G.backproject(depth[None, None], torch.linalg.inv(cam.intrinsics()).cuda()[None])
    h = G.pixel_camera_height(points, G.surface_normals(points))
    assert h.is_cuda and torch.allclose(h, torch.full_like(h, 1.65))
