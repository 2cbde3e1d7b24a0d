"""The FUMET proof: metric depth from plain driving video, end to end, on a world a network can learn.

    python -m benchmarks.fumet_proof --out DIR             # the full proof (CPU: at most ~90 min)
    python -m benchmarks.fumet_proof --out DIR --device cuda --preset gpu
    make proof

Route: **an encoder and decoder pretrained without metric scale on a separate world**, the stand-in
for the paper's ImageNet weights (no download is possible here, and a from-scratch Monodepth2 does
not learn in the steps two CPU cores buy in 90 minutes; see the README). Steps, each through the
project's real CLIs and reused when its output is already there:

1. ``fumet-synth`` renders two anti-aliased worlds: the *pretraining world* (its own seed, roads,
   cars and camera heights) and the *proof world* (>= 6 sequences, 3 camera heights).
2. ``fumet-pretrain`` trains a Monodepth2 depth network on the pretraining world with a
   scale-invariant log loss whose geometric mean is pinned to 1: it learns scene shape, never the
   metre. Its encoder also initialises the pose network.
3. An LSP is trained (``lsp-synth`` -> ``lsp-train`` -> ``lsp-export``) unless ``--lsp-model`` is
   given, and ``lsp-serve`` serves it on loopback.
4. From the same initialisation and seed, ``fumet-train`` trains (a) plain Monodepth2 (alpha = beta
   = 0) and (b) FUMET, both with a pose-only first epoch (road pixels auto-masked there only; four
   pose networks compete there and the lowest photometric loss is kept, ``--pose-candidates``), then
   the depth network at lr 2e-5 and the pose network at 1e-3
   (``reports/fumet_first_depth_epoch.md`` measured why), and FUMET car heights from the service
   over HTTP, with
   four of our options (``TrainSpec``; the ablation runs the official forms): L_cam and L_aux as a
   frame-wide change of scale (``--scale-losses global``) acting on one learnt metric scale shared
   by depth and pose translation (``--scale-parameter``: the photometric loss cannot see it, so the
   networks learn exactly what the baseline's learn), and scale samples only from cars at least 0.3
   of the image height tall and whole in the image (``--min-car-height-px``, ``--skip-border-cars``).
   One H* per rig, i.e. per date folder (``--rig-mode rig``): the world's sequences of one date share
   one camera mount, as KITTI's drives of one date share one calibration; ``--rig-mode sequence``
   learns one per drive (half the cars behind each H*). On CPU the two runs share the cores, one
   thread each.
5. ``fumet-eval`` scores both on the proof world's held-out test frames (chunks across every
   sequence, all with cars, never trained on) without and with per-image median scaling; the
   benchmark scores two trivial predictions the same way: a constant depth, and the per-pixel mean
   depth of the training frames.
6. The oracle: H* from the exact depth of the training frames (divided by a constant) through the
   same Silhouette Projector, filter and bank, with the LSP's and with the true car heights.

Writes ``DIR/fumet_proof.json``, ``DIR/fumet_proof.md`` and ``DIR/h_star.png``; checkpoints stay in
``DIR/runs``. ``fumet-eval --data-path DIR/world --checkpoint <checkpoint> --split synth --part test``
reproduces the JSON's AbsRel figures. ``--report reports/fumet_proof`` also copies the report.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import (
    LspService,
    child_env,
    cli,
    machine_description,
    md_table,
    run_cli,
    write_report,
)
from benchmarks.pipeline import (
    LspSpec,
    WorldSpec,
    camera_height_rows,
    evaluate_depth,
    fumet_history,
    make_lsp,
    make_world,
    plot_h_star,
    true_camera_heights,
)
from fumet.data.splits import RigMode, read_split_lines, resolve_split_dir
from fumet.depth_metrics import evaluate_image, summarise
from lsp.cli import HelpFormatter, configure_logging

log = logging.getLogger("benchmarks.fumet_proof")

# Targets (issue "FUMET converges").
BASELINE_ABS_REL_MAX = 0.15
H_STAR_TOLERANCE = 0.05
H_STAR_AIM = 0.02
RAW_OVER_MEDIAN_MAX = 1.10
FUMET_VS_BASELINE_MAX = 1.05


@dataclass
class TrainSpec:
    """Settings shared by the baseline and the FUMET run."""

    epochs: int = 5
    batch_size: int = 4
    lr: float = 2e-5
    lr_step_epochs: int = 4
    lr_gamma: float = 0.1
    tau_mid: int = 3
    pose_lr_scale: float = 50.0  # the pose network at 1e-3, the depth network (pretrained) at 2e-5
    freeze_depth_epochs: int = 1
    # Four pose networks compete in the warm-up, the lowest photometric loss is kept (ours): one
    # alone settles on a sideways motion on some seeds, and the depth training then collapses.
    pose_candidates: int = 4
    road_masking_epochs: int = 1  # road pixels auto-masked in the pose warm-up only (ours)
    encoder: str = "resnet18"
    seed: int = 0
    max_steps_per_epoch: int | None = None
    cpu_bf16: bool = False  # bf16 autocast of the forward pass on the CPU, both runs (ours)
    # One H* per rig = camera mount: the world's sequences of one date share it (KITTI's calibration
    # is per date too); "sequence" learns one per drive, as the proofs before 2026-12-18 did.
    rig_mode: RigMode = "rig"
    # FUMET only, our options (official: per-pixel, 0, False; measured in the ablation):
    scale_losses: str = "global"
    scale_parameter: bool = True
    # --scale-calibration (ours): "none" keeps the trained scale. The proof evaluates its FUMET
    # network at the other scale too (fumet-calibrate's refit, or the trained one), see the README.
    scale_calibration: str = "none"
    min_car_height_frac: float = 0.3  # of the training height: 29 px at 96, 58 px at 192
    skip_border_cars: bool = True


@dataclass
class PretrainSpec:
    steps: int = 900
    batch_size: int = 8
    lr: float = 2e-4


@dataclass
class ProofSpec:
    """One proof configuration (a preset, optionally overridden from the command line)."""

    world: WorldSpec
    pretrain_world: WorldSpec
    pretrain: PretrainSpec = field(default_factory=PretrainSpec)
    lsp: LspSpec = field(default_factory=LspSpec)
    train: TrainSpec = field(default_factory=TrainSpec)


def _world(
    width: int, height: int, sequences: int, frames: int, heights: tuple[float, ...], seed: int
) -> WorldSpec:
    return WorldSpec(
        sequences=sequences, frames=frames, width=width, height=height, camera_heights_m=heights, seed=seed
    )


PROOF_HEIGHTS_M = (1.40, 1.65, 1.90)
PRETRAIN_HEIGHTS_M = (1.30, 1.55, 1.75, 2.00)

PRESETS: dict[str, ProofSpec] = {
    # 2 CPU cores, at most ~90 minutes.
    "cpu": ProofSpec(
        world=_world(320, 96, 6, 240, PROOF_HEIGHTS_M, 7),
        pretrain_world=_world(320, 96, 4, 200, PRETRAIN_HEIGHTS_M, 1000),
        pretrain=PretrainSpec(steps=900, batch_size=8, lr=2e-4),
        # ResNet-18 at lr 1e-3 -> 1e-4: learns car size from random weights in a CPU budget where the
        # paper's ConvNeXt V2 schedule (made for ImageNet weights) does not (reports/lsp_from_scratch.md).
        lsp=LspSpec(
            images=1500, image_size=96, epochs=6, batch_size=32, backbone="resnet18", lr=1e-3, lr_end=1e-4
        ),
        train=TrainSpec(epochs=5, batch_size=4, lr=2e-5, lr_step_epochs=4, tau_mid=3),
    ),
    # One GPU at 640x192: a first sizing for the "under 10 minutes on one H100", never run (no GPU
    # was lent to the session that wrote it); time it before trusting it.
    "gpu": ProofSpec(
        world=_world(640, 192, 8, 400, PROOF_HEIGHTS_M, 7),
        pretrain_world=_world(640, 192, 6, 300, PRETRAIN_HEIGHTS_M, 1000),
        pretrain=PretrainSpec(steps=3000, batch_size=12, lr=2e-4),
        lsp=LspSpec(
            images=5000, image_size=160, epochs=8, batch_size=64, backbone="resnet18", lr=1e-3, lr_end=1e-4
        ),
        train=TrainSpec(epochs=12, batch_size=12, lr=2e-5, lr_step_epochs=10, tau_mid=5),
    ),
    # Seconds: the test suite's end-to-end check of the plumbing (learns nothing).
    "smoke": ProofSpec(
        world=_world(128, 64, 3, 16, PROOF_HEIGHTS_M, 7),
        pretrain_world=_world(128, 64, 2, 12, PRETRAIN_HEIGHTS_M, 1000),
        pretrain=PretrainSpec(steps=2, batch_size=2, lr=2e-4),
        lsp=LspSpec(images=24, image_size=32, epochs=1, batch_size=8),
        train=TrainSpec(epochs=2, batch_size=2, lr=2e-5, lr_step_epochs=5, tau_mid=1, max_steps_per_epoch=2),
    ),
}


# --- steps ---------------------------------------------------------------------------------------


def run_pretrain(world: Path, out: Path, spec: ProofSpec, device: str, logs: Path) -> Path:
    """``fumet-pretrain`` on the pretraining world unless ``out/depth.pt`` exists; returns ``out``."""
    if (out / "depth.pt").is_file() and (out / "encoder.pth").is_file():
        log.info("reusing pretrained depth network %s", out)
        return out
    argv = [*cli("fumet-pretrain"), "--data-path", str(world), "--split", "synth", "--out", str(out)]
    argv += [
        "--encoder",
        spec.train.encoder,
        "--width",
        str(spec.world.width),
        "--height",
        str(spec.world.height),
    ]
    argv += ["--steps", str(spec.pretrain.steps), "--batch-size", str(spec.pretrain.batch_size)]
    argv += ["--lr", str(spec.pretrain.lr), "--device", device]
    if (out / "last.pt").is_file():
        argv.append("--resume")
    _run(argv, logs / "fumet-pretrain.log")
    return out


def _run(argv: list[str], log_file: Path, threads: int | None = None) -> None:
    log.info("$ %s  (log %s)", " ".join(argv), log_file)
    log_file.parent.mkdir(parents=True, exist_ok=True)
    with log_file.open("wb") as fh:
        rc = subprocess.call(argv, stdout=fh, stderr=subprocess.STDOUT, env=child_env(threads))
    if rc != 0:
        tail = log_file.read_text(errors="replace")[-3000:]
        raise RuntimeError(f"{argv[0]} failed with exit code {rc}; last output:\n{tail}")


def train_argv(
    world: Path, out: Path, lsp: str, spec: ProofSpec, pretrained: Path, device: str, fumet: bool
) -> list[str]:
    """``fumet-train`` arguments of one proof run (baseline: ``fumet`` False)."""
    t = spec.train
    argv = [
        *cli("fumet-train"),
        "--data-path",
        str(world),
        "--split",
        "synth",
        "--lsp",
        lsp,
        "--out",
        str(out),
    ]
    argv += ["--encoder", t.encoder, "--width", str(spec.world.width), "--height", str(spec.world.height)]
    argv += ["--epochs", str(t.epochs), "--batch-size", str(t.batch_size), "--lr", str(t.lr)]
    argv += [
        "--lr-step-epochs",
        str(t.lr_step_epochs),
        "--lr-gamma",
        str(t.lr_gamma),
        "--tau-mid",
        str(t.tau_mid),
    ]
    argv += ["--seed", str(t.seed), "--num-workers", "0", "--log-every", "0", "--device", device]
    argv += ["--rig-mode", t.rig_mode]
    argv += ["--init-depth", str(pretrained / "depth.pt"), "--pretrained", str(pretrained / "encoder.pth")]
    argv += ["--pose-lr-scale", str(t.pose_lr_scale), "--freeze-depth-epochs", str(t.freeze_depth_epochs)]
    argv += ["--pose-candidates", str(t.pose_candidates)]
    if t.max_steps_per_epoch is not None:
        argv += ["--max-steps-per-epoch", str(t.max_steps_per_epoch)]
    if t.cpu_bf16:
        argv.append("--cpu-bf16")
    # Road pixels are auto-masked in the pose warm-up only, in both runs: a pose-only probe with the
    # official --disable_road_masking diverged, while auto-masking them once the depth trains let the
    # far road bend (see the README; a full run with the official handling did as well).
    argv += ["--no-road-masking", "--road-masking-epochs", str(t.road_masking_epochs)]
    if not fumet:
        argv += ["--alpha", "0", "--beta", "0"]  # plain Monodepth2 losses
    else:
        min_px = round(t.min_car_height_frac * spec.world.height)
        argv += ["--scale-losses", t.scale_losses, "--min-car-height-px", str(min_px)]
        argv.append("--scale-parameter" if t.scale_parameter else "--no-scale-parameter")
        argv.append("--skip-border-cars" if t.skip_border_cars else "--no-skip-border-cars")
        if t.scale_parameter and t.scale_calibration != "none":
            argv += ["--scale-calibration", t.scale_calibration]
    return argv


def _finished(run: Path, epochs: int) -> bool:
    metrics = run / "metrics.jsonl"
    return (
        (run / "last.pt").is_file() and metrics.is_file() and len(metrics.read_text().splitlines()) >= epochs
    )


def train_runs(
    jobs: dict[str, list[str]], runs: Path, logs: Path, epochs: int, parallel: bool
) -> dict[str, float]:
    """Run the ``fumet-train`` jobs (in parallel with one thread each, or one after the other).

    A run folder holding a finished run is reused; one holding a partial run resumes from its
    ``last.pt``. Returns each job's wall seconds.
    """
    seconds: dict[str, float] = {}
    todo = {}
    for name, argv in jobs.items():
        run = runs / name
        if _finished(run, epochs):
            log.info("reusing finished run %s", run)
            seconds[name] = 0.0
            continue
        if (run / "last.pt").is_file():
            argv = [*argv, "--resume"]
        todo[name] = argv
    if parallel and len(todo) > 1:
        t0 = time.perf_counter()
        procs = {}
        for name, argv in todo.items():
            log.info("$ %s  (log %s)", " ".join(argv), logs / f"fumet-train-{name}.log")
            fh = (logs / f"fumet-train-{name}.log").open("wb")
            procs[name] = (
                subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, env=child_env(1)),
                fh,
                t0,
            )
        # Poll rather than wait in order: a run that fails early stops the other at once instead
        # of after the other's full run.
        running = dict(procs)
        while running:
            for name, (proc, fh, start) in list(running.items()):
                rc = proc.poll()
                if rc is None:
                    continue
                fh.close()
                seconds[name] = time.perf_counter() - start
                del running[name]
                if rc != 0:
                    for p, other_fh, _ in running.values():
                        p.terminate()
                        p.wait()
                        other_fh.close()
                    tail = (logs / f"fumet-train-{name}.log").read_text(errors="replace")[-3000:]
                    raise RuntimeError(f"fumet-train {name} failed with exit code {rc}; last output:\n{tail}")
            if running:
                time.sleep(2.0)
    else:
        for name, argv in todo.items():
            t0 = time.perf_counter()
            _run(argv, logs / f"fumet-train-{name}.log")
            seconds[name] = time.perf_counter() - t0
    return seconds


def split_records(world: Path, part: str) -> list[tuple[str, int]]:
    """(sequence folder, frame) of every line of the world's ``synth`` split part."""
    lines = read_split_lines(resolve_split_dir(world, "synth"), part)
    return [(line[0], int(line[1])) for line in lines]


