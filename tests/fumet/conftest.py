"""Shared setup for the FUMET tests: makes ``fumet_scenes`` importable and keeps runs small."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)

torch.set_num_threads(1)
