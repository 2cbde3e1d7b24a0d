"""The one crop preparation: white outside the mask, box crop, square letterbox, resize, normalise."""

import numpy as np
import pytest

from lsp.preprocess import (
    REDUCING_GAP,
    CropError,
    CropSpec,
    as_image_and_mask,
    mask_bbox,
    normalise,
    prepare_batch,
    prepare_crop,
    whiten_and_letterbox,
)


def _crop(h: int = 40, w: int = 100) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 200, (h, w, 3), dtype=np.uint8)
    mask = np.zeros((h, w), bool)
    mask[10:30, 20:80] = True  # a 20 x 60 box: wider than tall
    return image, mask


def test_outside_mask_is_white_and_aspect_is_kept() -> None:
    image, mask = _crop()
    out = whiten_and_letterbox(image, mask, 60)
    assert out.shape == (60, 60, 3) and out.dtype == np.uint8
    # The 60 px wide box fills the width; 20 px tall box is centred vertically: rows 20..40.
    assert (out[:19] == 255).all() and (out[41:] == 255).all()
    np.testing.assert_array_equal(out[20:40], image[10:30, 20:80])


def test_pixels_outside_the_mask_inside_the_box_become_white() -> None:
    image, mask = _crop()
    mask[15, 30] = False
    out = whiten_and_letterbox(image, mask, 60)
    assert (out[25, 10] == 255).all()


def test_rgba_equals_image_plus_mask() -> None:
    image, mask = _crop()
    rgba = np.dstack([image, mask.astype(np.uint8) * 255])
    spec = CropSpec(input_size=32)
    np.testing.assert_array_equal(prepare_batch([rgba], spec)[0], prepare_crop(image, mask, spec))


def test_normalisation_uses_spec() -> None:
    image = np.full((4, 4, 3), 255, np.uint8)
    mask = np.ones((4, 4), bool)
    spec = CropSpec(input_size=8, mean=(0.5, 0.5, 0.5), std=(0.25, 0.5, 1.0))
    x = prepare_crop(image, mask, spec)
    assert x.shape == (3, 8, 8) and x.dtype == np.float32
    np.testing.assert_allclose(x[:, 0, 0], [2.0, 1.0, 0.5], rtol=1e-6)


def test_normalise_looks_up_exactly_what_the_float_arithmetic_gives() -> None:
    """The lookup tables hold ``(v / 255 - mean) / std`` in float32 for every level: every level in
    every channel, in a batch row written in place, matches the arithmetic bit for bit."""
    spec = CropSpec(input_size=16, mean=(0.3, 0.5, 0.7), std=(0.2, 0.25, 0.3))
    levels = np.arange(256, dtype=np.uint8)
    image = np.stack([levels, levels[::-1], np.roll(levels, 7)], axis=-1).reshape(16, 16, 3)
    expected = image.astype(np.float32) * np.float32(1.0 / 255.0)
    expected = (expected - np.asarray(spec.mean, np.float32)) / np.asarray(spec.std, np.float32)
    expected = expected.transpose(2, 0, 1)
    got = normalise(image, spec)
    assert got.dtype == np.float32 and got.shape == (3, 16, 16) and got.flags.c_contiguous
    np.testing.assert_array_equal(got.view(np.uint32), expected.view(np.uint32))
    batch = np.zeros((3, 3, 16, 16), np.float32)
    assert normalise(image, spec, out=batch[1]) is not None
    np.testing.assert_array_equal(batch[1], expected)
    assert not batch[0].any() and not batch[2].any()


def test_bbox() -> None:
    _, mask = _crop()
    assert mask_bbox(mask) == (10, 30, 20, 80)


@pytest.mark.parametrize(
    ("mask_shape", "reason"), [((40, 99), "mask_size_mismatch"), ((40, 100), "empty_mask")]
)
def test_bad_masks_are_named(mask_shape: tuple[int, int], reason: str) -> None:
    image, _ = _crop()
    with pytest.raises(CropError) as err:
        as_image_and_mask((image, np.zeros(mask_shape, bool)))
    assert err.value.reason == reason


def test_batch_error_carries_index() -> None:
    good = _crop()
    bad = (good[0], np.zeros_like(good[1]))
    with pytest.raises(CropError) as err:
        prepare_batch([good, good, bad], CropSpec(input_size=16))
    assert err.value.index == 2  # type: ignore[attr-defined]


def test_preprocess_does_not_import_torch() -> None:
    import subprocess
    import sys

    code = "import sys, lsp.preprocess; assert 'torch' not in sys.modules and 'timm' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def reference_whiten_and_letterbox(image: np.ndarray, mask: np.ndarray, size: int) -> np.ndarray:
    """The preprocessing before issue 14: whiten and letterbox at full resolution, then resize."""
    from PIL import Image

    image, mask = as_image_and_mask((image, mask))
    y0, y1, x0, x1 = mask_bbox(mask)
    box, box_mask = image[y0:y1, x0:x1], mask[y0:y1, x0:x1]
    h, w = box_mask.shape
    side = max(h, w)
    square = np.full((side, side, 3), 255, dtype=np.uint8)
    top, left = (side - h) // 2, (side - w) // 2
    square[top : top + h, left : left + w] = np.where(box_mask[..., None], box, 255)
    if side == size:
        return square
    return np.asarray(Image.fromarray(square).resize((size, size), Image.Resampling.BILINEAR))


