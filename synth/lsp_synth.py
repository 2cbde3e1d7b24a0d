"""``lsp-synth``: a synthetic car photo set in the exact DVM-CAR release layout.

Written under ``--out DIR``::

    DIR/Basic_table.csv           Automaker, Automaker_ID, Genmodel, Genmodel_ID (every catalogue model,
                                  whatever ``--catalogue-part``)
    DIR/Ad_table.csv              16 columns (Maker, Genmodel, Genmodel_ID, Adv_ID, ..., Seat_num, Door_num)
    DIR/Ad_table (extra).csv      24 columns: adds Engine_power, Annual_Tax, Wheelbase, Height, Width,
                                  Length (millimetres), Average_mpg, Top_speed
    DIR/Image_table.csv           Genmodel_ID, Image_ID, Image_name, Predicted_viewpoint, Quality_check
    DIR/resized_DVM/<Maker>/<Genmodel>/<Year>/<Color>/<Maker$$Genmodel$$Year$$Color$$Genmodel_ID$$AdvIndex$$image_K.jpg>
    DIR/synth_views.csv           ground truth per image: model_id, azimuth, elevation, distance, and
                                  its light (sun direction, sky share, exposure)
    DIR/lsp_synth_config.json     the arguments (``catalogue_part`` included)

As in the real release: ``Genmodel_ID`` is ``"<Automaker_ID>_<k>"``, ``Adv_ID`` is
``"<Genmodel_ID>$$<AdvIndex>"``, ``Image_ID`` is ``"<Adv_ID>$$<K>"``; some headers carry a leading
space (`` Genmodel``, `` Genmodel_ID``); ``Year`` in the path is the advert's ``Reg_year``;
images are 300 x 300 JPEGs of the car on white, letterboxed (``lsp.preprocess.whiten_and_letterbox``
of the rendered car and its mask). ``Predicted_viewpoint`` is the camera azimuth around the car
rounded to 45 degrees (0 = front, 90 = the car's right side, 180 = rear, 270 = left side);
``Quality_check`` is ``P`` for front-ish views (0, 45, 315) and empty otherwise. Dimensions are
the catalogue's, exact, in every advert.

Adverts (and so photos) show only the models of ``--catalogue-part`` (default ``train``: the test
part of ``synth.catalogue.catalogue_part`` is held out for evaluation on unseen car models; ``all``
uses every model). Each advert shows one model in one colour from several viewpoints (azimuth
anywhere, elevation 0-30 degrees, distance 1.1-3 car lengths), each photo under its own daylight
(``--lighting varied``: sun direction and height, sky share, exposure). Same ``--images`` and
``--seed`` give byte-identical files whatever ``--workers``.

Road views (``--road-views F``, default 0): a share F of the photos after each advert's first is
taken instead from where a driving car's camera sees other cars (``road_view``): from behind or in
front (azimuth within 40 degrees of the rear or the front), 4-40 m away (log-uniform), from a camera
1.2-2.0 m above the road, so a few degrees above the car. Ad photos are taken from a few metres
and the KITTI-format scenes from tens; an LSP that has seen only the first misreads the length and
the height of cars seen from behind in the second (``benchmarks.lsp_views`` measures it). The road views
are drawn from a stream of their own: with F = 0 the set is byte-identical to one made before the
option existed, and any F keeps the adverts, colours and lighting.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lsp.cli import HelpFormatter, configure_logging
from lsp.preprocess import whiten_and_letterbox
from synth.catalogue import (
    DVM_BODYTYPE,
    EDITIONS,
    LATEST_EDITION,
    PARTS,
    CarModel,
    catalogue,
    catalogue_part,
    get_model,
)
from synth.io import save_jpeg
from synth.render import FIXED_LIGHTING, CarView, Lighting, random_lighting, render_car_crop

LOG = logging.getLogger("lsp-synth")

BASIC_HEADER = ["Automaker", "Automaker_ID", "Genmodel", "Genmodel_ID"]
AD_HEADER = [
    "Maker", " Genmodel", " Genmodel_ID", "Adv_ID", "Adv_year", "Adv_month", "Color", "Reg_year", "Bodytype",
    "Runned_Miles", "Engin_size", "Gearbox", "Fuel_type", "Price", "Seat_num", "Door_num",
]  # fmt: skip
AD_EXTRA_HEADER = [
    *AD_HEADER[:14],
    "Engine_power", "Annual_Tax", "Wheelbase", "Height", "Width", "Length", "Average_mpg", "Top_speed",
    *AD_HEADER[14:],
]  # fmt: skip
IMAGE_HEADER = ["Genmodel_ID", " Image_ID", " Image_name", " Predicted_viewpoint", " Quality_check"]
IMAGE_DIR = "resized_DVM"
FRONTISH = frozenset({0, 45, 315})
LIGHTING_MODES = ("varied", "fixed")
VIEWS_HEADER = [
    "Image_name", "model_id", "azimuth_deg", "elevation_deg", "distance_m",
    "sun_x", "sun_y", "sun_z", "ambient", "exposure",
]  # fmt: skip


@dataclass(frozen=True)
class ImageSpec:
    """One photo to render."""

    model_id: int
    colour: str
    view: CarView
    relpath: str  # under DIR/resized_DVM
    name: str
    lighting: Lighting = FIXED_LIGHTING


@dataclass(frozen=True)
class Advert:
    """One advert: a model, a colour, tabular fields and its photos."""

    model_id: int
    adv_index: int
    colour: str
    reg_year: int
    adv_year: int
    adv_month: int
    miles: int
    price: int
    gearbox: str
    fuel: str
    images: tuple[ImageSpec, ...]

    @property
    def adv_id(self) -> str:
        return f"{get_model(self.model_id).genmodel_id}$${self.adv_index}"


def image_name(m: CarModel, year: int, colour: str, adv_index: int, k: int) -> str:
    """DVM-CAR's ``Maker$$Genmodel$$Year$$Color$$Genmodel_ID$$AdvIndex$$image_K.jpg``."""
    return f"{m.maker}$${m.model}$${year}$${colour}$${m.genmodel_id}$${adv_index}$$image_{k}.jpg"


