"""``fumet-train``: metric self-supervised monocular depth from driving video (FUMET).

A thin loop over named steps::

    build_data -> car heights (LSP pre-pass or npz) -> build_models -> [estimate H* (offline /
    fine-tune)] -> for each epoch: train_one_epoch (forward_batch, compute_losses) ->
    end_epoch_update (bank, eq. 6) -> save_checkpoint (last.pt, atomic)

Example::

    fumet-train --data-path data/kitti --split eigen_zhou --lsp http://127.0.0.1:8000 --out runs/fumet
    fumet-train ... --lsp v2+http://triton:8000/lsp --out runs/fumet    # Triton / KServe / lsp-serve /v2
    torchrun --nproc_per_node 4 -m fumet.train --data-path ... --lsp lsp.onnx --out runs/fumet4

Outputs in ``--out``: ``config.json`` (resolved; replay with ``--config``), ``train.log``
(readable), ``metrics.jsonl`` (one JSON line per epoch: loss terms, every rig's H*, sample and
inlier counts, step times), ``last.pt`` (model, optimiser, scheduler, scaler, camera-height bank,
RNG states; ``--resume`` continues exactly). Under DDP each rank also writes
``bank_rank<r>.jsonl`` (its local samples and the H* it holds), so agreement can be checked.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import logging
import math
import os
import random
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.data import DataLoader, DistributedSampler
from tqdm.auto import tqdm

from fumet import geometry as G
from fumet.config import CAMERA_HEIGHT_MODES, SCALE_CALIBRATIONS, TrainConfig, parse_source
from fumet.data import (
    NO_AUGMENT,
    AugmentConfig,
    CityscapesPreprocessedDataset,
    KittiRawDataset,
    MonoFrameDataset,
    read_rig_map,
    resolve_split_dir,
)
from fumet.data.masks import ROAD_LABEL
from fumet.data.mixed import MixedFrameDataset
from fumet.diagnostics import epoch_diagnostics
from fumet.losses import (
    LossWeights,
    aux_height_loss,
    camera_height_loss,
    edge_aware_smoothness,
    global_scale_loss,
    lambda_schedule,
    min_reprojection_loss,
    smoothness_weight,
)
from fumet.lsp_client import (
    LSPCacheError,
    LSPModelChangedError,
    LSPRequestError,
    LSPUnavailableError,
    collect_car_heights,
    make_predictor,
    official_car_heights,
)
from fumet.networks import DepthNet, PoseNet, create_depth_net, create_pose_net, disp_to_depth
from fumet.scale import CameraHeightBank, FrameSamples, all_gather_samples, compute_frame_samples
from lsp.cli import HelpFormatter, add_run_folder_args, tensorboard_writer
from lsp.utils.distributed import DistInfo, barrier, init_distributed, shutdown
from lsp.utils.state import (
    atomic_save,
    capture_rng,
    load_torch_file,
    prepare_run_folder,
    resolve_resume,
    restore_rng,
)

log = logging.getLogger("fumet.train")
TrainData = MonoFrameDataset | MixedFrameDataset
CHECKPOINT_NAME = "last.pt"
# Settings a resumed run may change without breaking exactness.
RESUME_MUTABLE = (
    "epochs", "num_workers", "log_every", "lsp", "lsp_token", "lsp_cache", "device", "diagnose_frames",
    "tensorboard", "out",
)  # fmt: skip


# --- data -------------------------------------------------------------------------------------


def make_source(
    cfg: TrainConfig, kind: str, data_path: Path, split: str, part: str, augment: AugmentConfig | None
) -> MonoFrameDataset:
    """One dataset (KITTI-layout or Cityscapes) of a split part at the training size.

    Cityscapes frames share the rig id ``cityscapes`` (one car) unless ``--rig-map`` names cities.
    """
    split_dir = resolve_split_dir(data_path, split)
    rig_map = read_rig_map(Path(cfg.rig_map)) if cfg.rig_map else None
    kwargs: dict[str, Any] = {
        "rig_map": rig_map,
        "size": (cfg.width, cfg.height),
        "augment": augment,
        "frame_offsets": tuple(cfg.frame_offsets),
        "seed": cfg.seed,
    }
    if kind == "kitti":
        mask_size = tuple(cfg.mask_size) if cfg.mask_size else None
        dataset: MonoFrameDataset = KittiRawDataset.from_split(
            data_path, split_dir, part, rig_mode=cfg.rig_mode, mask_size=mask_size, **kwargs
        )
    else:
        dataset = CityscapesPreprocessedDataset.from_split(
            data_path, split_dir, part, rig_mode="rig", **kwargs
        )
    if cfg.max_frames is not None:
        dataset.records = dataset.records[: cfg.max_frames]
    return dataset


def make_dataset(cfg: TrainConfig, part: str, augment: AugmentConfig | None) -> TrainData:
    """The training data of one split part: ``--data-path``/``--split``, plus every ``--mix`` source."""
    primary = make_source(cfg, cfg.dataset, Path(cfg.data_path), cfg.split, part, augment)
    if not cfg.mix:
        return primary
    extra = [make_source(cfg, k, Path(p), s, part, augment) for k, p, s in map(parse_source, cfg.mix)]
    return MixedFrameDataset([primary, *extra])


def load_car_heights(cfg: TrainConfig, dataset: TrainData, info: DistInfo) -> dict[str, Any]:
    """Fill the dataset's car heights from the ``--lsp`` source; returns predictor statistics.

    Rank 0 asks the LSP first (filling the on-disk cache); the other ranks then read the cache.
    """
    if cfg.lsp == "npz":
        dataset.set_car_heights(official_car_heights(dataset))
        return {"source": "npz"}
    cache = Path(cfg.lsp_cache) if cfg.lsp_cache else Path(cfg.out) / "lsp_cache"
    predictor = make_predictor(
        cfg.lsp,
        cache_dir=cache,
        token=cfg.lsp_token,
        **(
            {"batch_size": cfg.lsp_batch_size, "max_concurrency": cfg.lsp_concurrency}
            if cfg.lsp.startswith(("http", "v2+http"))
            else {}
        ),
    )
    assert predictor is not None
    # Every rank reads the version now, before anyone asks: each answer is then checked against it,
    # so a service that changes model during the pass stops the run rather than mixing two models.
    version = predictor.model_version
    table: dict[str, Any] = {}
    for turn in range(2 if info.world_size > 1 else 1):
        if (turn == 0) == info.is_main:
            table = collect_car_heights(dataset, predictor, show_progress=info.is_main)
        barrier(info)
    dataset.set_car_heights(table)
    return {"source": cfg.lsp, "model_version": version, **predictor.stats.as_dict()}


def build_data(cfg: TrainConfig, info: DistInfo) -> tuple[TrainData, DataLoader, DistributedSampler]:
    """Training dataset (augmented), its sampler (shuffled per epoch, sharded under DDP), its loader."""
    augment = AugmentConfig(flip_prob=cfg.flip_prob, jitter_prob=cfg.jitter_prob)
    dataset = make_dataset(cfg, "train", augment)
    if len(dataset) < cfg.batch_size * info.world_size:
        raise ValueError(
            f"{len(dataset)} training frames are fewer than one batch "
            f"({cfg.batch_size} x {info.world_size} ranks)"
        )
    sampler = DistributedSampler(
        dataset, num_replicas=info.world_size, rank=info.rank, shuffle=True, seed=cfg.seed, drop_last=True
    )
    loader = DataLoader(
        dataset,
        batch_size=cfg.batch_size,
        sampler=sampler,
        num_workers=cfg.num_workers,
        pin_memory=info.device.type == "cuda",
        drop_last=True,
        persistent_workers=False,
    )
    return dataset, loader, sampler


# --- models -----------------------------------------------------------------------------------


@dataclass
class Models:
    """The trained networks (possibly DDP-wrapped) and their unwrapped modules for checkpoints."""

    depth: nn.Module
    pose: nn.Module
    depth_module: DepthNet
    pose_module: PoseNet
    scale: MetricScale | None = None

    def train(self) -> None:
        self.depth.train()
        self.pose.train()

    def parameters(self) -> list[nn.Parameter]:
        extra = list(self.scale.parameters()) if self.scale is not None else []
        return [*self.depth_module.parameters(), *self.pose_module.parameters(), *extra]

    def depth_scale(self) -> float:
        """Metres per unit of the depth network's output (1 without ``--scale-parameter``)."""
        return 1.0 if self.scale is None else float(self.scale().detach())


