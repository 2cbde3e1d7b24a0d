"""``lsp-train``: train the learned size prior on DVM-CAR (one CPU, one GPU, or many through torchrun).

The paper's recipe is the default: AdamW, learning rate 5e-4 decreasing linearly to 4e-4 after 5
warm-up epochs, weight decay 0.05, 15 epochs, batch 32, L1 loss per dimension on standardised targets,
300x300 input, 80/20 split grouped by advert. Each epoch ends with a validation pass (AbsRel and L1
per dimension), a line in ``<out>/metrics.jsonl`` and atomic checkpoints ``<out>/last.pt`` and (when
the validation mean AbsRel improves) ``<out>/best.pt``. ``--resume auto`` (or ``--resume`` alone:
``<out>/last.pt``) or ``--resume PATH`` continues exactly: same batches, same augmentations, same
optimiser and scheduler state, same RNG streams; nothing to resume is an error. A folder that
already holds a run is never overwritten without ``--overwrite``.

    lsp-train --data-root /data/DVM-CAR --out runs/lsp_atto
    torchrun --nproc_per_node 8 -m lsp.train --data-root /data/DVM-CAR --out runs/lsp_tiny \\
        --backbone convnextv2_tiny
    lsp-train --config runs/lsp_atto/config.json --resume auto

``--batch-size`` is the global batch: under DDP each of the N processes takes batch/N samples.
From Python: ``train(TrainConfig(data_root=..., out=...)) -> TrainResult``.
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
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler, Sampler
from tqdm import tqdm

from lsp.augment import AugmentConfig, build_augmentations
from lsp.cli import HelpFormatter, add_run_folder_args, configure_logging, tensorboard_writer
from lsp.data.dvmcar import (
    DIMS,
    DvmCarDataset,
    DvmLoadSummary,
    TrainingView,
    load_dvmcar,
    split_records,
    subset_records,
    target_stats,
)
from lsp.model import ModelConfig, SizePriorNet
from lsp.preprocess import CropSpec
from lsp.utils.config import config_hash
from lsp.utils.distributed import DistInfo, all_reduce_sum, barrier, init_distributed, shutdown
from lsp.utils.state import (
    atomic_save,
    capture_rng,
    load_torch_file,
    prepare_run_folder,
    resolve_resume,
    restore_rng,
)

log = logging.getLogger("lsp.train")

# Fields that do not change what is trained: ignored when comparing a resumed run's config.
RUN_LOCAL_FIELDS: frozenset[str] = frozenset(
    {"out", "resume", "overwrite", "workers", "device", "progress", "data_root", "keep_every", "tensorboard"}
)


@dataclass
class TrainConfig:
    """The resolved configuration of one run (saved as ``<out>/config.json`` and in each checkpoint)."""

    data_root: str = ""
    out: str = "runs/lsp"
    backbone: str = "convnextv2_atto"
    pretrained: str | None = None
    dims: list[str] = field(default_factory=lambda: list(DIMS))
    image_size: int = 300
    hidden_dim: int = 256
    drop_path_rate: float = 0.0
    epochs: int = 15
    # Minutes of training (train + validation passes): the epochs become as many as fit, at most
    # ``epochs``, decided from epoch 1's measured time; the saved config then says ``epochs: N`` and no
    # budget, so a replay trains exactly those N epochs (``budget_epochs``). When later epochs run
    # slower than the first, the run ends sooner (``budget_cut``), recorded in ``budget_cuts``.
    time_budget_min: float | None = None
    # [at_step, planned_epochs, epochs] per cut: from optimiser step at_step on, the lr decays
    # linearly from its value there to lr_end at the end of the new ``epochs`` (``lr_factor_cut``).
    # Written by a time budget that ran short; a replay of the saved config follows the same lr.
    budget_cuts: list[list[int]] = field(default_factory=list)
    batch_size: int = 32
    lr: float = 5e-4
    lr_end: float = 4e-4
    warmup_epochs: float = 5.0
    weight_decay: float = 0.05
    val_fraction: float = 0.2
    workers: int = 4
    seed: int = 0
    max_images: int = 0
    device: str = "auto"
    amp: str = "auto"
    resume: str | None = None
    overwrite: bool = False
    progress: bool = True
    keep_every: int = 0
    validate_at_start: bool = False
    tensorboard: bool = True
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def __post_init__(self) -> None:
        if isinstance(self.augment, dict):
            self.augment = AugmentConfig.from_dict(self.augment)
        self.dims = list(self.dims)
        self.budget_cuts = [[int(v) for v in cut] for cut in self.budget_cuts]
        if any(len(cut) != 3 for cut in self.budget_cuts):
            raise ValueError(
                f"budget_cuts are [at_step, planned_epochs, epochs] triples, got {self.budget_cuts}"
            )
        if self.budget_cuts and self.budget_cuts[-1][2] != self.epochs:
            raise ValueError(
                f"budget_cuts end the run at {self.budget_cuts[-1][2]} epochs but epochs is {self.epochs}: "
                "replay the saved config as it is, or drop its budget_cuts to train another count"
            )
        if self.budget_cuts and self.time_budget_min is not None:
            raise ValueError("budget_cuts replay a budgeted run; give either them or time_budget_min")
        if not self.dims or set(self.dims) - set(DIMS):
            raise ValueError(f"dims must be a non-empty subset of {DIMS}, got {self.dims}")
        if self.amp not in {"auto", "none", "bf16", "fp16"}:
            raise ValueError(f"amp must be auto, none, bf16 or fp16, got {self.amp!r}")
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError("epochs and batch_size must be >= 1")
        if self.time_budget_min is not None:
            if not self.time_budget_min > 0:
                raise ValueError(f"time_budget_min must be > 0 minutes, got {self.time_budget_min}")
            if self.warmup_epochs < 1:
                # The lr decay depends on the epoch count, which the budget fixes after epoch 1: with a
                # warm-up of at least one epoch no step has used the decay yet, so the schedule is
                # exactly that of a run given --epochs N from the start.
                raise ValueError(
                    f"time_budget_min needs warmup_epochs >= 1 (got {self.warmup_epochs}): the budget "
                    "picks the epochs after epoch 1, before the lr decay starts"
                )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["augment"] = self.augment.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


@dataclass
class TrainResult:
    """What ``train`` returns: where the checkpoints are and the per-epoch metrics."""

    out_dir: Path
    last_path: Path
    best_path: Path
    metrics: list[dict[str, Any]]
    best_abs_rel: float
    config_hash: str


def resolve_amp(amp: str, device: torch.device) -> torch.dtype | None:
    """Autocast dtype. CUDA: bf16 where supported, else fp16 (``auto``), or as asked. A CPU: bf16 only
    when asked (``amp='bf16'``): ``auto`` stays fp32 there, since whether bf16 pays depends on the
    backbone and the CPU (``benchmarks.train_speed``: ConvNeXt V2 atto 0.89x fp32 with AMX; ResNet-18
    1.78x with AVX-512 BF16; anything ~0.1x where bf16 is emulated). None: full precision."""
    if amp == "none":
        return None
    if device.type != "cuda":
        return torch.bfloat16 if amp == "bf16" else None
    if amp == "auto":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return {"bf16": torch.bfloat16, "fp16": torch.float16}[amp]


class ShardSampler(Sampler[int]):
    """Rank ``r`` of ``n`` takes indices r, r+n, ...: each sample once over all ranks (no padding)."""

    def __init__(self, length: int, rank: int, world_size: int) -> None:
        self.indices = list(range(rank, length, world_size))

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


@dataclass
class Datasets:
    train: TrainingView
    val: TrainingView
    target_mean: list[float]
    target_std: list[float]
    summary: DvmLoadSummary


def build_datasets(
    config: TrainConfig, crop_spec_mean_std: tuple[Sequence[float], Sequence[float]]
) -> Datasets:
    """Load DVM-CAR, subset (``max_images``), split by advert, and wrap train (augmented) and val views.

    ``crop_spec_mean_std`` is the backbone's input normalisation (mean, std); the crop size is
    ``config.image_size``. Target statistics (metres) come from the training split only.
    """
    loaded = load_dvmcar(config.data_root)
    records = subset_records(loaded.records, config.max_images, seed=config.seed)
    train_recs, val_recs = split_records(records, config.val_fraction, seed=config.seed)
    if not train_recs or not val_recs:
        raise ValueError(
            f"the split left {len(train_recs)} train / {len(val_recs)} val images; need at least two adverts"
        )
    mean, std = target_stats(train_recs, config.dims)
    spec = CropSpec(config.image_size, tuple(crop_spec_mean_std[0]), tuple(crop_spec_mean_std[1]))
    train = TrainingView(
        DvmCarDataset(train_recs, config.dims), spec, build_augmentations(config.augment), seed=config.seed
    )
    val = TrainingView(DvmCarDataset(val_recs, config.dims), spec, None, seed=config.seed)
    return Datasets(train, val, mean, std, loaded.summary)


def build_loaders(
    data: Datasets, config: TrainConfig, info: DistInfo, device: torch.device
) -> tuple[DataLoader, DataLoader, DistributedSampler]:
    """Train loader (seeded shuffling by epoch via ``DistributedSampler``, also with one process) and
    val loader (each sample once over all ranks)."""
    if config.batch_size % info.world_size:
        raise ValueError(f"batch size {config.batch_size} is not divisible by world size {info.world_size}")
    per_rank = config.batch_size // info.world_size
    sampler = DistributedSampler(
        data.train,
        num_replicas=info.world_size,
        rank=info.rank,
        shuffle=True,
        seed=config.seed,
        drop_last=False,
    )
    common = {"num_workers": config.workers, "pin_memory": device.type == "cuda"}
    train_loader = DataLoader(data.train, batch_size=per_rank, sampler=sampler, **common)
    val_loader = DataLoader(
        data.val,
        batch_size=per_rank,
        sampler=ShardSampler(len(data.val), info.rank, info.world_size),
        **common,
    )
    return train_loader, val_loader, sampler


# ---------------------------------------------------------------------------------------------- optimisation


def lr_factor(step: int, warmup_steps: int, total_steps: int, end_ratio: float) -> float:
    """Factor of the base lr at optimiser step ``step``: linear warm-up to 1, then linear to ``end_ratio``."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    frac = (step - warmup_steps) / max(1, total_steps - warmup_steps)
    return 1.0 + (end_ratio - 1.0) * min(1.0, frac)


