"""``lsp-synth --road-views``: some photos from a driving car's camera, everything else unchanged."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from synth.catalogue import get_model
from synth.lsp_synth import (
    ROAD_AZIMUTH_SPREAD_DEG,
    ROAD_CAMERA_HEIGHT_M,
    ROAD_DISTANCE_M,
    plan_adverts,
    road_view,
)
from synth.render import render_car_crop


def _angle_between(a_deg: float, b_deg: float) -> float:
    return abs((a_deg - b_deg + 180.0) % 360.0 - 180.0)


def test_road_views_replace_only_views_after_each_adverts_first() -> None:
    base = plan_adverts(400, seed=2)
    road = plan_adverts(400, seed=2, road_views=0.5)
    assert [(a.model_id, a.colour, len(a.images)) for a in base] == [
        (a.model_id, a.colour, len(a.images)) for a in road
    ]
    changed = 0
    for a, b in zip(base, road, strict=True):
        assert a.images[0] == b.images[0]  # the advert's front-ish first photo stays
        for x, y in zip(a.images[1:], b.images[1:], strict=True):
            assert (x.name, x.colour, x.lighting) == (y.name, y.colour, y.lighting)
            changed += x.view != y.view
    later = sum(len(a.images) - 1 for a in base)
    assert 0.4 < changed / later < 0.6, (changed, later)
    assert plan_adverts(400, seed=2, road_views=0.0) == base


def test_road_view_geometry_is_a_driving_cameras() -> None:
    rng = np.random.default_rng(0)
    model = get_model(1)
    views = [road_view(model, rng) for _ in range(500)]
    for v in views:
        off_axis = min(_angle_between(v.azimuth_deg, 180.0), _angle_between(v.azimuth_deg, 0.0))
        assert off_axis <= ROAD_AZIMUTH_SPREAD_DEG + 1e-3
        rise = v.distance_m * np.sin(np.deg2rad(v.elevation_deg))  # camera above the car's mid-height
        ground = v.distance_m * np.cos(np.deg2rad(v.elevation_deg))
        camera_height = rise + model.height_m / 2
        assert ROAD_CAMERA_HEIGHT_M[0] - 1e-2 <= camera_height <= ROAD_CAMERA_HEIGHT_M[1] + 1e-2
        assert ROAD_DISTANCE_M[0] - 1e-2 <= ground <= ROAD_DISTANCE_M[1] + 1e-2
    behind = sum(_angle_between(v.azimuth_deg, 180.0) <= ROAD_AZIMUTH_SPREAD_DEG + 1e-3 for v in views)
    assert 0.4 < behind / len(views) < 0.6
    grounds = np.array([v.distance_m * np.cos(np.deg2rad(v.elevation_deg)) for v in views])
    # log-uniform: the geometric mean of the range is the median
    assert np.median(grounds) == pytest.approx(np.sqrt(ROAD_DISTANCE_M[0] * ROAD_DISTANCE_M[1]), rel=0.15)
    # a far view still frames the whole car (the focal length follows the distance)
    far = min(views, key=lambda v: -v.distance_m)
    _, mask, _ = render_car_crop(model, model.palette[0], far, size_px=96)
    assert mask.any() and max(mask.shape) >= 0.9 * 96


def test_road_views_share_is_checked(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="road_views must be a share in"):
        plan_adverts(4, seed=0, road_views=1.5)
    out = subprocess.run(
        [sys.executable, "-m", "synth.lsp_synth", "--out", str(tmp_path / "dvm"), "--road-views", "-0.1"],
        capture_output=True,
        text=True,
    )
    assert out.returncode != 0
    assert out.stderr.strip().splitlines()[-1] == "--road-views must be a share in [0, 1], got -0.1"