class MetricScale(nn.Module):
    """``--scale-parameter``: the metric scale as one learnt factor on depth and pose translation.

    Depth ``s D`` and translation ``s t`` warp every pixel exactly as ``D`` and ``t`` do, so the
    photometric loss cannot see ``s``; only L_cam and L_aux (global form, on ``s`` alone) move it,
    and they never touch the networks' geometry. Stored in checkpoints as ``metric_log_scale``;
    :func:`load_depth_model` folds it into the depth range (``s D`` is ``disp_to_depth`` with
    ``min_depth_m`` and ``max_depth_m`` times ``s``).
    """

    def __init__(self, log_scale: float = 0.0) -> None:
        super().__init__()
        self.log_scale = nn.Parameter(torch.tensor(float(log_scale)))

    def forward(self) -> Tensor:
        return self.log_scale.exp()


def build_models(cfg: TrainConfig, info: DistInfo) -> Models:
    """Depth and pose networks (seeded init; optional local encoder weights; DDP under torchrun)."""
    torch.manual_seed(cfg.seed)
    depth = create_depth_net(cfg.encoder, pretrained=cfg.pretrained, scales=tuple(cfg.scales)).to(info.device)
    pose = create_pose_net(cfg.pose_encoder or cfg.encoder, pretrained=cfg.pretrained).to(info.device)
    if cfg.init_depth:
        depth.load_state_dict(load_depth_weights(Path(cfg.init_depth)))
    if cfg.init_checkpoint and cfg.camera_height_mode == "fine-tune":
        ckpt = load_torch_file(cfg.init_checkpoint, "--init-checkpoint", info.device, keys=("depth", "pose"))
        depth.load_state_dict(ckpt["depth"])
        pose.load_state_dict(ckpt["pose"])
    if cfg.channels_last:  # NHWC convolutions: ~1.6x faster on CPU (oneDNN), the fast path with AMP on GPUs
        depth = depth.to(memory_format=torch.channels_last)
        pose = pose.to(memory_format=torch.channels_last)
    scale = MetricScale().to(info.device) if cfg.scale_parameter else None
    if info.world_size > 1:
        ids = [info.device.index] if info.device.type == "cuda" else None
        return Models(
            nn.parallel.DistributedDataParallel(depth, device_ids=ids),
            nn.parallel.DistributedDataParallel(pose, device_ids=ids),
            depth,
            pose,
            scale,  # one parameter, the same on every rank: its gradient is all-reduced in the step
        )
    return Models(depth, pose, depth, pose, scale)


def build_optimizer(cfg: TrainConfig, models: Models) -> tuple[torch.optim.Optimizer, Any]:
    """Adam (lr 5e-5 by default) with the learning rate times ``lr_gamma`` every ``lr_step_epochs``.

    The pose network's learning rate is ``lr * pose_lr_scale`` (1 in Monodepth2): when the depth
    network starts from pretrained weights, a faster pose lets the translation catch up with the
    depth's scale before the photometric loss bends the depth to fit a too-short translation.
    """
    optimizer = torch.optim.Adam(
        [
            {"params": list(models.depth_module.parameters()), "lr": cfg.lr},
            {"params": list(models.pose_module.parameters()), "lr": cfg.lr * cfg.pose_lr_scale},
            *([{"params": list(models.scale.parameters()), "lr": cfg.scale_lr}] if models.scale else []),
        ],
        lr=cfg.lr,
    )
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.lr_step_epochs, gamma=cfg.lr_gamma)
    return optimizer, scheduler


@dataclass
class PoseCandidates:
    """``--pose-candidates K``: K - 1 more pose networks that compete with the main one in epoch 1.

    A pose network trained from a random decoder against a frozen depth can settle on a wrong
    motion (on the proof world: a mostly sideways translation, cosine -0.2 to 0.4 to the true forward
    motion, at a higher photometric loss), and the depth training that follows collapses. The
    candidates train side by side on the same batches and the same (frozen, shared) depth output,
    each with its own Adam; at the end of the first frozen-depth epoch the one with the lowest
    photometric loss over the epoch's second half is kept (no ground truth involved) and the
    others are dropped. Candidate 0 is the main network, so K = 1 is the plain trainer.
    """

    nets: list[nn.Module]  # candidates 1..K-1 (DDP-wrapped under torchrun)
    modules: list[PoseNet]
    optimizers: list[torch.optim.Optimizer]
    rec_sums: list[float] = field(default_factory=list)  # candidate 0 first, over the counted steps
    counted_steps: int = 0

    @staticmethod
    def build(cfg: TrainConfig, info: DistInfo) -> PoseCandidates:
        """Candidates 1..K-1 with their own seeds, leaving the global RNG where it was."""
        nets, modules, optimizers = [], [], []
        name = cfg.pose_encoder or cfg.encoder
        ids = [info.device.index] if info.device.type == "cuda" else None
        with torch.random.fork_rng(devices=[info.device] if info.device.type == "cuda" else []):
            for k in range(1, cfg.pose_candidates):
                torch.manual_seed(cfg.seed * 1000 + k)
                pose = create_pose_net(name, pretrained=cfg.pretrained).to(info.device)
                if cfg.channels_last:
                    pose = pose.to(memory_format=torch.channels_last)
                modules.append(pose)
                ddp = info.world_size > 1
                nets.append(nn.parallel.DistributedDataParallel(pose, device_ids=ids) if ddp else pose)
                optimizers.append(torch.optim.Adam(pose.parameters(), lr=cfg.lr * cfg.pose_lr_scale))
        return PoseCandidates(nets, modules, optimizers, [0.0] * cfg.pose_candidates)

    def step(self, batch: dict[str, Tensor], outputs: dict[str, Any], cfg: TrainConfig,
             generator: torch.Generator, road_masking: bool) -> list[float]:  # fmt: skip
        """One optimiser step of each extra candidate on ``batch``; returns their photometric losses."""
        photometric = dataclasses.replace(cfg, alpha=0.0, beta=0.0)  # L_rec (+ a constant L_sm) only
        scale = outputs.get("depth_scale")
        scale = None if scale is None else scale.detach()  # L_cam / L_aux move s; candidates never do
        recs = []
        for net, optimizer in zip(self.nets, self.optimizers, strict=True):
            transforms = pose_transforms(batch["image"], net, cfg.frame_offsets, scale)
            out = compute_losses(
                batch, {**outputs, "T": transforms, "depth_scale": scale},
                torch.zeros(0), torch.zeros(0, dtype=torch.bool), 0.0, 0.0, photometric, generator,
                road_masking=road_masking,
            )  # fmt: skip
            optimizer.zero_grad(set_to_none=True)
            out.total.backward()
            optimizer.step()
            recs.append(out.terms["rec"])
        return recs

    def record(self, recs: list[float]) -> None:
        """Count one step's photometric losses (candidate 0 first)."""
        self.rec_sums = [a + b for a, b in zip(self.rec_sums, recs, strict=True)]
        self.counted_steps += 1

    def keep_best(self, models: Models, optimizer: torch.optim.Optimizer, info: DistInfo) -> dict[str, Any]:
        """Copy the winner's weights and Adam state into the main pose network; returns the tally."""
        tally = [*self.rec_sums, float(self.counted_steps)]
        sums = torch.tensor(tally, dtype=torch.float64, device=info.device)
        if info.world_size > 1:
            dist.all_reduce(sums)
        steps = max(float(sums[-1]), 1.0)
        means = (sums[:-1] / steps).tolist()
        best = int(np.argmin(means))
        if best > 0:
            winner = self.modules[best - 1]
            models.pose_module.load_state_dict(winner.state_dict())
            won = self.optimizers[best - 1].state
            main_params = list(models.pose_module.parameters())
            for p_main, p_won in zip(main_params, winner.parameters(), strict=True):
                optimizer.state[p_main] = {k: v.clone() if torch.is_tensor(v) else v
                                           for k, v in won[p_won].items()}  # fmt: skip
        return {"rec": means, "kept": best, "steps": int(steps)}


# --- one step ---------------------------------------------------------------------------------