#: Road views: camera height above the road (m), ground distance to the car's centre (m, drawn
#: log-uniform) and the largest angle (degrees) off the car's rear or front axis.
ROAD_CAMERA_HEIGHT_M = (1.2, 2.0)
ROAD_DISTANCE_M = (4.0, 40.0)
ROAD_AZIMUTH_SPREAD_DEG = 40.0


def road_view(model: CarModel, rng: np.random.Generator) -> CarView:
    """A view of ``model`` as a driving car's camera sees it: from behind or in front (either with
    probability 1/2, up to ``ROAD_AZIMUTH_SPREAD_DEG`` off the axis), ``ROAD_DISTANCE_M`` away on
    the ground (log-uniform), from ``ROAD_CAMERA_HEIGHT_M`` above the road."""
    axis_deg = 180.0 if rng.random() < 0.5 else 0.0  # the car's rear (a car ahead) or its front
    azimuth = axis_deg + float(rng.uniform(-ROAD_AZIMUTH_SPREAD_DEG, ROAD_AZIMUTH_SPREAD_DEG))
    ground_m = float(np.exp(rng.uniform(np.log(ROAD_DISTANCE_M[0]), np.log(ROAD_DISTANCE_M[1]))))
    rise_m = float(rng.uniform(*ROAD_CAMERA_HEIGHT_M)) - model.height_m / 2  # above the car's mid-height
    return CarView(
        azimuth_deg=round(azimuth % 360.0, 3),
        elevation_deg=round(float(np.degrees(np.arctan2(rise_m, ground_m))), 3),
        distance_m=round(float(np.hypot(ground_m, rise_m)), 3),
    )


