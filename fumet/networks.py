"""Depth and pose networks: Monodepth2 on timm ResNet encoders, behind a small plug-in interface.

A depth network is any :class:`DepthNet`: ``forward(image (B, 3, H, W) in [0, 1])`` returns
``{("disp", s): (B, 1, H / 2**s, W / 2**s)}`` sigmoid disparities for ``s`` in ``net.scales``;
:func:`disp_to_depth` maps them to depth. A pose network is any :class:`PoseNet`:
``forward(frame_a, frame_b)`` returns axis-angle and translation (B, 3) each, for
:func:`fumet.geometry.transformation_from_parameters`. New architectures register a builder with
:func:`register_depth_net` / :func:`register_pose_net` and are created by name.

Weights are never downloaded: ``pretrained`` is None (random init) or a local timm/torchvision
ResNet state-dict file.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import timm
import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "DepthNet",
    "MonodepthDepthNet",
    "MonodepthPoseNet",
    "PoseNet",
    "create_depth_net",
    "create_pose_net",
    "depth_net_names",
    "disp_to_depth",
    "pose_net_names",
    "register_depth_net",
    "register_pose_net",
]

# Monodepth2 normalises inputs with these constants rather than ImageNet's mean and std.
_MEAN = 0.45
_STD = 0.225


def disp_to_depth(disp: Tensor, min_depth: float = 0.1, max_depth: float = 100.0) -> tuple[Tensor, Tensor]:
    """Sigmoid disparity -> (scaled disparity, depth), Monodepth2's ``disp_to_depth``.

    ``scaled = 1/max + (1/min - 1/max) disp`` and ``depth = 1 / scaled``, so depth lies in
    ``[min_depth, max_depth]`` (metres once the network is metric).

    Args:
        disp: (B, 1, H, W) in [0, 1].
        min_depth, max_depth: depth range.

    Returns:
        (scaled_disp, depth), both (B, 1, H, W).
    """
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    scaled = min_disp + (max_disp - min_disp) * disp
    return scaled, 1.0 / scaled


def _resnet_encoder(name: str, in_chans: int, pretrained: str | Path | None) -> nn.Module:
    """timm ResNet feature extractor (5 stages); ``pretrained`` is a local weights file or None."""
    # zero_init_last=False: torchvision's ResNet (Monodepth2's encoder) starts every residual
    # block's last BatchNorm at weight 1, timm's default starts it at 0.
    if pretrained is None:
        return timm.create_model(
            name, pretrained=False, features_only=True, in_chans=in_chans, zero_init_last=False
        )
    path = Path(pretrained)
    if not path.is_file():
        raise FileNotFoundError(f"pretrained weights file not found: {path} (weights are never downloaded)")
    # timm adapts a 3-channel conv1 to in_chans by tiling and rescaling, as Monodepth2 does.
    return timm.create_model(
        name,
        pretrained=True,
        features_only=True,
        in_chans=in_chans,
        zero_init_last=False,
        pretrained_cfg_overlay={"file": str(path)},
    )


class _Conv3x3(nn.Module):
    """Reflection-padded 3x3 convolution."""

    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(in_ch, out_ch, 3)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(self.pad(x))


class _ConvBlock(nn.Module):
    """3x3 convolution followed by ELU (Monodepth2 ``ConvBlock``)."""

    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.conv = _Conv3x3(in_ch, out_ch)
        self.act = nn.ELU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.conv(x))


class DepthNet(nn.Module):
    """Interface of a depth network.

    Attributes:
        scales: the output scales ``s`` (disparity at ``1 / 2**s`` of the input size).

    ``forward(image)`` takes (B, 3, H, W) RGB in [0, 1] (H, W divisible by 32 for the ResNet
    nets) and returns ``{("disp", s): (B, 1, H / 2**s, W / 2**s)}`` in [0, 1].
    """

    scales: tuple[int, ...] = (0, 1, 2, 3)

    def forward(self, image: Tensor) -> dict[tuple[str, int], Tensor]:  # pragma: no cover - interface
        raise NotImplementedError


class PoseNet(nn.Module):
    """Interface of a pose network.

    ``forward(frame_a, frame_b)`` takes two (B, 3, H, W) RGB frames in [0, 1] in temporal order
    and returns ``(axis_angle (B, 3) radians, translation (B, 3))``, the motion of
    :func:`fumet.geometry.transformation_from_parameters`.
    """

    def forward(self, frame_a: Tensor, frame_b: Tensor) -> tuple[Tensor, Tensor]:  # pragma: no cover
        raise NotImplementedError


class MonodepthDepthNet(DepthNet):
    """Monodepth2 depth network: timm ResNet encoder + the skip-connected disparity decoder.

    Args:
        encoder: timm ResNet name (``resnet18``, ``resnet34``, ``resnet50``, ...).
        pretrained: None or a local encoder weights file.
        scales: decoder output scales.
        decoder_channels: Monodepth2's (16, 32, 64, 128, 256).
    """

    def __init__(
        self,
        encoder: str = "resnet18",
        pretrained: str | Path | None = None,
        scales: tuple[int, ...] = (0, 1, 2, 3),
        decoder_channels: tuple[int, ...] = (16, 32, 64, 128, 256),
    ) -> None:
        super().__init__()
        self.encoder_name = encoder
        self.scales = tuple(scales)
        self.encoder = _resnet_encoder(encoder, 3, pretrained)
        enc_ch = list(self.encoder.feature_info.channels())
        if len(enc_ch) != 5 or len(decoder_channels) != 5:
            raise ValueError(
                f"expected a 5-stage encoder and 5 decoder widths, got {enc_ch}, {decoder_channels}"
            )
        self.upconv0 = nn.ModuleList()
        self.upconv1 = nn.ModuleList()
        for i in range(4, -1, -1):
            in_ch = enc_ch[-1] if i == 4 else decoder_channels[i + 1]
            self.upconv0.append(_ConvBlock(in_ch, decoder_channels[i]))
            skip = enc_ch[i - 1] if i > 0 else 0
            self.upconv1.append(_ConvBlock(decoder_channels[i] + skip, decoder_channels[i]))
        self.dispconv = nn.ModuleDict({str(s): _Conv3x3(decoder_channels[s], 1) for s in self.scales})

    def forward(self, image: Tensor) -> dict[tuple[str, int], Tensor]:
        feats = self.encoder((image - _MEAN) / _STD)
        x = feats[-1]
        out: dict[tuple[str, int], Tensor] = {}
        for j, i in enumerate(range(4, -1, -1)):
            x = F.interpolate(self.upconv0[j](x), scale_factor=2, mode="nearest")
            if i > 0:
                x = torch.cat([x, feats[i - 1]], dim=1)
            x = self.upconv1[j](x)
            if i in self.scales:
                # fp32 sigmoid under autocast: a bf16 disparity would quantise depth in 0.4 % steps
                out[("disp", i)] = torch.sigmoid(self.dispconv[str(i)](x).float())
        return out


class MonodepthPoseNet(PoseNet):
    """Monodepth2 pose network: a ResNet on two stacked frames + the pose decoder.

    The encoder takes the 6-channel concatenation (conv1 weights of a pretrained file are tiled
    and halved by timm, as Monodepth2 does). The decoder squeezes the last feature map (1x1 conv,
    ReLU), applies two 3x3 convs with ReLU and a 1x1 conv to 6 channels, averages spatially and
    scales by 0.01.

    Args:
        encoder: timm ResNet name.
        pretrained: None or a local (3-channel) encoder weights file.
    """

    def __init__(self, encoder: str = "resnet18", pretrained: str | Path | None = None) -> None:
        super().__init__()
        self.encoder_name = encoder
        self.encoder = _resnet_encoder(encoder, 6, pretrained)
        last = self.encoder.feature_info.channels()[-1]
        self.squeeze = nn.Conv2d(last, 256, 1)
        self.pose0 = nn.Conv2d(256, 256, 3, padding=1)
        self.pose1 = nn.Conv2d(256, 256, 3, padding=1)
        self.pose2 = nn.Conv2d(256, 6, 1)

    def forward(self, frame_a: Tensor, frame_b: Tensor) -> tuple[Tensor, Tensor]:
        x = torch.cat([frame_a, frame_b], dim=1)
        f = self.encoder((x - _MEAN) / _STD)[-1]
        f = F.relu(self.squeeze(f))
        f = F.relu(self.pose0(f))
        f = F.relu(self.pose1(f))
        pose = 0.01 * self.pose2(f).mean(dim=(2, 3))  # (B, 6)
        return pose[:, :3], pose[:, 3:]


DepthBuilder = Callable[..., DepthNet]
PoseBuilder = Callable[..., PoseNet]
_DEPTH_NETS: dict[str, DepthBuilder] = {}
_POSE_NETS: dict[str, PoseBuilder] = {}


def register_depth_net(name: str, builder: DepthBuilder) -> None:
    """Register ``builder(pretrained=None, **kwargs) -> DepthNet`` under ``name``."""
    _DEPTH_NETS[name] = builder


def register_pose_net(name: str, builder: PoseBuilder) -> None:
    """Register ``builder(pretrained=None, **kwargs) -> PoseNet`` under ``name``."""
    _POSE_NETS[name] = builder


for _depth in (18, 34, 50, 101):
    register_depth_net(
        f"monodepth2_resnet{_depth}",
        lambda pretrained=None, _e=f"resnet{_depth}", **kw: MonodepthDepthNet(_e, pretrained, **kw),
    )
    register_pose_net(
        f"monodepth2_resnet{_depth}",
        lambda pretrained=None, _e=f"resnet{_depth}", **kw: MonodepthPoseNet(_e, pretrained, **kw),
    )


def _canonical(name: str) -> str:
    return f"monodepth2_{name}" if name.startswith("resnet") else name


def depth_net_names() -> list[str]:
    """Registered depth-network names (``resnet18`` is accepted for ``monodepth2_resnet18``)."""
    return sorted(_DEPTH_NETS)


def pose_net_names() -> list[str]:
    """Registered pose-network names."""
    return sorted(_POSE_NETS)


def create_depth_net(
    name: str = "resnet50", pretrained: str | Path | None = None, **kwargs: object
) -> DepthNet:
    """Build a registered depth network (``resnet18`` / ``resnet50`` = Monodepth2 on that ResNet)."""
    key = _canonical(name)
    if key not in _DEPTH_NETS:
        raise ValueError(f"unknown depth network {name!r}; known: {', '.join(depth_net_names())}")
    return _DEPTH_NETS[key](pretrained=pretrained, **kwargs)


def create_pose_net(
    name: str = "resnet50", pretrained: str | Path | None = None, **kwargs: object
) -> PoseNet:
    """Build a registered pose network (``resnet18`` / ``resnet50`` = Monodepth2 pose net)."""
    key = _canonical(name)
    if key not in _POSE_NETS:
        raise ValueError(f"unknown pose network {name!r}; known: {', '.join(pose_net_names())}")
    return _POSE_NETS[key](pretrained=pretrained, **kwargs)