@dataclass
class CarTensors:
    """Masks of a batch: road (B, 1, H, W) bool, cars (B, N, H, W) bool, heights (B, N) m, valid (B, N)."""

    road: Tensor
    cars: Tensor
    heights_m: Tensor
    valid: Tensor


def car_tensors(segms: Tensor, car_heights_m: Tensor) -> CarTensors:
    """Split label maps (B, H, W) into road and per-car masks over the car ids present in the batch.

    Args:
        segms: (B, H, W) uint8, 0 background, 1..99 cars, 100 road.
        car_heights_m: (B, 99) heights by id - 1 (NaN: no height).
    """
    segms = segms.long()
    road = (segms == ROAD_LABEL).unsqueeze(1)
    present = segms[(segms > 0) & (segms < ROAD_LABEL)]
    ids = torch.unique(present) if present.numel() else segms.new_zeros(0)
    cars = segms.unsqueeze(1) == ids.view(1, -1, 1, 1)
    heights = car_heights_m[:, ids - 1] if ids.numel() else car_heights_m[:, :0]
    valid = cars.any(dim=(2, 3)) & torch.isfinite(heights) & (heights > 0)
    return CarTensors(road, cars, heights, valid)


def forward_batch(
    batch: dict[str, Tensor], models: Models, cfg: TrainConfig, frozen_depth: bool = False
) -> dict[str, Any]:
    """Networks on one batch: disparities per scale and target->source transforms per source frame.

    With ``frozen_depth`` the depth network runs without gradients (pose warm-up epochs).

    Returns:
        ``{"disp": {s: (B, 1, H/2^s, W/2^s)}, "T": {j: (B, 4, 4)}}`` with j the index of a source in
        ``cfg.frame_offsets``.
    """
    images = batch["image"]
    with torch.set_grad_enabled(torch.is_grad_enabled() and not frozen_depth):
        outputs = models.depth(images[:, 0])
    scale = models.scale() if models.scale is not None else None
    transforms = pose_transforms(images, models.pose, cfg.frame_offsets, scale)
    return {"disp": {s: outputs[("disp", s)] for s in cfg.scales}, "T": transforms, "depth_scale": scale}


def pose_transforms(
    images: Tensor, pose: nn.Module, frame_offsets: Sequence[int], scale: Tensor | None = None
) -> dict[int, Tensor]:
    """Target->source transforms ``{j: (B, 4, 4)}`` of ``images`` (B, T, 3, H, W), target first.

    The pose network always sees the earlier frame first (Monodepth2); ``scale`` (metres per unit,
    ``--scale-parameter``) multiplies the translation.
    """
    transforms = {}
    for j, offset in enumerate(frame_offsets[1:], start=1):
        if offset < 0:
            axis_angle, translation = pose(images[:, j], images[:, 0])
        else:
            axis_angle, translation = pose(images[:, 0], images[:, j])
        translation = translation.float() if scale is None else translation.float() * scale
        transforms[j] = G.transformation_from_parameters(axis_angle.float(), translation, invert=offset < 0)
    return transforms


@dataclass
class LossOutput:
    """Total loss, its terms (floats for logs) and the batch's detached per-frame samples.

    ``samples`` is None for a plain Monodepth2 run (alpha = beta = 0: no metric terms).
    """

    total: Tensor
    terms: dict[str, float]
    samples: FrameSamples | None
    n_cars: int


def compute_losses(
    batch: dict[str, Tensor],
    outputs: dict[str, Any],
    camera_height_m: Tensor,
    has_camera_height: Tensor,
    lam_cam: float,
    lam_aux: float,
    cfg: TrainConfig,
    noise_generator: torch.Generator | None = None,
    road_masking: bool | None = None,
) -> LossOutput:
    """FUMET's loss ``alpha lam_cam L_cam + beta lam_aux L_aux + L_sm + L_rec``, averaged over scales.

    Geometry runs at full training resolution on each scale's upsampled depth. The per-frame
    samples (for the bank) and the car inliers come from scale 0, with ``H*`` as the outlier
    filter's prior where the frame's rig has one.

    Args:
        batch: a training item batch (see ``fumet.data.base``).
        outputs: ``forward_batch``'s result.
        camera_height_m: (B,) ``H*`` of each frame's rig, metres (0 where none).
        has_camera_height: (B,) bool, rig has ``H*``.
        lam_cam, lam_aux: this epoch's ``lambda_schedule``.
        road_masking: auto-mask road pixels like any other (None: ``cfg.road_masking``; the
            trainer passes ``cfg.road_masked(epoch)``).
    """
    raw = batch["image_raw"]
    K, inv_K = batch["K"], batch["inv_K"]
    H, W = raw.shape[-2:]
    target = raw[:, 0]
    masks = car_tensors(batch["segms"], batch["car_heights_m"])
    weights = LossWeights(alpha=cfg.alpha, beta=cfg.beta)
    prior = camera_height_m.to(torch.float32)
    use_cam = bool(has_camera_height.any()) and cfg.alpha * lam_cam > 0
    use_aux = cfg.beta * lam_aux > 0
    road_masked = cfg.road_masking if road_masking is None else road_masking
    metric = cfg.alpha > 0 or cfg.beta > 0  # else plain Monodepth2: no geometry, no samples
    scale = outputs.get("depth_scale")
    rec_sum = smooth_sum = cam_sum = aux_sum = torch.zeros((), device=raw.device)
    samples: FrameSamples | None = None
    for s in cfg.scales:
        disp = outputs["disp"][s].float()
        disp_up = F.interpolate(disp, size=(H, W), mode="bilinear", align_corners=False)
        _, depth = disp_to_depth(disp_up, cfg.min_depth_m, cfg.max_depth_m)
        # With --scale-parameter the metric terms see s times the network's depth with the network
        # detached: they move s alone; the warp sees both (and cannot tell s from the translation's).
        metric_depth = depth
        if scale is not None:
            metric_depth = scale * depth.detach()
            depth = scale * depth
        sources = [raw[:, j] for j in range(1, raw.shape[1])]
        warped = [G.warp_image(raw[:, j], depth, K, inv_K, outputs["T"][j]) for j in range(1, raw.shape[1])]
        rec, _ = min_reprojection_loss(
            target, warped, sources, automask=cfg.automask, generator=noise_generator,
            ssim_weight=cfg.ssim_weight, identity_excluded=None if road_masked else masks.road,
        )  # fmt: skip
        target_s = target if s == 0 else F.interpolate(target, size=disp.shape[-2:], mode="area")
        smooth = smoothness_weight(s, cfg.smoothness_weight) * edge_aware_smoothness(disp, target_s)
        points = normals = None
        if (metric and s == cfg.scales[0]) or (use_cam and cfg.scale_losses == "per-pixel"):
            points = G.backproject(metric_depth, inv_K)
            normals = G.surface_normals(points)
        if metric and samples is None:
            samples = compute_frame_samples(
                metric_depth, K, inv_K, masks.road, masks.cars, masks.heights_m,
                camera_height_prior_m=prior if bool(has_camera_height.any()) else None,
                car_valid=masks.valid, prior_valid=has_camera_height,
                min_road_fraction=cfg.min_road_fraction, rel_tol=cfg.outlier_rel_tol,
                points=points, normals=normals, silhouette=cfg.silhouette,
                min_car_height_px=cfg.min_car_height_px, skip_border_cars=cfg.skip_border_cars,
            )  # fmt: skip
        if use_cam and cfg.scale_losses == "global":
            assert samples is not None
            h = samples.unscaled_height
            valid = has_camera_height & samples.road_valid & (h > 0)
            cam = global_scale_loss(metric_depth, torch.log(prior.clamp_min(1e-6) / h.clamp_min(1e-6)), valid)
        elif use_cam:
            pixel_heights = G.pixel_camera_height(points, normals)
            assert samples is not None
            valid = has_camera_height & samples.road_valid
            cam = camera_height_loss(pixel_heights, masks.road, prior, valid)
        else:
            cam = torch.zeros((), device=raw.device)
        if use_aux and samples is not None and cfg.scale_losses == "global":
            # samples.scale is metres per unit of this depth: 1 for a metric network.
            aux = global_scale_loss(
                metric_depth, torch.log(samples.scale.clamp_min(1e-12)), samples.has_scale
            )
        elif use_aux and samples is not None:
            inliers = masks.valid & samples.inliers
            aux = aux_height_loss(
                metric_depth, K, masks.cars, masks.heights_m, inliers, cfg.aux_space, cfg.aux_normalisation
            )
        else:
            aux = torch.zeros((), device=raw.device)
        rec_sum, smooth_sum, cam_sum, aux_sum = (
            rec_sum + rec,
            smooth_sum + smooth,
            cam_sum + cam,
            aux_sum + aux,
        )
    n = len(cfg.scales)
    rec, smooth, cam, aux = rec_sum / n, smooth_sum / n, cam_sum / n, aux_sum / n
    total = weights.total(rec, smooth, cam, aux, lam_cam, lam_aux)
    terms = {
        "loss": float(total.detach()),
        "rec": float(rec.detach()),
        "smooth": float(smooth.detach()),
        "cam": float(cam.detach()),
        "aux": float(aux.detach()),
    }
    return LossOutput(total, terms, samples, int(masks.valid.sum()))


