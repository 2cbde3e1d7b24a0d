"""Each robustness augmentation has the property it is named for, on a car-like (image, mask)."""

from __future__ import annotations

import albumentations as A
import numpy as np
import pytest

from lsp.augment import (
    ABLATIONS,
    AugmentConfig,
    BeamOcclusion,
    InstanceOcclusion,
    Truncation,
    build_augmentations,
    count_regions,
    reseed,
)

SEEDS = range(12)


def _car(h: int = 120, w: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """A red car-like blob (body + cabin) on white, as DVM-CAR images look; mask uint8 (H, W)."""
    image = np.full((h, w, 3), 255, np.uint8)
    mask = np.zeros((h, w), np.uint8)
    mask[50:100, 15:185] = 1
    mask[25:50, 50:150] = 1
    image[mask.astype(bool)] = (200, 30, 30)
    return image, mask


def _apply(transform, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    image, mask = _car()
    transform.set_random_seed(seed)
    out = transform(image=image, mask=mask)
    return image, mask.astype(bool), out["image"], out["mask"].astype(bool)


def _touches_edge(mask: np.ndarray) -> bool:
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


@pytest.mark.parametrize("seed", SEEDS)
def test_beam_splits_mask_into_two_or_more_regions(seed: int) -> None:
    _, mask, image, out = _apply(BeamOcclusion(p=1.0), seed)
    assert count_regions(mask) == 1
    assert count_regions(out) >= 2
    assert (out <= mask).all()
    assert (image[mask & ~out] == 255).all()  # occluded pixels are background (white)


@pytest.mark.parametrize("seed", SEEDS)
def test_instance_occlusion_shrinks_visible_area(seed: int) -> None:
    _, mask, image, out = _apply(InstanceOcclusion(p=1.0), seed)
    assert 0 < out.sum() < mask.sum()
    assert (out <= mask).all()
    assert (image[mask & ~out] == 255).all()


@pytest.mark.parametrize("seed", SEEDS)
def test_truncation_touches_frame_edge_and_loses_area(seed: int) -> None:
    _, mask, image, out = _apply(Truncation(lost_area=(0.1, 0.5), p=1.0), seed)
    assert not _touches_edge(mask)
    assert _touches_edge(out)
    lost = 1 - out.sum() / mask.sum()
    assert 0.09 <= lost <= 0.55
    assert (image[~out] == 255).all()  # the shifted-in border is white


def test_probability_zero_is_identity() -> None:
    image, mask = _car()
    for t in (BeamOcclusion(p=0.0), InstanceOcclusion(p=0.0), Truncation(p=0.0)):
        out = t(image=image, mask=mask)
        assert (out["mask"] == mask).all() and (out["image"] == image).all()


def test_invalid_parameters_are_refused() -> None:
    with pytest.raises(ValueError):
        BeamOcclusion(p=1.5)
    with pytest.raises(ValueError):
        InstanceOcclusion(person_probability=2.0)


def test_builder_switches_and_seeded_replay() -> None:
    assert (
        build_augmentations(
            AugmentConfig(color=False, blur=False, beam=False, instance=False, truncation=False)
        )
        is None
    )
    names = {k: [type(t).__name__ for t in build_augmentations(c).transforms] for k, c in ABLATIONS.items()}
    assert names["all"] == ["ColorJitter", "GaussianBlur", "Truncation", "InstanceOcclusion", "BeamOcclusion"]
    assert "BeamOcclusion" not in names["no_beam"] and "InstanceOcclusion" not in names["no_instance"]
    assert "Truncation" not in names["no_truncation"] and names["none"] == ["ColorJitter", "GaussianBlur"]
    image, mask = _car()
    a, b = build_augmentations(AugmentConfig()), build_augmentations(AugmentConfig())
    reseed(a, 7)
    reseed(b, 7)
    out_a, out_b = a(image=image, mask=mask), b(image=image, mask=mask)
    assert (out_a["image"] == out_b["image"]).all() and (out_a["mask"] == out_b["mask"]).all()
    assert AugmentConfig.from_dict(AugmentConfig(beam=False).to_dict()) == AugmentConfig(beam=False)


def test_reseeded_transforms_decide_independently() -> None:
    """One shared stream: beam and instance (each p = 0.5) are not applied in lockstep."""
    image, mask = _car()
    pipeline = A.Compose([BeamOcclusion(p=0.5), InstanceOcclusion(p=0.5)])
    combos = set()
    for seed in range(40):
        reseed(pipeline, seed)
        pipeline(image=image, mask=mask)
        combos.add(tuple(bool(t.get_applied_params()) for t in pipeline.transforms))
    assert {(True, False), (False, True)} <= combos


def test_lowres_is_off_by_default_and_blurs_fine_detail_without_moving_the_mask() -> None:
    """``lowres`` (ours) down- then up-samples: a one-pixel checkerboard turns grey, the mask stays."""
    off = [type(t).__name__ for t in build_augmentations(AugmentConfig()).transforms]
    assert "Downscale" not in off
    cfg = AugmentConfig(
        color=False, blur=False, beam=False, instance=False, truncation=False, lowres=True, lowres_p=1.0
    )
    pipeline = build_augmentations(cfg, seed=0)
    assert [type(t).__name__ for t in pipeline.transforms] == ["Downscale"]
    image = ((np.indices((120, 200)).sum(0) % 2) * 255).astype(np.uint8)[..., None].repeat(3, axis=2)
    mask = np.zeros((120, 200), np.uint8)
    mask[30:90, 40:160] = 1
    out = pipeline(image=image, mask=mask)
    assert out["image"].shape == image.shape
    assert out["image"][10:-10, 10:-10].std() < 0.2 * image.std()  # the detail is gone
    assert np.array_equal(out["mask"], mask)
    assert AugmentConfig.from_dict(cfg.to_dict()) == cfg  # lowres_scale round-trips as a tuple


def test_lsp_train_lowres_flag() -> None:
    from lsp.train import parse_config

    assert parse_config(["--data-root", "d", "--out", "o"]).augment.lowres is False
    assert parse_config(["--data-root", "d", "--out", "o", "--lowres"]).augment.lowres is True


def test_truncation_and_occlusion_ranges_reach_the_transforms_and_round_trip() -> None:
    """``truncation_area`` / ``occlusion_area`` set how much of the car the two transforms take away:
    the defaults stop at KITTI's Hard, (0.6, 0.9) takes away more than any default draw can."""
    only = dict(color=False, blur=False, beam=False, truncation_p=1.0, instance_p=1.0)
    heavy = AugmentConfig(**only, instance=False, truncation_area=(0.6, 0.9))
    lost = []
    for seed in SEEDS:
        image, mask = _car()
        out = build_augmentations(heavy, seed=seed)(image=image, mask=mask)
        lost.append(1 - out["mask"].astype(bool).sum() / mask.sum())
    assert min(lost) >= 0.59 and max(lost) <= 0.92, lost
    default = build_augmentations(AugmentConfig(**only))
    trunc = next(t for t in default.transforms if isinstance(t, Truncation))
    occl = next(t for t in default.transforms if isinstance(t, InstanceOcclusion))
    assert trunc.lost_area == (0.1, 0.5) and occl.removed_area == (0.1, 0.6)
    wide = AugmentConfig(truncation_area=(0.1, 0.9), occlusion_area=(0.1, 0.9))
    occl = next(t for t in build_augmentations(wide).transforms if isinstance(t, InstanceOcclusion))
    assert occl.removed_area == (0.1, 0.9)
    assert AugmentConfig.from_dict(wide.to_dict()) == wide
    old = {k: v for k, v in AugmentConfig().to_dict().items() if not k.endswith("_area")}
    assert AugmentConfig.from_dict(old) == AugmentConfig()  # configs saved before the option replay
    with pytest.raises(ValueError, match="truncation_area"):
        AugmentConfig(truncation_area=(0.5, 1.0))


def test_lsp_train_area_flags(capsys) -> None:
    from lsp.train import parse_config

    base = ["--data-root", "d", "--out", "o"]
    cfg = parse_config([*base, "--truncation-area", "0.1", "0.9", "--occlusion-area", "0.2", "0.8"])
    assert cfg.augment.truncation_area == (0.1, 0.9) and cfg.augment.occlusion_area == (0.2, 0.8)
    assert parse_config(base).augment.truncation_area == (0.1, 0.5)
    with pytest.raises(SystemExit, match="occlusion_area must be 0 <= low <= high < 1"):
        parse_config([*base, "--occlusion-area", "0.9", "0.2"])
