"""Tests of the FUMET losses and their weighting schedule."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from fumet_scenes import Box, Camera, render

from fumet import geometry as G
from fumet import losses as L


def test_ssim_of_identical_images_is_one_and_dissimilar_is_less() -> None:
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 12, 16, generator=gen, dtype=torch.float64)
    assert torch.allclose(L.ssim(x, x), torch.ones_like(x))
    assert torch.allclose(L.dssim(x, x), torch.zeros_like(x))
    y = torch.rand(2, 3, 12, 16, generator=gen, dtype=torch.float64)
    assert L.ssim(x, y).mean() < 0.5
    assert L.reprojection_loss(x, y).shape == (2, 1, 12, 16)
    with pytest.raises(ValueError, match="match"):
        L.ssim(x, y[:, :, :4])


def _monodepth2_ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Monodepth2's SSIM module, written with nn.AvgPool2d(3, 1) on reflection-padded inputs."""
    pool = torch.nn.AvgPool2d(3, 1)
    x, y = torch.nn.ReflectionPad2d(1)(x), torch.nn.ReflectionPad2d(1)(y)
    mu_x, mu_y = pool(x), pool(y)
    sigma_x, sigma_y, sigma_xy = pool(x**2) - mu_x**2, pool(y**2) - mu_y**2, pool(x * y) - mu_x * mu_y
    num = (2 * mu_x * mu_y + 0.01**2) * (2 * sigma_xy + 0.03**2)
    return num / ((mu_x**2 + mu_y**2 + 0.01**2) * (sigma_x + sigma_y + 0.03**2))


def test_ssim_matches_monodepth2_values_and_gradients() -> None:
    gen = torch.Generator().manual_seed(5)
    x = torch.rand(2, 3, 9, 13, generator=gen, dtype=torch.float64, requires_grad=True)
    y = torch.rand(2, 3, 9, 13, generator=gen, dtype=torch.float64)
    ours, ref = L.ssim(x, y), _monodepth2_ssim(x, y)
    assert torch.allclose(ours, ref, atol=1e-12)
    (g_ours,) = torch.autograd.grad(ours.sum(), x)
    (g_ref,) = torch.autograd.grad(ref.sum(), x)
    assert torch.allclose(g_ours, g_ref, atol=1e-12)


def test_reprojection_with_identity_pose_and_identical_frames_is_zero() -> None:
    gen = torch.Generator().manual_seed(1)
    cam = Camera(H=16, W=32, fx=20.0, fy=20.0, cx=15.5, cy=7.5)
    frame = torch.rand(2, 3, 16, 32, generator=gen)
    depth = torch.rand(2, 1, 16, 32, generator=gen) + 1
    K = cam.intrinsics(torch.float32)
    T = G.transformation_from_parameters(torch.zeros(2, 3), torch.zeros(2, 3))
    warped = [G.warp_image(frame, depth, K, torch.linalg.inv(K), T) for _ in range(2)]
    loss, mask = L.min_reprojection_loss(frame, warped, [frame, frame], generator=gen)
    assert loss.item() < 1e-4 and mask.shape == (2, 1, 16, 32)
    loss, mask = L.min_reprojection_loss(frame, warped, automask=False)
    assert loss.item() < 1e-4 and mask.all()


def test_automask_keeps_pixels_where_warping_beats_identity() -> None:
    gen = torch.Generator().manual_seed(2)
    target = torch.rand(1, 3, 8, 8, generator=gen)
    source = torch.rand(1, 3, 8, 8, generator=gen)
    source[..., :4] = target[..., :4]  # left half static: the un-warped source already matches
    warped = target.clone()
    warped[..., :4] = 1 - target[..., :4]  # ... and the warp is wrong there
    loss, mask = L.min_reprojection_loss(target, [warped], [source], generator=gen)
    assert not mask[..., :2].any() and mask[..., 6:].all()
    plain, _ = L.min_reprojection_loss(target, [warped], automask=False)
    assert loss.item() < 0.25 * plain.item()
    with pytest.raises(ValueError, match="un-warped"):
        L.min_reprojection_loss(target, [warped])


