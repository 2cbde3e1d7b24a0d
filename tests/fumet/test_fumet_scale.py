"""Closed-form tests of the Silhouette Projector, the outlier filter and the camera-height bank."""

from __future__ import annotations

import math

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from fumet_scenes import Box, Camera, Scene, render

from fumet import geometry as G
from fumet import scale as S

CAM = Camera(camera_height_m=1.65, pitch_rad=0.05)


def _true_silhouettes(scene: Scene) -> torch.Tensor:
    """Silhouette heights measured against the true ground plane, (N,)."""
    points = G.backproject(scene.depth[None, None], torch.linalg.inv(scene.intrinsics)[None])
    n = scene.camera.up_normal()[None]
    h = torch.tensor([scene.camera.camera_height_m], dtype=torch.float64)
    return S.silhouette_heights(points, n, h, scene.car_masks[None])[0]


@pytest.mark.parametrize("yaw", [0.0, 0.4, 1.2, math.pi / 2, 2.5])
def test_box_car_silhouette_height_for_any_yaw(yaw: float) -> None:
    scene = render(CAM, cars=[Box(x_m=1.0, z_m=11.0, height_m=1.45, yaw_rad=yaw)])
    assert scene.car_masks[0].sum() > 300
    assert torch.allclose(_true_silhouettes(scene), torch.tensor([1.45], dtype=torch.float64), rtol=1e-9)
    # End to end from the depth alone (estimated road normal and camera height), at two scales.
    for c in (1.0, 0.2):
        est = S.estimate_frame_scale(
            scene.depth * c, scene.intrinsics, scene.road_mask, scene.car_masks, scene.car_heights_m
        )
        assert math.isclose(est.unscaled_camera_height, 1.65 * c, rel_tol=1e-9)
        assert math.isclose(est.silhouette_heights[0].item(), 1.45 * c, rel_tol=1e-6)
        assert math.isclose(est.scale, 1 / c, rel_tol=1e-6)
        assert math.isclose(est.scaled_camera_height, 1.65, rel_tol=1e-6)


def test_occluded_bottom_still_measures_the_top() -> None:
    car = Box(x_m=0.5, z_m=13.0, height_m=1.5, yaw_rad=0.3)
    wall = Box(x_m=0.5, z_m=8.0, height_m=0.9, width_m=4.0, length_m=0.3)  # hides the lower half
    scene = render(CAM, cars=[car], occluders=[wall])
    free = render(CAM, cars=[car])
    assert scene.car_masks[0].sum() < 0.8 * free.car_masks[0].sum()  # the occlusion is real
    points = G.backproject(scene.depth[None, None], torch.linalg.inv(scene.intrinsics)[None])
    above = (CAM.up_normal().reshape(1, 3, 1, 1) * points).sum(1)[0] + CAM.camera_height_m
    assert above[scene.car_masks[0]].min() > 0.3  # no visible pixel near the ground
    assert torch.allclose(_true_silhouettes(scene), torch.tensor([1.5], dtype=torch.float64), rtol=1e-9)
    est = S.estimate_frame_scale(
        scene.depth, scene.intrinsics, scene.road_mask, scene.car_masks, scene.car_heights_m
    )
    assert math.isclose(est.silhouette_heights[0].item(), 1.5, rel_tol=1e-2)


@pytest.mark.parametrize(
    ("car", "edge"),
    [(Box(x_m=-7.5, z_m=9.0, yaw_rad=0.2), "left"), (Box(x_m=0.3, z_m=4.5, yaw_rad=0.1), "bottom")],
)
def test_car_cut_by_image_edge(car: Box, edge: str) -> None:
    scene = render(CAM, cars=[car])
    mask = scene.car_masks[0]
    assert mask[:, 0].any() if edge == "left" else mask[-1].any(), "the car must touch the edge"
    assert torch.allclose(_true_silhouettes(scene), torch.tensor([1.5], dtype=torch.float64), rtol=1e-9)


