"""The end-to-end steps shared by ``benchmarks.demo`` and ``benchmarks.fumet_synthetic``.

Each step calls a real CLI (``fumet-synth``, ``lsp-synth``, ``lsp-train``, ``lsp-export``,
``fumet-train``, ``fumet-eval``) through ``benchmarks.common.run_cli``, reuses its output when it is
already there (so an interrupted run continues), and returns plain paths and numbers.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks.common import run_cli
from fumet.data.splits import RigMode, rig_id_for
from lsp.utils.state import RUN_MARKERS

log = logging.getLogger("benchmarks.pipeline")

METRICS: tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


@dataclass
class WorldSpec:
    """Synthetic driving world: sequences, frames, image size, one camera height per sequence."""

    sequences: int = 2
    frames: int = 40
    width: int = 320
    height: int = 96
    camera_heights_m: tuple[float, ...] = (1.35, 1.85)
    kitti_object_frames: int = 0
    kitti_width: int = 1242
    kitti_height: int = 375
    seed: int = 0


def make_world(out: Path, spec: WorldSpec, logs: Path, workers: int = 1) -> Path:
    """Render the world with ``fumet-synth`` unless ``out`` already holds it; returns ``out``.

    ``workers`` is ``fumet-synth --workers`` (the output does not depend on it).
    """
    if (out / "fumet_synth_config.json").is_file():
        log.info("reusing synthetic world %s", out)
        return out
    heights = ",".join(f"{h:g}" for h in spec.camera_heights_m)
    argv = [
        "fumet-synth",
        "--out",
        str(out),
        "--sequences",
        str(spec.sequences),
        "--frames",
        str(spec.frames),
    ]
    argv += ["--width", str(spec.width), "--height", str(spec.height), "--camera-heights", heights]
    argv += ["--seed", str(spec.seed), "--workers", str(max(1, workers))]
    if spec.kitti_object_frames > 0:
        argv += ["--kitti-object", str(spec.kitti_object_frames)]
        argv += ["--kitti-width", str(spec.kitti_width), "--kitti-height", str(spec.kitti_height)]
    run_cli(argv, logs / "fumet-synth.log")
    return out


def true_camera_heights(world: Path, rig_mode: RigMode = "sequence") -> dict[str, float]:
    """{rig id: camera height in metres} from each sequence's ``camera_height.txt``.

    ``rig_mode`` keys them as the trainer's ``--rig-mode`` does (``fumet.data.splits.rig_id_for``):
    ``sequence`` by ``<date>/<drive>``, ``rig`` by ``<date>``; sequences of one rig whose heights
    differ raise ``ValueError``.
    """
    out: dict[str, float] = {}
    for path in sorted(world.glob("*/*/camera_height.txt")):
        folder = f"{path.parent.parent.name}/{path.parent.name}"
        rig, height_m = rig_id_for(folder, rig_mode), float(path.read_text().split()[0])
        if rig in out and abs(out[rig] - height_m) > 1e-6:
            raise ValueError(
                f"{world}: rig {rig!r} has camera heights {out[rig]} and {height_m} m "
                "(one H* per sequence: --rig-mode sequence)"
            )
        out[rig] = height_m
    if not out:
        raise FileNotFoundError(f"{world}: no <date>/<drive>/camera_height.txt")
    return out


@dataclass
class LspSpec:
    """Budget of the small LSP trained for a run."""

    images: int = 240
    image_size: int = 64
    epochs: int = 3
    batch_size: int = 16
    backbone: str = "convnextv2_atto"
    seed: int = 0
    lr: float = 5e-4  # lsp-train's defaults: the paper's fine-tuning schedule
    lr_end: float = 4e-4
    augment: bool = True  # the paper's five augmentations; False passes every --no-* flag


#: ``lsp-train`` flags that switch every augmentation off.
NO_AUGMENTATION_FLAGS: tuple[str, ...] = (
    "--no-color",
    "--no-blur",
    "--no-beam",
    "--no-instance",
    "--no-truncation",
)


def make_lsp(out: Path, spec: LspSpec, logs: Path, workers: int = 1) -> tuple[Path, Path]:
    """``lsp-synth`` -> ``lsp-train`` -> ``lsp-export``; returns (ONNX model, checkpoint).

    ``workers`` is ``lsp-synth --workers`` (the photos do not depend on it).
    """
    dvm = out / "dvm"
    if not (dvm / "resized_DVM").is_dir():
        argv = ["lsp-synth", "--out", str(dvm), "--images", str(spec.images), "--seed", str(spec.seed)]
        argv += ["--workers", str(max(1, workers))]
        run_cli(argv, logs / "lsp-synth.log")
    run = out / "lsp_run"
    ckpt = run / "last.pt"
    if not ckpt.is_file():
        argv = ["lsp-train", "--data-root", str(dvm), "--out", str(run), "--backbone", spec.backbone]
        argv += ["--image-size", str(spec.image_size), "--epochs", str(spec.epochs)]
        argv += ["--batch-size", str(spec.batch_size), "--workers", "0", "--seed", str(spec.seed)]
        argv += ["--warmup-epochs", "0.5", "--lr", str(spec.lr), "--lr-end", str(spec.lr_end)]
        if not spec.augment:
            argv += list(NO_AUGMENTATION_FLAGS)
        if any((run / m).exists() for m in RUN_MARKERS):
            argv.append("--overwrite")  # a partial earlier run (no last.pt): start afresh
        run_cli(argv, logs / "lsp-train.log")
    onnx = out / "lsp.onnx"
    if not onnx.is_file():
        run_cli(["lsp-export", "--checkpoint", str(ckpt), "--out", str(onnx)], logs / "lsp-export.log")
    return onnx, ckpt


@dataclass
class FumetSpec:
    """Budget and settings of one ``fumet-train`` run (a short CPU schedule, see the report)."""

    epochs: int = 8
    batch_size: int = 4
    lr: float = 2e-4
    lr_step_epochs: int = 15
    tau_mid: int = 4
    encoder: str = "resnet18"
    seed: int = 0
    max_steps_per_epoch: int | None = None
    fumet: bool = True


def train_fumet(
    world: Path, width: int, height: int, lsp: str, out: Path, spec: FumetSpec, logs: Path
) -> Path:
    """One ``fumet-train`` run on the world's ``synth`` split; plain Monodepth2 when ``spec.fumet`` is off.

    Without FUMET the camera-height and auxiliary terms get weight 0 (``--alpha 0 --beta 0``), so
    the same network, data, seed and schedule train on L_rec + L_sm alone. Returns the checkpoint.
    """
    ckpt = out / "last.pt"
    if _finished_run_matches(out, spec, width, height):
        log.info("reusing %s (same settings, all %d epochs done)", ckpt, spec.epochs)
        return ckpt
    argv = ["fumet-train", "--data-path", str(world), "--split", "synth", "--lsp", lsp, "--out", str(out)]
    argv += ["--epochs", str(spec.epochs), "--batch-size", str(spec.batch_size), "--lr", str(spec.lr)]
    argv += ["--lr-step-epochs", str(spec.lr_step_epochs), "--tau-mid", str(spec.tau_mid)]
    argv += ["--encoder", spec.encoder, "--width", str(width), "--height", str(height)]
    argv += ["--num-workers", "0", "--seed", str(spec.seed), "--log-every", "0"]
    if spec.max_steps_per_epoch is not None:
        argv += ["--max-steps-per-epoch", str(spec.max_steps_per_epoch)]
    if not spec.fumet:
        argv += ["--alpha", "0", "--beta", "0"]
    if any((out / m).exists() for m in RUN_MARKERS):
        argv.append("--overwrite")  # an earlier run with other settings, or a partial one: start afresh
    run_cli(argv, logs / f"fumet-train-{out.name}.log")
    return ckpt


def _finished_run_matches(out: Path, spec: FumetSpec, width: int, height: int) -> bool:
    """True when ``out`` holds a finished ``fumet-train`` run with exactly these settings."""
    cfg_path, metrics = out / "config.json", out / "metrics.jsonl"
    if not ((out / "last.pt").is_file() and cfg_path.is_file() and metrics.is_file()):
        return False
    saved = json.loads(cfg_path.read_text())
    wanted = {
        "epochs": spec.epochs, "batch_size": spec.batch_size, "lr": spec.lr, "tau_mid": spec.tau_mid,
        "lr_step_epochs": spec.lr_step_epochs, "encoder": spec.encoder, "seed": spec.seed,
        "width": width, "height": height, "max_steps_per_epoch": spec.max_steps_per_epoch,
        "alpha": 0.01 if spec.fumet else 0.0, "beta": 1.0 if spec.fumet else 0.0,
    }  # fmt: skip
    same = all(saved.get(k) == v for k, v in wanted.items())
    return same and len(metrics.read_text().splitlines()) >= spec.epochs


def fumet_history(run: Path) -> list[dict[str, Any]]:
    """Per-epoch records of a ``fumet-train`` run (``metrics.jsonl``)."""
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]


EVAL_SOURCE = "eval_source.json"  # what an eval.json was computed from: its arguments and checkpoint


def evaluate_depth(
    world: Path, ckpt: Path, out: Path, logs: Path, part: str = "test", extra: Sequence[str] = ()
) -> dict[str, Any]:
    """``fumet-eval`` on the world's split against ``depth_gt_02``; returns its summary (eval.json).

    ``extra``: more ``fumet-eval`` arguments (e.g. ``--metric-scale trained``).

    An ``out`` already holding the evaluation of the same arguments and the same checkpoint bytes
    (sha256, in ``eval_source.json``) is reused, so a report rebuilt from finished runs does not
    evaluate them again; anything else (no stamp, another checkpoint) is evaluated afresh.
    """
    argv = ["fumet-eval", "--data-path", str(world), "--checkpoint", str(ckpt), "--split", "synth"]
    argv += ["--part", part, "--out", str(out), *extra]
    with ckpt.open("rb") as fh:
        source = {"argv": argv[1:], "checkpoint_sha256": hashlib.file_digest(fh, "sha256").hexdigest()}
    stamp, summary = out / EVAL_SOURCE, out / "eval.json"
    if summary.is_file() and stamp.is_file() and json.loads(stamp.read_text()) == source:
        log.info("reusing %s (same checkpoint and arguments)", summary)
        return json.loads(summary.read_text())
    stamp.unlink(missing_ok=True)
    run_cli(argv, logs / f"fumet-eval-{out.name}.log")
    stamp.write_text(json.dumps(source, indent=1) + "\n")
    return json.loads(summary.read_text())


def camera_height_rows(learned: dict[str, float], truth: dict[str, float]) -> list[dict[str, Any]]:
    """One row per rig: learned H*, true height, relative error (None where a rig learned nothing)."""
    rows = []
    for rig, true_m in sorted(truth.items()):
        got = learned.get(rig)
        rel = None if got is None else (got - true_m) / true_m
        rows.append({"rig": rig, "learned_m": got, "true_m": true_m, "rel_error": rel})
    return rows


def plot_h_star(history: list[dict[str, Any]], truth: dict[str, float], path: Path) -> Path:
    """PNG of every rig's H* after each epoch against its true camera height."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9.0, 4.2), dpi=110)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (rig, true_m) in enumerate(sorted(truth.items())):
        c = colours[i % len(colours)]
        pts = [
            (h["epoch"], h["camera_height_m"][rig]) for h in history if rig in h.get("camera_height_m", {})
        ]
        if pts:
            ax.plot(*zip(*pts, strict=True), "o-", color=c, label=f"{rig.split('/')[-1]}: H*")
        ax.axhline(true_m, color=c, ls="--", lw=1.0, label=f"true {true_m:.2f} m")
    if not any(h.get("camera_height_m") for h in history):
        ax.text(0.5, 0.5, "no H* yet: the first comes after the first update epoch", transform=ax.transAxes,
                ha="center", va="center", color="0.4")  # fmt: skip
    epochs = [h["epoch"] for h in history]
    if epochs:
        ax.set_xlim(0.5, max(epochs) + 0.5)
        ax.set_xticks(range(1, max(epochs) + 1))
    ax.set_xlabel("epoch (H* after it; none before the first update)")
    ax.set_ylabel("camera height (m)")
    ax.set_title("FUMET: learned camera height H* per rig (solid) vs the truth (dashed)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