def test_smoothness_of_constant_disparity_is_zero() -> None:
    image = torch.rand(2, 3, 10, 12)
    assert L.edge_aware_smoothness(torch.full((2, 1, 10, 12), 0.3), image).item() == 0
    ramp = torch.linspace(0.1, 1, 12).expand(2, 1, 10, 12)
    assert L.edge_aware_smoothness(ramp, image).item() > 0
    # Mean normalisation: scaling the disparity does not change the loss.
    assert math.isclose(
        L.edge_aware_smoothness(ramp, image).item(),
        L.edge_aware_smoothness(5 * ramp, image).item(),
        rel_tol=1e-5,
    )
    assert L.smoothness_weight(0) == 1e-3 and L.smoothness_weight(3) == 1e-3 / 8


def test_camera_height_loss() -> None:
    cam = Camera(camera_height_m=1.65, pitch_rad=0.1)
    scene = render(cam, cars=[Box(0.0, 10.0)])
    depth = scene.depth[None, None].clone().requires_grad_(True)
    points = G.backproject(depth, torch.linalg.inv(cam.intrinsics())[None])
    heights = G.pixel_camera_height(points, G.surface_normals(points))
    road = G.interior_mask(scene.road_mask[None, None])
    loss = L.camera_height_loss(
        heights, road, torch.tensor([1.65], dtype=torch.float64), torch.tensor([True])
    )
    assert loss.item() < 1e-9
    loss = L.camera_height_loss(
        heights, road, torch.tensor([1.45], dtype=torch.float64), torch.tensor([True])
    )
    assert math.isclose(loss.item(), 0.2, rel_tol=1e-9)
    loss.backward()
    assert torch.isfinite(depth.grad).all() and depth.grad.abs().sum() > 0
    none = L.camera_height_loss(
        heights, road, torch.tensor([1.0], dtype=torch.float64), torch.tensor([False])
    )
    assert none.item() == 0 and none.requires_grad


def test_aux_height_loss_height_and_depth_space() -> None:
    H, W, fy = 20, 30, 100.0
    K = torch.tensor([[100.0, 0, 15], [0, fy, 10], [0, 0, 1]])
    masks = torch.zeros(1, 3, H, W, dtype=torch.bool)
    masks[0, 0, 5:15, 2:10] = True  # 10 rows
    masks[0, 1, 2:6, 20:25] = True  # 4 rows
    # slot 2 is an empty padding mask
    depth = torch.full((1, 1, H, W), 8.0, requires_grad=True)
    lsp = torch.tensor([[10 * 8.0 / fy, 4 * 8.0 / fy * 1.5, 1.0]])  # car 0 exact, car 1 off by 50 %
    only0 = torch.tensor([[True, False, True]])
    assert L.aux_height_loss(depth, K, masks, lsp, only0).item() < 1e-6
    assert L.aux_height_loss(depth, K, masks, lsp, only0, mode="depth").item() < 1e-5
    only1 = torch.tensor([[False, True, True]])
    h_err = L.aux_height_loss(depth, K, masks, lsp, only1)
    d_err = L.aux_height_loss(depth, K, masks, lsp, only1, mode="depth")
    assert math.isclose(h_err.item(), lsp[0, 1].item() / 3, rel_tol=1e-5)
    assert math.isclose(d_err.item(), h_err.item() * fy / 4, rel_tol=1e-5)  # the per-car factor f_y/h_pix
    h_err.backward()
    assert torch.isfinite(depth.grad).all()
    none = L.aux_height_loss(depth, K, torch.zeros(1, 0, H, W, dtype=torch.bool), torch.zeros(1, 0))
    assert none.item() == 0
    with pytest.raises(ValueError, match="mode"):
        L.aux_height_loss(depth, K, masks, lsp, mode="width")


def test_lambda_schedule() -> None:
    assert L.lambda_schedule(0, 20) == (0.0, 1.0)
    lam_cam, lam_aux = L.lambda_schedule(9, 20)
    assert math.isclose(lam_cam, math.log(10) / math.log(21)) and math.isclose(lam_aux, 1 - lam_cam)
    assert L.lambda_schedule(20, 20) == (1.0, 0.005)
    assert L.lambda_schedule(49, 20, eps=0.01) == (1.0, 0.01)
    cams = [L.lambda_schedule(e, 20)[0] for e in range(25)]
    assert all(a <= b for a, b in itertools.pairwise(cams))


def test_loss_weights_total() -> None:
    w = L.LossWeights()
    one = torch.tensor(1.0)
    total = w.total(
        rec=one, smooth=one, cam=torch.tensor(10.0), aux=torch.tensor(2.0), lam_cam=0.5, lam_aux=0.5
    )
    assert math.isclose(total.item(), 0.01 * 0.5 * 10 + 1.0 * 0.5 * 2 + 1 + 1, rel_tol=1e-6)