def _silhouettes(scene: Scene, depth: torch.Tensor, mode: str) -> torch.Tensor:
    """Silhouettes of ``depth`` against the true road plane (height scaled like the road), (N,)."""
    points = G.backproject(depth[None, None], torch.linalg.inv(scene.intrinsics)[None])
    n = scene.camera.up_normal()[None]
    h = torch.tensor([scene.camera.camera_height_m], dtype=torch.float64)
    fy = scene.intrinsics[1, 1].reshape(1)
    return S.silhouette_heights(points, n, h, scene.car_masks[None], mode=mode, fy_px=fy)[0]


@pytest.mark.parametrize("k", [0.7, 1.0, 1.6])
def test_car_misplaced_against_its_road(k: float) -> None:
    """A car at k times its true depth: official measures k H for k >= 1, top h (1 - k) + k top(1)."""
    scene = render(CAM, cars=[Box(x_m=1.0, z_m=12.0, height_m=1.5, yaw_rad=0.4)])
    car = scene.car_masks[0]
    moved = torch.where(car, scene.depth * k, scene.depth)
    official = _silhouettes(scene, moved, "official")
    h = CAM.camera_height_m
    # Farther (k > 1): the bottom sinks (k - 1) h below the plane and counts; nearer, it floats.
    assert math.isclose(official.item(), k * 1.5 if k >= 1 else h * (1 - k) + k * 1.5, rel_tol=2e-3)
    top_true = _silhouettes(scene, scene.depth, "top").item()
    top = _silhouettes(scene, moved, "top").item()
    assert math.isclose(top, h * (1 - k) + k * top_true, rel_tol=1e-9)
    # The camera-height estimate each mode gives, against the truth 1.65 m.
    est_official = h * 1.5 / official.item()
    est_top = h * 1.5 / top
    assert abs(est_top / h - 1) <= 0.1 * abs(k - 1) + 0.03
    if k > 1:
        assert math.isclose(est_official, h / k, rel_tol=2e-3)  # the feedback loop's start


def test_top_silhouette_reaches_the_upper_pixel_edge() -> None:
    """A car taller than the camera shows no roof: the top pixel's centre lies up to a pixel low."""
    low = Camera(camera_height_m=1.2)
    for z_m in (8.0, 11.0, 15.5, 21.0):
        scene = render(low, cars=[Box(x_m=0.0, z_m=z_m, height_m=1.9, yaw_rad=0.0)])
        pixel_m = z_m / low.fy  # one pixel row on the car's back, metres
        official = _silhouettes(scene, scene.depth, "official").item()
        top = _silhouettes(scene, scene.depth, "top").item()
        assert 1.9 - pixel_m <= official <= 1.9 + 1e-9  # pixel centres: up to a row short
        assert abs(top - 1.9) <= 0.5 * pixel_m + 1e-9  # the upper edge: within half a row
    args = (torch.ones(1, 3, 4, 4), torch.tensor([[0.0, -1.0, 0.0]]), torch.ones(1), torch.ones(1, 1, 4, 4))
    with pytest.raises(ValueError, match="fy_px"):
        S.silhouette_heights(*args, mode="top")
    with pytest.raises(ValueError, match="silhouette mode"):
        S.silhouette_heights(*args, mode="x")


def test_scale_of_depth_times_c_is_one_over_c() -> None:
    scene = render(CAM, cars=[Box(1.0, 10.0, yaw_rad=0.7), Box(-4.0, 16.0, height_m=1.6, yaw_rad=2.0)])
    base = S.estimate_frame_scale(
        scene.depth, scene.intrinsics, scene.road_mask, scene.car_masks, scene.car_heights_m
    )
    for c in (0.01, 3.0, 250.0):
        est = S.estimate_frame_scale(
            scene.depth * c, scene.intrinsics, scene.road_mask, scene.car_masks, scene.car_heights_m
        )
        assert math.isclose(est.scale * c, base.scale, rel_tol=1e-9)
        assert math.isclose(est.scaled_camera_height, base.scaled_camera_height, rel_tol=1e-9)
        assert est.inliers.all()


