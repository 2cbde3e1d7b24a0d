"""Byte-reproducible writers for the synthetic data sets (same inputs -> identical files)."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

JPEG_QUALITY = 92
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


def save_jpeg(path: str | Path, image: np.ndarray, quality: int = JPEG_QUALITY) -> None:
    """Write an RGB uint8 (H, W, 3) JPEG (baseline, no EXIF, fixed quality: deterministic)."""
    Image.fromarray(image).save(path, format="JPEG", quality=quality, subsampling=0)


def save_npz(path: str | Path, compress: bool = True, **arrays: np.ndarray) -> None:
    """Like ``np.savez_compressed`` but with fixed zip timestamps, so equal arrays give equal bytes."""
    mode = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(path, "w", compression=mode) as zf:
        for name, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=_ZIP_EPOCH)
            info.compress_type = mode
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())


def save_json(path: str | Path, obj: Any) -> None:
    """Indented, key-ordered JSON with a trailing newline."""
    Path(path).write_text(json.dumps(obj, indent=1, sort_keys=False) + "\n")


def rounded(values: Any, ndigits: int = 6) -> Any:
    """Floats (or nested lists / arrays of them) rounded for stable, readable JSON."""
    if isinstance(values, np.ndarray):
        values = values.tolist()
    if isinstance(values, (list, tuple)):
        return [rounded(v, ndigits) for v in values]
    if isinstance(values, (float, np.floating)):
        return round(float(values), ndigits)
    if isinstance(values, np.integer):
        return int(values)
    return values
