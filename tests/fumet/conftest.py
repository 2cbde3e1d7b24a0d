"""Shared setup for the FUMET tests: makes ``fumet_scenes`` importable and keeps runs small."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)

torch.set_num_threads(1)


def write_world(
    out: Path, sequences: int = 2, frames: int = 6, size: tuple[int, int] = (320, 96), heights: str = "1.65",
    seed: int = 0,
) -> Path:
    """A tiny ``fumet-synth`` world (the project's one renderer) in the KITTI raw layout, split ``synth``.

    Sequences of one camera height share the date folder ``2030_01_01`` (one rig); a 6-frame
    sequence has training frames 1 and 2 (both neighbours exist, neither is a test frame).
    """
    from synth import fumet_synth

    argv = ["--out", str(out), "--sequences", str(sequences), "--frames", str(frames), "--seed", str(seed)]
    argv += ["--width", str(size[0]), "--height", str(size[1]), "--camera-heights", heights]
    assert fumet_synth.main(argv) == 0
    return out