# --- epochs -----------------------------------------------------------------------------------


@dataclass
class TrainState:
    """Everything that changes during training and goes into the checkpoint."""

    cfg: TrainConfig
    info: DistInfo
    dataset: TrainData
    models: Models
    optimizer: torch.optim.Optimizer
    scheduler: Any
    scaler: torch.amp.GradScaler
    bank: CameraHeightBank
    bank_fixed: bool
    epoch: int = 0  # completed epochs
    step: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)
    # --scale-calibration inference: log of the scale refitted for inference after the last epoch.
    inference_log_scale: float | None = None
    # --pose-candidates: the competing pose networks, during the first epoch only (never checkpointed)
    pose_candidates: PoseCandidates | None = None

    def inference_depth_scale(self) -> float:
        """Metres per unit of depth at inference: the refitted scale if there is one, else the trained."""
        if self.inference_log_scale is not None:
            return math.exp(self.inference_log_scale)
        return self.models.depth_scale()


def use_amp(cfg: TrainConfig, info: DistInfo) -> bool:
    """fp16 autocast with a gradient scaler: CUDA with ``amp``."""
    return cfg.amp and info.device.type == "cuda"


def autocast_dtype(cfg: TrainConfig, info: DistInfo) -> torch.dtype | None:
    """The forward pass's autocast dtype: fp16 on CUDA (``amp``), bf16 on a CPU (``cpu_bf16``) when
    it has bf16 matrix instructions (AMX or AVX-512 BF16; elsewhere bf16 is emulated and slower),
    else None (fp32). bf16 needs no gradient scaler: its range is fp32's."""
    if use_amp(cfg, info):
        return torch.float16
    if cfg.cpu_bf16 and info.device.type == "cpu":
        if cpu_has_native_bf16():
            return torch.bfloat16
        _warn_no_native_bf16()
    return None


@functools.cache
def _warn_no_native_bf16() -> None:  # once per process, not once per epoch
    log.warning("--cpu-bf16: this CPU has no AMX or AVX-512 BF16 (bf16 would be emulated): training in fp32")


def cpu_has_native_bf16() -> bool:
    """Whether oneDNN can run bf16 convolutions and matmuls natively on this CPU (AMX or AVX-512 BF16)."""
    return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())


