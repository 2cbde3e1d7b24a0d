"""`lsp-bench table` and the benchmark readers: KITTI difficulty, mask sources, the table layout."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lsp import bench
from lsp.bench_table import FixedPrior, abs_rel_by_level, best_constant, evaluate_dataset, row_label
from lsp.data import cityscapes3d, kitti_object
from lsp.data.kitti_object import MaskSource, difficulty_levels, parse_label_line


def _line(trunc: float, occ: int, y1: float, y2: float, kind: str = "Car") -> str:
    return f"{kind} {trunc} {occ} 0.1 100.0 {y1} 200.0 {y2} 1.50 1.70 4.20 1.0 1.6 20.0 0.2"


@pytest.mark.parametrize(
    ("trunc", "occ", "height_px", "levels"),
    [
        (0.0, 0, 40.0, ("easy", "moderate", "hard")),  # Easy threshold is inclusive
        (0.0, 0, 39.9, ("moderate", "hard")),  # too small for Easy
        (0.16, 0, 80.0, ("moderate", "hard")),  # truncated beyond Easy's 0.15
        (0.0, 1, 80.0, ("moderate", "hard")),
        (0.31, 1, 80.0, ("hard",)),
        (0.0, 2, 80.0, ("hard",)),
        (0.50, 2, 25.0, ("hard",)),
        (0.51, 0, 80.0, ()),  # truncated beyond Hard
        (0.0, 3, 80.0, ()),  # occlusion unknown
        (0.0, 0, 24.9, ()),  # too small for any level
    ],
)
def test_kitti_difficulty_is_cumulative(trunc: float, occ: int, height_px: float, levels: tuple) -> None:
    obj = parse_label_line(_line(trunc, occ, 100.0, 100.0 + height_px))
    assert difficulty_levels(obj) == levels


def test_label_line_fields() -> None:
    obj = parse_label_line(_line(0.25, 1, 50.0, 90.0))
    assert obj.type == "Car" and obj.truncated == 0.25 and obj.occluded == 1
    assert obj.bbox == (100.0, 50.0, 200.0, 90.0) and obj.dims_hwl_m == (1.5, 1.7, 4.2)
    assert obj.location_m == (1.0, 1.6, 20.0) and obj.rotation_y == 0.2
    with pytest.raises(ValueError, match="15 or 16 fields"):
        parse_label_line("Car 0 0 0.1 1 2 3")


def test_fixture_cars_levels_and_box_masks(kitti_fixture: Path) -> None:
    samples = list(kitti_object.iter_car_samples(kitti_fixture))
    assert len(samples) == 6
    assert {s.mask_source for s in samples} == {MaskSource.BOX}
    assert [s.levels for s in samples] == [
        (),  # truncated 0.88
        ("moderate", "hard"),  # occluded 1
        (),  # occluded 3
        ("moderate", "hard"),
        ("moderate", "hard"),  # 39.6 px: just below Easy
        ("easy", "moderate", "hard"),
    ]
    p2 = kitti_object.read_calib_p2(kitti_fixture / "training" / "calib" / "000008.txt")
    assert p2.shape == (3, 4) and p2[0, 0] == pytest.approx(721.5377)


def _write_frame(root: Path, labels: list[str], size: tuple[int, int] = (120, 200)) -> None:
    for sub in ("image_2", "label_2", "calib"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    h, w = size
    Image.fromarray(np.full((h, w, 3), 90, np.uint8)).save(root / "image_2" / "000000.png")
    (root / "label_2" / "000000.txt").write_text("\n".join(labels) + "\n")


def test_instance_maps_then_kins_then_box(tmp_path: Path) -> None:
    lines = [
        "Car 0.0 0 0 10 10 60 60 1.5 1.7 4.0 0 1.6 10 0",
        "DontCare -1 -1 -10 0 0 5 5 -1 -1 -1 -1000 -1000 -1000 -10",
        "Car 0.0 0 0 100 20 150 70 1.4 1.7 4.0 0 1.6 10 0",
    ]
    _write_frame(tmp_path, lines)
    # Box masks only.
    assert [s.mask_source for s in kitti_object.iter_car_samples(tmp_path)] == [MaskSource.BOX] * 2
    # instance_2: value i+1 marks line i; car of line 2 has an empty map, so it falls back to its box.
    (tmp_path / "instance_2").mkdir()
    ids = np.zeros((120, 200), np.uint16)
    ids[20:40, 15:55] = 1
    Image.fromarray(ids).save(tmp_path / "instance_2" / "000000.png")
    samples = list(kitti_object.iter_car_samples(tmp_path))
    assert [s.mask_source for s in samples] == [MaskSource.INSTANCE_MAP, MaskSource.BOX]
    assert samples[0].mask.shape == (20, 40) and samples[0].mask.all()
    # KINS (wins over instance_2): a triangle polygon matched to line 2 by box IoU.
    kins = {
        "images": [{"id": 7, "file_name": "000000.png"}],
        "categories": [{"id": 4, "name": "car"}],
        "annotations": [
            {
                "image_id": 7,
                "category_id": 4,
                "a_bbox": [100, 20, 50, 50],
                "i_segm": [[100, 70, 150, 70, 125, 20]],
            }
        ],
    }
    kins_path = tmp_path / "kins.json"
    kins_path.write_text(json.dumps(kins))
    samples = list(kitti_object.iter_car_samples(tmp_path, kins=kins_path))
    assert [s.mask_source for s in samples] == [MaskSource.INSTANCE_MAP, MaskSource.KINS]
    tri = samples[1].mask
    assert 0.3 < tri.mean() < 0.7  # a triangle fills about half its box


def test_abs_rel_and_columns() -> None:
    img, mask = np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), bool)

    def sample(levels: tuple[str, ...], dims: tuple[float, float, float]) -> kitti_object.CarSample:
        return kitti_object.CarSample("f", 0, dims, levels, MaskSource.BOX, img, mask, 50.0)

    samples = [sample(("easy", "moderate", "hard"), (1.59, 1.6, 3.9)), sample(("hard",), (2.0, 2.0, 5.0))]
    table = evaluate_dataset("toy", "-", samples, [], FixedPrior())
    fixed = table.rows[0]["abs_rel"]
    assert fixed["easy"] == {"height": 0.0, "width": 0.0, "length": 0.0}
    assert fixed["hard"]["height"] == pytest.approx((0.0 + 0.41 / 2.0) / 2)
    assert table.n_by_column == {"easy": 1, "moderate": 1, "hard": 2, "all": 2}
    only_h = abs_rel_by_level(samples, np.array([[1.59], [2.0]]), ("height",))
    assert only_h["all"] == {"height": 0.0, "width": None, "length": None}
    assert row_label(("height",)) == "LSP (only height)" and row_label(("height", "width", "length")) == "LSP"


def test_oracle_row_is_the_best_constant_per_dimension() -> None:
    img, mask = np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), bool)
    rng = np.random.default_rng(0)
    dims = rng.uniform([1.3, 1.6, 3.5], [1.9, 2.1, 5.4], size=(9, 3))
    samples = [
        kitti_object.CarSample("f", i, tuple(d), ("hard",), MaskSource.BOX, img, mask, 50.0)
        for i, d in enumerate(dims)
    ]
    table = evaluate_dataset("toy", "-", samples, [], FixedPrior())
    fixed, oracle = table.rows
    assert oracle["label"] == "Best constant (oracle)" and "9 cars" in oracle["model"]
    for k, dim in enumerate(("height", "width", "length")):
        c = oracle["constants_m"][dim]
        assert c in dims[:, k]  # a weighted median is one of the true sizes
        best = oracle["abs_rel"]["all"][dim]
        assert best == pytest.approx(np.mean(np.abs(c - dims[:, k]) / dims[:, k]))
        grid = np.linspace(dims[:, k].min() - 0.2, dims[:, k].max() + 0.2, 2001)
        brute = np.mean(np.abs(grid[:, None] - dims[None, :, k]) / dims[None, :, k], axis=1)
        assert best <= brute.min() + 1e-12 and best < fixed["abs_rel"]["all"][dim]
    # Weights 1/g pull the constant below the plain median: 1 m and 3 m -> 1 m is optimal.
    assert best_constant(np.array([1.0, 3.0])) == 1.0
    with pytest.raises(ValueError, match="positive"):
        best_constant(np.array([1.5, 0.0]))


def test_cityscapes_reader_and_height_difficulty(tmp_path: Path) -> None:
    city = "aachen"
    for sub in ("gtBbox3d", "leftImg8bit", "gtFine"):
        (tmp_path / sub / "val" / city).mkdir(parents=True)
    base = f"{city}_000000_000019"
    Image.fromarray(np.full((100, 160, 3), 80, np.uint8)).save(
        tmp_path / "leftImg8bit" / "val" / city / f"{base}_leftImg8bit.png"
    )
    ids = np.zeros((100, 160), np.uint16)
    ids[10:60, 10:80] = 26001
    Image.fromarray(ids).save(tmp_path / "gtFine" / "val" / city / f"{base}_gtFine_instanceIds.png")
    objects = [
        {
            "label": "car",
            "instanceId": 26001,
            "2d": {"modal": [10, 10, 70, 50]},
            "3d": {"dimensions": [4.1, 1.7, 1.4]},
            "occlusion": 0.0,
            "truncation": 0.0,
        },
        {
            "label": "car",
            "instanceId": 26002,
            "2d": {"modal": [100, 70, 30, 30]},
            "3d": {"dimensions": [4.5, 1.8, 1.5]},
            "occlusion": 0.5,
            "truncation": 0.0,
        },
        {
            "label": "person",
            "instanceId": 24001,
            "2d": {"modal": [0, 0, 5, 5]},
            "3d": {"dimensions": [1, 1, 1]},
        },
    ]
    (tmp_path / "gtBbox3d" / "val" / city / f"{base}_gtBbox3d.json").write_text(
        json.dumps({"objects": objects})
    )
    samples = list(cityscapes3d.iter_car_samples(tmp_path, "val"))
    assert [s.dims_hwl_m for s in samples] == [(1.4, 1.7, 4.1), (1.5, 1.8, 4.5)]
    assert [s.mask_source for s in samples] == [MaskSource.INSTANCE_MAP, MaskSource.BOX]
    assert samples[0].levels == ("easy", "moderate", "hard")
    assert samples[1].levels == ("hard",)  # 30 px and half occluded


def test_cli_table_on_kitti_fixture(
    kitti_fixture: Path,
    tiny_onnx: Path,
    tiny_onnx_height: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture,
) -> None:
    out = tmp_path / "report"
    args = ["table", "--model", str(tiny_onnx), "--model", str(tiny_onnx_height)]
    assert bench.main([*args, "--kitti-object", str(kitti_fixture), "--out", str(out), "--threads", "1"]) == 0
    text = capsys.readouterr().out
    assert "Masks: 6 from 2D box" in text
    assert "| Fixed height |" in text and "| LSP [tiny_lsp] |" in text
    assert "| LSP (only height) [tiny_lsp_height] |" in text
    data = json.loads(out.with_suffix(".json").read_text())
    (ds,) = data["datasets"]
    assert ds["n_by_column"] == {"easy": 1, "moderate": 4, "hard": 4, "all": 6}
    assert ds["mask_sources"] == {"box": 6}
    labels = [r["label"] for r in ds["rows"]]
    assert labels == [
        "Fixed height",
        "Best constant (oracle)",
        "LSP [tiny_lsp]",
        "LSP (only height) [tiny_lsp_height]",
    ]
    assert "| Best constant (oracle) |" in text
    assert ds["rows"][3]["abs_rel"]["all"]["width"] is None
    for row in ds["rows"][:3]:
        assert all(v is not None and v >= 0 for v in row["abs_rel"]["all"].values())
    assert out.with_suffix(".md").read_text().startswith("## LSP table")