def test_outlier_filter() -> None:
    cam = Camera(camera_height_m=1.65, pitch_rad=0.0)
    cars = [
        Box(x_m=1.0, z_m=10.0, height_m=1.5, yaw_rad=0.3),  # on the road: consistent with its LSP
        Box(x_m=-3.0, z_m=14.0, height_m=1.5, yaw_rad=1.0),  # on the road, LSP will be wrong
        Box(x_m=4.0, z_m=20.0, height_m=1.0, lift_m=2.2),  # floating above the camera
    ]
    scene = render(cam, cars=cars)
    dist_px = G.signed_distance_to_line(
        G.horizon_line(cam.intrinsics(), cam.up_normal()[None]), cam.H, cam.W
    )[0]
    assert (dist_px[scene.car_masks[2]] < 0).all(), "the third car must lie wholly above the horizon"
    lsp = torch.tensor([1.5, 2.4, 1.0], dtype=torch.float64)
    inlier = S.outlier_mask(cam.intrinsics(), cam.up_normal()[None], scene.car_masks[None], lsp[None], 1.65)
    assert inlier[0].tolist() == [True, False, False]
    # The single-frame entry point: the filter runs only with a prior.
    est = S.estimate_frame_scale(scene.depth, cam.intrinsics(), scene.road_mask, scene.car_masks, lsp)
    assert est.inliers.tolist() == [True, True, True]
    est = S.estimate_frame_scale(scene.depth, cam.intrinsics(), scene.road_mask, scene.car_masks, lsp, 1.65)
    assert est.inliers.tolist() == [True, False, False]
    assert math.isclose(est.scaled_camera_height, 1.65, rel_tol=1e-2)


def test_frame_scale_median_and_edge_cases() -> None:
    sil = torch.tensor([[1.0, 2.0, 4.0, 0.0], [0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0]])
    lsp = torch.tensor([[1.5, 3.0, 4.0, 1.5], [1.5, 1.5, 1.5, 1.5], [1.5, 1.6, float("nan"), 1.4]])
    valid = torch.tensor([[True, True, True, True], [True] * 4, [False, True, True, True]])
    scale, has = S.frame_scale(sil, lsp, valid)
    assert has.tolist() == [True, False, True]
    assert torch.allclose(scale, torch.tensor([1.5, 0.0, 1.5]))  # median(1.5, 1.5, 1.0); (1.6+1.4)/2
    assert torch.isfinite(scale).all()


def test_frame_without_cars_or_road() -> None:
    scene = render(CAM)
    est = S.estimate_frame_scale(
        scene.depth, scene.intrinsics, scene.road_mask, scene.car_masks, scene.car_heights_m
    )
    assert est.scale is None and est.scaled_camera_height is None and est.silhouette_heights.shape == (0,)
    sky = torch.zeros_like(scene.road_mask)
    car = render(CAM, cars=[Box(0.0, 10.0)])
    est = S.estimate_frame_scale(car.depth, car.intrinsics, sky, car.car_masks, car.car_heights_m, 1.65)
    assert not est.road_valid and est.scale is None and math.isfinite(est.unscaled_camera_height)


def test_compute_frame_samples_batch_edge_cases() -> None:
    # Frame 0: road + one car (+ an empty padding slot); frame 1: no road; frame 2: road, no car.
    a = render(CAM, cars=[Box(1.0, 10.0, yaw_rad=0.5)])
    b = render(Camera(pitch_rad=-0.9))  # looking up: sky only
    c = render(CAM)
    assert not b.road_mask.any()
    depth = torch.stack([a.depth, b.depth, c.depth])[:, None]
    road = torch.stack([a.road_mask, b.road_mask, c.road_mask])[:, None]
    masks = torch.zeros(3, 2, CAM.H, CAM.W, dtype=torch.bool)
    masks[0, 0] = a.car_masks[0]
    heights = torch.tensor([[1.5, 0.0], [1.5, 1.5], [1.5, 1.5]], dtype=torch.float64)
    K = CAM.intrinsics().expand(3, 3, 3)
    for prior in (None, torch.tensor([1.65, 1.65, 1.65], dtype=torch.float64)):
        s = S.compute_frame_samples(depth * 7, K, torch.linalg.inv(K), road, masks, heights, prior)
        assert s.has_scale.tolist() == [True, False, False]
        assert s.road_valid.tolist() == [True, False, True]
        assert s.n_inliers.tolist() == [1, 0, 0]
        assert math.isclose(s.scaled_height[0].item(), 1.65, rel_tol=1e-6)
        for value in vars(s).values():
            assert not value.requires_grad
            if value.is_floating_point():
                assert torch.isfinite(value).all()


