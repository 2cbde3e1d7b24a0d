"""``lsp-synth --lighting``: each photo its own daylight, the adverts and views unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from synth.catalogue import get_model
from synth.lsp_synth import plan_adverts
from synth.render import FIXED_LIGHTING, Lighting, random_lighting, render_car_crop


def test_varied_lighting_changes_only_the_light() -> None:
    varied = [s for a in plan_adverts(40, seed=3) for s in a.images]
    fixed = [s for a in plan_adverts(40, seed=3, lighting="fixed") for s in a.images]
    assert [(s.name, s.view, s.colour) for s in varied] == [(s.name, s.view, s.colour) for s in fixed]
    assert {s.lighting for s in fixed} == {FIXED_LIGHTING}
    lights = [s.lighting for s in varied]
    assert len(set(lights)) == len(lights)  # every photo its own
    for light in lights:
        assert np.linalg.norm(light.sun_dir_world) == pytest.approx(1.0, abs=1e-5)
        assert -np.sin(np.deg2rad(75)) - 1e-6 <= light.sun_dir_world[1] <= -np.sin(np.deg2rad(15)) + 1e-6
        assert 0.2 <= light.ambient <= 0.6 and 0.75 <= light.exposure <= 1.25
    with pytest.raises(ValueError, match="lighting must be one of"):
        plan_adverts(4, seed=0, lighting="studio")


def test_lighting_moves_the_pixels_not_the_mask() -> None:
    spec = next(s for a in plan_adverts(4, seed=0, lighting="fixed") for s in a.images)
    model = get_model(spec.model_id)
    base, base_mask, _ = render_car_crop(model, spec.colour, spec.view, size_px=96)
    again, _, _ = render_car_crop(model, spec.colour, spec.view, size_px=96, lighting=Lighting())
    np.testing.assert_array_equal(base, again)  # the default is the fixed sun
    dark = Lighting(sun_dir_world=FIXED_LIGHTING.sun_dir_world, ambient=FIXED_LIGHTING.ambient, exposure=0.5)
    dim, dim_mask, _ = render_car_crop(model, spec.colour, spec.view, size_px=96, lighting=dark)
    np.testing.assert_array_equal(base_mask, dim_mask)
    assert dim[base_mask].mean() < 0.8 * base[base_mask].mean()
    other, _, _ = render_car_crop(
        model, spec.colour, spec.view, size_px=96, lighting=random_lighting(np.random.default_rng(5))
    )
    assert np.abs(other[base_mask].astype(int) - base[base_mask]).mean() > 3
