"""Training throughput on this CPU: precision and memory layout of both trainers, and their loaders.

    python -m benchmarks.train_speed [--quick] [--out reports/train_speed]

1. ``lsp-train``'s step (``SizePriorNet`` behind ``lsp.train._Standardised``, the L1 on standardised
   targets, AdamW) on batches from the real ``lsp-train`` loader of an ``lsp-synth`` set, in four
   variants: fp32, channels-last, bf16 autocast, bf16 + channels-last. The variants are timed in
   interleaved rounds on the same batches; the report gives each one's images/s and its ratio to fp32
   per round (the median is the figure).
2. ``fumet-train``'s step: real ``fumet.train.train`` runs on a small ``fumet-synth`` world (FUMET
   losses on, an initial H*), fp32 NCHW, fp32 channels-last (the default) and channels-last with
   ``--cpu-bf16``, in interleaved rounds; the figure is each run's median step time.
3. Each trainer's data loader alone (images/s of iterating it at the trainer's worker count) beside
   the images/s of its step: a loader slower than the step would leave the network waiting.

bf16 autocast only pays where the CPU has bf16 matrix instructions (AMX or AVX-512 BF16); the report
names the CPU and its flags, and the load average before and after (the machine may be shared).
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from benchmarks.common import machine_description, md_table, run_cli, write_report
from benchmarks.lsp_int8 import cpu_description
from benchmarks.pipeline import WorldSpec, make_world
from lsp.cli import HelpFormatter, configure_logging

log = logging.getLogger("benchmarks.train_speed")
REPO = Path(__file__).resolve().parents[1]

LSP_VARIANTS: dict[str, tuple[bool, bool]] = {  # name: (channels_last, bf16)
    "fp32": (False, False),
    "channels-last": (True, False),
    "bf16": (False, True),
    "bf16 + channels-last": (True, True),
}
FUMET_VARIANTS: dict[str, dict[str, bool]] = {
    "fp32 NCHW": {"channels_last": False, "cpu_bf16": False},
    "fp32 channels-last (default)": {"channels_last": True, "cpu_bf16": False},
    "bf16 channels-last (--cpu-bf16)": {"channels_last": True, "cpu_bf16": True},
}


def _lsp_setup(
    data_root: Path, image_size: int, batch_size: int, workers: int, backbone: str = "resnet18"
) -> tuple[Any, Any, Any]:
    """The ``lsp-train`` config, datasets and train loader for ``data_root`` (one process)."""
    from lsp.model import create_model
    from lsp.train import TrainConfig, build_datasets, build_loaders
    from lsp.utils.distributed import DistInfo

    config = TrainConfig(
        data_root=str(data_root),
        image_size=image_size,
        batch_size=batch_size,
        workers=workers,
        out="-",
        backbone=backbone,
    )
    spec = create_model(config.backbone, input_size=image_size).crop_spec
    data = build_datasets(config, (spec.mean, spec.std))
    loader, _, sampler = build_loaders(data, config, DistInfo(), torch.device("cpu"))
    sampler.set_epoch(0)
    return config, data, loader


def loader_images_per_s(loader: Any, batches: int) -> float:
    """Images/s of iterating ``loader`` alone (its worker start-up included, as at an epoch's start)."""
    t0, n = time.perf_counter(), 0
    for i, (x, _) in enumerate(loader):
        n += x.shape[0]
        if i + 1 >= batches:
            break
    return n / (time.perf_counter() - t0)


def lsp_step_speed(
    data_root: Path, image_size: int, batch_size: int, steps: int, rounds: int, backbone: str = "resnet18"
) -> dict:
    """Images/s of the ``lsp-train`` step of ``backbone`` per variant (interleaved rounds) and of its
    loader."""
    from lsp.model import ModelConfig, SizePriorNet
    from lsp.train import _Standardised, l1_per_dim

    config, data, loader = _lsp_setup(data_root, image_size, batch_size, 0, backbone)
    batches = []
    for x, y in loader:
        batches.append((x, y))
        if len(batches) >= steps + 1:
            break
    models: dict[str, tuple[Any, Any, bool, bool]] = {}
    for name, (channels_last, bf16) in LSP_VARIANTS.items():
        torch.manual_seed(0)
        cfg = ModelConfig(backbone=config.backbone, dims=tuple(config.dims), input_size=image_size)
        net = SizePriorNet(cfg)
        net.target_mean.copy_(torch.tensor(data.target_mean))
        net.target_std.copy_(torch.tensor(data.target_std))
        model = _Standardised(net)
        if channels_last:
            model = model.to(memory_format=torch.channels_last)
        optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr)
        models[name] = (model, optimizer, channels_last, bf16)
    per_round: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(rounds):
        for name, (model, optimizer, channels_last, bf16) in models.items():
            model.train()
            for i, (x, y) in enumerate(batches):
                if i == 1:  # the first step of a round warms the variant's kernels up
                    t0 = time.perf_counter()
                if channels_last:
                    x = x.contiguous(memory_format=torch.channels_last)
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    pred_z = model(x)
                loss = l1_per_dim(pred_z, model.standardise(y)).mean()
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
            per_round[name].append(sum(x.shape[0] for x, _ in batches[1:]) / (time.perf_counter() - t0))
    fp32 = per_round["fp32"]
    rows = {
        name: {
            "images_per_s": statistics.median(v),
            "ratio_vs_fp32": statistics.median(a / b for a, b in zip(v, fp32, strict=True)),
            "ratios_per_round": [round(a / b, 3) for a, b in zip(v, fp32, strict=True)],
        }
        for name, v in per_round.items()
    }
    workers = max(1, min(4, (os.cpu_count() or 2) - 1))
    _, _, worker_loader = _lsp_setup(data_root, image_size, batch_size, workers, backbone)
    return {
        "backbone": config.backbone,
        "image_size": image_size,
        "batch_size": batch_size,
        "steps_per_round": steps,
        "rounds": rounds,
        "variants": rows,
        "loader": {
            "workers_0_images_per_s": loader_images_per_s(
                _lsp_setup(data_root, image_size, batch_size, 0, backbone)[2], steps
            ),
            f"workers_{workers}_images_per_s": loader_images_per_s(worker_loader, steps),
        },
    }