def to_device(batch: dict[str, Tensor], device: torch.device) -> dict[str, Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def train_one_epoch(state: TrainState, loader: DataLoader, sampler: DistributedSampler) -> dict[str, Any]:
    """One pass over the training frames; buffers every frame's camera-height sample in the bank.

    Returns the epoch's mean loss terms, sample/inlier counts and step times (this rank's view;
    the caller reduces across ranks).
    """
    cfg, info = state.cfg, state.info
    epoch_index = state.epoch  # 0-based index of the epoch being run
    lam_cam, lam_aux = lambda_schedule(epoch_index, cfg.tau_mid, cfg.aux_eps)
    frozen = epoch_index < cfg.freeze_depth_epochs  # pose warm-up: the depth network is not updated
    amp_dtype = autocast_dtype(cfg, info)
    sampler.set_epoch(epoch_index)
    state.dataset.set_epoch(epoch_index)
    state.models.train()
    noise = torch.Generator(device=info.device).manual_seed(
        cfg.seed * 100003 + epoch_index * 7919 + info.rank
    )
    # The candidates' automask noise has its own stream: the main network's is that of a K = 1 run.
    candidate_noise = torch.Generator(device=info.device).manual_seed(cfg.seed * 100019 + info.rank)
    sums = {"loss": 0.0, "rec": 0.0, "smooth": 0.0, "cam": 0.0, "aux": 0.0}
    counts = {"steps": 0, "frames": 0, "frames_with_scale": 0, "cars": 0, "inliers": 0}
    step_times: list[float] = []
    rig_ids = state.dataset.rig_ids
    n_steps = len(loader) if cfg.max_steps_per_epoch is None else min(len(loader), cfg.max_steps_per_epoch)
    bar = tqdm(
        total=n_steps, desc=f"epoch {epoch_index + 1}/{cfg.epochs}", disable=not info.is_main, leave=False
    )
    for i, batch in enumerate(loader):
        if i >= n_steps:
            break
        t0 = time.perf_counter()
        batch = to_device(batch, info.device)
        frame_rigs = [rig_ids[int(r)] for r in batch["rig_index"].cpu()]
        h_star, has = state.bank.lookup(frame_rigs, device=info.device)
        autocast_on = amp_dtype is not None
        with torch.autocast(info.device.type, dtype=amp_dtype or torch.float32, enabled=autocast_on):
            outputs = forward_batch(batch, state.models, cfg, frozen_depth=frozen)
        out = compute_losses(
            batch,
            outputs,
            h_star,
            has,
            lam_cam,
            lam_aux,
            cfg,
            noise,
            road_masking=cfg.road_masked(epoch_index),
        )
        state.optimizer.zero_grad(set_to_none=True)
        state.scaler.scale(out.total).backward()
        state.scaler.step(state.optimizer)
        state.scaler.update()
        if state.pose_candidates is not None and frozen:
            recs = state.pose_candidates.step(
                batch, outputs, cfg, candidate_noise, road_masking=cfg.road_masked(epoch_index)
            )
            if i >= n_steps // 2:  # the second half: past the first steps' transient
                state.pose_candidates.record([out.terms["rec"], *recs])
        if out.samples is not None:
            state.bank.add(frame_rigs, out.samples.scaled_height, out.samples.has_scale)
            counts["frames_with_scale"] += int(out.samples.has_scale.sum())
            counts["inliers"] += int(out.samples.n_inliers.sum())
        if info.device.type == "cuda":
            torch.cuda.synchronize(info.device)
        step_times.append(time.perf_counter() - t0)
        state.step += 1
        for k in sums:
            sums[k] += out.terms[k]
        counts["steps"] += 1
        counts["frames"] += len(frame_rigs)
        counts["cars"] += out.n_cars
        bar.update(1)
        if info.is_main and cfg.log_every and state.step % cfg.log_every == 0:
            log.info("step %d  %s", state.step, "  ".join(f"{k} {v:.4f}" for k, v in out.terms.items()))
    bar.close()
    if counts["steps"] == 0:
        raise RuntimeError("the epoch ran no step: check --batch-size against the training frames")
    means = {k: v / counts["steps"] for k, v in sums.items()}
    return {
        "lam_cam": lam_cam,
        "lam_aux": lam_aux,
        "lr": state.optimizer.param_groups[0]["lr"],
        **means,
        **counts,
        "step_s_mean": float(np.mean(step_times)),
        "step_s_median": float(np.median(step_times)),
    }


def reduce_stats(stats: dict[str, Any], info: DistInfo) -> dict[str, Any]:
    """Average loss terms and sum counts over ranks (identity without DDP)."""
    if info.world_size == 1:
        return stats
    mean_keys = ["loss", "rec", "smooth", "cam", "aux", "step_s_mean", "step_s_median"]
    sum_keys = ["steps", "frames", "frames_with_scale", "cars", "inliers"]
    t = torch.tensor([float(stats[k]) for k in mean_keys + sum_keys], dtype=torch.float64, device=info.device)
    dist.all_reduce(t)
    out = dict(stats)
    for i, k in enumerate(mean_keys):
        out[k] = float(t[i]) / info.world_size
    for i, k in enumerate(sum_keys, start=len(mean_keys)):
        out[k] = int(t[i])
    return out


def calibrate_after_epoch(state: TrainState) -> dict[str, Any] | None:
    """``--scale-calibration inference`` at an epoch's end, once the bank has an ``H*``; None otherwise.

    Sets ``state.inference_log_scale`` (kept from an earlier epoch when this pass finds no frame).
    """
    cfg, heights = state.cfg, state.bank.heights()
    if cfg.scale_calibration != "inference" or state.models.scale is None or not heights:
        return None
    log_scale = float(state.models.scale.log_scale.detach())
    result = calibrate_inference_scale(
        state.models.depth_module, cfg, state.info, heights, log_scale, cfg.calibration_frames
    )
    if result is not None:
        state.inference_log_scale = result["log_scale"]
        log.info(
            "scale calibration: trained s %.4f -> inference s %.4f (median log ratio %+.4f over %d frames)",
            math.exp(log_scale), math.exp(result["log_scale"]), result["median_log_ratio"], result["frames"],
        )  # fmt: skip
    return result


def end_epoch_update(state: TrainState) -> dict[str, Any]:
    """Close the epoch in the bank: gather samples over ranks, eq. 6 update (unless ``H*`` is fixed).

    Returns per rig: this epoch's sample count and median, and ``H*`` after the update.
    """
    epoch_number = state.epoch + 1
    local = state.bank.export_samples()
    gathered = all_gather_samples(local)
    medians = {rig: float(np.median(v)) for rig, v in sorted(gathered.items()) if v}
    discarded = state.epoch < state.cfg.first_update_epoch
    if state.bank_fixed or discarded:
        # The official code's first_update_epoch: samples of the first, near-untrained epochs are
        # dropped; eq. 6 then weighs the epochs that count by their 0-based index.
        state.bank.import_samples({}, replace=True)
        heights = state.bank.heights()
    else:
        heights = state.bank.end_epoch(epoch_number - state.cfg.first_update_epoch, gather=True)
    report = {
        "samples_discarded": bool(discarded and not state.bank_fixed),
        "samples": {rig: len(v) for rig, v in sorted(gathered.items())},
        "epoch_median_m": medians,
        "camera_height_m": heights,
    }
    if state.info.world_size > 1:
        line = {"epoch": epoch_number, "rank": state.info.rank, "local_samples": local, **report}
        with open(Path(state.cfg.out) / f"bank_rank{state.info.rank}.jsonl", "a") as fh:
            fh.write(json.dumps(line) + "\n")
    return report


# --- camera-height estimation pass (offline / fine-tune) ----------------------------------------


@torch.no_grad()
def _eval_mode_samples(
    depth_net: DepthNet,
    cfg: TrainConfig,
    info: DistInfo,
    car_heights: dict[str, np.ndarray] | None,
    depth_scale: float = 1.0,
    max_frames: int | None = None,
    desc: str = "estimating H*",
) -> Iterator[tuple[list[str], FrameSamples]]:
    """``compute_frame_samples`` of ``depth_net`` as inference sees it: eval mode, no augmentation.

    Over the training frames (``max_frames`` of them spread evenly, or all), this rank's share;
    yields each batch's rig ids and samples. ``depth_scale`` multiplies the network's depth.
    """
    dataset = make_dataset(cfg, "train", NO_AUGMENT)
    dataset.set_car_heights(car_heights)
    n = len(dataset)
    picks = range(n) if not max_frames or max_frames >= n else np.linspace(0, n - 1, max_frames).round()
    indices = [int(i) for i in dict.fromkeys(int(i) for i in picks)][info.rank :: info.world_size]
    subset = torch.utils.data.Subset(dataset, indices)
    loader = DataLoader(subset, batch_size=cfg.batch_size, num_workers=cfg.num_workers)
    was_training = depth_net.training
    depth_net.eval()
    try:
        for batch in tqdm(loader, desc=desc, disable=not info.is_main, leave=False):
            batch = to_device(batch, info.device)
            _, depth = disp_to_depth(
                depth_net(batch["image"][:, 0])[("disp", 0)].float(), cfg.min_depth_m, cfg.max_depth_m
            )
            masks = car_tensors(batch["segms"], batch["car_heights_m"])
            samples = compute_frame_samples(
                depth * depth_scale,
                batch["K"],
                batch["inv_K"],
                masks.road,
                masks.cars,
                masks.heights_m,
                car_valid=masks.valid,
                min_road_fraction=cfg.min_road_fraction,
                silhouette=cfg.silhouette,
                min_car_height_px=cfg.min_car_height_px,
                skip_border_cars=cfg.skip_border_cars,
            )
            yield [dataset.rig_ids[r] for r in batch["rig_index"].tolist()], samples
    finally:
        depth_net.train(was_training)


def estimate_camera_heights(
    depth_net: DepthNet, cfg: TrainConfig, info: DistInfo, car_heights: dict[str, np.ndarray] | None
) -> dict[str, float]:
    """Median metric camera height per rig from ``depth_net`` over the training frames (no update).

    Frames are sharded over ranks and the samples all-gathered, so every rank returns the same.
    ``car_heights`` is the per-frame table of the LSP pre-pass.
    """
    samples: dict[str, list[float]] = {}
    for rigs, s in _eval_mode_samples(depth_net, cfg, info, car_heights):
        for rig, h, ok in zip(rigs, s.scaled_height.tolist(), s.has_scale.tolist(), strict=True):
            if ok:
                samples.setdefault(rig, []).append(h)
    gathered = all_gather_samples(samples)
    return {rig: float(np.median(v)) for rig, v in sorted(gathered.items()) if v}


def calibrate_inference_scale(
    depth_net: DepthNet,
    cfg: TrainConfig,
    info: DistInfo,
    camera_heights_m: Mapping[str, float],
    log_scale: float,
    max_frames: int | None = None,
) -> dict[str, Any] | None:
    """``--scale-calibration inference``: the metric scale refitted to the network as inference runs it.

    ``--scale-parameter`` learns ``s`` from L_cam on training batches: BatchNorm on batch statistics,
    flips and colour jitter. Inference runs BatchNorm on its running statistics and unaugmented
    frames, and the same network can give a differently scaled depth there. This refits ``s`` the
    way L_cam's global form would with L_cam alone, on the frames as inference sees them: per
    training frame the road camera height ``h`` of ``s D`` (eval mode, no augmentation) and
    ``r = log(H*_rig / h)``; the new log scale is ``log s + median(r)`` (the L1 optimum). Uses no
    ground truth: only the learnt ``H*`` and the training frames.

    Args:
        camera_heights_m: rig id -> ``H*`` (metres); frames of rigs without one do not count.
        log_scale: the trained ``log s``.
        max_frames: training frames used (spread evenly), None for all.

    Returns:
        ``{"log_scale", "trained_log_scale", "median_log_ratio", "mad_log_ratio", "frames"}``, or
        None when no frame has both road and an ``H*``.
    """
    ratios: dict[str, list[float]] = {}
    for rigs, s in _eval_mode_samples(
        depth_net, cfg, info, None, math.exp(log_scale), max_frames, desc="calibrating scale"
    ):
        for rig, h, ok in zip(rigs, s.unscaled_height.tolist(), s.road_valid.tolist(), strict=True):
            if ok and h > 0 and rig in camera_heights_m:
                ratios.setdefault(rig, []).append(math.log(camera_heights_m[rig] / h))
    values = np.asarray([v for vals in all_gather_samples(ratios).values() for v in vals], np.float64)
    if values.size == 0:
        return None
    median = float(np.median(values))
    return {
        "log_scale": log_scale + median,
        "trained_log_scale": log_scale,
        "median_log_ratio": median,
        "mad_log_ratio": float(np.median(np.abs(values - median))),
        "frames": int(values.size),
    }


def parse_initial_heights(value: str | None, rig_ids: Sequence[str]) -> dict[str, float]:
    """``--initial-camera-height``: one number for every rig, or a file of ``<rig id> <metres>`` lines."""
    if not value:
        return {}
    try:
        height = float(value)
    except ValueError:
        path = Path(value)
        if not path.is_file():
            raise ValueError(
                f"--initial-camera-height must be metres or a mapping file, got {value!r}"
            ) from None
        out = {}
        for line in path.read_text().splitlines():
            line = line.split("#", 1)[0].strip()
            if line:
                rig, h = line.rsplit(maxsplit=1)
                out[rig] = float(h)
        return out
    return {rig: height for rig in rig_ids}


# --- diagnostics and TensorBoard ---------------------------------------------------------------


def diagnostics_dataset(cfg: TrainConfig) -> MonoFrameDataset | None:
    """The val frames for ``epoch_diagnostics`` (frames 0 and +1, true car heights), or None."""
    if cfg.diagnose_frames <= 0 or cfg.dataset != "kitti":
        return None
    try:
        dataset = make_source(
            dataclasses.replace(cfg, frame_offsets=[0, 1], max_frames=None),
            cfg.dataset, Path(cfg.data_path), cfg.split, "val", NO_AUGMENT,
        )  # fmt: skip
    except (FileNotFoundError, ValueError) as exc:
        log.info("no per-epoch diagnostics: %s", exc)
        return None
    if len(dataset) == 0 or not dataset.depth_gt_path(dataset.records[0]).is_file():
        log.info("no per-epoch diagnostics: the val frames have no ground-truth depth")
        return None
    dataset.set_car_heights(official_car_heights(dataset))
    return dataset


def run_tensorboard_writer(cfg: TrainConfig, out: Path) -> Any:
    """A ``SummaryWriter`` on ``<out>/tb`` when asked for and tensorboard is installed, else None."""
    return tensorboard_writer(out / "tb") if cfg.tensorboard else None


def log_epoch_scalars(writer: Any, record: dict[str, Any]) -> None:
    """Loss terms, lambdas, learning rate, every rig's H* and the diagnostics of one epoch."""
    step = int(record["epoch"])
    for key in ("loss", "rec", "smooth", "cam", "aux"):
        writer.add_scalar(f"loss/{key}", record[key], step)
    for key in ("lam_cam", "lam_aux", "lr", "step_s_mean"):
        writer.add_scalar(f"schedule/{key}", record[key], step)
    writer.add_scalar("cars/inliers", record["inliers"], step)
    for rig, h in record["camera_height_m"].items():
        writer.add_scalar(f"camera_height_m/{rig}", h, step)
    for key, value in (record.get("diagnostics") or {}).items():
        if isinstance(value, (int, float)):
            writer.add_scalar(f"diagnostics/{key}", value, step)
    writer.flush()


@torch.no_grad()
def log_sample_depth(
    writer: Any, depth_net: nn.Module, dataset: Any, cfg: TrainConfig, step: int, depth_scale: float = 1.0
) -> None:
    """One fixed frame above its colour-mapped depth (near bright), as a TensorBoard image."""
    from fumet.predict import colour_map

    if len(dataset) == 0:
        return
    image = dataset[0]["image"][:1].to(next(depth_net.parameters()).device)  # (1, 3, H, W), [0, 1]
    was = depth_net.training
    depth_net.eval()
    try:
        disp = depth_net(image)[("disp", 0)].float()
    finally:
        depth_net.train(was)
    depth = depth_scale * disp_to_depth(disp, cfg.min_depth_m, cfg.max_depth_m)[1][0, 0].cpu().numpy()
    frame = (image[0].permute(1, 2, 0).clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)
    panel = np.concatenate([frame, colour_map(depth)], axis=0)
    writer.add_image("depth/sample", panel, step, dataformats="HWC")
    writer.add_scalar("depth/sample_median_m", float(np.median(depth)), step)


# --- checkpoints ------------------------------------------------------------------------------


def save_checkpoint(state: TrainState, path: Path) -> None:
    """Write the checkpoint atomically (temporary file, then rename)."""
    ckpt = {
        "format": "fumet-train/1",
        "config": state.cfg.to_dict(),
        "config_hash": state.cfg.hash(),
        "epoch": state.epoch,
        "step": state.step,
        "depth": state.models.depth_module.state_dict(),
        "pose": state.models.pose_module.state_dict(),
        "metric_log_scale": (
            None if state.models.scale is None else float(state.models.scale.log_scale.detach())
        ),
        "inference_log_scale": state.inference_log_scale,
        "optimizer": state.optimizer.state_dict(),
        "scheduler": state.scheduler.state_dict(),
        "scaler": state.scaler.state_dict(),
        "bank": state.bank.state_dict(),
        "bank_fixed": state.bank_fixed,
        "rig_ids": list(state.dataset.rig_ids),
        "rng": capture_rng(),
        "metrics": state.history,
    }
    atomic_save(ckpt, path)


def check_resumable(saved: dict[str, Any], cfg: TrainConfig) -> None:
    """Raise naming the settings that differ from the checkpoint's (except ``RESUME_MUTABLE``)."""
    now = cfg.to_dict()
    saved = TrainConfig.from_dict(saved).to_dict()  # fields added since get their defaults
    diff = sorted(k for k in now if k not in RESUME_MUTABLE and saved.get(k) != now[k])
    if diff:
        pairs = ", ".join(f"{k}: {saved.get(k)!r} -> {now[k]!r}" for k in diff)
        raise ValueError(f"cannot resume: settings differ from the checkpoint's ({pairs})")


def restore_checkpoint(state: TrainState, path: Path) -> None:
    """Load a ``last.pt`` into ``state`` for an exact resume."""
    ckpt = load_torch_file(path, "--resume checkpoint", state.info.device, keys=("config", "depth", "epoch"))
    check_resumable(ckpt["config"], state.cfg)
    state.models.depth_module.load_state_dict(ckpt["depth"])
    state.models.pose_module.load_state_dict(ckpt["pose"])
    if state.models.scale is not None and ckpt.get("metric_log_scale") is not None:
        with torch.no_grad():
            state.models.scale.log_scale.fill_(float(ckpt["metric_log_scale"]))
    state.inference_log_scale = ckpt.get("inference_log_scale")
    state.optimizer.load_state_dict(ckpt["optimizer"])
    state.scheduler.load_state_dict(ckpt["scheduler"])
    state.scaler.load_state_dict(ckpt["scaler"])
    state.bank.load_state_dict(ckpt["bank"])
    state.bank_fixed = bool(ckpt["bank_fixed"])
    state.epoch = int(ckpt["epoch"])
    state.step = int(ckpt["step"])
    state.history = list(ckpt["metrics"])
    restore_rng(ckpt["rng"])


def load_depth_weights(path: Path) -> dict[str, Tensor]:
    """Depth-network weights from a ``fumet-pretrain`` file or a ``fumet-train`` checkpoint."""
    return load_torch_file(path, "--init-depth", keys=("depth",))["depth"]


def load_depth_model(
    checkpoint: Path, device: str | torch.device = "cpu", metric_scale: str = "inference"
) -> tuple[DepthNet, TrainConfig]:
    """The trained depth network (eval mode) and the run's config from a ``fumet-train`` checkpoint.

    With ``--scale-parameter`` the depth range carries the metric scale: ``metric_scale="inference"``
    takes the ``--scale-calibration`` refit when the checkpoint has one (else the trained scale),
    ``"trained"`` the trained scale.

    Raises ``FileNotFoundError`` or ``ValueError`` with one line naming the file.
    """
    if not Path(checkpoint).is_file():
        raise FileNotFoundError(f"checkpoint {checkpoint}: no such file")
    try:
        ckpt = torch.load(checkpoint, map_location=device, weights_only=False)
    except Exception as e:  # pickle, zip and torch errors alike: the file is not a checkpoint
        raise ValueError(
            f"checkpoint {checkpoint}: not a readable torch file ({type(e).__name__}: {e})"
        ) from None
    if not isinstance(ckpt, dict) or "depth" not in ckpt or "config" not in ckpt:
        keys = sorted(ckpt) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"checkpoint {checkpoint}: not a fumet-train checkpoint (keys: {keys})")
    cfg = TrainConfig.from_dict(ckpt["config"])
    net = create_depth_net(cfg.encoder, scales=tuple(cfg.scales))
    net.load_state_dict(ckpt["depth"])
    # --scale-parameter: s D is the range times s (the --scale-calibration refit when there is one).
    if metric_scale not in ("inference", "trained"):
        raise ValueError(f"metric_scale must be inference or trained, got {metric_scale!r}")
    log_scale = ckpt.get("inference_log_scale") if metric_scale == "inference" else None
    if log_scale is None:
        log_scale = ckpt.get("metric_log_scale")
    if log_scale is not None:
        s = math.exp(float(log_scale))
        cfg = dataclasses.replace(cfg, min_depth_m=cfg.min_depth_m * s, max_depth_m=cfg.max_depth_m * s)
    return net.to(device).eval(), cfg