def test_compute_frame_samples_float32_matches_float64() -> None:
    scene = render(CAM, cars=[Box(1.0, 10.0, yaw_rad=0.5)])
    out = {}
    for dtype in (torch.float32, torch.float64):
        K = CAM.intrinsics(dtype)[None]
        out[dtype] = S.compute_frame_samples(
            scene.depth.to(dtype)[None, None],
            K,
            torch.linalg.inv(K),
            scene.road_mask[None, None],
            scene.car_masks[None],
            scene.car_heights_m.to(dtype)[None],
        )
        assert out[dtype].scaled_height.dtype == dtype
    assert math.isclose(
        out[torch.float32].scaled_height.item(), out[torch.float64].scaled_height.item(), rel_tol=1e-4
    )


# ------------------------------------------------------------------------------------------------
# The camera-height bank.


def test_bank_weighted_moving_average_matches_eq6_by_hand() -> None:
    bank = S.CameraHeightBank()
    assert bank.get("kitti") is None
    bank.add(["kitti", "kitti", "kitti", "city"], torch.tensor([1.0, 2.0, 9.0, 1.2], dtype=torch.float64))
    assert bank.end_epoch(1) == {"kitti": 2.0, "city": 1.2}
    bank.add(["kitti", "kitti"], [1.5, 1.7])  # median 1.6 (even count: mean of the middle two)
    h = bank.end_epoch(2)
    assert math.isclose(h["kitti"], (1 * 2.0 + 2 * 1.6) / 3)
    assert h["city"] == 1.2  # no samples this epoch: unchanged
    bank.add(["city", "kitti"], [1.0, 1.65])
    h = bank.end_epoch(3)
    assert math.isclose(h["kitti"], (1 * 2.0 + 2 * 1.6 + 3 * 1.65) / 6)
    assert math.isclose(h["city"], (1 * 1.2 + 3 * 1.0) / 4)


def test_bank_buffer_resets_every_epoch_and_skips_invalid() -> None:
    bank = S.CameraHeightBank()
    bank.add(["r"] * 3, [5.0, 5.0, 5.0])
    bank.end_epoch(1)
    assert bank.num_samples() == {}
    bank.add(["r", "r", "r", "r"], [1.0, float("nan"), -1.0, 1.0], valid=[True, True, True, False])
    bank.end_epoch(2)
    assert bank.epoch_medians("r") == [(1, 5.0), (2, 1.0)]  # epoch 1's samples did not leak
    with pytest.raises(ValueError, match="epoch"):
        bank.end_epoch(2)


def test_bank_initial_heights_and_lookup() -> None:
    bank = S.CameraHeightBank(initial_heights_m={"a": 1.7})
    assert bank.get("a") == 1.7 and bank.get("b") is None
    values, has = bank.lookup(["a", "b"], dtype=torch.float64)
    assert values.tolist() == [1.7, 0.0] and has.tolist() == [True, False]
    bank.add(["a"], [1.5])
    assert bank.end_epoch(1) == {"a": 1.5}  # the first estimate replaces the initial height


def test_bank_state_round_trip_mid_epoch() -> None:
    bank = S.CameraHeightBank(initial_heights_m={"x": 2.0})
    bank.add(["a", "b"], [1.0, 2.0])
    bank.end_epoch(1)
    bank.add(["a"], [1.4])  # an unfinished epoch in the buffer
    state = bank.state_dict()
    restored = S.CameraHeightBank()
    restored.load_state_dict(state)
    assert restored.state_dict() == state
    for b in (bank, restored):
        b.add(["a", "b"], [1.2, 2.2])
    assert bank.end_epoch(2) == restored.end_epoch(2)