def fumet_step_speed(
    world: Path, width: int, height: int, batch: int, steps: int, rounds: int, work: Path
) -> dict:
    """Median step seconds of real ``fumet.train.train`` runs per variant, interleaved rounds."""
    from fumet.config import TrainConfig
    from fumet.train import autocast_dtype, cpu_has_native_bf16, make_dataset, train

    per_round: dict[str, list[float]] = {name: [] for name in FUMET_VARIANTS}
    for r in range(rounds):
        for i, (name, options) in enumerate(FUMET_VARIANTS.items()):
            cfg = TrainConfig(
                data_path=str(world), split="synth", lsp="npz", out=str(work / f"r{r}_{i}"), width=width,
                height=height, encoder="resnet18", epochs=1, batch_size=batch, max_steps_per_epoch=steps,
                num_workers=0, initial_camera_height="1.5", log_every=0, tensorboard=False, device="cpu",
                **options,
            )  # fmt: skip
            history = train(cfg)["history"]
            per_round[name].append(history[-1]["step_s_median"])
    base = per_round["fp32 NCHW"]
    cfg = TrainConfig(
        data_path=str(world), split="synth", lsp="npz", width=width, height=height, batch_size=batch
    )
    dataset = make_dataset(cfg, "train", None)
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch, shuffle=True, num_workers=0)
    t0, frames = time.perf_counter(), 0
    for k, item in enumerate(loader):
        frames += item["image_raw"].shape[0]
        if k + 1 >= steps:
            break
    loader_fps = frames / (time.perf_counter() - t0)
    return {
        "resolution": f"{width}x{height}",
        "batch_size": batch,
        "steps_per_run": steps,
        "rounds": rounds,
        "cpu_has_native_bf16": cpu_has_native_bf16(),
        "bf16_active": autocast_dtype(TrainConfig(cpu_bf16=True, device="cpu"), _cpu_info()) is not None,
        "variants": {
            name: {
                "step_s": statistics.median(v),
                "frames_per_s": batch / statistics.median(v),
                "speedup_vs_fp32_nchw": statistics.median(b / a for a, b in zip(v, base, strict=True)),
                "step_s_per_round": [round(x, 4) for x in v],
            }
            for name, v in per_round.items()
        },
        "loader_frames_per_s_workers_0": loader_fps,
    }


def _cpu_info() -> Any:
    from lsp.utils.distributed import DistInfo

    return DistInfo(device=torch.device("cpu"))


