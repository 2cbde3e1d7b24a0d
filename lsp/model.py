"""The LSP network: a timm backbone and two linear layers giving car dimensions in metres.

The paper's backbone is ConvNeXt V2 (the default, ``convnextv2_atto``); any timm model name builds
(``resnet18`` trains much faster from random init on a CPU: see the README's LSP section).

Model building (``create_model``) is separate from checkpoint loading (``load_checkpoint``), as in
timm. Targets are standardised with the training set's statistics during training; the statistics
live in the model as buffers, so ``forward`` returns metres and an exported graph does too.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import timm
import torch
from torch import nn

from lsp.preprocess import DEFAULT_INPUT_SIZE, CropSpec
from lsp.utils.state import load_torch_file

ALL_DIMS: tuple[str, ...] = ("height", "width", "length")


@dataclass
class ModelConfig:
    """Everything needed to rebuild the network; stored in every checkpoint."""

    backbone: str = "convnextv2_atto"
    dims: tuple[str, ...] = ALL_DIMS
    hidden_dim: int = 256
    input_size: int = DEFAULT_INPUT_SIZE
    drop_path_rate: float = 0.0
    target_mean: list[float] = field(default_factory=lambda: [1.55, 1.80, 4.40])
    target_std: list[float] = field(default_factory=lambda: [0.15, 0.10, 0.45])

    def __post_init__(self) -> None:
        self.dims = tuple(self.dims)
        if not timm.is_model(self.backbone):
            raise ValueError(
                f"backbone must be a timm model name (the paper's is convnextv2_*), got {self.backbone!r}"
            )
        unknown = set(self.dims) - set(ALL_DIMS)
        if not self.dims or unknown:
            raise ValueError(f"dims must be a non-empty subset of {ALL_DIMS}, got {self.dims}")
        if len(self.target_mean) != len(self.dims) or len(self.target_std) != len(self.dims):
            # Statistics given for all three dims but a subset requested: keep the matching ones.
            if len(self.target_mean) == len(ALL_DIMS) == len(self.target_std):
                idx = [ALL_DIMS.index(d) for d in self.dims]
                self.target_mean = [self.target_mean[i] for i in idx]
                self.target_std = [self.target_std[i] for i in idx]
            else:
                raise ValueError("target_mean/target_std need one value per output dim")

    @property
    def output_names(self) -> list[str]:
        return [f"{d}_m" for d in self.dims]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["dims"] = list(self.dims)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


#: Containers a weights file may nest its state dict in (timm training checkpoints, EMA, ...).
STATE_DICT_KEYS: tuple[str, ...] = ("state_dict", "model", "state_dict_ema", "model_ema")


def _examples(keys: Sequence[str], n: int = 2) -> str:
    return ", ".join(keys[:n]) + (", ..." if len(keys) > n else "")


def load_backbone_weights(backbone: nn.Module, path: str | Path, name: str) -> None:
    """Load a local timm state dict of the model ``name`` into ``backbone`` (never a download).

    The file is a ``torch.save``'d state dict (or ``.safetensors``), possibly nested under one of
    ``STATE_DICT_KEYS`` and with DDP's ``module.`` prefix; its classifier (timm's
    ``pretrained_cfg["classifier"]``, e.g. ``head.fc``) is dropped, since the size prior's head is new.
    Every backbone tensor must be in the file with the backbone's shape: otherwise a one-line
    ValueError names the file and the mismatch (counts and examples of missing, unexpected and
    differently shaped tensors). A missing file is a FileNotFoundError.
    """
    path = Path(path)
    what = "--pretrained weights"
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path}: no such file (weights are never downloaded)")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        state: dict[str, Any] = dict(load_file(str(path)))
    else:
        state = load_torch_file(path, what)
    for key in STATE_DICT_KEYS:
        if isinstance(state.get(key), dict):
            state = state[key]
            break
    tensors = {k.removeprefix("module."): v for k, v in state.items() if isinstance(v, torch.Tensor)}
    if not tensors:
        raise ValueError(f"{what} {path}: holds no tensors (not a state dict)")
    own = backbone.state_dict()
    classifier = str(getattr(backbone, "pretrained_cfg", {}).get("classifier") or "head.fc")
    missing = [k for k in own if k not in tensors]
    unexpected = [k for k in tensors if k not in own and not k.startswith(classifier + ".")]
    shapes = [
        f"{k} {tuple(tensors[k].shape)} in the file vs {tuple(own[k].shape)}"
        for k in own
        if k in tensors and tensors[k].shape != own[k].shape
    ]
    if missing or unexpected or shapes:
        raise ValueError(
            f"{what} {path}: not a {name} state dict: {len(missing)} of the backbone's {len(own)} "
            f"tensors missing ({_examples(missing) or 'none'}), {len(unexpected)} unexpected "
            f"({_examples(unexpected) or 'none'}), {len(shapes)} of another shape "
            f"({_examples(shapes, 1) or 'none'})"
        )
    backbone.load_state_dict({k: tensors[k] for k in own})


class SizePriorNet(nn.Module):
    """Backbone features (ConvNeXt V2 by default) -> Linear -> GELU -> Linear -> standardised dims -> metres.

    Input: float (N, 3, S, S) prepared by ``lsp.preprocess``. Output of ``forward``: (N, D) metres in
    the order of ``config.dims`` (always a sub-sequence of height, width, length).
    """

    def __init__(self, config: ModelConfig, pretrained: str | Path | None = None) -> None:
        """Build the net; ``pretrained`` is a local timm weights file of the backbone (see
        ``load_backbone_weights``) or None (random init). The head is always newly initialised."""
        super().__init__()
        self.config = config
        self.backbone = timm.create_model(
            config.backbone, pretrained=False, num_classes=0, drop_path_rate=config.drop_path_rate
        )
        if pretrained is not None:
            load_backbone_weights(self.backbone, pretrained, config.backbone)
        n_out = len(config.dims)
        self.head = nn.Sequential(
            nn.Linear(self.backbone.num_features, config.hidden_dim),
            nn.GELU(),
            nn.Linear(config.hidden_dim, n_out),
        )
        self.register_buffer("target_mean", torch.tensor(config.target_mean, dtype=torch.float32))
        self.register_buffer("target_std", torch.tensor(config.target_std, dtype=torch.float32))

    @property
    def crop_spec(self) -> CropSpec:
        """The crop preparation this backbone expects (input size and its normalisation)."""
        cfg = self.backbone.pretrained_cfg
        return CropSpec(
            input_size=self.config.input_size,
            mean=tuple(cfg.get("mean", CropSpec.mean)),
            std=tuple(cfg.get("std", CropSpec.std)),
        )

    def forward_standardised(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) -> (N, D) standardised targets (what the L1 loss compares)."""
        return self.head(self.backbone(x))

    def to_metres(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.target_std + self.target_mean

    def standardise(self, metres: torch.Tensor) -> torch.Tensor:
        return (metres - self.target_mean) / self.target_std

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) -> (N, D) dimensions in metres."""
        return self.to_metres(self.forward_standardised(x))


def create_model(
    backbone: str = "convnextv2_atto",
    *,
    dims: Sequence[str] = ALL_DIMS,
    pretrained: str | Path | None = None,
    **config_kwargs: Any,
) -> SizePriorNet:
    """Model factory: ``create_model("convnextv2_tiny", dims=("height",))`` for the height-only LSP."""
    return SizePriorNet(ModelConfig(backbone=backbone, dims=tuple(dims), **config_kwargs), pretrained)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[SizePriorNet, dict]:
    """Rebuild a trained model from an ``lsp-train`` checkpoint; returns (model in eval mode, checkpoint)."""
    ckpt = load_torch_file(path, "LSP checkpoint", map_location, keys=("model_config", "model"))
    model = SizePriorNet(ModelConfig.from_dict(ckpt["model_config"]))
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, ckpt