# --- the run ----------------------------------------------------------------------------------


def setup_logging(out: Path, info: DistInfo) -> None:
    level = logging.INFO if info.is_main else logging.WARNING
    log.setLevel(level)
    log.propagate = False
    for h in list(log.handlers):
        log.removeHandler(h)
    fmt = logging.Formatter("%(asctime)s %(levelname)s %(message)s")
    stream = logging.StreamHandler(sys.stderr)
    stream.setFormatter(fmt)
    log.addHandler(stream)
    if info.is_main:
        fh = logging.FileHandler(out / "train.log")
        fh.setFormatter(fmt)
        log.addHandler(fh)


def train(cfg: TrainConfig, resume: str | bool | None = None, overwrite: bool = False) -> dict[str, Any]:
    """Run (or with ``resume`` continue) a training; returns the per-epoch history and final H*.

    ``resume``: None for a fresh run, ``"auto"`` (or True) for ``<out>/last.pt``, or a checkpoint
    path; a missing checkpoint is an error. A fresh run refuses an ``--out`` that already holds a
    run unless ``overwrite``. Python callers (benchmarks) use this directly; ``main`` parses the CLI.
    """
    cfg.validate()
    resume_path = resolve_resume(resume, cfg.out, CHECKPOINT_NAME)
    info = init_distributed(cfg.device)
    out = Path(cfg.out)
    if info.is_main:
        prepare_run_folder(out, resuming=resume_path is not None, overwrite=overwrite)
    barrier(info)
    setup_logging(out, info)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)
    if info.is_main:
        (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
        log.info("fumet-train on %s (world %d): %s", info.device, info.world_size, json.dumps(cfg.to_dict()))

    dataset, loader, sampler = build_data(cfg, info)
    lsp_stats = load_car_heights(cfg, dataset, info)
    if info.is_main:
        log.info("%d training frames, rigs %s; car heights: %s", len(dataset), dataset.rig_ids, lsp_stats)
    models = build_models(cfg, info)
    optimizer, scheduler = build_optimizer(cfg, models)
    scaler = torch.amp.GradScaler(info.device.type, enabled=use_amp(cfg, info))
    initial = parse_initial_heights(cfg.initial_camera_height, dataset.rig_ids)
    initial_heights = dict(initial)
    state = TrainState(cfg, info, dataset, models, optimizer, scheduler, scaler,
                       CameraHeightBank(initial), bank_fixed=cfg.camera_height_mode == "offline")  # fmt: skip
    ckpt_path = out / CHECKPOINT_NAME
    if resume_path is not None:
        restore_checkpoint(state, resume_path)
        log.info("resumed from %s at epoch %d (step %d)", resume_path, state.epoch, state.step)
        if info.is_main:  # the log holds exactly the checkpoint's epochs (a crash may have cut one)
            (out / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in state.history))
    elif cfg.camera_height_mode in ("offline", "fine-tune") and cfg.init_checkpoint and not initial:
        init_net, _ = load_depth_model(Path(cfg.init_checkpoint), info.device)
        heights = estimate_camera_heights(init_net, cfg, info, dataset.car_heights_table)
        del init_net
        if not heights:
            raise RuntimeError("the initial depth network gave no camera-height sample (no road or no cars)")
        state.bank = CameraHeightBank(heights)
        initial_heights = heights
        log.info("initial H* from %s: %s", cfg.init_checkpoint, heights)

    if state.epoch == 0 and cfg.pose_candidates > 1:  # a resumed run is past the competition
        state.pose_candidates = PoseCandidates.build(cfg, info)
    metrics_path = out / "metrics.jsonl"
    diag_data = diagnostics_dataset(cfg) if info.is_main else None
    writer = run_tensorboard_writer(cfg, out) if info.is_main else None
    while state.epoch < cfg.epochs:
        t0 = time.perf_counter()
        stats = reduce_stats(train_one_epoch(state, loader, sampler), info)
        if state.pose_candidates is not None:
            stats["pose_candidates"] = state.pose_candidates.keep_best(state.models, state.optimizer, info)
            state.pose_candidates = None
            if info.is_main:
                tally = stats["pose_candidates"]
                log.info("pose candidates: photometric loss over the epoch's second half %s; keeping %d "
                         "(the epoch's logged losses are candidate 0's)",
                         [round(r, 5) for r in tally["rec"]], tally["kept"])  # fmt: skip
        bank_report = end_epoch_update(state)
        calibration = calibrate_after_epoch(state)
        state.scheduler.step()
        state.epoch += 1
        record = {"epoch": state.epoch, "step": state.step, **stats, **bank_report,
                  "metric_scale": state.models.depth_scale(), "calibration": calibration,
                  "epoch_s": time.perf_counter() - t0}  # fmt: skip
        if diag_data is not None:
            record["diagnostics"] = epoch_diagnostics(
                state.models.depth_module, state.models.pose_module, diag_data, info.device,
                cfg.min_depth_m, cfg.max_depth_m, cfg.diagnose_frames, state.inference_depth_scale(),
            )  # fmt: skip
        state.history.append(record)
        if info.is_main:
            save_checkpoint(state, ckpt_path)  # first: a crash between the two never duplicates a line
            with open(metrics_path, "a") as fh:
                fh.write(json.dumps(record) + "\n")
            log.info(
                "epoch %d/%d  loss %.4f (rec %.4f sm %.4f cam %.4f aux %.4f)  lam_cam %.3f lam_aux %.3f  "
                "frames with scale %d/%d  inliers %d/%d  step %.2fs  H* %s",
                state.epoch, cfg.epochs, stats["loss"], stats["rec"], stats["smooth"], stats["cam"],
                stats["aux"],
                stats["lam_cam"], stats["lam_aux"], stats["frames_with_scale"], stats["frames"],
                stats["inliers"], stats["cars"], stats["step_s_mean"],
                {k: round(v, 4) for k, v in bank_report["camera_height_m"].items()},
            )  # fmt: skip
            if record.get("diagnostics"):
                diag = json.dumps(record["diagnostics"])
                log.info("epoch %d diagnostics (1.0 is right): %s", state.epoch, diag)
            if writer is not None:
                log_epoch_scalars(writer, record)
                log_sample_depth(
                    writer, state.models.depth_module, diag_data or dataset, cfg, state.epoch,
                    state.inference_depth_scale(),
                )  # fmt: skip
                writer.flush()
        barrier(info)
    if writer is not None:
        writer.close()
    result = {
        "history": state.history,
        "camera_height_m": state.bank.heights(),
        "initial_camera_height_m": initial_heights,
        "checkpoint": str(ckpt_path),
    }
    shutdown(info)
    return result


