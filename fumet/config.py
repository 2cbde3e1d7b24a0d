"""The resolved configuration of one ``fumet-train`` run (saved with the run, replayable).

Defaults are the paper's (FUMET, ECCV 2024, and Monodepth2): Adam 5e-5 halved every 15 epochs,
50 epochs, batch 8, 640x192, frames (0, -1, +1), flips and colour jitter with p 0.5, alpha 0.01,
beta 1.0, tau_mid 20, eps 0.005, Monodepth2 ResNet-50 depth and pose networks, and the official
FUMET code's choices: L_aux divided by the number of frames holding cars (``aux_normalisation``
official; ``cars`` is our plain mean over cars), the first epoch's camera-height samples discarded
(``first_update_epoch`` 1; 0 keeps them), and road pixels never auto-masked (the official
``--disable_road_masking``; ``road_masking`` true masks them like any other pixel, and
``road_masking_epochs`` N does so in the first N epochs only, e.g. a pose warm-up).

Camera-height modes (paper table 4):

- ``online`` (default, the paper's method): train from scratch; each epoch's per-frame samples give
  the next ``H*`` (eq. 6 moving average); L_cam and the outlier filter start once an estimate (or
  ``initial_camera_height``) exists.
- ``offline``: estimate ``H*`` once before training with the depth network of ``init_checkpoint``
  (a previously trained, scale-ambiguous model) over the training frames, then train a fresh
  network from scratch with that fixed ``H*`` (never updated). ``initial_camera_height`` instead
  fixes ``H*`` to a known value.
- ``fine-tune``: start from ``init_checkpoint``'s depth and pose weights, estimate ``H*`` with them
  before the first epoch, then update it online each epoch.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from lsp.utils.config import config_hash

CAMERA_HEIGHT_MODES = ("online", "offline", "fine-tune")
# --scale-calibration: "inference" refits --scale-parameter's scale to eval-mode, unaugmented frames.
SCALE_CALIBRATIONS = ("none", "inference")


def parse_source(text: str) -> tuple[str, str, str]:
    """A ``--mix`` entry ``KIND:DATA_PATH:SPLIT`` (kind kitti or cityscapes) as (kind, path, split)."""
    parts = text.split(":")
    if len(parts) < 3 or parts[0] not in ("kitti", "cityscapes"):
        raise ValueError(
            f"--mix entries are KIND:DATA_PATH:SPLIT with KIND kitti or cityscapes, got {text!r}"
        )
    return parts[0], ":".join(parts[1:-1]), parts[-1]


@dataclass
class TrainConfig:
    """Every setting of a training run; see ``fumet-train --help`` for each field's meaning."""

    data_path: str = ""
    split: str = ""
    out: str = ""
    lsp: str = ""
    dataset: str = "kitti"
    mix: list[str] = field(default_factory=list)
    # data
    width: int = 640
    height: int = 192
    frame_offsets: list[int] = field(default_factory=lambda: [0, -1, 1])
    mask_size: list[int] = field(default_factory=list)
    flip_prob: float = 0.5
    jitter_prob: float = 0.5
    rig_mode: str = "sequence"
    rig_map: str | None = None
    num_workers: int = 4
    max_frames: int | None = None
    # LSP source
    lsp_token: str | None = None
    lsp_batch_size: int = 32
    lsp_concurrency: int = 4
    lsp_cache: str | None = None
    # networks
    encoder: str = "resnet50"
    pose_encoder: str | None = None
    pretrained: str | None = None
    init_depth: str | None = None
    channels_last: bool = True
    min_depth_m: float = 0.1
    max_depth_m: float = 100.0
    scales: list[int] = field(default_factory=lambda: [0, 1, 2, 3])
    # optimisation
    epochs: int = 50
    batch_size: int = 8
    lr: float = 5e-5
    lr_step_epochs: int = 15
    lr_gamma: float = 0.5
    pose_lr_scale: float = 1.0
    freeze_depth_epochs: int = 0
    # ours: K pose networks (different decoder inits) compete in the first frozen-depth epoch
    pose_candidates: int = 1
    seed: int = 0
    amp: bool = True
    cpu_bf16: bool = False
    device: str = "auto"
    max_steps_per_epoch: int | None = None
    # losses
    ssim_weight: float = 0.85
    smoothness_weight: float = 1e-3
    automask: bool = True
    alpha: float = 0.01
    beta: float = 1.0
    tau_mid: int = 20
    aux_eps: float = 0.005
    aux_space: str = "height"
    aux_normalisation: str = "official"
    road_masking: bool = False
    road_masking_epochs: int = 0
    scale_losses: str = "per-pixel"
    scale_parameter: bool = False
    scale_lr: float = 0.02
    scale_calibration: str = "none"
    calibration_frames: int = 256
    # camera height
    camera_height_mode: str = "online"
    initial_camera_height: str | None = None
    init_checkpoint: str | None = None
    min_road_fraction: float = 0.01
    outlier_rel_tol: float = 0.2
    first_update_epoch: int = 1
    silhouette: str = "official"
    min_car_height_px: int = 0
    skip_border_cars: bool = False
    # logging and diagnostics
    log_every: int = 50
    diagnose_frames: int = 32
    tensorboard: bool = True

    def road_masked(self, epoch_index: int) -> bool:
        """Whether road pixels are auto-masked like any other in 0-based epoch ``epoch_index``."""
        return self.road_masking or epoch_index < self.road_masking_epochs

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first inconsistent setting."""
        for name in ("data_path", "split", "out", "lsp"):
            if not getattr(self, name):
                raise ValueError(f"--{name.replace('_', '-')} is required")
        if self.camera_height_mode not in CAMERA_HEIGHT_MODES:
            raise ValueError(f"camera_height_mode must be one of {CAMERA_HEIGHT_MODES}")
        if self.camera_height_mode == "fine-tune" and not self.init_checkpoint:
            raise ValueError("camera_height_mode fine-tune needs --init-checkpoint")
        if self.camera_height_mode == "offline" and not (self.init_checkpoint or self.initial_camera_height):
            raise ValueError("camera_height_mode offline needs --init-checkpoint or --initial-camera-height")
        if self.silhouette not in ("official", "top"):
            raise ValueError(f"silhouette must be official or top, got {self.silhouette!r}")
        if self.scale_losses not in ("per-pixel", "global"):
            raise ValueError(f"scale_losses must be per-pixel or global, got {self.scale_losses!r}")
        if self.scale_parameter and self.scale_losses != "global":
            raise ValueError("--scale-parameter needs --scale-losses global")
        if self.scale_calibration not in SCALE_CALIBRATIONS:
            got = self.scale_calibration
            raise ValueError(f"scale_calibration must be one of {SCALE_CALIBRATIONS}, got {got!r}")
        if self.scale_calibration != "none" and not self.scale_parameter:
            raise ValueError("--scale-calibration inference needs --scale-parameter (it refits that scale)")
        if self.calibration_frames < 1:
            raise ValueError(f"calibration_frames must be >= 1, got {self.calibration_frames}")
        if self.scale_lr <= 0:
            raise ValueError(f"scale_lr must be > 0, got {self.scale_lr}")
        if self.min_car_height_px < 0:
            raise ValueError(f"min_car_height_px must be >= 0, got {self.min_car_height_px}")
        if self.aux_normalisation not in ("official", "cars"):
            raise ValueError(f"aux_normalisation must be official or cars, got {self.aux_normalisation!r}")
        if self.aux_normalisation != "official" and self.scale_losses == "global":
            # The global form is one log-scale error per frame: nothing is averaged over cars there.
            raise ValueError("--aux-normalisation cars needs --scale-losses per-pixel (global has no mean)")
        if self.pose_lr_scale <= 0 or self.freeze_depth_epochs < 0:
            raise ValueError("pose_lr_scale must be > 0 and freeze_depth_epochs >= 0")
        if self.pose_candidates < 1:
            raise ValueError(f"pose_candidates must be >= 1, got {self.pose_candidates}")
        if self.pose_candidates > 1 and self.freeze_depth_epochs < 1:
            # The candidates share the depth network's output, which only a frozen depth makes fair.
            raise ValueError("--pose-candidates > 1 needs --freeze-depth-epochs >= 1 (they compete there)")
        if self.road_masking_epochs < 0:
            raise ValueError(f"road_masking_epochs must be >= 0, got {self.road_masking_epochs}")
        if self.first_update_epoch < 0:
            raise ValueError(f"first_update_epoch must be >= 0, got {self.first_update_epoch}")
        if self.aux_space not in ("height", "depth"):
            raise ValueError(f"aux_space must be height or depth, got {self.aux_space!r}")
        if self.rig_mode not in ("sequence", "rig"):
            raise ValueError(f"rig_mode must be sequence or rig, got {self.rig_mode!r}")
        if self.dataset not in ("kitti", "cityscapes"):
            raise ValueError(f"dataset must be kitti or cityscapes, got {self.dataset!r}")
        for source in self.mix:
            parse_source(source)
        if not self.frame_offsets or self.frame_offsets[0] != 0 or len(self.frame_offsets) < 2:
            raise ValueError(
                f"frame_offsets must start with 0 and name a source frame, got {self.frame_offsets}"
            )
        if self.mask_size and len(self.mask_size) != 2:
            raise ValueError(f"mask_size is W H, got {self.mask_size}")
        if self.width % 32 or self.height % 32:
            raise ValueError(f"width and height must be multiples of 32, got {self.width}x{self.height}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> TrainConfig:
        """Build from a dict; unknown keys raise ``ValueError`` naming them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown config keys: {unknown}")
        return cls(**values)

    @classmethod
    def load(cls, path: Path) -> TrainConfig:
        return cls.from_dict(json.loads(Path(path).read_text()))

    def hash(self) -> str:
        """First 12 hex of sha256 of the canonical JSON (the checkpoint's ``config_hash``)."""
        return config_hash(self.to_dict())