def _gt(world: Path, folder: str, frame: int) -> np.ndarray:
    return np.load(world / folder / "depth_gt_02" / f"{frame:010d}.npy").astype(np.float32)


def trivial_baselines(world: Path, max_depth_m: float = 80.0) -> dict[str, Any]:
    """Median-scaled metrics on the test frames of two predictions that know nothing of the image.

    ``constant``: the same depth everywhere (after median scaling every constant scores the
    same). ``mean_depth``: each pixel's mean true depth over the training frames (pixels with
    ground truth in (0, max] m), the best an image-blind predictor can learn.
    """
    train = split_records(world, "train")
    total = count = None
    for folder, frame in train:
        gt = _gt(world, folder, frame)
        ok = (gt > 1e-3) & (gt <= max_depth_m)
        total = np.where(ok, gt, 0.0) if total is None else total + np.where(ok, gt, 0.0)
        count = ok.astype(np.int64) if count is None else count + ok
    assert total is not None and count is not None
    mean_map = np.where(count > 0, total / np.maximum(count, 1), max_depth_m).astype(np.float32)
    out: dict[str, Any] = {}
    for name, pred_of in (
        ("constant", lambda gt: np.full_like(gt, 10.0)),
        ("mean_depth", lambda gt: mean_map),
    ):
        results = []
        for folder, frame in split_records(world, "test"):
            gt = _gt(world, folder, frame)
            res = evaluate_image(gt, pred_of(gt))
            if res is not None:
                results.append(res)
        summary = summarise(results)
        out[name] = {
            "abs_rel_median": summary["median_scaled"]["abs_rel"],
            "metrics": summary["median_scaled"],
        }
    return out