# --- CLI --------------------------------------------------------------------------------------

HELP = {
    "data_path": "dataset root (KITTI raw / synthetic layout, or preprocessed Cityscapes)",
    "split": "split name: <data-path>/splits/NAME/{train,val,test}_files.txt (or a folder)",
    "out": "run folder: config.json, train.log, metrics.jsonl, last.pt",
    "lsp": "car heights: LSP service URL (http://host:port), an Open Inference Protocol server "
    "(v2+http://host:port/<model>: lsp-serve, Triton, KServe), a local .onnx model, or 'npz' "
    "(official precomputed heights)",
    "dataset": "loader: kitti (also the synthetic sequences) or cityscapes",
    "mix": "more training sources read at the same size (mixed training), e.g. cityscapes:data/cs:cs_train",
    "width": "training width (px, multiple of 32)",
    "height": "training height (px, multiple of 32)",
    "frame_offsets": "temporal offsets of the frames (target first)",
    "mask_size": "W H of the KITTI-layout mask files to read, resized to the training size (default: same)",
    "flip_prob": "probability of a horizontal flip",
    "jitter_prob": "probability of colour jitter",
    "rig_mode": "which frames share a camera height: sequence (<date>/<drive>) or rig (<date>)",
    "rig_map": "file of '<sequence-or-date> <rig id>' lines (overrides --rig-mode)",
    "num_workers": "DataLoader workers",
    "max_frames": "use only the first N training frames (smoke runs)",
    "lsp_token": "bearer token of the LSP service",
    "lsp_batch_size": "crops per LSP request",
    "lsp_concurrency": "LSP requests in flight",
    "lsp_cache": "LSP answer cache folder (default <out>/lsp_cache)",
    "encoder": "depth network: resnet18 | resnet50 (Monodepth2) or a registered name",
    "pose_encoder": "pose network (default: same as --encoder)",
    "pretrained": "local ResNet encoder weights file for the depth and pose encoders (never downloaded)",
    "init_depth": "initial depth-network weights (encoder and decoder): a fumet-pretrain depth.pt or a "
    "fumet-train checkpoint",
    "channels_last": "NHWC memory layout for the networks (faster convolutions on CPU and with AMP)",
    "aux_normalisation": "L_aux normalisation: official (mean over cars / frames holding cars) or cars "
    "(mean over cars)",
    "road_masking": "auto-mask road pixels like any other (off: the official --disable_road_masking)",
    "road_masking_epochs": "auto-mask road pixels in the first N epochs even with --no-road-masking (ours: "
    "a pose warm-up that the official road handling destabilises)",
    "silhouette": "Silhouette Projector: official (max - min(0, min) of heights above the road) or top "
    "(road plane to the top pixel's upper edge; no feedback from cars misplaced against the road)",
    "scale_losses": "form of L_cam and L_aux: per-pixel (official: each road pixel's height, each car "
    "pixel's depth) or global (a frame-wide change of scale; leaves the geometry to L_rec)",
    "min_car_height_px": "cars spanning fewer rows give no scale sample and no L_aux (0: all, official)",
    "scale_parameter": "learn the metric scale as one factor on depth and pose translation, moved by "
    "L_cam and L_aux only (needs --scale-losses global; the photometric loss cannot see it)",
    "scale_lr": "Adam learning rate of --scale-parameter's log scale",
    "scale_calibration": "after each epoch, refit --scale-parameter's scale on training frames as inference "
    "runs the network (eval-mode BatchNorm, no augmentation; ours): none | inference. Checkpoints keep "
    "both; inference uses the refitted one",
    "calibration_frames": "training frames (spread evenly) of --scale-calibration's pass",
    "skip_border_cars": "cars touching the left, right or bottom edge give no scale sample and no L_aux",
    "first_update_epoch": "0-based epoch whose samples first enter H* (official 1: epoch 1's are dropped)",
    "diagnose_frames": "val frames with ground-truth depth used for the per-epoch diagnostics (0: off)",
    "tensorboard": "write TensorBoard events to <out>/tb (when tensorboard is installed)",
    "min_depth_m": "depth range lower bound (m)",
    "max_depth_m": "depth range upper bound (m)",
    "scales": "decoder scales used in the loss",
    "epochs": "epochs to train",
    "batch_size": "frames per batch per rank",
    "lr": "Adam learning rate",
    "lr_step_epochs": "multiply the learning rate by --lr-gamma every N epochs",
    "lr_gamma": "learning-rate decay factor",
    "pose_lr_scale": "pose network learning rate = --lr times this (1 in Monodepth2)",
    "freeze_depth_epochs": "first N epochs train the pose network only (warm-up from a pretrained depth net)",
    "pose_candidates": "K pose networks from different initialisations train side by side in the first "
    "frozen-depth epoch; the lowest photometric loss over its second half is kept (ours; 1: off)",
    "seed": "seed of init, shuffling and augmentation",
    "amp": "mixed precision on CUDA (fp16 autocast, gradient scaler)",
    "cpu_bf16": "bf16 autocast of the forward pass on a CPU with AMX or AVX-512 BF16 (ours; losses and "
    "geometry stay fp32); ignored elsewhere",
    "device": "auto | cpu | cuda | cuda:N",
    "max_steps_per_epoch": "cap on steps per epoch (smoke runs, benchmarks)",
    "ssim_weight": "SSIM weight in the photometric error",
    "smoothness_weight": "edge-aware smoothness weight (divided by 2^scale)",
    "automask": "Monodepth2 identity auto-masking",
    "alpha": "weight of L_cam",
    "beta": "weight of L_aux",
    "tau_mid": "epoch where lambda_cam reaches 1 and lambda_aux drops to eps",
    "aux_eps": "lambda_aux after tau_mid",
    "aux_space": "L_aux in height space (official code) or depth space (paper)",
    "camera_height_mode": "online (estimate each epoch), offline (fixed H* from --init-checkpoint or "
    "--initial-camera-height), fine-tune (start from --init-checkpoint, then online)",
    "initial_camera_height": "H* before the first estimate: metres for every rig, or a '<rig> <m>' file",
    "init_checkpoint": "fumet-train checkpoint of a pre-trained network (offline / fine-tune modes)",
    "min_road_fraction": "a frame counts for metric terms with more than this road fraction",
    "outlier_rel_tol": "outlier filter tolerance |H_approx - H_LSP| / H_LSP",
    "log_every": "log a line every N steps (0: never)",
}


