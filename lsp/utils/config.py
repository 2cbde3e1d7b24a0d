"""Config identity: the hash that checkpoints and exported models carry (no torch needed)."""

from __future__ import annotations

import hashlib
import json
from typing import Any


def config_hash(config: dict[str, Any]) -> str:
    """First 12 hex digits of the sha256 of the canonical JSON of a config dict."""
    canon = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(canon.encode()).hexdigest()[:12]