def oracle(
    world: Path,
    run: Path,
    lsp_url: str,
    truth: dict[str, float],
    networks: dict[str, Path] | None = None,
) -> dict[str, Any]:
    """H* from the exact depth of the training frames, with the LSP's and the true car heights.

    ``networks`` ({name: checkpoint}) also puts each trained network's depth of the same frames
    through the same bank (``benchmarks.fumet_synthetic.network_h_star``), with ``run``'s
    settings for all of them: what each network's geometry alone would give H*.
    """
    from benchmarks.fumet_synthetic import (
        load_training_frames,
        lsp_height_errors,
        network_h_star,
        oracle_geometry,
    )
    from fumet.config import TrainConfig
    from fumet.lsp_client import make_predictor

    cfg = TrainConfig.load(run / "config.json")
    cfg.data_path = str(world)
    predictor = make_predictor(lsp_url, cache_dir=run / "lsp_cache")
    assert predictor is not None
    frames = load_training_frames(cfg, predictor)
    result = oracle_geometry(frames, cfg, truth)
    nets = {name: network_h_star(ckpt, frames, cfg, truth) for name, ckpt in (networks or {}).items()}
    return {
        "rows": result["rows"],
        "depth_divisor": result["depth_divisor"],
        "networks": nets,
        "lsp_heights": lsp_height_errors(frames, cfg),
    }


def judge(result: dict[str, Any]) -> dict[str, Any]:
    """Each target with the figure it is judged on."""
    base, fumet, trivial = result["baseline"], result["fumet"], result["trivial_baselines"]
    errs = [abs(r["rel_error"]) for r in result["rigs"] if r["rel_error"] is not None]
    all_rigs = len(errs) == len(result["rigs"]) and bool(errs)
    best_trivial = min(v["abs_rel_median"] for v in trivial.values())
    return {
        "baseline_abs_rel_median_le_0p15": base["abs_rel_median"] <= BASELINE_ABS_REL_MAX,
        "baseline_beats_trivial": base["abs_rel_median"] < best_trivial,
        "fumet_beats_trivial": fumet["abs_rel_median"] < best_trivial,
        "h_star_within_5pct": all_rigs and max(errs) <= H_STAR_TOLERANCE,
        "h_star_within_2pct": all_rigs and max(errs) <= H_STAR_AIM,
        "h_star_max_abs_rel_error": max(errs) if errs else None,
        "fumet_raw_over_median": fumet["abs_rel_raw"] / fumet["abs_rel_median"],
        "fumet_raw_over_median_le_1p10": fumet["abs_rel_raw"] / fumet["abs_rel_median"]
        <= RAW_OVER_MEDIAN_MAX,
        "fumet_over_baseline_median": fumet["abs_rel_median"] / base["abs_rel_median"],
        "fumet_within_5pct_of_baseline": fumet["abs_rel_median"]
        <= FUMET_VS_BASELINE_MAX * base["abs_rel_median"],
        # bool(): a numpy bool would reach the JSON as the string "True"
        "baseline_scale_ambiguous": bool(abs(np.log(base["scale_ratio_median"])) > np.log(1.5)),
    }


# --- report --------------------------------------------------------------------------------------


def _min(seconds: float | None) -> str:
    return "–" if seconds is None else f"{seconds / 60:.1f} min"


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:+.1f} %"


def _abs_pct(v: float | None) -> str:
    """An unsigned magnitude (a largest absolute error), so no sign that could read as a direction."""
    return "–" if v is None else f"{100 * v:.1f} %"


#: What one H* covers under each ``--rig-mode`` (runs before the option recorded ``sequence``).
_RIG_UNITS = {"rig": "rig (date folder: its sequences share one camera mount)", "sequence": "sequence"}

NETWORK_LABELS = {"fumet": "FUMET", "baseline": "plain Monodepth2", "init": "pretrained init"}


def render_decomposition(r: dict[str, Any]) -> list[str]:
    """The section 'where the H* error comes from' (empty for results without network rows)."""
    nets = r["oracle"].get("networks") or {}
    if not nets:
        return []
    learned = {x["rig"]: x["rel_error"] for x in r["rigs"]}
    names = [n for n in ("fumet", "baseline", "init") if n in nets]
    header = ["rig", "true (m)", "exact depth, LSP", "exact depth, true heights"]
    header += [f"{NETWORK_LABELS[n]} depth, {src}" for n in names for src in ("true heights", "LSP")]
    header += ["learned H* (training)"]
    by_rig = {n: {x["rig"]: x for x in nets[n]["rows"]} for n in names}
    rows = []
    for x in r["oracle"]["rows"]:
        rig = x["rig"]
        row = [rig, x["true_m"], _pct(x["lsp_filtered_rel_error"]), _pct(x["true_filtered_rel_error"])]
        for n in names:
            y = by_rig[n].get(rig, {})
            row += [_pct(y.get("true_filtered_rel_error")), _pct(y.get("lsp_filtered_rel_error"))]
        rows.append([*row, _pct(learned.get(rig))])
    geo_rows = []
    for n in names:
        for rig, g in nets[n]["geometry"].items():
            ratios = [g["road_height_ratio"], g["silhouette_ratio"], g["cam_over_sil_ratio"]]
            geo_rows.append([NETWORK_LABELS[n], rig, *ratios, g["cars"]])
    geo = md_table(
        ["network", "rig", "road height", "silhouette", "(h_road/H_sil) / (H_cam/H_car)", "cars"],
        geo_rows,
    )
    band_rows = []
    for n in names:
        for kind, values in (nets[n].get("depth_ratio_by_row_band") or {}).items():
            band_rows.append([NETWORK_LABELS[n], kind, *["–" if v is None else f"{v:.2f}" for v in values]])
    n_bands = max((len(r) - 2 for r in band_rows), default=0)
    bands = md_table(["network", "pixels", *[f"rows {i + 1}/{n_bands}" for i in range(n_bands)]], band_rows)
    return [
        "## Where the H* error comes from",
        "",
        "Each trained network's depth of the same training frames (eval mode, no augmentation) through "
        "the same bank as the oracle (two epochs, outlier filter, the FUMET run's car selection), with "
        "the true car heights (the network's geometry alone) and with the LSP's. H* is scale-free, so "
        "the scale-ambiguous baseline and the pretrained initialisation can be read the same way. "
        "Error against the true camera height:",
        "",
        md_table(header, rows),
        "",
        "Geometry per rig on the cars that give samples, after per-image median alignment (1.0 is "
        "right; the last ratio is the factor by which a car's sample misses the truth, median):",
        "",
        geo,
        "",
        "Depth after per-image median alignment over the exact depth, median per band of image rows "
        "(band 1 at the top): a road bent upwards (far bands below 1) tilts "
        "the fitted plane and raises the camera height measured against it.",
        "",
        bands,
        "",
    ]