def build_optimizer_and_scheduler(
    model: nn.Module, config: TrainConfig, steps_per_epoch: int
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    """AdamW (no weight decay on biases and norm parameters, as in timm) and a per-step LambdaLR."""
    decay, no_decay = [], []
    for _, p in model.named_parameters():
        if p.requires_grad:
            (no_decay if p.ndim <= 1 else decay).append(p)
    optimizer = torch.optim.AdamW(
        [{"params": decay, "weight_decay": config.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=config.lr,
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(config, steps_per_epoch))
    return optimizer, scheduler


def lr_factor_cut(
    step: int, warmup_steps: int, total_steps: int, end_ratio: float, cuts: tuple[tuple[int, int], ...]
) -> float:
    """``lr_factor`` of a run shortened at each of ``cuts`` = ((at_step, new_total_steps), ...), in step
    order: from ``at_step`` on, linear from the factor there to ``end_ratio`` at ``new_total_steps``."""
    applied = tuple(c for c in cuts if c[0] <= step)
    if not applied:
        return lr_factor(step, warmup_steps, total_steps, end_ratio)
    at_step, new_total = applied[-1]
    at = lr_factor_cut(at_step, warmup_steps, total_steps, end_ratio, applied[:-1])
    return at + (end_ratio - at) * min(1.0, (step - at_step) / max(1, new_total - at_step))


def lr_lambda(config: TrainConfig, steps_per_epoch: int) -> Callable[[int], float]:
    """``lr_factor`` for ``config.epochs`` epochs of ``steps_per_epoch`` steps (LambdaLR's lambda), or
    ``lr_factor_cut`` when a time budget shortened the run (``config.budget_cuts``)."""
    warmup_steps = round(config.warmup_epochs * steps_per_epoch)
    end_ratio = config.lr_end / config.lr
    if not config.budget_cuts:
        return functools.partial(
            lr_factor,
            warmup_steps=warmup_steps,
            total_steps=config.epochs * steps_per_epoch,
            end_ratio=end_ratio,
        )
    return functools.partial(
        lr_factor_cut,
        warmup_steps=warmup_steps,
        total_steps=config.budget_cuts[0][1] * steps_per_epoch,
        end_ratio=end_ratio,
        cuts=tuple((at, epochs * steps_per_epoch) for at, _, epochs in config.budget_cuts),
    )


def set_lr_schedule(
    scheduler: torch.optim.lr_scheduler.LambdaLR, config: TrainConfig, steps_per_epoch: int
) -> None:
    """Give every param group of ``scheduler`` the lr schedule of ``config`` (once a time budget has
    chosen or cut the epochs). LambdaLR keeps one lambda per group: the weights' and the no-decay
    biases' and norms' must change together."""
    scheduler.lr_lambdas = [lr_lambda(config, steps_per_epoch) for _ in scheduler.optimizer.param_groups]


def budget_epochs(time_budget_min: float, first_epoch_s: float, max_epochs: int) -> int:
    """Epochs that fit in ``time_budget_min`` minutes when each takes ``first_epoch_s`` seconds
    (epoch 1's train + validation time), between 1 and ``max_epochs``."""
    fit = math.floor(time_budget_min * 60.0 / max(first_epoch_s, 1e-9))
    return max(1, min(max_epochs, fit))


def budget_cut(time_budget_min: float, spent_s: float, last_epoch_s: float, epoch: int, epochs: int) -> int:
    """The epochs a budgeted run should end at after epoch ``epoch`` of ``epochs``: ``epochs`` while the
    rest fits in what is left of the budget at the last epoch's pace, else ``epoch`` plus as many more
    as still fit (possibly none). ``spent_s``: seconds of every epoch so far, this one included."""
    left_s = time_budget_min * 60.0 - spent_s
    if (epochs - epoch) * last_epoch_s <= left_s:
        return epochs
    return epoch + max(0, math.floor(left_s / max(last_epoch_s, 1e-9)))


class _Standardised(nn.Module):
    """Wraps the net so that ``forward(x, standardised=True)`` gives standardised outputs (DDP-safe)."""

    def __init__(self, net: SizePriorNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor, standardised: bool = True) -> torch.Tensor:
        return self.net.forward_standardised(x) if standardised else self.net(x)

    @property
    def config(self) -> ModelConfig:
        return self.net.config

    def standardise(self, metres: torch.Tensor) -> torch.Tensor:
        return self.net.standardise(metres)

    def to_metres(self, z: torch.Tensor) -> torch.Tensor:
        return self.net.to_metres(z)


def l1_per_dim(pred_z: torch.Tensor, target_z: torch.Tensor) -> torch.Tensor:
    """Mean absolute error per dimension of standardised targets: (N, D), (N, D) -> (D,)."""
    return (pred_z.float() - target_z.float()).abs().mean(0)


def _unwrap(model: nn.Module) -> _Standardised:
    """The ``_Standardised`` wrapper inside a possible DDP wrapper."""
    return model.module if isinstance(model, DistributedDataParallel) else model  # type: ignore[return-value]


def train_one_epoch(
    model: nn.Module,
    loader: DataLoader,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    scaler: torch.amp.GradScaler,
    device: torch.device,
    amp_dtype: torch.dtype | None,
    info: DistInfo,
    epoch: int,
    progress: bool = True,
) -> dict[str, float]:
    """One pass over the training loader; returns train loss, per-dim L1 (standardised), img/s, steps."""
    model.train()
    net = _unwrap(model)
    dims = net.config.dims
    sums = torch.zeros(len(dims) + 1, dtype=torch.float64)  # per-dim L1 sums, sample count
    t0 = time.perf_counter()
    steps = 0
    bar = tqdm(
        loader,
        desc=f"epoch {epoch} train",
        unit="batch",
        disable=not (progress and info.is_main),
        leave=False,
    )
    for x, y in bar:
        x, y = x.to(device, non_blocking=True), y.to(device, non_blocking=True)
        with torch.autocast(device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None):
            pred_z = model(x)
        per_dim = l1_per_dim(pred_z, net.standardise(y))
        loss = per_dim.mean()
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
        scheduler.step()
        steps += 1
        n = x.shape[0]
        sums[:-1] += per_dim.detach().double().cpu() * n
        sums[-1] += n
        bar.set_postfix(loss=f"{loss.item():.4f}", lr=f"{scheduler.get_last_lr()[0]:.2e}")
    elapsed = time.perf_counter() - t0
    sums = all_reduce_sum(sums, info)
    count = max(1.0, float(sums[-1]))
    out = {f"train_l1_{d}": float(sums[i] / count) for i, d in enumerate(dims)}
    out["train_loss"] = float(sums[:-1].sum() / count / len(dims))
    out["train_img_per_s"] = float(sums[-1]) / max(elapsed, 1e-9)
    out["train_time_s"] = elapsed
    out["steps"] = steps
    return out


@torch.no_grad()
def evaluate(
    model: nn.Module,
    loader: DataLoader,
    device: torch.device,
    amp_dtype: torch.dtype | None,
    info: DistInfo,
    progress: bool = False,
) -> dict[str, float]:
    """Validation: L1 on standardised targets, AbsRel and MAE (metres) per dimension, over all ranks.

    ``val_abs_rel_mean`` (mean over dims of mean |pred - gt| / gt) selects the best checkpoint.
    """
    model.eval()
    net = _unwrap(model)
    dims = net.config.dims
    d = len(dims)
    sums = torch.zeros(3 * d + 1, dtype=torch.float64)  # l1_z, abs_rel, mae_m per dim; count
    for x, y in tqdm(
        loader, desc="validate", unit="batch", disable=not (progress and info.is_main), leave=False
    ):
        x, y = x.to(device, non_blocking=True), y.to(device, non_blocking=True)
        with torch.autocast(device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None):
            pred_z = model(x)
        pred_z = pred_z.float()
        pred_m = net.to_metres(pred_z)
        err = (pred_m - y).abs()
        sums[:d] += (pred_z - net.standardise(y)).abs().sum(0).double().cpu()
        sums[d : 2 * d] += (err / y).sum(0).double().cpu()
        sums[2 * d : 3 * d] += err.sum(0).double().cpu()
        sums[-1] += x.shape[0]
    sums = all_reduce_sum(sums, info)
    n = max(1.0, float(sums[-1]))
    out: dict[str, float] = {}
    for i, name in enumerate(dims):
        out[f"val_l1_{name}"] = float(sums[i] / n)
        out[f"val_abs_rel_{name}"] = float(sums[d + i] / n)
        out[f"val_mae_m_{name}"] = float(sums[2 * d + i] / n)
    out["val_l1"] = float(sums[:d].sum() / n / d)
    out["val_abs_rel_mean"] = float(sums[d : 2 * d].sum() / n / d)
    out["val_images"] = int(sums[-1])
    return out


# ---------------------------------------------------------------------------------------------- checkpoints


def load_for_resume(path: str | Path) -> dict[str, Any]:
    """Read a ``last.pt``/``best.pt`` for resumption, checking it has the training state."""
    ckpt = load_torch_file(path, "--resume checkpoint")
    missing = [
        k
        for k in ("model_config", "model", "optimizer", "scheduler", "scaler", "rng", "epoch")
        if k not in ckpt
    ]
    if missing:
        raise ValueError(f"{path} cannot be resumed: missing {missing}")
    return ckpt


def _gather_rng(info: DistInfo) -> list[dict[str, Any]]:
    state = capture_rng()
    if not info.enabled:
        return [state]
    states: list[Any] = [None] * info.world_size
    dist.all_gather_object(states, state)
    return states


def _max_over_ranks(value: float, info: DistInfo, device: torch.device) -> float:
    """The largest ``value`` over the processes (every rank then makes the same budget decision)."""
    if not info.enabled:
        return value
    t = torch.tensor([value], dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return float(t.item())


def _write_metrics(path: Path, metrics: Sequence[dict[str, Any]]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(m, sort_keys=True) + "\n" for m in metrics))
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------- train


def _check_resume_config(saved: dict[str, Any], current: dict[str, Any]) -> None:
    diff = sorted(
        k for k in set(saved) | set(current) if k not in RUN_LOCAL_FIELDS and saved.get(k) != current.get(k)
    )
    if diff:
        log.warning(
            "resuming with a config that differs from the checkpoint's in %s: it will not replay exactly",
            diff,
        )


def train(config: TrainConfig) -> TrainResult:
    """Run (or resume) one training; returns checkpoint paths and the per-epoch metrics (rank 0's view)."""
    info = init_distributed(config.device)
    try:
        return _train(config, info)
    finally:
        shutdown(info)


def _train(config: TrainConfig, info: DistInfo) -> TrainResult:
    device = info.device
    amp_dtype = resolve_amp(config.amp, device)
    out = Path(config.out)
    resume_path = resolve_resume(config.resume, out)
    if info.is_main:
        prepare_run_folder(out, resuming=resume_path is not None, overwrite=config.overwrite)
    cfg_dict = config.to_dict()
    chash = config_hash(cfg_dict)

    random.seed(config.seed)
    np.random.seed(config.seed)
    torch.manual_seed(config.seed)

    # The net comes first: its backbone fixes the input normalisation of the datasets; the target
    # statistics (placeholders until then) are set from the training split right after.
    model_cfg = ModelConfig(
        backbone=config.backbone,
        dims=tuple(config.dims),
        hidden_dim=config.hidden_dim,
        input_size=config.image_size,
        drop_path_rate=config.drop_path_rate,
    )
    net = SizePriorNet(model_cfg, pretrained=config.pretrained)
    spec = net.crop_spec
    data = build_datasets(config, (spec.mean, spec.std))
    model_cfg.target_mean, model_cfg.target_std = data.target_mean, data.target_std
    net.target_mean.copy_(torch.tensor(data.target_mean))
    net.target_std.copy_(torch.tensor(data.target_std))
    net.to(device)

    train_loader, val_loader, sampler = build_loaders(data, config, info, device)
    optimizer, scheduler = build_optimizer_and_scheduler(net, config, len(train_loader))
    scaler = torch.amp.GradScaler(device.type, enabled=amp_dtype == torch.float16)

    metrics: list[dict[str, Any]] = []
    start_epoch, step, best = 1, 0, math.inf
    if resume_path is not None:
        ckpt = load_for_resume(resume_path)
        if config.time_budget_min is not None:
            # The budget was spent on the decision after epoch 1 (every checkpoint comes after it):
            # the resumed run trains the epochs the checkpoint's config says.
            saved_epochs = int(ckpt.get("config", {}).get("epochs", config.epochs))
            if ckpt.get("budget") is None:
                log.warning(
                    "%s holds no time-budget decision; resuming to its config's %d epochs",
                    resume_path,
                    saved_epochs,
                )
            saved_cuts = ckpt.get("config", {}).get("budget_cuts", [])
            config = dataclasses.replace(
                config, epochs=saved_epochs, time_budget_min=None, budget_cuts=saved_cuts
            )
            cfg_dict, chash = config.to_dict(), config_hash(config.to_dict())
            set_lr_schedule(scheduler, config, len(train_loader))
        _check_resume_config(ckpt.get("config", {}), cfg_dict)
        net.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        scaler.load_state_dict(ckpt["scaler"])
        rng = ckpt["rng"]
        if len(rng) != info.world_size:
            log.warning(
                "checkpoint has RNG states of %d processes, this run has %d", len(rng), info.world_size
            )
        restore_rng(rng[info.rank] if info.rank < len(rng) else rng[0])
        start_epoch, step, best = int(ckpt["epoch"]) + 1, int(ckpt["step"]), float(ckpt["best"])
        metrics = list(ckpt.get("metrics", []))
        log.info("resumed from %s at epoch %d (step %d)", resume_path, start_epoch, step)

    model: nn.Module = _Standardised(net)
    if info.enabled:
        # ConvNeXt's depthwise (C, 1, 7, 7) kernels get grads with equivalent but different strides.
        warnings.filterwarnings("ignore", message="Grad strides do not match bucket view strides")
        model = DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None, gradient_as_bucket_view=True
        )

    if info.is_main:
        (out / "config.json").write_text(json.dumps(cfg_dict, indent=2, sort_keys=True) + "\n")
        _write_metrics(out / "metrics.jsonl", metrics)
        log.info(
            "train %d / val %d images, %d steps/epoch, device %s, amp %s, world %d, config %s",
            len(data.train),
            len(data.val),
            len(train_loader),
            device,
            amp_dtype,
            info.world_size,
            chash,
        )

    if config.validate_at_start and not metrics:
        va0 = evaluate(model, val_loader, device, amp_dtype, info, config.progress)
        metrics.append({"epoch": 0, "step": 0, **va0})
        if info.is_main:
            log.info("before training: val L1 %.4f  AbsRel mean %.4f", va0["val_l1"], va0["val_abs_rel_mean"])

    writer = tensorboard_writer(out / "tb") if info.is_main and config.tensorboard else None
    if writer is not None and resume_path is None:
        for row in metrics:  # a fresh run's epoch 0 (a resumed run's rows are in its earlier events)
            _log_row(writer, row)
    last_path, best_path = out / "last.pt", out / "best.pt"
    budget: dict[str, Any] | None = ckpt.get("budget") if resume_path is not None else None
    epoch = start_epoch
    while epoch <= config.epochs:
        t_epoch = time.perf_counter()
        sampler.set_epoch(epoch)
        data.train.set_epoch(epoch)
        tr = train_one_epoch(
            model, train_loader, optimizer, scheduler, scaler, device, amp_dtype, info, epoch, config.progress
        )
        step += tr.pop("steps")
        va = evaluate(model, val_loader, device, amp_dtype, info, config.progress)
        row = {"epoch": epoch, "step": step, "lr": scheduler.get_last_lr()[0], **tr, **va}
        epoch_s = _max_over_ranks(time.perf_counter() - t_epoch, info, device)
        if config.time_budget_min is not None:  # epoch 1 of a budgeted run: how many epochs fit
            chosen = budget_epochs(config.time_budget_min, epoch_s, config.epochs)
            budget = {
                "time_budget_min": config.time_budget_min,
                "first_epoch_s": round(epoch_s, 3),
                "max_epochs": config.epochs,
                "epochs": chosen,
                "spent_s": round(epoch_s, 3),
            }
            row["budget"] = budget
            config = dataclasses.replace(config, epochs=chosen, time_budget_min=None)
            cfg_dict, chash = config.to_dict(), config_hash(config.to_dict())
            set_lr_schedule(scheduler, config, len(train_loader))
            if info.is_main:
                (out / "config.json").write_text(json.dumps(cfg_dict, indent=2, sort_keys=True) + "\n")
                log.info(
                    "time budget %.1f min: epoch 1 took %.1f s, so %d epoch(s) (at most %d); config.json "
                    "now says epochs %d",
                    budget["time_budget_min"], epoch_s, chosen, budget["max_epochs"], chosen,
                )  # fmt: skip
        elif budget is not None:  # a later epoch of a budgeted run: does the rest still fit?
            budget = {**budget, "spent_s": round(budget.get("spent_s", 0.0) + epoch_s, 3)}
            ends = budget_cut(budget["time_budget_min"], budget["spent_s"], epoch_s, epoch, config.epochs)
            if ends < config.epochs:
                cuts = [*config.budget_cuts, [step, config.epochs, ends]]
                row["budget_cut"] = {"at_step": step, "epoch_s": round(epoch_s, 3), "epochs": ends}
                log.warning(
                    "time budget %.1f min: epoch %d took %.1f s (epoch 1: %.1f s), %.1f min spent; the run "
                    "now ends after epoch %d instead of %d, its lr decaying to lr_end by then",
                    budget["time_budget_min"], epoch, epoch_s, budget["first_epoch_s"],
                    budget["spent_s"] / 60, ends, config.epochs,
                )  # fmt: skip
                config = dataclasses.replace(config, epochs=ends, budget_cuts=cuts)
                cfg_dict, chash = config.to_dict(), config_hash(config.to_dict())
                set_lr_schedule(scheduler, config, len(train_loader))
                if info.is_main:
                    (out / "config.json").write_text(json.dumps(cfg_dict, indent=2, sort_keys=True) + "\n")
        metrics.append(row)
        improved = va["val_abs_rel_mean"] < best
        best = min(best, va["val_abs_rel_mean"])
        rng_states = _gather_rng(info)
        if info.is_main:
            ckpt = {
                "model_config": net.config.to_dict(),
                "model": net.state_dict(),
                "config": cfg_dict,
                "config_hash": chash,
                "epoch": epoch,
                "step": step,
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "scaler": scaler.state_dict(),
                "rng": rng_states,
                "metrics": metrics,
                "best": best,
                "budget": budget,
            }
            atomic_save(ckpt, last_path)
            if improved:
                atomic_save(ckpt, best_path)
            if config.keep_every > 0 and epoch % config.keep_every == 0:
                atomic_save(ckpt, out / f"epoch_{epoch:03d}.pt")
            _write_metrics(out / "metrics.jsonl", metrics)
            if writer is not None:
                _log_row(writer, row)
            log.info(
                "epoch %d/%d  train loss %.4f (%.1f img/s)  val L1 %.4f  AbsRel %s%s",
                epoch,
                config.epochs,
                tr["train_loss"],
                tr["train_img_per_s"],
                va["val_l1"],
                " ".join(f"{d}={va[f'val_abs_rel_{d}']:.4f}" for d in config.dims),
                "  (best)" if improved else "",
            )
        barrier(info)
        epoch += 1
    if writer is not None:
        writer.close()
    return TrainResult(out, last_path, best_path, metrics, best, chash)


def _log_row(writer: Any, row: dict[str, Any]) -> None:
    """One metrics row as scalars: ``train/train_loss``, ``val/val_abs_rel_height``, ``lr/lr``, ..."""
    for key, value in row.items():
        if key not in ("epoch", "step") and isinstance(value, int | float) and math.isfinite(value):
            writer.add_scalar(f"{key.split('_')[0]}/{key}", value, int(row["epoch"]))
    writer.flush()


# ---------------------------------------------------------------------------------------------- CLI

_AUG_SWITCHES = ("color", "blur", "beam", "instance", "truncation")


def build_parser(defaults: TrainConfig | None = None) -> argparse.ArgumentParser:
    """The ``lsp-train`` parser; ``defaults`` (e.g. from ``--config``) replace the built-in defaults."""
    d = defaults or TrainConfig()
    p = argparse.ArgumentParser(
        prog="lsp-train",
        description="Train the learned size prior (ConvNeXt V2 -> height/width/length in metres) on DVM-CAR.",
        formatter_class=HelpFormatter,
    )
    p.add_argument(
        "--config", type=Path, default=None, help="a saved config.json to replay (flags override it)"
    )
    p.add_argument("--data-root", default=d.data_root or None, required=not d.data_root, help="DVM-CAR root")
    p.add_argument(
        "--out", default=d.out, help="run directory (config.json, metrics.jsonl, last.pt, best.pt)"
    )
    p.add_argument("--backbone", default=d.backbone, help="timm model name (the paper's: convnextv2_*)")
    p.add_argument(
        "--pretrained", default=d.pretrained, help="local backbone weights file (never downloaded)"
    )
    p.add_argument("--dims", default=",".join(d.dims), help="comma-separated subset of height,width,length")
    p.add_argument("--image-size", type=int, default=d.image_size, help="network input side, px")
    p.add_argument("--hidden-dim", type=int, default=d.hidden_dim, help="width of the head's hidden layer")
    p.add_argument("--drop-path-rate", type=float, default=d.drop_path_rate, help="stochastic depth rate")
    p.add_argument(
        "--epochs", type=int, default=d.epochs, help="training epochs (with --time-budget-min: at most)"
    )
    p.add_argument(
        "--time-budget-min",
        type=float,
        default=d.time_budget_min,
        help="train as many epochs as fit in this many minutes (train + validation), at most --epochs, "
        "decided from epoch 1's time (needs --warmup-epochs >= 1); config.json then records the "
        "epochs chosen. When later epochs run slower the run ends sooner, its lr decayed to --lr-end "
        "by then (config.json's budget_cuts replay it)",
    )
    p.add_argument(
        "--batch-size", type=int, default=d.batch_size, help="global batch size (split over processes)"
    )
    p.add_argument("--lr", type=float, default=d.lr, help="peak learning rate (after warm-up)")
    p.add_argument(
        "--lr-end", type=float, default=d.lr_end, help="learning rate at the last step (linear decay)"
    )
    p.add_argument(
        "--warmup-epochs", type=float, default=d.warmup_epochs, help="linear warm-up length, epochs"
    )
    p.add_argument("--weight-decay", type=float, default=d.weight_decay, help="AdamW weight decay")
    p.add_argument(
        "--val-fraction", type=float, default=d.val_fraction, help="adverts held out for validation"
    )
    p.add_argument("--workers", type=int, default=d.workers, help="DataLoader worker processes per rank")
    p.add_argument(
        "--seed", type=int, default=d.seed, help="seed of init, split, shuffling and augmentations"
    )
    p.add_argument("--max-images", type=int, default=d.max_images, help="use a subset of N images (0 = all)")
    p.add_argument("--device", default=d.device, help="auto, cpu, cuda")
    p.add_argument(
        "--amp",
        default=d.amp,
        choices=["auto", "none", "bf16", "fp16"],
        help="autocast: auto = bf16 (fp16 where bf16 is missing) on CUDA, fp32 on a CPU; bf16 is honoured "
        "on a CPU too (with AMX or AVX-512 BF16: ResNet-18 1.8x fp32, ConvNeXt V2 atto 0.9x; "
        "python -m benchmarks.train_speed measures yours)",
    )
    add_run_folder_args(p)
    p.add_argument(
        "--keep-every",
        type=int,
        default=d.keep_every,
        help="also keep <out>/epoch_NNN.pt every N epochs (0 = never)",
    )
    p.add_argument(
        "--validate-at-start",
        action=argparse.BooleanOptionalAction,
        default=d.validate_at_start,
        help="also validate the untrained model (an epoch-0 row in metrics.jsonl)",
    )
    p.add_argument(
        "--no-progress", dest="progress", action="store_false", default=d.progress, help="no tqdm bars"
    )
    p.add_argument(
        "--tensorboard",
        action=argparse.BooleanOptionalAction,
        default=d.tensorboard,
        help="write TensorBoard events to <out>/tb (losses, val AbsRel per dim, learning rate)",
    )
    p.add_argument(
        "--lowres",
        action=argparse.BooleanOptionalAction,
        default=d.augment.lowres,
        help="augment with down- then up-sampling to 0.1-0.4 of the photo's size (ours; "
        "FUMET's cars are small crops)",
    )
    for flag, name, what in (
        ("--truncation-area", "truncation_area", "that truncation pushes out of the frame"),
        ("--occlusion-area", "occlusion_area", "that instance occlusion covers"),
    ):
        p.add_argument(
            flag,
            dest=name,
            nargs=2,
            type=float,
            metavar=("LOW", "HIGH"),
            default=list(getattr(d.augment, name)),
            help=f"range of the share of the car's visible area {what} (default: %(default)s, up to "
            "KITTI's Hard; 0.1 0.9 also teaches the cars beyond it)",
        )
    for name in _AUG_SWITCHES:
        p.add_argument(
            f"--no-{name}",
            dest=name,
            action="store_false",
            default=getattr(d.augment, name),
            help=f"disable the {name} augmentation (default: enabled = %(default)s)",
        )
    return p


#: Augmentation settings with a flag of their own (beside the ``--no-<name>`` switches).
_AUG_SETTINGS = ("lowres", "truncation_area", "occlusion_area")


def parse_config(argv: list[str] | None = None) -> TrainConfig:
    """CLI -> TrainConfig: defaults, then ``--config`` file values, then explicit flags."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config", type=Path, default=None)
    known, _ = pre.parse_known_args(argv)
    base = None
    if known.config is not None:
        if not known.config.is_file():
            raise SystemExit(f"--config file not found: {known.config}")
        base = TrainConfig.from_dict(json.loads(known.config.read_text()))
    args = build_parser(base).parse_args(argv)
    try:
        aug = AugmentConfig.from_dict(
            {
                **(base.augment.to_dict() if base else {}),
                **{k: getattr(args, k) for k in (*_AUG_SWITCHES, *_AUG_SETTINGS)},
            }
        )
    except ValueError as e:
        raise SystemExit(f"lsp-train: {e}") from None
    return TrainConfig(
        data_root=str(args.data_root),
        out=str(args.out),
        backbone=args.backbone,
        pretrained=args.pretrained,
        dims=[s.strip() for s in args.dims.split(",") if s.strip()],
        image_size=args.image_size,
        hidden_dim=args.hidden_dim,
        drop_path_rate=args.drop_path_rate,
        epochs=args.epochs,
        time_budget_min=args.time_budget_min,
        batch_size=args.batch_size,
        lr=args.lr,
        lr_end=args.lr_end,
        warmup_epochs=args.warmup_epochs,
        weight_decay=args.weight_decay,
        val_fraction=args.val_fraction,
        workers=args.workers,
        seed=args.seed,
        max_images=args.max_images,
        device=args.device,
        amp=args.amp,
        resume=args.resume,
        overwrite=args.overwrite,
        progress=args.progress,
        keep_every=args.keep_every,
        validate_at_start=args.validate_at_start,
        tensorboard=args.tensorboard,
        augment=aug,
        budget_cuts=base.budget_cuts if base is not None else [],
    )


def main(argv: list[str] | None = None) -> None:
    rank = int(os.environ.get("RANK", "0"))
    configure_logging(logging.INFO if rank == 0 else logging.WARNING, prefix=f"[rank {rank}] ")
    result = train(parse_config(argv))
    if rank == 0:
        last = result.metrics[-1] if result.metrics else {}
        log.info(
            "done: best val AbsRel %.4f, last epoch %s; checkpoints %s, %s",
            result.best_abs_rel,
            last.get("epoch"),
            result.last_path,
            result.best_path,
        )


if __name__ == "__main__":
    main()