def test_aux_official_normalisation_divides_by_frames_holding_cars() -> None:
    H, W, fy = 20, 30, 100.0
    K = torch.tensor([[100.0, 0, 15], [0, fy, 10], [0, 0, 1]])
    masks = torch.zeros(3, 2, H, W, dtype=torch.bool)
    masks[0, 0, 5:15, 2:10] = True  # frame 0: two cars
    masks[0, 1, 2:6, 20:25] = True
    masks[1, 0, 4:8, 3:9] = True  # frame 1: one car; frame 2: none
    depth = torch.full((3, 1, H, W), 8.0)
    lsp = torch.full((3, 2), 1.7)
    cars = L.aux_height_loss(depth, K, masks, lsp, normalisation="cars")
    official = L.aux_height_loss(depth, K, masks, lsp)  # the default is the official code's
    assert math.isclose(official.item(), cars.item() / 2, rel_tol=1e-6)  # two frames hold cars
    with pytest.raises(ValueError, match="normalisation"):
        L.aux_height_loss(depth, K, masks, lsp, normalisation="frames")


def test_identity_excluded_pixels_always_take_the_warped_error() -> None:
    gen = torch.Generator().manual_seed(2)
    target = torch.rand(1, 3, 8, 8, generator=gen)
    source = target.clone()  # the identity candidate is perfect everywhere ...
    warped = 1 - target  # ... and the warp is wrong
    road = torch.zeros(1, 1, 8, 8, dtype=torch.bool)
    road[..., 4:, :] = True
    loss_masked, mask = L.min_reprojection_loss(target, [warped], [source], generator=gen)
    loss_road, mask_road = L.min_reprojection_loss(
        target, [warped], [source], generator=gen, identity_excluded=road
    )
    assert not mask.any()  # identity wins everywhere: every pixel is auto-masked
    assert mask_road[road].all() and not mask_road[~road].any()
    warped_err = L.reprojection_loss(warped, target)
    assert math.isclose(loss_road.item(), warped_err[road].sum().item() / 64, rel_tol=1e-3, abs_tol=1e-4)
    assert loss_masked.item() < 1e-3 < loss_road.item()


def test_ssim_weight_reaches_the_minimum_reprojection() -> None:
    gen = torch.Generator().manual_seed(3)
    target, warped = torch.rand(2, 3, 8, 8, generator=gen)
    l1 = (target - warped).abs().mean()
    loss, _ = L.min_reprojection_loss(target[None], [warped[None]], automask=False, ssim_weight=0.0)
    assert math.isclose(loss.item(), l1.item(), rel_tol=1e-6)


def test_global_scale_loss_pushes_every_pixel_alike() -> None:
    # Frame 0 should grow by e^0.3, frame 1 shrink by e^-0.2, frame 2 does not count.
    depth = (torch.rand(3, 1, 6, 8) * 20 + 1).requires_grad_(True)
    r = torch.tensor([0.3, -0.2, 5.0])
    valid = torch.tensor([True, True, False])
    loss = L.global_scale_loss(depth, r, valid)
    assert math.isclose(loss.item(), 0.25, rel_tol=1e-6)  # mean of |r| over valid frames
    loss.backward()
    grad_log = depth.grad * depth.detach()  # d loss / d log D
    n = 6 * 8
    assert torch.allclose(grad_log[0], torch.full_like(grad_log[0], -1 / (2 * n)), atol=1e-7)  # grow
    assert torch.allclose(grad_log[1], torch.full_like(grad_log[1], 1 / (2 * n)), atol=1e-7)  # shrink
    assert torch.count_nonzero(depth.grad[2]) == 0
    # A gradient step on log D is a pure rescaling: the depth's shape (ratios) is kept.
    log_d = depth.detach().log() - 10.0 * grad_log
    ratio = (log_d - depth.detach().log()).exp()
    assert torch.allclose(ratio[0], ratio[0].flatten()[0].expand_as(ratio[0]))
    # No valid frame, or a non-finite ratio: zero, still attached.
    nan_first = torch.tensor([float("nan"), 0.1, 0.1])
    none = L.global_scale_loss(depth, nan_first, torch.tensor([True, False, False]))
    assert none.item() == 0 and none.requires_grad
