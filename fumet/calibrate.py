"""``fumet-calibrate``: refit a finished run's metric scale to the network as inference runs it.

The same pass as ``fumet-train --scale-calibration inference`` after each epoch (see
:func:`fumet.train.calibrate_inference_scale`). The refit never feeds back into training (the
trained scale is kept for resuming), so calibrating a run's last checkpoint afterwards gives what
the option would have given during the run. Needs a ``--scale-parameter`` run and its training
frames; uses the run's learnt ``H*``, never ground truth.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import torch

from lsp.cli import HelpFormatter
from lsp.utils.distributed import DistInfo
from lsp.utils.state import atomic_save, load_torch_file

__all__ = ["build_parser", "calibrate_checkpoint", "main"]


def calibrate_checkpoint(
    checkpoint: Path,
    out: Path | None = None,
    max_frames: int | None = None,
    data_path: Path | None = None,
    device: str = "cpu",
) -> dict[str, Any]:
    """Write ``inference_log_scale`` (and the pass's figures) into ``out`` (default: in place).

    Raises ``ValueError`` with one line naming the file when the run has no ``--scale-parameter``,
    no ``H*`` yet, or no training frame with road.
    """
    from fumet.config import TrainConfig
    from fumet.networks import create_depth_net
    from fumet.scale import CameraHeightBank
    from fumet.train import calibrate_inference_scale

    ckpt = load_torch_file(checkpoint, "--checkpoint", device, keys=("config", "depth", "bank"))
    cfg = TrainConfig.from_dict(ckpt["config"])
    if data_path is not None:
        cfg = dataclasses.replace(cfg, data_path=str(data_path))
    if ckpt.get("metric_log_scale") is None:
        raise ValueError(f"checkpoint {checkpoint}: trained without --scale-parameter, no scale to refit")
    bank = CameraHeightBank()
    bank.load_state_dict(ckpt["bank"])
    heights = bank.heights()
    if not heights:
        epoch = ckpt.get("epoch")
        raise ValueError(f"checkpoint {checkpoint}: no camera height H* learnt yet (epoch {epoch})")
    net = create_depth_net(cfg.encoder, scales=tuple(cfg.scales))
    net.load_state_dict(ckpt["depth"])
    info = DistInfo(device=torch.device(device))
    frames = max_frames or cfg.calibration_frames
    result = calibrate_inference_scale(
        net.to(device), cfg, info, heights, float(ckpt["metric_log_scale"]), frames
    )
    if result is None:
        raise ValueError(f"checkpoint {checkpoint}: no training frame with road and an H* to calibrate on")
    ckpt["inference_log_scale"] = result["log_scale"]
    target = out or checkpoint
    atomic_save(ckpt, target)
    return {
        "checkpoint": str(target),
        "trained_scale": math.exp(result["trained_log_scale"]),
        "inference_scale": math.exp(result["log_scale"]),
        **result,
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fumet-calibrate",
        description="Refit a --scale-parameter run's metric scale on its training frames as inference "
        "runs the network (eval-mode BatchNorm, no augmentation), from its learnt H*.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="fumet-train checkpoint (last.pt)")
    p.add_argument("--out", type=Path, default=None, help="write here instead of over --checkpoint")
    p.add_argument("--frames", type=int, default=None, help="training frames (default: the run's setting)")
    p.add_argument("--data-path", type=Path, default=None, help="the run's dataset root, if it moved")
    p.add_argument("--device", default="cpu", help="cpu | cuda")
    return p


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``fumet-calibrate``."""
    args = build_parser().parse_args(argv)
    if args.frames is not None and args.frames < 1:
        raise SystemExit(f"fumet-calibrate: --frames must be >= 1, got {args.frames}")
    result = calibrate_checkpoint(args.checkpoint, args.out, args.frames, args.data_path, args.device)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