def render_markdown(r: dict[str, Any]) -> str:
    t = r["targets"]
    ok = {True: "met", False: "**MISSED**"}
    w, tr = r["world"], r["spec"]["train"]
    rigs = md_table(
        ["rig", "true camera height (m)", "learned H* (m)", "error"],
        [
            [x["rig"], x["true_camera_height_m"], x["learned_camera_height_m"], _pct(x["rel_error"])]
            for x in r["rigs"]
        ],
    )
    metrics = md_table(
        [
            "prediction",
            "AbsRel, no scaling",
            "AbsRel, median scaled",
            "median GT/pred",
            "RMSE (m), no scaling",
        ],
        [
            [
                "plain Monodepth2 (baseline)",
                r["baseline"]["abs_rel_raw"],
                r["baseline"]["abs_rel_median"],
                r["baseline"]["scale_ratio_median"],
                r["baseline"]["rmse_raw"],
            ],
            [
                "FUMET",
                r["fumet"]["abs_rel_raw"],
                r["fumet"]["abs_rel_median"],
                r["fumet"]["scale_ratio_median"],
                r["fumet"]["rmse_raw"],
            ],
            *(
                [
                    [
                        r["fumet_other_scale"]["label"],
                        r["fumet_other_scale"]["abs_rel_raw"],
                        r["fumet_other_scale"]["abs_rel_median"],
                        r["fumet_other_scale"]["scale_ratio_median"],
                        r["fumet_other_scale"]["rmse_raw"],
                    ]
                ]
                if _has_figures(r.get("fumet_other_scale"))
                else []
            ),
            [
                "trivial: constant depth",
                None,
                r["trivial_baselines"]["constant"]["abs_rel_median"],
                None,
                None,
            ],
            [
                "trivial: per-pixel mean training depth",
                None,
                r["trivial_baselines"]["mean_depth"]["abs_rel_median"],
                None,
                None,
            ],
            [
                "pretrained init (no video training)",
                r["init"]["abs_rel_raw"],
                r["init"]["abs_rel_median"],
                r["init"]["scale_ratio_median"],
                r["init"]["rmse_raw"],
            ],
        ],
    )
    diag_rows = []
    for h in r["fumet_history"]:
        d = h.get("diagnostics") or {}
        diag_rows.append(
            [
                h["epoch"],
                h["lam_cam"],
                h["rec"],
                h["aux"],
                h["cam"],
                f"{h['inliers']}/{h['cars']}",
                d.get("abs_rel_median"),
                d.get("scale_ratio"),
                d.get("road_height_ratio"),
                d.get("silhouette_ratio"),
                d.get("translation_ratio"),
            ]
        )
    diag = md_table(
        [
            "epoch",
            "lam_cam",
            "L_rec",
            "L_aux",
            "L_cam",
            "inliers/cars",
            "val AbsRel (med.)",
            "scale GT/pred",
            "road height (aligned/true)",
            "silhouettes (aligned/true)",
            "s|t| / true motion",
        ],
        diag_rows,
    )
    base_diag = [
        [
            h["epoch"],
            h["rec"],
            (h.get("diagnostics") or {}).get("abs_rel_median"),
            (h.get("diagnostics") or {}).get("scale_ratio"),
            (h.get("diagnostics") or {}).get("road_height_ratio"),
            (h.get("diagnostics") or {}).get("translation_ratio"),
        ]
        for h in r["baseline_history"]
    ]
    base_tab = md_table(
        [
            "epoch",
            "L_rec",
            "val AbsRel (med.)",
            "scale GT/pred",
            "road height (aligned/true)",
            "s|t| / true motion",
        ],
        base_diag,
    )
    oracle_rows = [
        [
            x["rig"],
            x["true_m"],
            x["lsp_filtered_m"],
            _pct(x["lsp_filtered_rel_error"]),
            x["true_filtered_m"],
            _pct(x["true_filtered_rel_error"]),
        ]
        for x in r["oracle"]["rows"]
    ]
    oracle_tab = md_table(
        ["rig", "true (m)", "H* with LSP heights (m)", "error", "H* with true heights (m)", "error"],
        oracle_rows,
    )
    decomposition = render_decomposition(r)
    lsp_cars = r["oracle"].get("lsp_heights") or {}

    lsp_tab = md_table(
        ["rig", "car-frames", "distinct true heights", "median LSP / true", "mean abs(LSP / true - 1)"],
        [
            [rig, e["cars"], e["distinct_heights"],
             "–" if e["median_ratio"] is None else f"{e['median_ratio']:.3f}",
             "–" if e["mean_abs_rel"] is None else f"{100 * e['mean_abs_rel']:.1f} %"]
            for rig, e in lsp_cars.items()
        ],
    )  # fmt: skip
    lsp_section = (
        [
            "The LSP's heights on the same cars (those that may give samples), against the truth: its "
            "bias per rig (median ratio) goes straight into H*; the same car is seen in many frames, so "
            "a rig's cars are far fewer than its car-frames.",
            "",
            lsp_tab,
            "",
        ]
        if lsp_cars
        else []
    )
    secs = r["seconds"]
    sc = r.get("stage_compute_s", {})
    heights = ", ".join(f"{h:g}" for h in w["camera_heights_m"])
    pre_heights = ", ".join(f"{h:g}" for h in r["pretrain_world"]["camera_heights_m"])
    stages = ", ".join(f"{k} {secs.get(k, 0):.0f} s" for k in ("render", "pretrain", "lsp", "train", "eval"))
    lines = [
        "# FUMET proof: metric depth from plain driving video on the synthetic world",
        "",
        f"Machine: {r['machine']}; device `{r['device']}`; load average at start "
        f"{r['load_average'][0]:.2f}. Wall time {r['wall_s'] / 60:.1f} min ({stages}; stages already "
        f"done in `{r['out']}` are reused and count 0). When they ran: pretraining "
        f"{_min(sc.get('pretrain'))}, training epochs {_min(sc.get('train_baseline_epochs'))}"
        f" (baseline) and {_min(sc.get('train_fumet_epochs'))} (FUMET), the two runs side by "
        "side on one core each.",
        "",
        *[line for note in r.get("notes", []) for line in (f"Note: {note}", "")],
        f"Proof world `{w['path']}`: {w['sequences']} sequences x {w['frames']} frames at "
        f"{w['width']}x{w['height']}, 2x2 supersampled, camera heights {heights} m, seed {w['seed']}; "
        f"{r['split']['train_frames']} training and {r['split']['test_frames']} test frames (test = chunks "
        "across every sequence, each frame with cars, never trained on). Pretraining world: seed "
        f"{r['pretrain_world']['seed']}, heights {pre_heights} m.",
        "Route: depth network pretrained with a scale-invariant loss on the pretraining world "
        f"({r['spec']['pretrain']['steps']} steps), then Monodepth2 {tr['encoder']} trained "
        f"{tr['epochs']} epochs, batch {tr['batch_size']}, lr {tr['lr']:g} (x{tr['lr_gamma']:g} after "
        f"epoch {tr['lr_step_epochs']}), pose lr x{tr['pose_lr_scale']:g}, the first "
        f"{tr['freeze_depth_epochs']} epoch(s) training the pose only"
        + (
            f" ({tr['pose_candidates']} pose networks competing in the first, lowest photometric loss kept)"
            if tr.get("pose_candidates", 1) > 1
            else ""
        )
        + ", road pixels auto-masked in the first "
        f"{tr.get('road_masking_epochs', 0)} epoch(s) only (official afterwards), tau_mid {tr['tau_mid']}, "
        f"one H* per {_RIG_UNITS[tr.get('rig_mode', 'sequence')]}, "
        "twice from "
        f"the same initialisation and seed"
        + (", forward pass in bf16 autocast (`--cpu-bf16`)" if tr.get("cpu_bf16") else ", fp32")
        + f". LSP `{r['lsp_model']}` over HTTP{_lsp_recipe(r)}.",
        "",
        "## Learned camera heights (FUMET)",
        "",
        rigs,
        "",
        "![H* per epoch](h_star.png)",
        "",
        "## Depth on the test frames",
        "",
        metrics,
        "",
        *_other_scale_val_lines(r.get("fumet_other_scale")),
        "## Targets",
        "",
        f"- Plain Monodepth2 median-scaled AbsRel <= {BASELINE_ABS_REL_MAX}: "
        f"{ok[t['baseline_abs_rel_median_le_0p15']]} ({r['baseline']['abs_rel_median']:.3f}).",
        f"- Both networks beat both trivial predictions: baseline {ok[t['baseline_beats_trivial']]}, "
        f"FUMET {ok[t['fumet_beats_trivial']]}.",
        f"- FUMET H* within 5 % of the truth for every rig: {ok[t['h_star_within_5pct']]} (largest "
        f"|error| {_abs_pct(t['h_star_max_abs_rel_error'])}; 2 % aim: {ok[t['h_star_within_2pct']]}).",
        f"- FUMET AbsRel without scaling <= {RAW_OVER_MEDIAN_MAX}x with median scaling: "
        f"{ok[t['fumet_raw_over_median_le_1p10']]} ({t['fumet_raw_over_median']:.3f}x).",
        "- FUMET median-scaled AbsRel within 5 % of the baseline's: "
        f"{ok[t['fumet_within_5pct_of_baseline']]} ({t['fumet_over_baseline_median']:.3f}x).",
        "- The baseline stays scale-ambiguous (median GT/pred far from 1): "
        f"{ok[t['baseline_scale_ambiguous']]} ({r['baseline']['scale_ratio_median']:.2f}).",
        "",
        "## Per-epoch diagnostics",
        "",
        "Pose warm-up (epoch 1, depth frozen; L_rec over the epoch's second half): "
        + pose_warmup_sentence("FUMET", pose_warmup(r["fumet_history"]))
        + "; "
        + pose_warmup_sentence("baseline", pose_warmup(r["baseline_history"]))
        + ".",
        "",
        "FUMET (val frames, after per-frame median alignment; 1.0 is right):",
        "",
        diag,
        "",
        "Baseline:",
        "",
        base_tab,
        "",
        "## Oracle: the scale pipeline on exact geometry",
        "",
        f"H* from the exact depth of the training frames divided by {r['oracle']['depth_divisor']:g} (no "
        "metric unit), through the trainer's Silhouette Projector, outlier filter and bank (two epochs): "
        "what the LSP's heights alone allow.",
        "",
        oracle_tab,
        "",
        *lsp_section,
        *decomposition,
        "Reproduce the AbsRel figures: "
        f"`fumet-eval --data-path {r['out']}/{w['path']} --checkpoint {r['out']}/{r['fumet']['checkpoint']} "
        "--split synth --part test` (and the same with the baseline's checkpoint).",
    ]
    return "\n".join(lines) + "\n"