def plan_adverts(
    n_images: int,
    seed: int,
    min_per_ad: int = 2,
    max_per_ad: int = 6,
    part: str = "train",
    lighting: str = "varied",
    road_views: float = 0.0,
    edition: int = LATEST_EDITION,
) -> list[Advert]:
    """Plan adverts until ``n_images`` photos (models in shuffled rounds, so all appear evenly).

    Only models of the catalogue part ``part`` (``train``, ``test`` or ``all``) of ``edition`` are
    advertised.
    ``lighting``: ``varied`` draws each photo's sun, sky and exposure (``synth.render.random_lighting``)
    from a stream of its own, so the adverts and views are the same as with ``fixed`` (one sun).
    ``road_views``: the share of photos after each advert's first that ``road_view`` replaces (its
    own stream too: 0 gives the set of earlier versions).
    """
    if not 1 <= min_per_ad <= max_per_ad:
        raise ValueError(f"need 1 <= min_per_ad <= max_per_ad, got {min_per_ad}, {max_per_ad}")
    if lighting not in LIGHTING_MODES:
        raise ValueError(f"lighting must be one of {LIGHTING_MODES}, got {lighting!r}")
    if not 0.0 <= road_views <= 1.0:
        raise ValueError(f"road_views must be a share in [0, 1], got {road_views}")
    rng = np.random.default_rng([seed, 7])
    light_rng = np.random.default_rng([seed, 11])
    road_rng = np.random.default_rng([seed, 13])
    models = catalogue_part(part, edition)
    adverts: list[Advert] = []
    counters: dict[int, int] = {}
    total = 0
    order: list[int] = []
    while total < n_images:
        if not order:
            order = [int(i) for i in rng.permutation(len(models))]
        m = models[order.pop()]
        counters[m.model_id] = counters.get(m.model_id, 0) + 1
        adv_index = counters[m.model_id]
        colour = m.palette[int(rng.integers(len(m.palette)))]
        reg_year = int(rng.integers(2005, 2021))
        n = min(int(rng.integers(min_per_ad, max_per_ad + 1)), n_images - total)
        images = []
        for k in range(n):
            # The first photo of an advert is front-ish, the others from anywhere.
            azimuth = float(rng.uniform(-50.0, 50.0)) if k == 0 else float(rng.uniform(0.0, 360.0))
            view = CarView(
                azimuth_deg=round(azimuth % 360.0, 3),
                elevation_deg=round(float(rng.uniform(0.0, 30.0)), 3),
                distance_m=round(m.length_m * float(rng.uniform(1.1, 3.0)), 3),
            )
            if k > 0 and road_views > 0 and road_rng.random() < road_views:
                view = road_view(m, road_rng)
            name = image_name(m, reg_year, colour, adv_index, k)
            rel = f"{m.maker}/{m.model}/{reg_year}/{colour}/{name}"
            light = random_lighting(light_rng) if lighting == "varied" else FIXED_LIGHTING
            images.append(ImageSpec(m.model_id, colour, view, rel, name, light))
        adverts.append(
            Advert(
                model_id=m.model_id,
                adv_index=adv_index,
                colour=colour,
                reg_year=reg_year,
                adv_year=int(rng.integers(max(reg_year, 2016), 2022)),
                adv_month=int(rng.integers(1, 13)),
                miles=int(rng.integers(10, 120_000)),
                price=int(rng.integers(20, 400)) * 100 - 5,
                gearbox=("Manual", "Automatic", "Semi-Automatic")[int(rng.integers(3))],
                fuel=("Petrol", "Diesel", "Hybrid  Petrol/Electric", "Electric")[int(rng.integers(4))],
                images=tuple(images),
            )
        )
        total += n
    return adverts


def _render_job(job: tuple[ImageSpec, str, int]) -> str:
    spec, root, size = job
    model = get_model(spec.model_id)
    image, mask, _ = render_car_crop(model, spec.colour, spec.view, size_px=size, lighting=spec.lighting)
    out = Path(root) / IMAGE_DIR / spec.relpath
    out.parent.mkdir(parents=True, exist_ok=True)
    save_jpeg(out, whiten_and_letterbox(image, mask, size))
    return spec.name


