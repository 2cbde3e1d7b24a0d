"""Renderer speed: car crops per second at 300 x 300 and street frames per second at 640 x 192.

Run: ``python -m benchmarks.render_speed [--crops 40 --frames 12]``. One process, one thread
(the renderer is numpy; the CLIs scale with ``--workers``). Writes reports/render_speed.md and .json
and prints the table. The load average is recorded: on a shared machine the figures are lower bounds.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from lsp.cli import HelpFormatter
from lsp.preprocess import whiten_and_letterbox
from synth import fumet_synth
from synth.camera import kitti_intrinsics
from synth.catalogue import catalogue
from synth.io import save_jpeg
from synth.render import CarView, render_car_crop
from synth.scene import render_scene


def _rate(fn: Callable[[int], object], n: int) -> tuple[float, float]:
    """(items per wall-clock second, items per CPU second of this process) of fn(i), i < n, after a warm-up.

    On a shared, loaded machine the CPU-second rate is what one free core would give.
    """
    fn(0)
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(n):
        fn(i)
    return n / (time.perf_counter() - t0), n / max(time.process_time() - c0, 1e-9)


def measure(n_crops: int, n_frames: int) -> dict[str, object]:
    models = catalogue()
    rng = np.random.default_rng(0)
    views = [
        CarView(float(rng.uniform(0, 360)), float(rng.uniform(0, 30)), float(rng.uniform(5, 12)))
        for _ in range(n_crops + 1)
    ]
    tmp = Path(tempfile.mkdtemp(prefix="render_speed_"))

    def crop(i: int) -> np.ndarray:
        m = models[i % len(models)]
        image, mask, _ = render_car_crop(m, m.palette[0], views[i], 300)
        return whiten_and_letterbox(image, mask, 300)

    def crop_jpeg(i: int) -> None:
        save_jpeg(tmp / "crop.jpg", crop(i))

    results: dict[str, object] = {}
    rows = []
    for name, fn in [
        ("car crop 300x300 (render + letterbox)", crop),
        ("car crop 300x300 + JPEG write", crop_jpeg),
    ]:
        rows.append((name, *_rate(fn, n_crops)))

    for width, height, label in [(640, 192, "street frame 640x192"), (1242, 375, "street frame 1242x375")]:
        plan = fumet_synth.plan_sequences(1, n_frames + 1, seed=0, heights=[1.65])[0]
        K = kitti_intrinsics(width, height)

        def frame(i: int, plan: fumet_synth.SequencePlan = plan, K: np.ndarray = K, w: int = width,
                  h: int = height) -> None:  # fmt: skip
            cam = fumet_synth.frame_camera(plan, i, K, w, h)
            cars = [t.at(plan.world, i) for t in plan.tracks]
            render_scene(plan.world, cars, cam)

        n = n_frames if width <= 640 else max(2, n_frames // 4)
        rows.append((f"{label} (render)", *_rate(frame, n)))

    # The whole fumet-synth per-frame work (render, labels, JPEG/npz/npy writes) at 640x192.
    plan = fumet_synth.plan_sequences(1, n_frames + 1, seed=0, heights=[1.65])[0]
    for sub in ("image_02/data", "heights_segms_with_road_640x192_02", "depth_gt_02"):
        (tmp / plan.date / plan.drive / sub).mkdir(parents=True, exist_ok=True)
    ss = fumet_synth.DEFAULT_SUPERSAMPLE
    rate = _rate(lambda i: fumet_synth._render_frame((plan, i, str(tmp), 640, 192, ss)), n_frames)
    rows.append((f"fumet-synth frame 640x192 (render + write, {ss}x{ss} rays per pixel)", *rate))

    results["rows"] = [
        {"what": w, "per_wall_second": round(p, 3), "per_cpu_second": round(c, 3)} for w, p, c in rows
    ]
    results["machine"] = {
        "cpu_count": os.cpu_count(),
        "load_average_1m": round(os.getloadavg()[0], 2),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "processor": platform.processor() or platform.machine(),
    }
    results["settings"] = {"crops": n_crops, "frames": n_frames, "processes": 1}
    return results


def to_markdown(results: dict[str, object]) -> str:
    machine = results["machine"]
    lines = [
        "# Renderer speed (synthetic world)",
        "",
        f"One process; {machine['cpu_count']} CPU cores, load average {machine['load_average_1m']} "
        "at the end of the run (shared machine: figures are lower bounds).",
        "",
        "| what | per wall-clock second | per CPU second (one free core) |",
        "|---|---:|---:|",
    ]
    for r in results["rows"]:  # type: ignore[union-attr]
        lines.append(f"| {r['what']} | {r['per_wall_second']:.2f} | {r['per_cpu_second']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    ap.add_argument("--crops", type=int, default=40, help="car crops to time")
    ap.add_argument("--frames", type=int, default=12, help="640x192 frames to time (1242x375: a quarter)")
    ap.add_argument("--out", type=Path, default=Path("reports"), help="report folder")
    args = ap.parse_args(argv)
    results = measure(args.crops, args.frames)
    args.out.mkdir(parents=True, exist_ok=True)
    md = to_markdown(results)
    (args.out / "render_speed.md").write_text(md)
    (args.out / "render_speed.json").write_text(json.dumps(results, indent=1) + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