# --- ablation of the differences from the official code ---------------------------------------

ABLATIONS: dict[str, tuple[str, list[str]]] = {
    "proof": ("the proof's FUMET settings (reference)", []),
    "official_scale_losses": (
        "L_cam and L_aux per pixel on the network (official)",
        ["--scale-losses", "per-pixel", "--no-scale-parameter"],
    ),
    "no_scale_parameter": (
        "global L_cam and L_aux on the network, no scale parameter",
        ["--no-scale-parameter"],
    ),
    "all_cars": (
        "every car gives samples and L_aux (official)",
        ["--min-car-height-px", "0", "--no-skip-border-cars"],
    ),
    # L_aux's normalisation exists in the per-pixel form only: compare with official_scale_losses.
    "aux_cars": (
        "per-pixel L_cam and L_aux, L_aux averaged over cars only (ours; vs the official per-pixel row)",
        ["--scale-losses", "per-pixel", "--no-scale-parameter", "--aux-normalisation", "cars"],
    ),
    "first_update_0": ("first epoch's samples kept in H* (ours)", ["--first-update-epoch", "0"]),
    "official_road": (
        "road pixels never auto-masked, warm-up included (official)",
        ["--road-masking-epochs", "0"],
    ),
    "road_masked": ("road pixels auto-masked in every epoch (Monodepth2's rule)", ["--road-masking"]),
    "cpu_bf16": ("bf16 autocast of the forward pass on the CPU (ours)", ["--cpu-bf16"]),
    "top_silhouette": ("Silhouette Projector from the road plane (ours; diverged)", ["--silhouette", "top"]),
    # Not differences: the reference again with other seeds, the spread the other rows must beat.
    "next_seed": ("the reference with the next training seed (run-to-run spread)", ["--seed", "<seed + 1>"]),
    "third_seed": ("the reference with the seed after that (run-to-run spread)", ["--seed", "<seed + 2>"]),
}

# The rows that repeat the reference with another seed: their offset from the spec's seed.
SEED_ROWS = {"next_seed": 1, "third_seed": 2}


def ablation_flags(name: str, spec: ProofSpec) -> list[str]:
    """The ``fumet-train`` flags of one ablation row (a seed row: the spec's seed + its offset)."""
    if name in SEED_ROWS:
        return ["--seed", str(spec.train.seed + SEED_ROWS[name])]
    return list(ABLATIONS[name][1])


def selected_ablations(only: list[str] | None) -> dict[str, tuple[str, list[str]]]:
    """The rows of ``ABLATIONS`` to run: all, or the reference and ``only`` (unknown names: ValueError)."""
    if only is None:
        return dict(ABLATIONS)
    unknown = sorted(set(only) - set(ABLATIONS))
    if unknown:
        raise ValueError(f"--ablation-only: unknown rows {', '.join(unknown)}; known: {', '.join(ABLATIONS)}")
    return {name: row for name, row in ABLATIONS.items() if name == "proof" or name in only}


def skipped_ablations(device: str) -> dict[str, str]:
    """Rows that cannot measure their option on this machine, each with the reason."""
    from fumet.train import cpu_has_native_bf16

    if device == "cpu" and not cpu_has_native_bf16():
        return {"cpu_bf16": "this CPU has no AMX or AVX-512 BF16, so `--cpu-bf16` trains in fp32: the row "
                "would repeat the reference"}  # fmt: skip
    return {}


def run_ablations(args: argparse.Namespace, spec: ProofSpec, out: Path) -> dict[str, Any]:
    """FUMET once per option of ``ABLATIONS``, same init, seed and budget; returns the table's data.

    Needs the proof's worlds, pretrained network, LSP and FUMET run (for its LSP cache); with
    ``--ablation-steps`` every run (the reference included) is capped to that many steps an epoch.
    At the full budget the reference row is the proof's own FUMET run (the same arguments), not a
    second copy of it. The reference and the seed rows (``SEED_ROWS``) also get a plain Monodepth2
    run of their own seed and budget (at the full budget the reference's is the proof's baseline),
    so that FUMET's geometry cost (its median-scaled AbsRel over the baseline's) is read per seed.
    """
    logs, world, pretrained = out / "logs", out / "world", out / "pretrain"
    spec = replace(spec, train=replace(spec.train, max_steps_per_epoch=args.ablation_steps))
    ablations = selected_ablations(getattr(args, "ablation_only", None))
    skipped = {k: v for k, v in skipped_ablations(args.device).items() if k in ablations}
    ablations = {k: v for k, v in ablations.items() if k not in skipped}
    lsp_model = args.lsp_model.resolve() if args.lsp_model is not None else out / "lsp" / "lsp.onnx"
    cache = out / "runs" / "fumet" / "lsp_cache"
    runs = out / "ablation"
    runs.mkdir(parents=True, exist_ok=True)
    truth = true_camera_heights(world, spec.train.rig_mode)
    t0 = time.perf_counter()
    run_dirs = {name: runs / name for name in ablations}
    baseline_dirs = {name: runs / f"{name}_baseline" for name in ("proof", *SEED_ROWS) if name in ablations}
    full_budget = args.ablation_steps is None
    if full_budget and _finished(out / "runs" / "fumet", spec.train.epochs):
        run_dirs["proof"] = out / "runs" / "fumet"
    if full_budget and _finished(out / "runs" / "baseline", spec.train.epochs) and "proof" in baseline_dirs:
        baseline_dirs["proof"] = out / "runs" / "baseline"
    with LspService(lsp_model, logs / "lsp-serve-ablation.log", threads=1) as service:
        jobs = {
            name: [
                *train_argv(world, run_dirs[name], service.url, spec, pretrained, args.device, fumet=True),
                "--lsp-cache",
                str(cache),
                *ablation_flags(name, spec),
            ]
            for name in ablations
            if run_dirs[name].parent == runs
        }
        for name, run_dir in baseline_dirs.items():
            if run_dir.parent == runs:
                seed = ablation_flags(name, spec) if name in SEED_ROWS else []
                argv = train_argv(world, run_dir, service.url, spec, pretrained, args.device, fumet=False)
                jobs[run_dir.name] = [*argv, *seed]
        train_runs(jobs, runs, logs, spec.train.epochs, parallel=args.device == "cpu")
    rows = []
    for name, (label, _) in ablations.items():
        run_dir = run_dirs[name]
        ev = evaluate_depth(world, run_dir / "last.pt", runs / f"eval_{name}", logs)
        baseline = None
        if name in baseline_dirs:
            bev = evaluate_depth(world, baseline_dirs[name] / "last.pt", runs / f"eval_{name}_baseline", logs)
            baseline = {
                "run": str(baseline_dirs[name].relative_to(out)),
                **_eval_summary(bev, baseline_dirs[name] / "last.pt", out),
                "pose_warmup": pose_warmup(fumet_history(baseline_dirs[name])),
            }
        # The reference's settings (its seed rows too): the other scale, on val and test frames.
        other = None
        if name == "proof" or name in SEED_ROWS:
            tag = "" if run_dir == out / "runs" / "fumet" else f"_{name}"
            other = fumet_at_other_scale(world, run_dir, out, logs, spec, tag=tag)
        history = fumet_history(run_dir)
        learned = history[-1]["camera_height_m"]
        heights = camera_height_rows(learned, truth)
        errs = [r["rel_error"] for r in heights]
        rows.append(
            {
                "variant": name,
                "label": label,
                "flags": " ".join(ablation_flags(name, spec)) or "(none)",
                "run": str(run_dir.relative_to(out)),
                "h_star_rel_errors": errs,
                "h_star_max_abs_rel_error": max((abs(e) for e in errs if e is not None), default=None),
                **_eval_summary(ev, run_dir / "last.pt", out),
                "baseline": baseline,
                "other_scale": other,
                "pose_warmup": pose_warmup(history),
            }
        )
    proof_json = out / "fumet_proof.json"
    trivial = None
    if proof_json.is_file():  # the proof writes it before its ablations run
        baselines = json.loads(proof_json.read_text()).get("trivial_baselines") or {}
        trivial = {name: b["abs_rel_median"] for name, b in baselines.items()} or None
    return {
        "rows": rows,
        "trivial_abs_rel_median": trivial,
        "skipped": skipped,
        "rigs": sorted(truth),
        "steps_per_epoch_cap": args.ablation_steps,
        "epochs": spec.train.epochs,
        "wall_s": time.perf_counter() - t0,
        "machine": machine_description(),
    }