def _write_csv(path: Path, header: list[str], rows: list[list[object]]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        w.writerows(rows)


def write_tables(out: Path, adverts: list[Advert], edition: int = LATEST_EDITION) -> None:
    """The four DVM-CAR tables plus ``synth_views.csv``; ``Basic_table.csv`` lists every model of
    ``edition``."""
    models = catalogue(edition)
    _write_csv(
        out / "Basic_table.csv", BASIC_HEADER, [[m.maker, m.maker_id, m.model, m.genmodel_id] for m in models]
    )
    ad_rows, extra_rows, image_rows, view_rows = [], [], [], []
    for a in adverts:
        m = get_model(a.model_id)
        common = [
            m.maker,
            m.model,
            m.genmodel_id,
            a.adv_id,
            a.adv_year,
            a.adv_month,
            a.colour,
            a.reg_year,
            DVM_BODYTYPE[m.body_type],
            a.miles,
            f"{m.engine_size_l:.1f}L",
            a.gearbox,
            a.fuel,
            a.price,
        ]
        tail = [m.seats, m.doors]
        ad_rows.append([*common, *tail])
        extra = [
            m.engine_power_bhp,
            30 + 5 * int(10 * m.engine_size_l),
            round(m.wheelbase_m * 1000),
            round(m.height_m * 1000),
            round(m.width_m * 1000),
            round(m.length_m * 1000),
            f"{m.average_mpg:.1f} mpg",
            f"{m.top_speed_mph} mph",
        ]
        extra_rows.append([*common, *extra, *tail])
        for k, spec in enumerate(a.images):
            vp = spec.view.viewpoint_bin_deg
            image_rows.append(
                [m.genmodel_id, f"{a.adv_id}$${k}", spec.name, vp, "P" if vp in FRONTISH else ""]
            )
            light = spec.lighting
            view_rows.append(
                [spec.name, m.model_id, spec.view.azimuth_deg, spec.view.elevation_deg, spec.view.distance_m,
                 *light.sun_dir_world, light.ambient, light.exposure]
            )  # fmt: skip
    _write_csv(out / "Ad_table.csv", AD_HEADER, ad_rows)
    _write_csv(out / "Ad_table (extra).csv", AD_EXTRA_HEADER, extra_rows)
    _write_csv(out / "Image_table.csv", IMAGE_HEADER, image_rows)
    _write_csv(
        out / "synth_views.csv",
        VIEWS_HEADER,
        view_rows,
    )


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="lsp-synth",
        description="Render a synthetic car photo set with exact dimensions in the DVM-CAR release layout.",
        formatter_class=HelpFormatter,
    )
    ap.add_argument("--out", type=Path, required=True, help="output root (the DVM-CAR root)")
    ap.add_argument("--images", type=int, default=2000, help="number of photos")
    ap.add_argument("--seed", type=int, default=0, help="random seed (same seed -> identical files)")
    ap.add_argument("--size", type=int, default=300, help="image side in pixels (DVM-CAR: 300)")
    ap.add_argument("--min-per-advert", type=int, default=2, help="fewest photos per advert")
    ap.add_argument("--max-per-advert", type=int, default=6, help="most photos per advert")
    ap.add_argument(
        "--catalogue-part",
        choices=PARTS,
        default="train",
        help="car models the adverts show (test is held out for evaluation on unseen models)",
    )
    ap.add_argument(
        "--catalogue-edition",
        type=int,
        choices=EDITIONS,
        default=LATEST_EDITION,
        help="catalogue edition (1: the 154 models of the first release; 2: with two later generations "
        "of each, 462)",
    )
    ap.add_argument(
        "--lighting",
        choices=LIGHTING_MODES,
        default="varied",
        help="varied: each photo its own sun direction, sky share and exposure; "
        "fixed: the street scenes' sun",
    )
    ap.add_argument(
        "--road-views",
        type=float,
        default=0.0,
        metavar="SHARE",
        help="share of photos (after each advert's first) taken as a driving car's camera sees cars: "
        "from behind or in front, 4-40 m away, from 1.2-2.0 m above the road",
    )
    ap.add_argument("--workers", type=int, default=1, help="worker processes (output does not depend on it)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging()
    if args.images < 1 or args.size < 16:
        raise SystemExit("--images must be >= 1 and --size >= 16")
    if not 0.0 <= args.road_views <= 1.0:
        raise SystemExit(f"--road-views must be a share in [0, 1], got {args.road_views}")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    adverts = plan_adverts(
        args.images,
        args.seed,
        args.min_per_advert,
        args.max_per_advert,
        args.catalogue_part,
        args.lighting,
        args.road_views,
        args.catalogue_edition,
    )
    specs = [s for a in adverts for s in a.images]
    LOG.info("rendering %d photos of %d adverts into %s", len(specs), len(adverts), out)
    write_tables(out, adverts, args.catalogue_edition)
    jobs = [(s, str(out), args.size) for s in specs]
    if args.workers > 1:
        with get_context("spawn").Pool(args.workers) as pool:
            for _ in tqdm(
                pool.imap_unordered(_render_job, jobs, chunksize=8),
                total=len(jobs),
                desc="photos",
                unit="img",
            ):
                pass
    else:
        for job in tqdm(jobs, desc="photos", unit="img"):
            _render_job(job)
    config = {
        k: (str(v) if isinstance(v, Path) else v)
        for k, v in vars(args).items()
        if k not in ("out", "workers")
    }
    config["adverts"] = len(adverts)
    (out / "lsp_synth_config.json").write_text(json.dumps(config, indent=1) + "\n")
    LOG.info("done: %s", out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
