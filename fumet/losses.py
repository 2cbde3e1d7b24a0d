"""FUMET training losses: photometric reprojection, smoothness, L_cam, L_aux and their weights.

Monodepth2 terms (reprojection with SSIM + L1, per-pixel minimum over source frames with
auto-masking, edge-aware smoothness) plus FUMET's metric terms: the camera-height loss ``L_cam``
and the auxiliary car-height loss ``L_aux``, weighted by the ``tau_mid`` schedule. All functions
are pure and batch-first; images are (B, 3, H, W) in [0, 1].
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from fumet import geometry as G

__all__ = [
    "LossWeights",
    "aux_height_loss",
    "camera_height_loss",
    "dssim",
    "edge_aware_smoothness",
    "global_scale_loss",
    "lambda_schedule",
    "min_reprojection_loss",
    "reprojection_loss",
    "smoothness_weight",
    "ssim",
]

AUX_NORMALISATIONS = ("official", "cars")
SCALE_LOSS_FORMS = ("per-pixel", "global")
_C1 = 0.01**2
_C2 = 0.03**2


def _mean_3x3(t: Tensor) -> Tensor:
    """``F.avg_pool2d(t, 3, 1)`` (a (B, C, H+2, W+2) input gives (B, C, H, W)) as a separable sum of
    shifted views: the same means, and on CPU ~20x faster forward and ~4x with backward (0.3 ms
    against 5.2 ms at 4x3x96x320); SSIM takes five per call, many calls per training step."""
    rows = t[..., :-2] + t[..., 1:-1] + t[..., 2:]
    return (rows[..., :-2, :] + rows[..., 1:-1, :] + rows[..., 2:, :]) / 9.0


def ssim(x: Tensor, y: Tensor) -> Tensor:
    """Per-pixel SSIM index over 3x3 windows with reflection padding (as Monodepth2).

    Args:
        x, y: (B, C, H, W) images in [0, 1].

    Returns:
        (B, C, H, W) SSIM in [-1, 1]; 1 where the images agree.
    """
    if x.shape != y.shape:
        raise ValueError(f"ssim inputs must match, got {tuple(x.shape)} and {tuple(y.shape)}")
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x = _mean_3x3(x)
    mu_y = _mean_3x3(y)
    sigma_x = _mean_3x3(x * x) - mu_x * mu_x
    sigma_y = _mean_3x3(y * y) - mu_y * mu_y
    sigma_xy = _mean_3x3(x * y) - mu_x * mu_y
    num = (2 * mu_x * mu_y + _C1) * (2 * sigma_xy + _C2)
    den = (mu_x * mu_x + mu_y * mu_y + _C1) * (sigma_x + sigma_y + _C2)
    return num / den


def dssim(x: Tensor, y: Tensor) -> Tensor:
    """Structural dissimilarity ``clamp((1 - SSIM) / 2, 0, 1)``, (B, C, H, W) (Monodepth2's SSIM)."""
    return torch.clamp((1 - ssim(x, y)) / 2, 0, 1)


def reprojection_loss(pred: Tensor, target: Tensor, ssim_weight: float = 0.85) -> Tensor:
    """Photometric error ``0.85 * (1 - SSIM) / 2 + 0.15 * |pred - target|``, channel mean.

    Args:
        pred, target: (B, C, H, W) images in [0, 1].
        ssim_weight: weight of the SSIM term (the L1 term gets ``1 - ssim_weight``).

    Returns:
        (B, 1, H, W) per-pixel error.
    """
    l1 = (target - pred).abs().mean(1, keepdim=True)
    return ssim_weight * dssim(pred, target).mean(1, keepdim=True) + (1 - ssim_weight) * l1


def min_reprojection_loss(
    target: Tensor,
    warped: Sequence[Tensor],
    sources: Sequence[Tensor] | None = None,
    automask: bool = True,
    noise_std: float = 1e-5,
    generator: torch.Generator | None = None,
    ssim_weight: float = 0.85,
    identity_excluded: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Per-pixel minimum reprojection over source frames with auto-masking (Monodepth2).

    With auto-masking the un-warped sources' errors (identity reprojection, plus tiny Gaussian
    noise to break ties) join the minimum; pixels where an identity error wins (static scenes,
    objects moving with the camera) are thereby excluded from the warped terms.

    Args:
        target: (B, 3, H, W) target frame.
        warped: source frames warped into the target view, each (B, 3, H, W).
        sources: the un-warped source frames (required when ``automask``).
        automask: use identity reprojection auto-masking.
        noise_std: std of the tie-breaking noise added to the identity errors.
        generator: optional RNG for the noise (reproducible runs).
        ssim_weight: weight of the SSIM term of the photometric error (see ``reprojection_loss``).
        identity_excluded: optional (B, 1, H, W) bool; where True the identity candidates do not
            join the minimum (the official FUMET ``--disable_road_masking`` passes the road mask,
            so road pixels always count in L_rec).

    Returns:
        loss: scalar, the mean over pixels of the per-pixel minimum.
        mask: (B, 1, H, W) bool, True where a warped source won (all True without auto-masking).
    """
    if not warped:
        raise ValueError("min_reprojection_loss needs at least one warped source frame")
    errors = torch.cat([reprojection_loss(w, target, ssim_weight) for w in warped], dim=1)
    if automask:
        if sources is None or len(sources) != len(warped):
            raise ValueError("automask needs the un-warped source frames, one per warped frame")
        identity = torch.cat([reprojection_loss(s, target, ssim_weight) for s in sources], dim=1)
        noise = torch.randn(identity.shape, device=identity.device, dtype=identity.dtype, generator=generator)
        identity = identity + noise * noise_std
        if identity_excluded is not None:
            identity = identity.masked_fill(identity_excluded.bool(), float("inf"))
        errors = torch.cat([identity, errors], dim=1)
    best, index = errors.min(dim=1, keepdim=True)
    mask = index >= (len(warped) if automask else 0)
    return best.mean(), mask


def edge_aware_smoothness(disp: Tensor, image: Tensor) -> Tensor:
    """Edge-aware smoothness of mean-normalised disparity (Monodepth2 ``get_smooth_loss``).

    ``mean(|d_x d*| e^{-|d_x I|}) + mean(|d_y d*| e^{-|d_y I|})`` with ``d* = d / mean(d)`` per
    image and image gradients averaged over channels.

    Args:
        disp: (B, 1, H, W) disparity.
        image: (B, C, H, W) the target image at the same size.

    Returns:
        scalar loss (unweighted; see :func:`smoothness_weight`).
    """
    norm = disp / (disp.mean(dim=(2, 3), keepdim=True) + 1e-7)
    dx = (norm[:, :, :, :-1] - norm[:, :, :, 1:]).abs()
    dy = (norm[:, :, :-1, :] - norm[:, :, 1:, :]).abs()
    ix = (image[:, :, :, :-1] - image[:, :, :, 1:]).abs().mean(1, keepdim=True)
    iy = (image[:, :, :-1, :] - image[:, :, 1:, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def smoothness_weight(scale: int, base: float = 1e-3) -> float:
    """Monodepth2's per-scale smoothness weight ``base / 2**scale``."""
    return base / (2**scale)


def camera_height_loss(pixel_heights: Tensor, road_mask: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """L_cam: mean absolute deviation of the road pixels' camera heights from ``H*``.

    Per frame the mean of ``|h_p - H*|`` over its road pixels, then the mean over valid frames
    (each frame weighs the same). Gradients flow through the points and the normals.

    Args:
        pixel_heights: (B, 1, H, W) per-pixel camera heights of the (metric) depth, metres.
        road_mask: (B, 1, H, W) or (B, H, W) bool.
        target: (B,) pseudo label ``H*`` per frame, metres (detached inside).
        valid: (B,) bool, frames that count (road fraction > 1 %, rig has ``H*``).

    Returns:
        scalar; 0 (still attached to the graph) when no frame is valid.
    """
    if road_mask.dim() == 3:
        road_mask = road_mask.unsqueeze(1)
    B = pixel_heights.shape[0]
    m = road_mask.bool().reshape(B, -1)
    h = pixel_heights.reshape(B, -1)
    t = target.detach().to(h.dtype).reshape(B, 1)
    m = m & torch.isfinite(h)
    err = torch.where(m, (h - t).abs(), torch.zeros_like(h))
    count = m.sum(dim=1)
    use = valid.bool().reshape(B) & (count > 0)
    per_frame = err.sum(dim=1) / count.clamp_min(1)
    if not bool(use.any()):
        return (pixel_heights * 0).sum()
    return per_frame[use].mean()


def aux_height_loss(
    depth: Tensor,
    K: Tensor,
    car_masks: Tensor,
    car_heights_m: Tensor,
    car_valid: Tensor | None = None,
    mode: str = "height",
    normalisation: str = "official",
) -> Tensor:
    """L_aux: each car's depth must agree with its LSP height through the pinhole relation.

    For a car whose mask spans ``h_pix`` rows, a pixel ``p`` of it at depth ``D(p)`` implies the
    metric height ``h_pix D(p) / f_y``. ``mode="height"`` (the official code) averages
    ``|H_LSP - h_pix D(p) / f_y|`` (metres) over the car's pixels; ``mode="depth"`` (the paper)
    averages ``|D(p) - f_y H_LSP / h_pix|`` (metres of depth), which is the same up to the per-car
    factor ``f_y / h_pix``. ``normalisation="cars"`` returns the mean over valid cars;
    ``"official"`` (the official code's ``loss.mean() / n_inst_appear_frames``) divides that mean
    once more by the number of frames in the batch holding a valid car, so it is several times weaker.

    Args:
        depth: (B, 1, H, W) metric depth prediction, metres.
        K: (B, 3, 3) or (3, 3) pixel intrinsics at H x W (``f_y = K[1, 1]``).
        car_masks: (B, N, H, W) bool.
        car_heights_m: (B, N) LSP heights, metres.
        car_valid: optional (B, N) bool (e.g. inliers, not padding).
        mode: ``"height"`` or ``"depth"``.
        normalisation: ``"official"`` or ``"cars"`` (see above).

    Returns:
        scalar; 0 (attached to the graph) without valid cars.
    """
    if mode not in ("height", "depth"):
        raise ValueError(f"mode must be 'height' or 'depth', got {mode!r}")
    if normalisation not in AUX_NORMALISATIONS:
        raise ValueError(f"normalisation must be one of {AUX_NORMALISATIONS}, got {normalisation!r}")
    B, N, H, W = car_masks.shape
    if depth.shape != (B, 1, H, W):
        raise ValueError(f"depth must have shape ({B}, 1, {H}, {W}), got {tuple(depth.shape)}")
    if N == 0:
        return (depth * 0).sum()
    masks = car_masks.bool()
    fy = (K if K.dim() == 3 else K.unsqueeze(0)).to(depth.dtype)[:, 1, 1].expand(B).reshape(B, 1)
    h_pix = G.mask_row_extent(masks).to(depth.dtype)  # (B, N)
    lsp = car_heights_m.to(depth.dtype)
    valid = masks.any(dim=(2, 3)) & (h_pix > 0) & torch.isfinite(lsp) & (lsp > 0)
    if car_valid is not None:
        valid = valid & car_valid.bool()
    if not bool(valid.any()):
        return (depth * 0).sum()
    h_pix_safe = torch.where(valid, h_pix, torch.ones_like(h_pix))
    d = depth  # (B, 1, H, W) broadcast over N
    if mode == "height":
        err = (lsp[..., None, None] - h_pix_safe[..., None, None] * d / fy[..., None, None]).abs()
    else:
        err = (d - fy[..., None, None] * lsp[..., None, None] / h_pix_safe[..., None, None]).abs()
    err = torch.where(masks, err, torch.zeros_like(err))
    per_car = err.sum(dim=(2, 3)) / masks.sum(dim=(2, 3)).clamp_min(1)
    loss = per_car[valid].mean()
    if normalisation == "official":
        loss = loss / valid.any(dim=1).sum()
    return loss


def global_scale_loss(depth: Tensor, log_ratio: Tensor, valid: Tensor) -> Tensor:
    """A metric term as a pure change of scale: every pixel's log depth is pushed by the same amount.

    Per frame the mean over its pixels of ``|log D(p) - sg(log D(p) + r)|``, then the mean over
    valid frames. Its value is ``|r|`` and its gradient on each ``log D(p)`` is ``-sign(r) / (H W)``,
    the same for every pixel: the frame's depth is rescaled towards ``exp(r) D`` and its shape is
    left to the photometric loss. This is the ``--scale-losses global`` form of L_cam (``r = log(H* /
    h)``, ``h`` the frame's road camera height) and L_aux (``r = log`` of the frame's scale from its
    cars); the official per-pixel forms can bend the road or move cars against it instead.

    Args:
        depth: (B, 1, H, W) positive depth (metres).
        log_ratio: (B,) target log scale change per frame (detached inside; non-finite entries
            count as invalid).
        valid: (B,) bool, frames that count.

    Returns:
        scalar; 0 (still attached to the graph) when no frame is valid.
    """
    B = depth.shape[0]
    r = log_ratio.detach().to(depth.dtype).reshape(B)
    use = valid.bool().reshape(B) & torch.isfinite(r)
    if not bool(use.any()):
        return (depth * 0).sum()
    log_d = depth.clamp_min(1e-6).log().reshape(B, -1)
    target = (log_d + torch.where(use, r, torch.zeros_like(r)).unsqueeze(1)).detach()
    per_frame = (log_d - target).abs().mean(dim=1)
    return per_frame[use].mean()


def lambda_schedule(epoch: int, tau_mid: int, eps: float = 0.005) -> tuple[float, float]:
    """FUMET's weights of L_cam and L_aux for a 0-based epoch index ``e``.

    For ``e < tau_mid``: ``lam_cam = log(e + 1) / log(tau_mid + 1)`` (0 in the first epoch, rising
    to 1) and ``lam_aux = 1 - lam_cam``. From ``e >= tau_mid`` on: ``lam_cam = 1`` and
    ``lam_aux = eps``. ``tau_mid <= 0`` means the late regime from the start.

    Returns:
        (lam_cam, lam_aux).
    """
    if epoch < 0:
        raise ValueError(f"epoch must be >= 0, got {epoch}")
    if tau_mid <= 0 or epoch >= tau_mid:
        return 1.0, float(eps)
    lam_cam = math.log(epoch + 1) / math.log(tau_mid + 1)
    return lam_cam, 1.0 - lam_cam


@dataclass(frozen=True)
class LossWeights:
    """Total loss ``alpha lam_cam L_cam + beta lam_aux L_aux + L_sm + L_rec`` (alpha 0.01, beta 1)."""

    alpha: float = 0.01
    beta: float = 1.0

    def total(
        self, rec: Tensor, smooth: Tensor, cam: Tensor, aux: Tensor, lam_cam: float, lam_aux: float
    ) -> Tensor:
        """Combine the (already scale-averaged) terms; ``smooth`` is already weighted per scale."""
        return self.alpha * lam_cam * cam + self.beta * lam_aux * aux + smooth + rec