def _seed_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The reference and the rows that repeat it with another seed, in table order."""
    return [r for r in rows if r["variant"] == "proof" or r["variant"] in SEED_ROWS]


def learned_something(row: dict[str, Any], trivial: dict[str, float] | None) -> bool:
    """Whether a run's median-scaled AbsRel beats every trivial prediction (``trivial``: their
    median-scaled AbsRel by name; None: not known, so every run counts)."""
    return trivial is None or row["abs_rel_median"] < min(trivial.values())


def _learned_nothing(rows: list[dict[str, Any]], trivial: dict[str, float] | None) -> str:
    """The clause naming the seed rows that beat no trivial prediction ('' when none)."""
    failed = [r for r in _seed_rows(rows) if not learned_something(r, trivial)]
    if not failed or trivial is None:
        return ""
    names = ", ".join(f"`{r['variant']}` ({r['abs_rel_median']:.3f})" for r in failed)
    return (
        "learned nothing (median-scaled AbsRel not below a trivial prediction's "
        f"{min(trivial.values()):.3f}): {names}"
    )


def seed_spread(
    rows: list[dict[str, Any]], trivial: dict[str, float] | None = None
) -> dict[str, float] | None:
    """How far the reference and its seed twins (``SEED_ROWS``) differ: the noise floor of one-seed rows.

    Returns the largest per-rig range (max - min over the seeds) of the H* errors, over the rigs
    that learned an H* in at least two of them, and the range of the median-scaled AbsRel; None
    without the reference and a twin, or without such a rig. Seeds that learned nothing
    (``learned_something``) are left out: a collapse is not run-to-run spread.
    """
    seeds = [r for r in _seed_rows(rows) if learned_something(r, trivial)]
    if len(seeds) < 2 or seeds[0]["variant"] != "proof":
        return None
    ranges = []
    for errs in zip(*(r["h_star_rel_errors"] for r in seeds), strict=True):
        learned = [e for e in errs if e is not None]
        if len(learned) >= 2:
            ranges.append(max(learned) - min(learned))
    if not ranges:
        return None
    abs_rel = [r["abs_rel_median"] for r in seeds]
    return {"h_star_max_abs_diff": max(ranges), "abs_rel_median_abs_diff": max(abs_rel) - min(abs_rel)}


def seed_spread_sentence(rows: list[dict[str, Any]], trivial: dict[str, float] | None = None) -> str:
    spread = seed_spread(rows, trivial)
    failed = _learned_nothing(rows, trivial)
    tail = f" (Left out of the spread, as they {failed}.)" if failed else ""
    if spread is None:
        return (
            "One seed each: differences below the run-to-run spread (unmeasured here) are not evidence."
            + tail
        )
    n = sum(learned_something(r, trivial) for r in _seed_rows(rows))
    return (
        f"One seed each; the reference's settings with {n} seeds differ by up to "
        f"{100 * spread['h_star_max_abs_diff']:.1f} points of H* error on a rig and by "
        f"{spread['abs_rel_median_abs_diff']:.3f} in median-scaled AbsRel: a row that differs from the "
        "reference by less than that is not evidence." + tail
    )


def seed_summary_sentence(
    rows: list[dict[str, Any]], raw_over_median_target: float = 1.10, trivial: dict[str, float] | None = None
) -> str:
    """The reference's settings over its seeds, the figures a reader checks for "reliably": each
    seed's largest |H* error|, raw / median AbsRel (and how many meet the target: a seed that
    learned nothing never does, whatever its ratio) and FUMET's cost over its own baseline (none
    where that baseline learned nothing). Empty with fewer than two seeds."""
    seeds = _seed_rows(rows)
    if len(seeds) < 2:
        return ""
    ratios = [r["abs_rel_raw"] / r["abs_rel_median"] for r in seeds]
    met = sum(
        x <= raw_over_median_target and learned_something(r, trivial)
        for x, r in zip(ratios, seeds, strict=True)
    )

    def cost(r: dict[str, Any]) -> str:
        if not r.get("baseline"):
            return "–"
        if not learned_something(r["baseline"], trivial):
            return "– (its baseline learned nothing)"
        return f"{r['abs_rel_median'] / r['baseline']['abs_rel_median']:.3f}"

    names = ", ".join(f"`{r['variant']}`" for r in seeds)
    worst = " / ".join(_abs_pct(r["h_star_max_abs_rel_error"]) for r in seeds)
    failed = _learned_nothing(rows, trivial)
    return (
        f"The reference's settings over {len(seeds)} seeds ({names}): largest |H* error| {worst}; "
        f"raw / median AbsRel {' / '.join(f'{x:.3f}' for x in ratios)} (at most "
        f"{raw_over_median_target:.2f} in {met} of {len(seeds)}); FUMET's cost over the same seed's "
        f"baseline {' / '.join(cost(r) for r in seeds)}." + (f" Seeds that {failed}." if failed else "")
    )


def pose_warmup(history: list[dict[str, Any]]) -> dict[str, Any] | None:
    """A run's pose-only first epoch: the pose candidates' tally (``--pose-candidates``; None for
    one) and the pose's translation against the true motion after it (None without diagnostics)."""
    if not history:
        return None
    first = history[0]
    return {
        "candidates": first.get("pose_candidates"),
        "translation_ratio": (first.get("diagnostics") or {}).get("translation_ratio"),
        "rec": first.get("rec"),
    }


def pose_warmup_sentence(name: str, warmup: dict[str, Any] | None) -> str:
    """One run's warm-up in words: candidates' photometric losses, the one kept, its translation."""
    if not warmup:
        return f"{name}: no warm-up record"
    ratio = warmup.get("translation_ratio")
    moved = f"s|t| / true motion {ratio:.2f} after it" if ratio is not None else "no translation diagnostic"
    tally = warmup.get("candidates")
    if not tally:
        return f"{name}: one pose network, {moved}"
    losses = " / ".join(f"{x:.4f}" for x in tally["rec"])
    return f"{name}: candidates' L_rec {losses}, kept {tally['kept']}, {moved}"


def other_scale_table(rows: list[dict[str, Any]]) -> list[str]:
    """The reference's settings per seed at the judged scale and at the other one (the inference
    refit, ``fumet_at_other_scale``), on the val frames (where a choice belongs) and the test frames."""
    seeds = [
        r for r in _seed_rows(rows) if _has_figures(r.get("other_scale")) and r["other_scale"].get("val")
    ]
    refused = [
        f"`{r['variant']}` has no other scale: `fumet-calibrate` refused ({r['other_scale']['refused']})."
        for r in _seed_rows(rows)
        if (r.get("other_scale") or {}).get("refused")
    ]
    if not seeds:
        return [line for note in refused for line in (note, "")]

    def ratio(e: dict[str, Any]) -> str:
        return f"{e['abs_rel_raw'] / e['abs_rel_median']:.3f} ({e['scale_ratio_median']:.3f})"

    table = md_table(
        ["seed row", "val: judged scale", "val: other scale", "test: judged scale", "test: other scale"],
        [
            [
                r["variant"],
                ratio(r["other_scale"]["val"]["judged"]),
                ratio(r["other_scale"]["val"]["other"]),
                ratio(r),
                ratio(r["other_scale"]),
            ]
            for r in seeds
        ],
    )
    return [
        f"Raw / median-scaled AbsRel (median GT/pred in brackets) per seed at the scale the proof judges "
        f"and at the other one ({seeds[0]['other_scale']['label']}); a choice between them belongs to the "
        "val columns, the test columns report it:",
        "",
        table,
        "",
        *[line for note in refused for line in (note, "")],
    ]


def warmup_lines(rows: list[dict[str, Any]]) -> list[str]:
    """The seed rows' pose warm-ups (FUMET and the same seed's baseline), one bullet each."""
    bullets = [
        f"- `{r['variant']}`: "
        + pose_warmup_sentence("FUMET", r.get("pose_warmup"))
        + "; "
        + pose_warmup_sentence("baseline", (r.get("baseline") or {}).get("pose_warmup"))
        for r in _seed_rows(rows)
        if r.get("pose_warmup") or (r.get("baseline") or {}).get("pose_warmup")
    ]
    if not bullets:
        return []
    return [
        "Pose warm-up per seed (epoch 1, depth frozen; L_rec over the epoch's second half):",
        "",
        *bullets,
        "",
    ]