def _ellipse_crop(h: int, w: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A smooth image (gradients, not noise) with an elliptical mask."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    image = np.stack(
        [(yy * 200 // h), (xx * 200 // w), ((yy + xx) * 100 // (h + w)) + rng.integers(0, 50)], axis=2
    ).astype(np.uint8)
    mask = ((yy - h / 2) / (0.4 * h)) ** 2 + ((xx - w / 2) / (0.45 * w)) ** 2 <= 1.0
    return image, mask


@pytest.mark.parametrize("size", [64, 300])
@pytest.mark.parametrize(("h", "w"), [(40, 100), (375, 1242), (2000, 1500), (31, 24), (300, 299)])
def test_resize_first_matches_the_full_resolution_reference(size: int, h: int, w: int) -> None:
    """Any mask gives the reference's pixels within rounding (one grey level); downscales by more than
    2 * REDUCING_GAP differ by the integer pre-shrink only (a few grey levels, on a few pixels)."""
    image, mask = _ellipse_crop(h, w, seed=h + w)
    box_mask = np.zeros((h, w), bool)
    box_mask[h // 8 : h - h // 5, w // 10 : w - w // 7] = True
    pre_shrunk = max(h, w) / size >= 2 * REDUCING_GAP
    for m in (box_mask, mask):
        got = whiten_and_letterbox(image, m, size).astype(int)
        want = reference_whiten_and_letterbox(image, m, size).astype(int)
        assert got.shape == want.shape == (size, size, 3)
        diff = np.abs(got - want)
        if pre_shrunk:
            assert diff.max() <= 24 and diff.mean() <= 0.25 and (diff > 2).mean() <= 0.005, (
                diff.max(),
                diff.mean(),
            )
        else:
            assert diff.max() <= 1, diff.max()


def test_background_does_not_bleed_into_the_car() -> None:
    """The road around a car leaves no trace: a car on black and the same car on white prepare to
    the same pixels (resizing before whitening drew a dark outline and grey lines along the box)."""
    image, mask = _ellipse_crop(30, 70, seed=1)
    on_black = np.where(mask[..., None], image, 0).astype(np.uint8)
    on_white = np.where(mask[..., None], image, 255).astype(np.uint8)
    for size in (64, 128, 300):
        black = whiten_and_letterbox(on_black, mask, size).astype(int)
        white = whiten_and_letterbox(on_white, mask, size).astype(int)
        assert np.array_equal(black, white), (size, np.abs(black - white).max())


def test_resize_first_on_kitti_and_synthetic_crops() -> None:
    """Prepared tensors of the KITTI fixture crops and lsp-synth renders stay close to the reference."""
    from pathlib import Path

    from lsp.export import crops_from_kitti_frame
    from synth.catalogue import get_model
    from synth.lsp_synth import plan_adverts
    from synth.render import render_car_crop

    kitti = crops_from_kitti_frame(Path(__file__).resolve().parents[1] / "data" / "kitti_object")
    synthetic = [
        render_car_crop(get_model(im.model_id), im.colour, im.view, size_px=200)[:2]
        for advert in plan_adverts(4, seed=3)
        for im in advert.images
    ]
    for size in (64, 300):
        for kind, crops in (("kitti", kitti), ("synthetic", synthetic)):
            for image, mask in crops:
                diff = np.abs(
                    whiten_and_letterbox(image, mask, size).astype(int)
                    - reference_whiten_and_letterbox(image, mask, size).astype(int)
                )
                y0, y1, x0, x1 = mask_bbox(mask)
                if max(y1 - y0, x1 - x0) >= 2 * REDUCING_GAP * size:  # the integer pre-shrink
                    assert diff.max() <= 8 and diff.mean() <= 0.5, (kind, size, diff.max(), diff.mean())
                else:
                    assert diff.max() <= 1, (kind, size, diff.max())


def test_resize_first_changes_model_heights_by_at_most_5_mm() -> None:
    """The network's heights on the KITTI fixture crops and lsp-synth renders, both preparations, at
    the default input size (300 px; at 64 px this random-init net moved by up to 5.3 mm on renders)."""
    from pathlib import Path

    import torch

    from lsp.export import crops_from_kitti_frame
    from lsp.model import create_model
    from synth.catalogue import get_model
    from synth.lsp_synth import plan_adverts
    from synth.render import render_car_crop

    torch.manual_seed(0)
    model = create_model("convnextv2_atto", input_size=300).eval()
    spec = model.crop_spec
    crops = crops_from_kitti_frame(Path(__file__).resolve().parents[1] / "data" / "kitti_object")
    crops += [
        render_car_crop(get_model(im.model_id), im.colour, im.view, size_px=200)[:2]
        for advert in plan_adverts(6, seed=4)
        for im in advert.images
    ]
    new = prepare_batch(crops, spec)
    old = np.stack([normalise(reference_whiten_and_letterbox(i, m, spec.input_size), spec) for i, m in crops])
    with torch.inference_mode():
        heights = model(torch.from_numpy(np.concatenate([new, old])))[:, 0].numpy()
    change = np.abs(heights[: len(crops)] - heights[len(crops) :])
    print(f"max height change {change.max() * 1000:.2f} mm")
    assert change.max() <= 0.005, change
