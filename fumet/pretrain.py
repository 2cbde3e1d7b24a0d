"""``fumet-pretrain``: scale-free supervised pretraining of a depth network on a synthetic world.

The stand-in for the paper's ImageNet weights on a machine that cannot download them: a depth
network (encoder and decoder) learns the *shape* of street scenes from a separate synthetic world
with exact depth, through a loss that cannot see metric scale, so no metric unit reaches the
network that FUMET later trains.

Loss per image and decoder scale (each upsampled to the input size), with ``d = log D_pred - log
D_gt`` over pixels with ground truth in (0, 80] m:

    L = sqrt(var(d) + 1e-8) + anchor * mean(log D_pred)^2

``sqrt(var(d))`` is Eigen et al.'s scale-invariant log error with lambda = 1: it is unchanged
when the prediction is multiplied by any constant, so the metric scale of the ground truth never
enters. The small ``anchor`` term pins the geometric-mean predicted depth to 1 (unit-free), which
keeps the output scale in the sigmoid's working range instead of drifting.

Every frame of the world's split (train, val and test parts) is used. Outputs in ``--out``:
``depth.pt`` (``{"depth": state_dict, "encoder": name, ...}``; pass it to
``fumet-train --init-depth``), ``encoder.pth`` (a timm ResNet state dict; pass it to
``fumet-train --pretrained`` to start the depth *and* pose encoders from it), ``last.pt`` (model,
optimiser and RNG, for ``--resume``), ``metrics.jsonl`` and ``config.json``.

Example::

    fumet-synth --out data/pretrain_world --sequences 4 --frames 200 --width 320 --height 96 --seed 1000
    fumet-pretrain --data-path data/pretrain_world --split synth --out runs/pretrain --steps 1500
    fumet-train ... --init-depth runs/pretrain/depth.pt --pretrained runs/pretrain/encoder.pth
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import timm
import torch
import torch.nn.functional as F
from torch import Tensor
from tqdm.auto import tqdm

from fumet.data import NO_AUGMENT, KittiRawDataset, resolve_split_dir
from fumet.networks import create_depth_net, disp_to_depth
from lsp.cli import HelpFormatter, configure_logging
from lsp.utils.state import atomic_save, capture_rng, load_torch_file, restore_rng

log = logging.getLogger("fumet.pretrain")
MAX_GT_DEPTH_M = 80.0


@dataclass
class PretrainConfig:
    """Settings of one pretraining run (saved as ``config.json``)."""

    data_path: str = ""
    split: str = "synth"
    out: str = ""
    encoder: str = "resnet18"
    width: int = 320
    height: int = 96
    steps: int = 1500
    batch_size: int = 8
    lr: float = 2e-4
    anchor: float = 0.01
    flip_prob: float = 0.5
    min_depth: float = 0.1
    max_depth: float = 100.0
    seed: int = 0
    checkpoint_every: int = 100
    device: str = "cpu"


def scale_invariant_loss(pred: Tensor, gt: Tensor, anchor: float = 0.01) -> Tensor:
    """``sqrt(var(log pred - log gt)) + anchor * mean(log pred)^2`` per image, mean over the batch.

    Args:
        pred: (B, 1, H, W) predicted depth (any unit, > 0).
        gt: (B, 1, H, W) true depth in metres; pixels outside (0, 80] m are ignored.
        anchor: weight of the term pinning the geometric-mean prediction to 1.

    Returns:
        scalar loss; invariant to ``pred * c`` for any c > 0 up to the anchor term.
    """
    valid = (gt > 1e-3) & (gt <= MAX_GT_DEPTH_M)
    log_pred = torch.log(pred.clamp_min(1e-6))
    d = torch.where(valid, log_pred - torch.log(gt.clamp_min(1e-3)), torch.zeros_like(log_pred))
    n = valid.flatten(1).sum(1).clamp_min(1).to(pred.dtype)
    mean_d = d.flatten(1).sum(1) / n
    # Two passes, not E[d^2] - E[d]^2: a unit far from metres shifts d by log(c), and the one-pass form
    # then loses the variance to cancellation in fp32.
    centred = torch.where(valid, d - mean_d.view(-1, 1, 1, 1), torch.zeros_like(d))
    var_d = (centred.flatten(1) ** 2).sum(1) / n
    mean_log = torch.where(valid, log_pred, torch.zeros_like(log_pred)).flatten(1).sum(1) / n
    loss = torch.sqrt(var_d.clamp_min(0) + 1e-8) + anchor * mean_log**2
    return loss[valid.flatten(1).any(1)].mean()


class DepthFrames(torch.utils.data.Dataset):
    """Frames of a split part with their ground-truth depth at the training size (optional flips)."""

    def __init__(self, frames: KittiRawDataset, flip_prob: float, seed: int) -> None:
        self.frames = frames
        self.flip_prob = flip_prob
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> tuple[Tensor, Tensor]:
        image = self.frames[index]["image"][0]
        path = self.frames.depth_gt_path(self.frames.records[index])
        if not path.is_file():
            raise FileNotFoundError(f"no ground-truth depth for {self.frames.records[index].key!r}: {path}")
        gt = torch.from_numpy(np.load(path).astype(np.float32))[None, None]
        gt = F.interpolate(gt, size=image.shape[-2:], mode="nearest")[0]
        if np.random.default_rng([self.seed, self.epoch, index]).random() < self.flip_prob:
            image, gt = image.flip(-1), gt.flip(-1)
        return image, gt


def encoder_state_for_timm(depth_net: torch.nn.Module, encoder: str) -> dict[str, Tensor]:
    """The depth network's encoder as a full timm classifier state dict (new, unused ``fc``).

    ``fumet.networks`` loads ``--pretrained`` files through timm, which expects a whole model's
    state dict; the classifier head is never used by the feature extractor.
    """
    model = timm.create_model(encoder, pretrained=False)
    missing, unexpected = model.load_state_dict(depth_net.encoder.state_dict(), strict=False)
    if unexpected or any(not k.startswith("fc.") for k in missing):
        raise RuntimeError(f"encoder keys do not match timm {encoder}: {missing[:3]} {unexpected[:3]}")
    return model.state_dict()


def pretrain(cfg: PretrainConfig, resume: bool = False) -> dict[str, Any]:
    """Run the pretraining; returns the final metrics line and the output paths."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n")
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    split_dir = resolve_split_dir(Path(cfg.data_path), cfg.split)
    # Every frame of the pretraining world counts (it is never evaluated on).
    parts = [
        KittiRawDataset.from_split(
            Path(cfg.data_path),
            split_dir,
            part,
            size=(cfg.width, cfg.height),
            frame_offsets=(0,),
            augment=NO_AUGMENT,
            require_masks=False,
        )
        for part in ("train", "val", "test")
        if (split_dir / f"{part}_files.txt").is_file()
    ]
    frames = parts[0]
    frames.records = [r for p in parts for r in p.records]
    data = DepthFrames(frames, cfg.flip_prob, cfg.seed)
    if len(data) < cfg.batch_size:
        raise ValueError(f"{len(data)} frames with depth are fewer than one batch ({cfg.batch_size})")
    net = create_depth_net(cfg.encoder).to(device).to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=cfg.steps, eta_min=cfg.lr * 0.05)
    step = 0
    ckpt_path = out / "last.pt"
    if resume:
        ckpt = load_torch_file(ckpt_path, "--resume: checkpoint", device, keys=("depth", "optimizer", "step"))
        net.load_state_dict(ckpt["depth"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        step = int(ckpt["step"])
        restore_rng(ckpt["rng"])
        log.info("resumed from %s at step %d", ckpt_path, step)
    metrics = out / "metrics.jsonl"
    if not resume and metrics.exists():
        metrics.unlink()
    log.info(
        "pretraining %s on %d frames of %s for %d steps", cfg.encoder, len(data), cfg.data_path, cfg.steps
    )
    bar = tqdm(total=cfg.steps, initial=step, desc="pretrain", unit="step")
    losses: list[float] = []
    t0 = time.perf_counter()
    while step < cfg.steps:
        data.epoch = step // max(1, len(data) // cfg.batch_size)
        gen = torch.Generator().manual_seed(cfg.seed * 7919 + data.epoch)
        loader = torch.utils.data.DataLoader(
            data, batch_size=cfg.batch_size, shuffle=True, drop_last=True, generator=gen
        )
        for image, gt in loader:
            if step >= cfg.steps:
                break
            image, gt = image.to(device), gt.to(device)
            outputs = net(image)
            loss = torch.zeros((), device=device)
            for disp in outputs.values():
                disp_up = F.interpolate(
                    disp.float(), size=gt.shape[-2:], mode="bilinear", align_corners=False
                )
                loss = loss + scale_invariant_loss(
                    disp_to_depth(disp_up, cfg.min_depth, cfg.max_depth)[1], gt, cfg.anchor
                )
            loss = loss / len(outputs)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            scheduler.step()
            step += 1
            losses.append(float(loss.detach()))
            bar.update(1)
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}")
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                line = {
                    "step": step,
                    "loss": float(np.mean(losses[-cfg.checkpoint_every :])),
                    "lr": scheduler.get_last_lr()[0],
                    "elapsed_s": time.perf_counter() - t0,
                }
                with open(metrics, "a") as fh:
                    fh.write(json.dumps(line) + "\n")
                atomic_save(
                    {
                        "depth": net.state_dict(),
                        "optimizer": optimizer.state_dict(),
                        "scheduler": scheduler.state_dict(),
                        "step": step,
                        "rng": capture_rng(),
                    },
                    ckpt_path,
                )
                log.info("step %d loss %.4f", step, line["loss"])
    bar.close()
    meta = {
        "depth": net.state_dict(),
        "encoder": cfg.encoder,
        "scales": list(net.scales),
        "steps": step,
        "loss": "scale-invariant log (lambda 1) + geometric-mean anchor",
        "config": asdict(cfg),
    }
    atomic_save(meta, out / "depth.pt")
    atomic_save(encoder_state_for_timm(net, cfg.encoder), out / "encoder.pth")
    return {
        "depth": str(out / "depth.pt"),
        "encoder": str(out / "encoder.pth"),
        "steps": step,
        "final_loss": float(np.mean(losses[-50:])) if losses else None,
    }


HELP = {
    "data_path": "synthetic world root (fumet-synth output, with depth_gt_02)",
    "split": "split name or folder; its train part is used",
    "out": "output folder",
    "encoder": "timm ResNet of the Monodepth2 depth network",
    "width": "input width (px, multiple of 32)",
    "height": "input height (px, multiple of 32)",
    "steps": "optimisation steps",
    "batch_size": "frames per step",
    "lr": "Adam learning rate (cosine decay to 5 %%)",
    "anchor": "weight pinning the geometric-mean predicted depth to 1 (no metric unit)",
    "flip_prob": "probability of a horizontal flip",
    "min_depth": "depth range lower bound of disp_to_depth",
    "max_depth": "depth range upper bound of disp_to_depth",
    "seed": "seed of init and shuffling",
    "checkpoint_every": "write last.pt and a metrics line every N steps",
    "device": "cpu | cuda | cuda:N",
}


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``fumet-pretrain``."""
    parser = argparse.ArgumentParser(
        prog="fumet-pretrain",
        description=__doc__.split("\n\n")[0].split(": ", 1)[1],
        formatter_class=HelpFormatter,
    )
    defaults = PretrainConfig()
    for f in fields(PretrainConfig):
        value = getattr(defaults, f.name)
        parser.add_argument(
            "--" + f.name.replace("_", "-"),
            dest=f.name,
            type=type(value),
            default=value,
            required=f.name in ("data_path", "out"),
            help=HELP[f.name],
        )
    parser.add_argument("--resume", action="store_true", help="continue from <out>/last.pt")
    args = parser.parse_args(argv)
    configure_logging()
    cfg = PretrainConfig(**{f.name: getattr(args, f.name) for f in fields(PretrainConfig)})
    if cfg.width % 32 or cfg.height % 32:
        raise SystemExit(
            f"fumet-pretrain: width and height must be multiples of 32, got {cfg.width}x{cfg.height}"
        )
    try:
        result = pretrain(cfg, resume=args.resume)
    except (FileNotFoundError, ValueError) as exc:
        raise SystemExit(f"fumet-pretrain: {exc}") from None
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