def render_ablation(data: dict[str, Any]) -> str:
    summary = seed_summary_sentence(data["rows"], trivial=data.get("trivial_abs_rel_median"))
    cap = data["steps_per_epoch_cap"]
    budget = f"{data['epochs']} epochs" + (f" of at most {cap} steps" if cap else "")
    table = md_table(
        [
            "variant",
            "flags",
            "H* error per rig",
            "largest |H* error|",
            "AbsRel raw",
            "AbsRel median",
            "raw / median",
            "median GT/pred",
            "AbsRel median / same seed's baseline",
        ],
        [
            [
                r["label"],
                f"`{r['flags']}`",
                " / ".join(_pct(e) for e in r["h_star_rel_errors"]),
                _abs_pct(r["h_star_max_abs_rel_error"]),
                r["abs_rel_raw"],
                r["abs_rel_median"],
                r["abs_rel_raw"] / r["abs_rel_median"],
                r["scale_ratio_median"],
                f"{r['abs_rel_median'] / r['baseline']['abs_rel_median']:.3f} "
                f"({r['baseline']['abs_rel_median']:.3f})"
                if r.get("baseline")
                else "–",
            ]
            for r in data["rows"]
        ],
    )
    skipped = [f"Not run: `{name}`: {why}." for name, why in data.get("skipped", {}).items()]
    return (
        "\n".join(
            [
                "# FUMET: where we differ from the official code, measured",
                "",
                f"Machine: {data['machine']}. Each row is one FUMET run from the proof's "
                f"initialisation and seed ({budget}), changing one setting of the reference (the "
                "proof's settings; each row's label says whether its setting is the official form or "
                "ours); evaluated on the proof world's test frames. Wall time "
                f"{data['wall_s'] / 60:.1f} min (runs already finished are reused and count 0). "
                + seed_spread_sentence(data["rows"], data.get("trivial_abs_rel_median")),
                "",
                *[line for note in data.get("notes", []) for line in (f"Note: {note}", "")],
                table,
                "",
                "The last column is FUMET's cost to geometry: its median-scaled AbsRel over that of plain "
                "Monodepth2 trained from the same initialisation, seed and budget (in brackets; the target "
                "is at most 1.05).",
                "",
                *([summary, ""] if summary else []),
                *warmup_lines(data["rows"]),
                *other_scale_table(data["rows"]),
                *[line for note in skipped for line in (note, "")],
            ]
        )
        + "\n"
    )


# --- the run -------------------------------------------------------------------------------------


def build_spec(args: argparse.Namespace) -> ProofSpec:
    spec = PRESETS[args.preset]
    train = spec.train
    if args.epochs is not None:
        train = replace(train, epochs=args.epochs, lr_step_epochs=max(1, args.epochs - 1))
    if args.max_steps_per_epoch is not None:
        train = replace(train, max_steps_per_epoch=args.max_steps_per_epoch)
    if getattr(args, "cpu_bf16", False):
        train = replace(train, cpu_bf16=True)
    if getattr(args, "rig_mode", None) is not None:
        train = replace(train, rig_mode=args.rig_mode)
    if getattr(args, "seed", None) is not None:
        train = replace(train, seed=args.seed)
    return replace(spec, train=train)


def _eval_summary(ev: dict[str, Any], checkpoint: Path, out: Path) -> dict[str, Any]:
    return {
        "abs_rel_raw": ev["raw"]["abs_rel"],
        "abs_rel_median": ev["median_scaled"]["abs_rel"],
        "rmse_raw": ev["raw"]["rmse"],
        "scale_ratio_median": ev["scale_ratio_median"],
        "metrics_raw": ev["raw"],
        "metrics_median": ev["median_scaled"],
        "n_images": ev["n_images"],
        "checkpoint": str(checkpoint.relative_to(out)) if checkpoint.is_relative_to(out) else str(checkpoint),
    }


def _has_figures(other: dict[str, Any] | None) -> bool:
    """Whether an other-scale entry (``fumet_at_other_scale``) holds an evaluation."""
    return other is not None and "abs_rel_raw" in other


def _other_scale_val_lines(other: dict[str, Any] | None) -> list[str]:
    """The report's line on the val frames: FUMET at the judged scale and at the other one."""
    if other is None:
        return []
    if other.get("refused"):
        return [f"{other['label']}: none, `fumet-calibrate` refused ({other['refused']}).", ""]
    if not _has_figures(other) or not other.get("val"):
        return []
    val, label = other["val"], other["label"]

    def fig(e: dict[str, Any]) -> str:
        ratio = e["abs_rel_raw"] / e["abs_rel_median"]
        return f"AbsRel {e['abs_rel_raw']:.3f} raw / {e['abs_rel_median']:.3f} median scaled ({ratio:.3f}x)"

    return [
        f"On the {val['judged']['n_images']} val frames (where a choice between the two scales may be made; "
        f"the test rows above only report it): FUMET {fig(val['judged'])}, median GT/pred "
        f"{val['judged']['scale_ratio_median']:.3f}; {label} {fig(val['other'])}, median GT/pred "
        f"{val['other']['scale_ratio_median']:.3f}.",
        "",
    ]


def fumet_at_other_scale(
    world: Path, run: Path, out: Path, logs: Path, spec: ProofSpec, tag: str = ""
) -> dict[str, Any] | None:
    """The FUMET network at the scale the proof does not judge: with ``--scale-calibration inference``
    its trained scale, else ``fumet-calibrate``'s inference refit (a copy beside ``last.pt``); None
    without ``--scale-parameter``.

    Both scales are also evaluated on the world's val frames (``val``: the judged one and the other
    one): a choice between them belongs there, the test figures only report it. When
    ``fumet-calibrate`` refuses (a collapsed run has no road to refit on), ``{label, refused}``.
    ``tag`` goes into the evaluation folders' names (``out/eval_*{tag}``), one per run evaluated."""
    if not spec.train.scale_parameter:
        return None
    ckpt = run / "last.pt"
    if has_inference_scale(ckpt):
        other_extra: tuple[str, ...] = ("--metric-scale", "trained")
        other_ckpt, name = ckpt, "fumet_trained_scale"
        label = "FUMET at its trained scale (no inference refit)"
    else:
        other_extra, other_ckpt, name = (), run / "last_inference_refit.pt", "fumet_inference_refit"
        label = "FUMET after `fumet-calibrate` (inference refit)"
        if not other_ckpt.is_file():
            try:
                run_cli(
                    ["fumet-calibrate", "--checkpoint", str(ckpt), "--out", str(other_ckpt)],
                    logs / f"fumet-calibrate{tag}.log",
                )
            except RuntimeError as exc:  # a run whose geometry collapsed has no road to refit on
                lines = [line for line in str(exc).splitlines() if "error:" in line] or [str(exc)]
                log.warning("no inference refit of %s: %s", ckpt, lines[-1])
                reason = lines[-1].split("(--debug")[0].strip()  # the CLI's one-line error, without its hint
                return {"label": label, "refused": reason}
    ev = evaluate_depth(world, other_ckpt, out / f"eval_{name}{tag}", logs, extra=other_extra)
    val = {
        "judged": evaluate_depth(world, ckpt, out / f"eval_fumet_val{tag}", logs, part="val"),
        "other": evaluate_depth(
            world, other_ckpt, out / f"eval_{name}_val{tag}", logs, part="val", extra=other_extra
        ),
    }
    return {
        "label": label,
        **_eval_summary(ev, other_ckpt, out),
        "val": {
            k: {key: v for key, v in _eval_summary(e, other_ckpt, out).items() if key in _VAL_KEYS}
            for k, e in val.items()
        },
    }


# What the report keeps of a val-frame evaluation.
_VAL_KEYS = ("abs_rel_raw", "abs_rel_median", "scale_ratio_median", "n_images")


def has_inference_scale(checkpoint: Path) -> bool:
    """Whether a ``fumet-train`` checkpoint carries a ``--scale-calibration`` refit of its scale."""
    import torch

    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    return ckpt.get("inference_log_scale") is not None


def init_checkpoint(pretrained: Path, run: Path, out: Path) -> Path:
    """A ``fumet-train``-format checkpoint of the pretrained depth network (for ``fumet-eval``)."""
    import torch

    from fumet.config import TrainConfig

    path = out / "runs" / "init.pt"
    if path.is_file():
        return path
    cfg = TrainConfig.load(run / "config.json")
    depth = torch.load(pretrained / "depth.pt", map_location="cpu", weights_only=False)["depth"]
    torch.save({"config": cfg.to_dict(), "depth": depth, "format": "fumet-pretrain-init"}, path)
    return path


def lsp_identity(onnx_path: Path) -> dict[str, Any]:
    """What an exported LSP says about itself (``lsp-export``'s metadata): name, backbone, input
    size, weights version and training-config hash, so a report names the model it used."""
    import onnxruntime as ort

    meta = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"]).get_modelmeta()
    props = meta.custom_metadata_map
    keys = ("name", "backbone", "input_size", "version", "config_hash")
    return {k: props[k] for k in keys if k in props}