def render(result: dict[str, Any]) -> str:
    cpu = result["cpu"]
    lines = [
        "# Training throughput on this CPU",
        "",
        f"{result['machine']}. CPU: {cpu['name']}, {cpu['cores']} cores; flags: {', '.join(cpu['flags'])}"
        + (f"; missing: {', '.join(cpu['missing_flags'])}" if cpu["missing_flags"] else "")
        + f". 1-minute load average {result['load_before'][0]:.2f} before, {result['load_after'][0]:.2f} "
        "after (the benchmark's own threads included; a shared machine moves absolute figures, the "
        "interleaved ratios less).",
        "",
    ]
    if "lsp" in result:
        lsp = result["lsp"]
        lines += [
            f"## lsp-train step ({lsp['backbone']}, {lsp['image_size']} px, batch {lsp['batch_size']})",
            "",
            f"{lsp['rounds']} interleaved rounds of {lsp['steps_per_round']} steps on the same batches.",
            "",
            md_table(
                ["variant", "images/s", "x fp32 (median)", "per round"],
                [
                    [
                        k,
                        v["images_per_s"],
                        v["ratio_vs_fp32"],
                        ", ".join(f"{x:.2f}" for x in v["ratios_per_round"]),
                    ]
                    for k, v in lsp["variants"].items()
                ],
                ".2f",
            ),
            "",
            "Loader alone (images/s): "
            + ", ".join(
                f"{k.replace('_images_per_s', '').replace('_', ' ')}: {v:.1f}"
                for k, v in lsp["loader"].items()
            )
            + f"; the fp32 step takes {lsp['variants']['fp32']['images_per_s']:.1f} images/s.",
            "",
        ]
    if "fumet" in result:
        fm = result["fumet"]
        lines += [
            f"## fumet-train step (ResNet-18 depth + pose, {fm['resolution']}, batch {fm['batch_size']})",
            "",
            f"Real `fumet.train.train` runs of {fm['steps_per_run']} steps, {fm['rounds']} interleaved "
            f"rounds; native bf16 on this CPU: {fm['cpu_has_native_bf16']}.",
            "",
            md_table(
                ["variant", "step s (median)", "frames/s", "x fp32 NCHW (median)", "step s per round"],
                [
                    [
                        k,
                        v["step_s"],
                        v["frames_per_s"],
                        v["speedup_vs_fp32_nchw"],
                        ", ".join(f"{x:.3f}" for x in v["step_s_per_round"]),
                    ]
                    for k, v in fm["variants"].items()
                ],
                ".3f",
            ),
            "",
            f"Loader alone: {fm['loader_frames_per_s_workers_0']:.1f} frames/s in the main process "
            "(`--num-workers 0`), against the step's frames/s above.",
            "",
        ]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.train_speed",
        description=__doc__.split("\n\n")[0],
        formatter_class=HelpFormatter,
    )
    p.add_argument(
        "--out", type=Path, default=REPO / "reports" / "train_speed", help="report stem (.md/.json)"
    )
    p.add_argument("--workdir", type=Path, default=None, help="scratch folder (default: a temporary one)")
    p.add_argument("--quick", action="store_true", help="toy sizes (seconds; for tests)")
    p.add_argument("--lsp-images", type=int, default=160, help="lsp-synth photos to load batches from")
    p.add_argument(
        "--lsp-backbone",
        default="resnet18",
        help="lsp-train --backbone (resnet18: the CPU proof's; convnextv2_atto: the paper's)",
    )
    p.add_argument("--lsp-image-size", type=int, default=128, help="lsp-train --image-size")
    p.add_argument("--lsp-batch-size", type=int, default=32, help="lsp-train --batch-size")
    p.add_argument("--lsp-steps", type=int, default=4, help="timed lsp steps per variant and round")
    p.add_argument("--fumet-width", type=int, default=320, help="fumet-train --width")
    p.add_argument("--fumet-height", type=int, default=96, help="fumet-train --height")
    p.add_argument("--fumet-batch-size", type=int, default=4, help="fumet-train --batch-size")
    p.add_argument("--fumet-steps", type=int, default=8, help="steps per fumet-train run")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds")
    p.add_argument("--skip", nargs="*", default=[], choices=["lsp", "fumet"], help="parts to skip")
    return p


def main(argv: list[str] | None = None) -> int:
    configure_logging()
    args = build_parser().parse_args(argv)
    if args.quick:
        args.lsp_images, args.lsp_image_size, args.lsp_batch_size, args.lsp_steps = 24, 32, 4, 1
        args.fumet_width, args.fumet_height, args.fumet_batch_size, args.fumet_steps = 128, 64, 2, 2
        args.rounds = 1
    result: dict[str, Any] = {
        "machine": machine_description(),
        "cpu": cpu_description(),
        "load_before": list(os.getloadavg()),
        "quick": args.quick,
    }
    with tempfile.TemporaryDirectory(prefix="bench-train-speed-") as tmp:
        work = args.workdir or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        if "lsp" not in args.skip:
            root = work / "dvm"
            if not (root / "tables").is_dir():
                run_cli(
                    ["lsp-synth", "--out", str(root), "--images", str(args.lsp_images), "--size", "128"],
                    work / "lsp-synth.log",
                )
            log.info("timing lsp-train steps")
            result["lsp"] = lsp_step_speed(
                root, args.lsp_image_size, args.lsp_batch_size, args.lsp_steps, args.rounds, args.lsp_backbone
            )
        if "fumet" not in args.skip:
            world = make_world(
                work / "world",
                WorldSpec(sequences=2, frames=12, width=args.fumet_width, height=args.fumet_height),
                work / "logs",
            )
            log.info("timing fumet-train steps")
            result["fumet"] = fumet_step_speed(
                world, args.fumet_width, args.fumet_height, args.fumet_batch_size, args.fumet_steps,
                args.rounds, work / "fumet",
            )  # fmt: skip
    result["load_after"] = list(os.getloadavg())
    text = render(result)
    print(text)
    md, js = write_report(args.out, text, result)
    print(f"wrote {md} and {js}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