def build_parser() -> argparse.ArgumentParser:
    """``fumet-train`` flags, one per ``TrainConfig`` field, defaults from the dataclass."""
    parser = argparse.ArgumentParser(
        prog="fumet-train",
        description=__doc__.split("\n\n")[0],
        formatter_class=HelpFormatter,
    )
    defaults = TrainConfig()
    for f in fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        value = getattr(defaults, f.name)
        kwargs: dict[str, Any] = {"dest": f.name, "default": value, "help": HELP.get(f.name, f.name)}
        if isinstance(value, bool):
            kwargs["action"] = argparse.BooleanOptionalAction
        elif f.name == "mix":
            kwargs.update(nargs="*", type=str, metavar="KIND:DATA_PATH:SPLIT")
        elif isinstance(value, list):
            kwargs.update(nargs="+", type=int)
        elif f.name in ("max_frames", "max_steps_per_epoch"):
            kwargs["type"] = int
        elif value is None or isinstance(value, str):
            kwargs["type"] = str
        else:
            kwargs["type"] = type(value)
        if f.name == "camera_height_mode":
            kwargs["choices"] = CAMERA_HEIGHT_MODES
        if f.name in ("aux_space",):
            kwargs["choices"] = ("height", "depth")
        if f.name in ("silhouette", "aux_normalisation"):
            kwargs["choices"] = ("official", "top") if f.name == "silhouette" else ("official", "cars")
        if f.name == "scale_losses":
            kwargs["choices"] = ("per-pixel", "global")
        if f.name == "scale_calibration":
            kwargs["choices"] = SCALE_CALIBRATIONS
        if f.name == "rig_mode":
            kwargs["choices"] = ("sequence", "rig")
        if f.name == "dataset":
            kwargs["choices"] = ("kitti", "cityscapes")
        parser.add_argument(flag, **kwargs)
    parser.add_argument(
        "--config", type=Path, default=None, help="replay a saved config.json (flags override)"
    )
    add_run_folder_args(parser)
    return parser


def config_from_args(argv: Sequence[str] | None = None) -> tuple[TrainConfig, str | None, bool]:
    """Parse the CLI: ``--config`` gives the base, flags given explicitly override it."""
    parser = build_parser()
    unset = object()
    namespace = argparse.Namespace(**{f.name: unset for f in fields(TrainConfig)})
    args = parser.parse_args(argv, namespace)
    given = {f.name: getattr(args, f.name) for f in fields(TrainConfig) if getattr(args, f.name) is not unset}
    base = TrainConfig.load(args.config).to_dict() if args.config else TrainConfig().to_dict()
    base.update(given)
    return TrainConfig.from_dict(base), args.resume, bool(args.overwrite)


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``fumet-train``."""
    cfg, resume, overwrite = config_from_args(argv)
    try:
        cfg.validate()
    except ValueError as exc:
        raise SystemExit(f"fumet-train: {exc}") from exc
    try:
        result = train(cfg, resume=resume, overwrite=overwrite)
    except (LSPCacheError, LSPModelChangedError, LSPRequestError, LSPUnavailableError) as exc:
        raise SystemExit(f"fumet-train: {exc}") from exc
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps({"camera_height_m": result["camera_height_m"], "checkpoint": result["checkpoint"]}))


if __name__ == "__main__":
    main()