def _lsp_recipe(r: dict[str, Any]) -> str:
    """How the proof's LSP was trained, or what a given one (``--lsp-model``) says it is."""
    lsp = r.get("spec", {}).get("lsp")
    if r.get("lsp_given"):
        ident = r.get("lsp_identity") or {}
        if not ident:
            return ""
        return (
            f" (given: {ident.get('backbone', '?')} at {ident.get('input_size', '?')} px, "
            f"weights version {ident.get('version', '?')}, training config {ident.get('config_hash', '?')})"
        )
    if not lsp or "lr" not in lsp:
        return ""
    augment = "the paper's augmentations" if lsp["augment"] else "no augmentations"
    return (
        f" (trained here: {lsp['images']} `lsp-synth` photos, {lsp['backbone']} from random weights at "
        f"{lsp['image_size']} px, {lsp['epochs']} epochs, batch {lsp['batch_size']}, lr {lsp['lr']:g} -> "
        f"{lsp['lr_end']:g}, {augment})"
    )


def run(args: argparse.Namespace) -> dict[str, Any]:
    t_start = time.perf_counter()
    spec = build_spec(args)
    out: Path = args.out.resolve()
    logs, runs = out / "logs", out / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()
    seconds: dict[str, float] = {}

    t0 = time.perf_counter()
    # Rendering is the one stage that parallelises over processes; every core helps.
    workers = os.cpu_count() or 1
    pre_world = make_world(out / "pretrain_world", spec.pretrain_world, logs, workers=workers)
    world = make_world(out / "world", spec.world, logs, workers=workers)
    seconds["render"] = time.perf_counter() - t0
    truth = true_camera_heights(world, spec.train.rig_mode)

    t0 = time.perf_counter()
    pretrained = run_pretrain(pre_world, out / "pretrain", spec, args.device, logs)
    seconds["pretrain"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    if args.lsp_model is not None:
        lsp_model = args.lsp_model.resolve()
    else:
        lsp_model, _ = make_lsp(out / "lsp", replace(spec.lsp, seed=spec.train.seed), logs, workers=workers)
    seconds["lsp"] = time.perf_counter() - t0

    with LspService(lsp_model, logs / "lsp-serve.log", threads=1) as service:
        t0 = time.perf_counter()
        jobs = {
            name: train_argv(
                world, runs / name, service.url, spec, pretrained, args.device, fumet=name == "fumet"
            )
            for name in ("baseline", "fumet")
        }
        train_s = train_runs(jobs, runs, logs, spec.train.epochs, parallel=args.device == "cpu")
        seconds["train"] = time.perf_counter() - t0
        seconds.update({f"train_{k}": v for k, v in train_s.items()})
        t0 = time.perf_counter()
        init_ckpt = init_checkpoint(pretrained, runs / "baseline", out)
        nets = {name: runs / name / "last.pt" for name in jobs} | {"init": init_ckpt}
        oracle_result = oracle(world, runs / "fumet", service.url, truth, nets)
        seconds["oracle"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    evals = {
        name: evaluate_depth(world, runs / name / "last.pt", out / f"eval_{name}", logs) for name in jobs
    }
    evals["init"] = evaluate_depth(world, init_ckpt, out / "eval_init", logs)
    other_scale = fumet_at_other_scale(world, runs / "fumet", out, logs, spec)
    trivial = trivial_baselines(world)
    seconds["eval"] = time.perf_counter() - t0

    history = fumet_history(runs / "fumet")
    learned = history[-1]["camera_height_m"] if history else {}
    rigs = [
        {
            "rig": row["rig"],
            "true_camera_height_m": row["true_m"],
            "learned_camera_height_m": row["learned_m"],
            "rel_error": row["rel_error"],
        }
        for row in camera_height_rows(learned, truth)
    ]
    plot_h_star(history, truth, out / "h_star.png")
    result: dict[str, Any] = {
        "out": str(out),
        "rigs": rigs,
        "fumet": _eval_summary(evals["fumet"], runs / "fumet" / "last.pt", out),
        "baseline": _eval_summary(evals["baseline"], runs / "baseline" / "last.pt", out),
        "init": _eval_summary(evals["init"], init_ckpt, out),
        "fumet_other_scale": other_scale,
        "trivial_baselines": trivial,
        "world": {**asdict(spec.world), "path": str((out / "world").relative_to(out))},
        "pretrain_world": {
            **asdict(spec.pretrain_world),
            "path": str((out / "pretrain_world").relative_to(out)),
        },
        "split": {
            "name": "synth",
            "part": "test",
            "train_frames": len(split_records(world, "train")),
            "test_frames": len(split_records(world, "test")),
        },
        "spec": {"preset": args.preset, **asdict(spec)},
        "device": args.device,
        "machine": machine_description(),
        "load_average": list(load),
        "lsp_model": str(lsp_model),
        "lsp_given": args.lsp_model is not None,
        "lsp_identity": lsp_identity(lsp_model),
        "oracle": oracle_result,
        "fumet_history": history,
        "baseline_history": fumet_history(runs / "baseline"),
        "seconds": seconds,
        "wall_s": time.perf_counter() - t_start,
        "h_star_png": "h_star.png",
    }
    result["stage_compute_s"] = stage_compute_seconds(out)
    result["targets"] = judge(result)
    return result


def stage_compute_seconds(out: Path) -> dict[str, float | None]:
    """Seconds the reused stages took when they ran, read from their own logs (None if unknown)."""

    def last_json(path: Path) -> dict[str, Any] | None:
        lines = path.read_text().splitlines() if path.is_file() else []
        return json.loads(lines[-1]) if lines else None

    pre = last_json(out / "pretrain" / "metrics.jsonl")
    seconds: dict[str, float | None] = {"pretrain": pre["elapsed_s"] if pre else None}
    for name in ("baseline", "fumet"):
        hist = fumet_history(out / "runs" / name) if (out / "runs" / name / "metrics.jsonl").is_file() else []
        seconds[f"train_{name}_epochs"] = sum(h["epoch_s"] for h in hist) if hist else None
    return seconds


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.fumet_proof",
        description="The FUMET proof: baseline and FUMET from a scale-free initialisation, "
        "evaluated on held-out frames.",
        formatter_class=HelpFormatter,
    )
    ap.add_argument(
        "--out", type=Path, required=True, help="proof folder (worlds, runs, reports); reused if present"
    )
    ap.add_argument(
        "--preset", choices=sorted(PRESETS), default="cpu", help="sizes and budgets (see PRESETS)"
    )
    ap.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    ap.add_argument(
        "--lsp-model", type=Path, default=None, help="an exported LSP .onnx (default: train a small one)"
    )
    ap.add_argument("--epochs", type=int, default=None, help="override the preset's training epochs")
    ap.add_argument("--max-steps-per-epoch", type=int, default=None, help="cap steps per epoch (smoke runs)")
    ap.add_argument(
        "--cpu-bf16",
        action="store_true",
        help="train both runs with bf16 autocast of the forward pass (CPUs with AMX / AVX-512 BF16)",
    )
    ap.add_argument(
        "--seed",
        type=int,
        default=None,
        help="seed of both training runs and of an LSP trained here (default 0); the worlds and the "
        "pretraining keep theirs. A seed study with one LSP: pass it with --lsp-model",
    )
    ap.add_argument(
        "--rig-mode",
        choices=("rig", "sequence"),
        default=None,
        help="which frames share one H*: rig (the date folder: one camera mount, the default) or sequence "
        "(one per drive, a stricter test with half the cars per H*)",
    )
    ap.add_argument(
        "--report", type=Path, default=None, help="also copy the report to REPORT.md/.json and its PNG"
    )
    ap.add_argument(
        "--ablations",
        action="store_true",
        help="after the proof, run FUMET once per difference from the official code (fumet_ablation.md)",
    )
    ap.add_argument(
        "--ablation-steps", type=int, default=None, help="cap steps per epoch of the ablation runs"
    )
    ap.add_argument(
        "--ablation-only",
        type=lambda text: [name.strip() for name in text.split(",") if name.strip()],
        default=None,
        metavar="NAME,...",
        help="run only these ablation rows (the reference 'proof' row always runs); of: "
        + ", ".join(ABLATIONS),
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    configure_logging()
    args = build_parser().parse_args(argv)
    if args.preset == "gpu" and not str(args.device).startswith("cuda"):
        raise SystemExit("--preset gpu needs --device cuda")
    result = run(args)
    markdown = render_markdown(result)
    md, js = write_report(args.out.resolve() / "fumet_proof", markdown, result)
    print(markdown)
    print(f"wrote {md} and {js}")
    if args.report is not None:
        write_report(
            args.report, markdown.replace("](h_star.png)", f"]({args.report.name}_h_star.png)"), result
        )
        shutil.copyfile(args.out / "h_star.png", args.report.parent / f"{args.report.name}_h_star.png")
    if args.ablations:
        data = run_ablations(args, build_spec(args), args.out.resolve())
        text = render_ablation(data)
        print(text)
        write_report(args.out.resolve() / "fumet_ablation", text, data)
        if args.report is not None:
            write_report(args.report.parent / "fumet_ablation", text, data)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
