"""Metric scale from cars: the Silhouette Projector, the outlier filter and the camera-height bank.

FUMET (Kinoshita & Nishino, ECCV 2024) reads each car's metric height ``H_LSP`` from a learned
size prior and its unscaled height ``H_sil`` from the network's depth (the Silhouette Projector);
``H_LSP / H_sil`` is a per-car scale, their median a per-frame scale, and scale times the frame's
unscaled camera height a metric camera height sample. :class:`CameraHeightBank` turns the
samples of an epoch into the pseudo label ``H*`` of each camera rig (paper eq. 6).

Conventions are those of :mod:`fumet.geometry` (camera y down, upward unit normals ``n``, camera
height ``h = -n . P`` on the ground). The *height above ground* of a point is therefore
``n . P + h`` (0 on the road, positive above it); the design notes write the same quantity as
``y = n.P - h`` with the opposite sign convention for ``n``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from fumet import geometry as G

__all__ = [
    "SILHOUETTE_MODES",
    "CameraHeightBank",
    "FrameSamples",
    "FrameScale",
    "all_gather_samples",
    "compute_frame_samples",
    "estimate_frame_scale",
    "frame_scale",
    "outlier_mask",
    "sample_cars",
    "silhouette_heights",
]


def _check_car_masks(car_masks: Tensor, B: int, H: int, W: int) -> Tensor:
    if car_masks.dim() != 4 or car_masks.shape[0] != B or car_masks.shape[2:] != (H, W):
        raise ValueError(f"car_masks must have shape ({B}, N, {H}, {W}), got {tuple(car_masks.shape)}")
    return car_masks.bool()


def _masked_max(values: Tensor, masks: Tensor) -> Tensor:
    """values (B, 1, H, W), masks (B, N, H, W) bool -> (B, N) max over each mask (-inf if empty)."""
    if masks.shape[1] == 0:
        return values.new_zeros(masks.shape[0], 0)
    neg = torch.full((), float("-inf"), device=values.device, dtype=values.dtype)
    return torch.where(masks, values, neg).amax(dim=(2, 3))


SILHOUETTE_MODES = ("official", "top")


def silhouette_heights(
    points: Tensor,
    road_normal: Tensor,
    camera_height: Tensor,
    car_masks: Tensor,
    mode: str = "official",
    fy_px: Tensor | float | None = None,
) -> Tensor:
    """The Silhouette Projector: each car's height from its mask pixels' heights above the road.

    For each mask pixel the height above ground is ``a = n . P + h``.

    - ``mode="official"`` (the paper and the official code): ``H_sil = max(a) - min(0, min(a))``.
      A car whose bottom is hidden still measures its top against the road plane; a car whose
      lowest pixel lies below the estimated plane is measured from that pixel instead.
    - ``mode="top"``: ``H_sil = max(a + Z / (2 f_y))``, the road plane to the upper edge of the
      car's top pixel. A car the network places k > 1 times too far relative to its road measures
      ``k H`` in the official mode (its bottom sinks below the plane by ``(k - 1) h``), which makes
      the camera-height estimate ``h / k`` and, through L_cam, a feedback loop; here it measures
      ``h (1 - k) + k H``, nearly independent of k for cars about as tall as the camera. The half
      pixel removes the sampling bias of pixel-centre masks (the true top lies on average half
      a pixel above the top pixel's centre), as the inclusive pixel count does for L_aux.

    Args:
        points: (B, 3, H, W) camera-frame points (any consistent unit).
        road_normal: (B, 3) upward unit road normal (:func:`fumet.geometry.road_normal`).
        camera_height: (B,) unscaled camera height above the road, same unit as ``points``.
        car_masks: (B, N, H, W) bool instance masks (N may be 0; padding masks may be empty).
        mode: ``"official"`` or ``"top"``.
        fy_px: (B,) or scalar vertical focal length in pixels at H x W; required for ``"top"``.

    Returns:
        (B, N) silhouette heights in the points' unit; 0 for empty masks (never NaN or inf).
    """
    if mode not in SILHOUETTE_MODES:
        raise ValueError(f"silhouette mode must be one of {SILHOUETTE_MODES}, got {mode!r}")
    G._check_points(points)
    B, _, H, W = points.shape
    car_masks = _check_car_masks(car_masks, B, H, W)
    if road_normal.shape != (B, 3) or camera_height.shape != (B,):
        raise ValueError(
            f"road_normal must be ({B}, 3) and camera_height ({B},), got "
            f"{tuple(road_normal.shape)} and {tuple(camera_height.shape)}"
        )
    above = (road_normal.to(points.dtype).reshape(B, 3, 1, 1) * points).sum(1, keepdim=True)
    above = above + camera_height.to(points.dtype).reshape(B, 1, 1, 1)  # (B, 1, H, W)
    if mode == "top":
        if fy_px is None:
            raise ValueError("silhouette mode 'top' needs fy_px")
        fy = torch.as_tensor(fy_px, device=points.device, dtype=points.dtype).reshape(-1, 1, 1, 1)
        sil = _masked_max(above + points[:, 2:3] / (2.0 * fy), car_masks)
    else:
        top = _masked_max(above, car_masks)
        bottom = -_masked_max(-above, car_masks)
        sil = top - torch.clamp(bottom, max=0.0)
    return torch.where(car_masks.any(dim=(2, 3)) & torch.isfinite(sil), sil, torch.zeros_like(sil))


def sample_cars(car_masks: Tensor, min_height_px: int = 0, skip_border: bool = False) -> Tensor:
    """Which cars may give a scale sample: tall enough, and (optionally) whole in the image.

    The official code uses every car. Small cars measure badly in a network's depth: on the proof
    world's training frames, a Monodepth2 network's H* from all cars was 32-65 % high, from cars at
    least 30 px tall (at 320x96) -1.7 to +7.6 %; exact depth gives +2..+4 % and 0.0..0.1 %.

    Args:
        car_masks: (B, N, H, W) bool.
        min_height_px: cars spanning fewer rows are left out (0: keep all).
        skip_border: leave out cars touching the left, right or bottom image edge (truncated:
            their visible part is not the car the LSP was asked about).

    Returns:
        (B, N) bool.
    """
    masks = car_masks.bool()
    keep = masks.any(dim=(2, 3))
    if min_height_px > 0:
        keep = keep & (G.mask_row_extent(masks) >= min_height_px)
    if skip_border:
        edge = masks[..., :, 0].any(-1) | masks[..., :, -1].any(-1) | masks[..., -1, :].any(-1)
        keep = keep & ~edge
    return keep


def outlier_mask(
    K: Tensor,
    road_normal_lsq: Tensor,
    car_masks: Tensor,
    car_heights_m: Tensor,
    camera_height_prior_m: Tensor | float,
    rel_tol: float = 0.2,
) -> Tensor:
    """The horizon-based outlier filter: does a car's image height agree with its LSP height?

    With the horizon of the road plane (``l = K^-T n``) and signed pixel distances ``d`` (positive
    below it), a car's mask spans ``top = -min(d)`` pixels above and ``bottom = max(d)`` below the
    horizon. A car standing on the road has ``(top + bottom + 1) / bottom = H_car / H_cam``, so
    ``H_approx = r H*_cam`` with ``r = (top + |bottom| + 1) / |bottom|``. A car is an inlier when
    ``|H_approx - H_LSP| / H_LSP <= rel_tol``. Cars wholly above the horizon (``bottom <= 0``),
    empty masks and non-positive LSP heights are outliers.

    Args:
        K: (B, 3, 3) or (3, 3) pixel intrinsics at the masks' resolution.
        road_normal_lsq: (B, 3) upward road normal of the least-squares plane
            (:func:`fumet.geometry.fit_road_plane`).
        car_masks: (B, N, H, W) bool.
        car_heights_m: (B, N) LSP heights, metres.
        camera_height_prior_m: (B,) or scalar current camera-height estimate ``H*``, metres.
        rel_tol: relative tolerance (the paper's 0.2).

    Returns:
        (B, N) bool, True for inliers.
    """
    B, _, H, W = car_masks.shape
    car_masks = car_masks.bool()
    dtype = road_normal_lsq.dtype if road_normal_lsq.is_floating_point() else torch.float32
    dist = G.signed_distance_to_line(G.horizon_line(K, road_normal_lsq.to(dtype)), H, W).unsqueeze(1)
    bottom = _masked_max(dist, car_masks)  # lowest pixel, pixels below the horizon
    top = _masked_max(-dist, car_masks)  # highest pixel, pixels above the horizon
    nonempty = car_masks.any(dim=(2, 3))
    below = nonempty & (bottom > 0)
    safe_bottom = torch.where(below, bottom.abs(), torch.ones_like(bottom))
    ratio = (torch.where(below, top, torch.zeros_like(top)) + safe_bottom + 1.0) / safe_bottom
    prior = torch.as_tensor(camera_height_prior_m, device=dist.device, dtype=dist.dtype)
    prior = prior.reshape(-1, 1).expand(B, 1) if prior.dim() <= 1 else prior
    approx = ratio * prior
    lsp = car_heights_m.to(dist.dtype)
    ok_lsp = torch.isfinite(lsp) & (lsp > 0)
    rel = (approx - lsp).abs() / torch.where(ok_lsp, lsp, torch.ones_like(lsp))
    return below & ok_lsp & (rel <= rel_tol)


def frame_scale(
    silhouette_heights: Tensor, car_heights_m: Tensor, valid_cars: Tensor | None = None, eps: float = 1e-9
) -> tuple[Tensor, Tensor]:
    """Per-frame scale: the median over usable cars of ``s_i = H_LSP,i / H_sil,i``.

    A car is usable when ``valid_cars`` (e.g. inlier and not padding) holds, ``H_sil > eps`` and
    ``H_LSP`` is finite and positive.

    Args:
        silhouette_heights: (B, N) unscaled silhouette heights.
        car_heights_m: (B, N) LSP heights, metres.
        valid_cars: optional (B, N) bool.
        eps: smallest usable silhouette height.

    Returns:
        scale: (B,) metres per depth unit (0 where there is none; never NaN).
        has_scale: (B,) bool, at least one usable car.
    """
    if silhouette_heights.shape != car_heights_m.shape:
        raise ValueError(
            f"silhouette_heights {tuple(silhouette_heights.shape)} and car_heights_m "
            f"{tuple(car_heights_m.shape)} must match"
        )
    lsp = car_heights_m.to(silhouette_heights.dtype)
    usable = (silhouette_heights > eps) & torch.isfinite(lsp) & (lsp > 0) & torch.isfinite(silhouette_heights)
    if valid_cars is not None:
        usable = usable & valid_cars.bool()
    ratio = lsp / torch.where(usable, silhouette_heights, torch.ones_like(silhouette_heights))
    scale, count = G.masked_median(torch.where(usable, ratio, torch.zeros_like(ratio)), usable)
    return scale, count > 0


@dataclass
class FrameSamples:
    """Detached per-frame outputs of :func:`compute_frame_samples` (B frames, N car slots).

    Attributes:
        unscaled_height: (B,) median road camera height in depth units.
        road_valid: (B,) bool, more than ``min_road_fraction`` road pixels.
        road_normal: (B, 3) road normal (normalised sum of road normals).
        silhouette_heights: (B, N) depth units (0 for empty masks).
        inliers: (B, N) bool, cars that passed the outlier filter (all valid cars without a prior).
        n_inliers: (B,) int64, usable inlier cars per frame.
        scale: (B,) metres per depth unit (0 where ``has_scale`` is False).
        has_scale: (B,) bool, road valid with a positive height and at least one usable inlier car.
        scaled_height: (B,) metres, ``scale * unscaled_height`` (0 where ``has_scale`` is False).
    """

    unscaled_height: Tensor
    road_valid: Tensor
    road_normal: Tensor
    silhouette_heights: Tensor
    inliers: Tensor
    n_inliers: Tensor
    scale: Tensor
    has_scale: Tensor
    scaled_height: Tensor


@torch.no_grad()
def compute_frame_samples(
    depth: Tensor,
    K: Tensor,
    inv_K: Tensor,
    road_mask: Tensor,
    car_masks: Tensor,
    car_heights_m: Tensor,
    camera_height_prior_m: Tensor | float | None = None,
    car_valid: Tensor | None = None,
    prior_valid: Tensor | None = None,
    min_road_fraction: float = 0.01,
    rel_tol: float = 0.2,
    interior_road_normal: bool = True,
    points: Tensor | None = None,
    normals: Tensor | None = None,
    silhouette: str = "official",
    min_car_height_px: int = 0,
    skip_border_cars: bool = False,
) -> FrameSamples:
    """Batched scale estimation for the trainer: one metric camera-height sample per frame.

    Runs without gradients (the paper detaches the frame height and the scale). Pass ``points``
    and ``normals`` when already computed for L_cam to avoid recomputing them.

    Args:
        depth: (B, 1, H, W) network depth (any consistent unit).
        K, inv_K: (B, 3, 3) or (3, 3) pixel intrinsics at H x W and their inverse.
        road_mask: (B, 1, H, W) or (B, H, W) bool.
        car_masks: (B, N, H, W) bool (N may be 0).
        car_heights_m: (B, N) LSP heights, metres.
        camera_height_prior_m: None (no outlier filter), a float, or (B,) current ``H*`` per frame
            (metres); frames with ``prior_valid`` False skip the filter.
        car_valid: optional (B, N) bool, False for padding slots.
        prior_valid: optional (B,) bool, which frames have a prior.
        min_road_fraction: see :func:`fumet.geometry.frame_camera_height`.
        rel_tol: outlier tolerance (see :func:`outlier_mask`).
        interior_road_normal: sum only interior road normals (see
            :func:`fumet.geometry.road_normal`); False is the paper's plain sum.
        points, normals: optional precomputed (B, 3, H, W) tensors for ``depth``.
        silhouette: the Silhouette Projector's mode (see :func:`silhouette_heights`).
        min_car_height_px, skip_border_cars: which cars give samples (see :func:`sample_cars`);
            the defaults keep every car, as the official code does.

    Returns:
        :class:`FrameSamples`, all detached.
    """
    B, _, H, W = depth.shape
    if points is None:
        points = G.backproject(depth.detach(), inv_K)
    points = points.detach()
    normals = G.surface_normals(points) if normals is None else normals.detach()
    road_mask = G._check_mask(road_mask, depth, "road_mask")
    car_masks = _check_car_masks(car_masks, B, H, W)
    heights, road_valid = G.frame_camera_height(
        G.pixel_camera_height(points, normals), road_mask, min_road_fraction
    )
    normal = G.road_normal(normals, road_mask, interior_only=interior_road_normal)
    fy = G._batched_matrix(K, B, "K")[:, 1, 1]
    sil = silhouette_heights(points, normal, heights, car_masks, mode=silhouette, fy_px=fy)
    valid = sample_cars(car_masks, min_car_height_px, skip_border_cars)
    if car_valid is not None:
        valid = valid & car_valid.bool()
    inliers = valid.clone()
    if camera_height_prior_m is not None:
        lsq_normal, _ = G.fit_road_plane(points, road_mask)
        filt = outlier_mask(K, lsq_normal, car_masks, car_heights_m, camera_height_prior_m, rel_tol)
        use_prior = torch.ones(B, dtype=torch.bool, device=depth.device)
        if prior_valid is not None:
            use_prior = prior_valid.bool().to(depth.device)
        inliers = torch.where(use_prior.unsqueeze(1), valid & filt, valid)
    scale, has = frame_scale(sil, car_heights_m, inliers)
    lsp = car_heights_m.to(sil.dtype)
    n_inliers = (inliers & (sil > 1e-9) & torch.isfinite(lsp) & (lsp > 0)).sum(dim=1)
    has = has & road_valid & (heights > 0)
    zero = torch.zeros_like(scale)
    scale = torch.where(has, scale, zero)
    return FrameSamples(
        unscaled_height=heights,
        road_valid=road_valid,
        road_normal=normal,
        silhouette_heights=sil,
        inliers=inliers,
        n_inliers=n_inliers,
        scale=scale,
        has_scale=has,
        scaled_height=torch.where(has, scale * heights, zero),
    )


@dataclass
class FrameScale:
    """Result of :func:`estimate_frame_scale` for one frame with N cars.

    Attributes:
        unscaled_camera_height: median road camera height in depth units (0.0 when the frame has
            too little road; see ``road_valid``).
        silhouette_heights: (N,) silhouette heights in depth units (0 for empty masks).
        inliers: (N,) bool; all True when no prior was given (False only for empty masks then).
        scale: metres per depth unit, or None without road or without a usable inlier car.
        scaled_camera_height: metres, or None when ``scale`` is None.
        road_valid: more than 1 % road pixels.
        car_scales: (N,) per-car ``H_LSP / H_sil`` (0 where undefined).
    """

    unscaled_camera_height: float
    silhouette_heights: Tensor
    inliers: Tensor
    scale: float | None
    scaled_camera_height: float | None
    road_valid: bool
    car_scales: Tensor


def estimate_frame_scale(
    depth: Tensor,
    K: Tensor,
    road_mask: Tensor,
    car_masks: Tensor,
    car_heights_m: Tensor,
    camera_height_prior_m: float | None = None,
    silhouette: str = "official",
) -> FrameScale:
    """Single-frame scale estimation (for tools and checks).

    Args:
        depth: (H, W) float depth in any consistent unit.
        K: (3, 3) pixel intrinsics at H x W.
        road_mask: (H, W) bool.
        car_masks: (N, H, W) bool (N may be 0).
        car_heights_m: (N,) LSP heights, metres.
        camera_height_prior_m: optional ``H*`` in metres; enables the outlier filter.
        silhouette: the Silhouette Projector's mode (see :func:`silhouette_heights`).

    Returns:
        :class:`FrameScale`.
    """
    if depth.dim() != 2:
        raise ValueError(f"depth must have shape (H, W), got {tuple(depth.shape)}")
    H, W = depth.shape
    if not depth.is_floating_point():
        depth = depth.float()
    if car_masks.dim() != 3 or car_masks.shape[1:] != (H, W):
        raise ValueError(f"car_masks must have shape (N, {H}, {W}), got {tuple(car_masks.shape)}")
    if road_mask.shape != (H, W):
        raise ValueError(f"road_mask must have shape ({H}, {W}), got {tuple(road_mask.shape)}")
    N = car_masks.shape[0]
    heights_m = torch.as_tensor(car_heights_m, device=depth.device, dtype=depth.dtype).reshape(N)
    K = K.to(device=depth.device, dtype=depth.dtype)
    s = compute_frame_samples(
        depth[None, None],
        K[None],
        torch.linalg.inv(K)[None],
        road_mask[None, None].to(depth.device),
        car_masks[None].to(depth.device),
        heights_m[None],
        camera_height_prior_m=camera_height_prior_m,
        silhouette=silhouette,
    )
    sil = s.silhouette_heights[0]
    usable = (sil > 1e-9) & (heights_m > 0)
    car_scales = torch.where(usable, heights_m / torch.where(usable, sil, torch.ones_like(sil)), 0 * sil)
    has = bool(s.has_scale[0])
    return FrameScale(
        unscaled_camera_height=float(s.unscaled_height[0]),
        silhouette_heights=sil,
        inliers=s.inliers[0],
        scale=float(s.scale[0]) if has else None,
        scaled_camera_height=float(s.scaled_height[0]) if has else None,
        road_valid=bool(s.road_valid[0]),
        car_scales=car_scales,
    )


# ----------------------------------------------------------------------------------------------
# The camera-height bank.


def _median(values: Sequence[float]) -> float:
    ordered = sorted(values)
    n = len(ordered)
    mid = n // 2
    return ordered[mid] if n % 2 else 0.5 * (ordered[mid - 1] + ordered[mid])


def all_gather_samples(samples: Mapping[str, Sequence[float]]) -> dict[str, list[float]]:
    """Merge per-rig sample lists across all ranks (``torch.distributed.all_gather_object``).

    Works with any backend (gloo included). Without an initialised process group it returns a
    copy of ``samples``. The merged lists are ordered by rank, so every rank gets the same result.

    Args:
        samples: rig id -> this rank's samples (metres).

    Returns:
        rig id -> all ranks' samples.
    """
    local = {str(k): [float(v) for v in vals] for k, vals in samples.items()}
    dist = torch.distributed
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return local
    gathered: list[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(gathered, local)
    merged: dict[str, list[float]] = {}
    for part in gathered:
        for rig, vals in part.items():
            merged.setdefault(rig, []).extend(vals)
    return merged


class CameraHeightBank:
    """Per-rig metric camera heights ``H*`` from per-frame samples (paper eq. 6).

    Each epoch, :meth:`add` buffers the scaled camera-height samples (metres) of the frames seen,
    keyed by the rig id the data layer assigns (a sequence or a physical rig). :meth:`end_epoch`
    with the 1-based epoch number ``e`` computes, for every rig with samples this epoch, the median
    ``m_e`` (NumPy median: the two middle values averaged for an even count) and then

        ``H*_e = sum_k k * m_k / sum_k k``

    over all epochs ``k <= e`` in which that rig had samples (weights proportional to the epoch
    number, so later, better-trained epochs count more). A rig without samples in an epoch keeps
    its previous ``H*``. The buffer is emptied at every epoch end (the official code's shallow copy
    kept stale samples). Initial heights (the fine-tune / known-height mode) serve as ``H*`` until
    a rig's first estimate; they carry weight 0 in eq. 6. Under DDP, ``end_epoch`` all-gathers the
    samples first, so every rank computes the same ``H*``.

    Args:
        initial_heights_m: optional rig id -> initial ``H*`` in metres.
    """

    def __init__(self, initial_heights_m: Mapping[str, float] | None = None) -> None:
        self._initial: dict[str, float] = {str(k): float(v) for k, v in (initial_heights_m or {}).items()}
        self._history: dict[str, list[tuple[int, float]]] = {}
        self._buffer: dict[str, list[float]] = {}
        self._last_epoch = 0

    # -- samples --------------------------------------------------------------------------------
    def add(
        self,
        rig_ids: Sequence[str],
        scaled_heights_m: Tensor | Sequence[float],
        valid: Tensor | Sequence[bool] | None = None,
    ) -> None:
        """Buffer one sample per frame.

        Args:
            rig_ids: B rig ids.
            scaled_heights_m: (B,) metric camera heights (metres).
            valid: optional (B,) bool; False entries (and non-finite or non-positive heights) are
                skipped.
        """
        if isinstance(scaled_heights_m, Tensor):
            heights = scaled_heights_m.detach().reshape(-1).double().cpu().tolist()
        else:
            heights = [float(h) for h in scaled_heights_m]
        if len(heights) != len(rig_ids):
            raise ValueError(f"got {len(rig_ids)} rig ids for {len(heights)} heights")
        flags = [True] * len(heights) if valid is None else torch.as_tensor(valid).reshape(-1).bool().tolist()
        if len(flags) != len(heights):
            raise ValueError(f"got {len(flags)} validity flags for {len(heights)} heights")
        for rig, h, ok in zip(rig_ids, heights, flags, strict=True):
            if ok and math.isfinite(h) and h > 0:
                self._buffer.setdefault(str(rig), []).append(h)

    def export_samples(self) -> dict[str, list[float]]:
        """A copy of this epoch's buffered samples (rig id -> metres)."""
        return {rig: list(vals) for rig, vals in self._buffer.items()}

    def import_samples(self, samples: Mapping[str, Iterable[float]], replace: bool = False) -> None:
        """Add (or with ``replace`` set) this epoch's buffered samples."""
        if replace:
            self._buffer = {}
        for rig, vals in samples.items():
            self._buffer.setdefault(str(rig), []).extend(float(v) for v in vals)

    def num_samples(self) -> dict[str, int]:
        """Buffered sample count per rig."""
        return {rig: len(vals) for rig, vals in self._buffer.items()}

    # -- epochs ---------------------------------------------------------------------------------
    def end_epoch(self, epoch: int, gather: bool = True) -> dict[str, float]:
        """Close epoch ``epoch`` (1-based weight ``k``), update ``H*``, empty the buffer.

        Args:
            epoch: 1-based number of the epoch that just ended; must increase between calls.
            gather: all-gather the samples across DDP ranks first (no-op without DDP). Under DDP
                every rank must call this (it is a collective); with NCCL the current CUDA
                device must be set (``torch.cuda.set_device``), as ``all_gather_object`` needs.

        Returns:
            rig id -> ``H*`` (metres) for every rig with an estimate or an initial height.
        """
        if epoch < 1 or epoch <= self._last_epoch:
            raise ValueError(f"epoch must be >= 1 and increasing, got {epoch} after {self._last_epoch}")
        samples = all_gather_samples(self._buffer) if gather else self.export_samples()
        for rig in sorted(samples):
            if samples[rig]:
                self._history.setdefault(rig, []).append((int(epoch), _median(samples[rig])))
        self._buffer = {}
        self._last_epoch = int(epoch)
        return self.heights()

    def get(self, rig_id: str) -> float | None:
        """``H*`` of a rig in metres, or None before its first estimate (and no initial height)."""
        hist = self._history.get(str(rig_id))
        if hist:
            return sum(k * m for k, m in hist) / sum(k for k, _ in hist)
        return self._initial.get(str(rig_id))

    def heights(self) -> dict[str, float]:
        """rig id -> ``H*`` (metres) for every rig that has one."""
        rigs = sorted(set(self._history) | set(self._initial))
        return {rig: h for rig in rigs if (h := self.get(rig)) is not None}

    def epoch_medians(self, rig_id: str) -> list[tuple[int, float]]:
        """The (epoch, median) pairs that enter eq. 6 for ``rig_id``."""
        return list(self._history.get(str(rig_id), []))

    def lookup(
        self,
        rig_ids: Sequence[str],
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> tuple[Tensor, Tensor]:
        """Batch lookup for the trainer.

        Returns:
            heights: (B,) ``H*`` in metres (0 where a rig has none).
            has: (B,) bool, the rig has an ``H*`` (initial or estimated).
        """
        values = [self.get(r) for r in rig_ids]
        has = torch.tensor([v is not None for v in values], dtype=torch.bool, device=device)
        out = torch.tensor([v if v is not None else 0.0 for v in values], dtype=dtype, device=device)
        return out, has

    # -- checkpoints ----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything needed for an exact resume (plain Python types; safe for ``torch.save``).

        The state includes this process's unfinished-epoch buffer. Under DDP each rank buffers its
        own samples, so checkpoints meant for exact DDP resume are taken at epoch ends, when the
        buffer is empty.
        """
        return {
            "version": 1,
            "initial": dict(self._initial),
            "history": {rig: [[k, m] for k, m in hist] for rig, hist in self._history.items()},
            "buffer": self.export_samples(),
            "last_epoch": self._last_epoch,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore from :meth:`state_dict`."""
        if state.get("version") != 1:
            raise ValueError(f"unsupported CameraHeightBank state version {state.get('version')!r}")
        self._initial = {str(k): float(v) for k, v in state["initial"].items()}
        self._history = {
            str(rig): [(int(k), float(m)) for k, m in hist] for rig, hist in state["history"].items()
        }
        self._buffer = {str(rig): [float(v) for v in vals] for rig, vals in state["buffer"].items()}
        self._last_epoch = int(state["last_epoch"])