def _ddp_worker(rank: int, world: int, init_file: str, queue: mp.Queue) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        bank = S.CameraHeightBank()
        samples = {0: [1.0, 1.2, 1.3], 1: [1.6, 5.0]}[rank]
        bank.add(["rig"] * len(samples), samples)
        bank.add([f"only{rank}"], [1.0 + rank])
        queue.put((rank, bank.end_epoch(1)))
    finally:
        dist.destroy_process_group()


def test_bank_all_gather_gives_every_rank_the_same_height(tmp_path) -> None:
    # fork is fast (no re-import of torch); the workers never touch CUDA.
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_ddp_worker, args=(r, 2, str(tmp_path / "init"), queue)) for r in range(2)]
    for p in procs:
        p.start()
    results = dict(queue.get(timeout=120) for _ in procs)
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    expected = {"rig": 1.3, "only0": 1.0, "only1": 2.0}  # median of all five samples: 1.3
    assert results[0] == results[1] == expected
    assert S.all_gather_samples({"a": [1.0]}) == {"a": [1.0]}  # no process group: a copy


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_compute_frame_samples_on_cuda_float32() -> None:
    scene = render(CAM, cars=[Box(1.0, 10.0, yaw_rad=0.5), Box(-3.0, 14.0, yaw_rad=1.4)])
    K = CAM.intrinsics(torch.float32)[None].cuda()
    s = S.compute_frame_samples(
        scene.depth.float()[None, None].cuda() * 4,
        K,
        torch.linalg.inv(K),
        scene.road_mask[None, None].cuda(),
        scene.car_masks[None].cuda(),
        scene.car_heights_m.float()[None].cuda(),
        torch.tensor([1.65], device="cuda"),
    )
    assert s.scaled_height.is_cuda and s.has_scale.item() and s.n_inliers.item() == 2
    assert math.isclose(s.scaled_height.item(), 1.65, rel_tol=1e-3)


def test_sample_cars_by_height_and_image_edge() -> None:
    masks = torch.zeros(1, 4, 40, 60, dtype=torch.bool)
    masks[0, 0, 5:35, 10:30] = True  # 30 rows, inside
    masks[0, 1, 20:30, 35:45] = True  # 10 rows, inside
    masks[0, 2, 5:35, 0:8] = True  # 30 rows, cut by the left edge
    masks[0, 3, 15:40, 40:50] = True  # 25 rows, cut by the bottom edge
    assert S.sample_cars(masks).tolist() == [[True, True, True, True]]  # official: every car
    assert S.sample_cars(masks, min_height_px=25).tolist() == [[True, False, True, True]]
    assert S.sample_cars(masks, skip_border=True).tolist() == [[True, True, False, False]]
    assert S.sample_cars(masks, 25, True).tolist() == [[True, False, False, False]]
    assert G.mask_row_extent(masks).tolist() == [[30, 10, 30, 25]]


def test_compute_frame_samples_ignores_small_cars() -> None:
    near = Box(x_m=-1.5, z_m=8.0, height_m=1.5)
    far = Box(x_m=2.0, z_m=30.0, height_m=1.5)
    scene = render(CAM, cars=[near, far])
    extent = G.mask_row_extent(scene.car_masks[None])[0]
    assert extent[0] > 2 * extent[1] > 0
    depth = scene.depth.clone()
    far_pixels = scene.car_masks[1]
    depth[far_pixels] *= 1.6  # the far car is badly placed
    heights = scene.car_heights_m[None]
    args = (depth[None, None], scene.intrinsics[None], torch.linalg.inv(scene.intrinsics)[None],
            scene.road_mask[None, None], scene.car_masks[None], heights)  # fmt: skip
    everyone = S.compute_frame_samples(*args)
    tall = S.compute_frame_samples(*args, min_car_height_px=int(extent[1]) + 1)
    assert tall.inliers.tolist() == [[True, False]] and everyone.inliers.tolist() == [[True, True]]
    assert math.isclose(float(tall.scaled_height[0]), 1.65, rel_tol=1e-6)
    assert abs(float(everyone.scaled_height[0]) - 1.65) > 0.05
