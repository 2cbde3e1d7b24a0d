"""The one crop preparation: white outside the mask, box crop, square letterbox, resize, normalise."""

import numpy as np
import pytest

from lsp.preprocess import (
    CropError,
    CropSpec,
    as_image_and_mask,
    mask_bbox,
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
