"""A tiny DVM-CAR release written by the tests: car-like shapes of known size on white, real layout."""

from __future__ import annotations

import csv
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

# (Maker, Genmodel, Genmodel_ID, (height, width, length) mm, body colour RGB)
GENMODELS: list[tuple[str, str, str, tuple[int, int, int], tuple[int, int, int]]] = [
    ("Smart", "ForTwo", "80_1", (1555, 1665, 2695), (200, 40, 40)),
    ("Ford", "Focus", "29_20", (1470, 1825, 4360), (40, 60, 190)),
    ("Land Rover", "Range Rover", "50_3", (1840, 2075, 5000), (30, 30, 30)),
    ("Ford", "Transit", "29_40", (2500, 2060, 5530), (230, 230, 235)),
]

AD_HEADER = [
    "Maker", " Genmodel", " Genmodel_ID", "Adv_ID", " Adv_year", " Adv_month", " Color", " Reg_year",
    " Bodytype", " Runned_Miles", " Engin_size", " Gearbox", " Fuel_type", " Price", " Seat_num",
    " Door_num", " Engine_power", " Annual_Tax", " Wheelbase", " Height", " Width", " Length",
    " Average_mpg", " Top_speed",
]  # fmt: skip


def draw_car(
    size_px: int, dims_mm: tuple[int, int, int], colour: tuple[int, int, int], viewpoint: int
) -> np.ndarray:
    """RGB uint8 (S, S, 3): a side (90) or front (0) view of a box car, aspect from its dimensions."""
    h_mm, w_mm, l_mm = dims_mm
    extent_mm = l_mm if viewpoint in (90, 270) else w_mm
    img = np.full((size_px, size_px, 3), 255, np.uint8)
    scale = 0.9 * size_px / max(extent_mm, h_mm)
    bw, bh = int(extent_mm * scale), int(h_mm * scale)
    x0, y0 = (size_px - bw) // 2, (size_px - bh) // 2
    body_top = y0 + int(0.4 * bh)
    cv2.rectangle(img, (x0, body_top), (x0 + bw, y0 + int(0.85 * bh)), colour, -1)
    cv2.rectangle(
        img, (x0 + int(0.2 * bw), y0), (x0 + int(0.8 * bw), body_top), tuple(c // 2 for c in colour), -1
    )
    r = max(2, int(0.15 * bh))
    wheels = (0.2, 0.8) if viewpoint in (90, 270) else (0.15, 0.85)
    for fx in wheels:
        cv2.circle(img, (x0 + int(fx * bw), y0 + bh - r), r, (20, 20, 20), -1)
    return img


@dataclass
class DvmFixture:
    root: Path
    n_images: int
    # Expected per image name: (height, width, length) mm, or None when the reader must drop it.
    expected_mm: dict[str, tuple[int, int, int] | None]


def write_dvm(
    root: Path,
    adverts_per_model: int = 4,
    images_per_advert: int = 2,
    size_px: int = 64,
    anomalies: bool = True,
    tables_subdir: bool = False,
    image_dir_name: str = "resized_DVM",
) -> DvmFixture:
    """Write images, ``Ad_table (extra).csv`` (leading-space headers) and ``Image_table.csv`` under root.

    With ``anomalies``: advert 1 of the Focus misses its height, advert 2 has a zero width and advert 3
    an 805 mm height (all repaired with the Focus mode); advert 99 of each model has images but no
    table row (genmodel mode); a 'Mystery' model has only an advert with a typo (dropped); one file
    does not follow the naming scheme (dropped).
    """
    table_dir = root / "tables" if tables_subdir else root
    table_dir.mkdir(parents=True, exist_ok=True)
    ad_rows: list[list[str]] = []
    img_rows: list[list[str]] = []
    expected: dict[str, tuple[int, int, int] | None] = {}

    def add_images(maker: str, model: str, gid: str, adv: int, dims, colour, expect) -> None:
        for k in range(images_per_advert):
            viewpoint = 90 if (adv + k) % 3 else 0
            name = f"{maker}$${model}$$2018$$Red$${gid}$${adv}$$image_{k}.jpg"
            folder = root / image_dir_name / maker / model / "2018" / "Red"
            folder.mkdir(parents=True, exist_ok=True)
            Image.fromarray(draw_car(size_px, dims, colour, viewpoint)).save(folder / name, quality=95)
            img_rows.append([gid, f"{gid}$${adv}$${k}", name, str(viewpoint), "P"])
            expected[name] = expect

    for maker, model, gid, dims, colour in GENMODELS:
        for adv in range(adverts_per_model):
            cells = [str(v) for v in dims]
            expect: tuple[int, int, int] | None = dims
            if anomalies and gid == "29_20":
                if adv == 1:
                    cells[0] = ""
                elif adv == 2:
                    cells[1] = "0"
                elif adv == 3:
                    cells[0] = "805"
            ad_rows.append(
                [maker, model, gid, f"{gid}$${adv}", "2018", "5", "Red", "2017", "Hatchback", "1000", "1.6L",
                 "Manual", "Petrol", "9000", "5", "5", "120", "150", "2600", *cells, "50", "120"]
            )  # fmt: skip
            add_images(maker, model, gid, adv, dims, colour, expect)
        if anomalies:
            add_images(maker, model, gid, 99, dims, colour, dims)  # no table row: genmodel mode
    if anomalies:
        typo = (805, 1700, 4000)
        ad_rows.append(["Mystery", "X", "99_9", "99_9$$0", *["1"] * 15, *map(str, typo), "1", "1"])
        add_images("Mystery", "X", "99_9", 0, (1505, 1700, 4000), (90, 160, 90), None)
        odd = root / image_dir_name / "Odd" / "bad_name.jpg"
        odd.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(draw_car(size_px, (1500, 1800, 4400), (0, 0, 0), 90)).save(odd)
        expected[odd.name] = None
    with (table_dir / "Ad_table (extra).csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(AD_HEADER)
        w.writerows(ad_rows)
    with (table_dir / "Image_table.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["Genmodel_ID", " Image_ID", " Image_name", " Predicted_viewpoint", " Quality_check"])
        w.writerows(img_rows)
    return DvmFixture(root=root, n_images=len(expected), expected_mm=expected)


@pytest.fixture
def make_dvm(tmp_path: Path) -> Callable[..., DvmFixture]:
    """Factory: ``make_dvm(name, **write_dvm_kwargs)`` writes a release under tmp_path/name."""

    def factory(name: str = "dvm", **kwargs) -> DvmFixture:
        return write_dvm(tmp_path / name, **kwargs)

    return factory


@pytest.fixture(scope="session")
def train_dvm(tmp_path_factory: pytest.TempPathFactory) -> DvmFixture:
    """About 64 clean images (4 models x 8 adverts x 2) for the training tests, shared by the session."""
    return write_dvm(
        tmp_path_factory.mktemp("dvm_train"), adverts_per_model=8, images_per_advert=2, anomalies=False
    )
