"""A deterministic catalogue of synthetic car models with exact dimensions and shape parameters.

Each model has a maker, a model name, a body type, manufacturer dimensions (height, width, length in
metres) and the shape parameters the renderer builds it from (ground clearance, wheel radius and
placement, beltline, hood, cabin and boot proportions, cabin taper) plus a colour palette.
Dimensions are readable from appearance as they are for real cars: the wheel radius stays within
0.30-0.38 m for every model (an absolute scale cue) and each body type has its own silhouette.

The catalogue depends on nothing random at run time: every number comes from a fixed hash of the
model's name, so it is the same on every machine and numpy version.

Held-out models: ``catalogue_part("train")`` / ``catalogue_part("test")`` split the catalogue by
model (``model_part``: a fixed hash of ``"<maker>/<model>"`` below ``TEST_FRACTION`` puts a model in
test), so that an LSP trained on the train part can be evaluated on car models it never saw. The
rule depends on the model's name only: adding models never moves an existing one between parts.
Every body type has models in both parts.

Editions: edition 1 is the 154 hand-named models of the first release; edition 2 (the default,
``LATEST_EDITION``) adds two later generations of each (``"<model> II"``, ``"<model> III"``: the same
body type, dimensions and shape drawn afresh from that body type's ranges, as successive generations
of a real model differ), 462 models. Nine to fifteen models per body type let a network remember each
one; three times as many make it read size from the shape. Every edition is a prefix of the next
(ids, dimensions and parts of earlier models never change), so ``catalogue(1)`` replays what earlier
versions rendered; the FUMET driving sequences keep drawing their traffic from edition 1.

Ids: ``model_id`` is a stable integer (1..N, catalogue order); ``maker_id`` is the maker's stable
integer; ``genmodel_id`` is the DVM-CAR style string ``"<maker_id>_<k>"`` (k-th model of that
maker), which is what ``Genmodel_ID`` looks like in the real release.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Any

BODY_TYPES: tuple[str, ...] = (
    "city car",
    "hatchback",
    "sedan",
    "estate",
    "SUV",
    "MPV",
    "van",
    "pickup",
    "sports",
)

# DVM-CAR's Bodytype vocabulary for each of our body types.
DVM_BODYTYPE: dict[str, str] = {
    "city car": "Hatchback",
    "hatchback": "Hatchback",
    "sedan": "Saloon",
    "estate": "Estate",
    "SUV": "SUV",
    "MPV": "MPV",
    "van": "Panel Van",
    "pickup": "Pickup",
    "sports": "Coupe",
}

# DVM-CAR colour names and the sRGB paint colour we render for each.
COLOURS: dict[str, tuple[int, int, int]] = {
    "Black": (22, 23, 26),
    "White": (228, 228, 224),
    "Silver": (172, 176, 182),
    "Grey": (104, 108, 114),
    "Blue": (34, 66, 150),
    "Red": (168, 24, 28),
    "Green": (30, 96, 52),
    "Yellow": (222, 184, 30),
    "Orange": (224, 110, 24),
    "Brown": (98, 62, 38),
    "Beige": (204, 188, 150),
    "Purple": (92, 40, 118),
    "Turquoise": (30, 150, 150),
    "Maroon": (100, 20, 32),
}


@dataclass(frozen=True)
class CarModel:
    """One catalogue model. Lengths in metres; fractions are of the car's length ``length_m``.

    Shape parameters (car frame: x right, y down, z forward, origin at the bottom centre):
        clearance_m: height of the body's underside above the road.
        wheel_radius_m: tyre outer radius; wheels touch the road.
        wheelbase_frac: axle distance / length; front_overhang_frac: front bumper to front axle.
        beltline_m: height of the body's top (bottom of the windows, top of the bonnet at the base).
        hood_frac: front bumper to windscreen base; boot_frac: rear bumper to rear-window base.
        roof_front_frac / roof_rear_frac: where the flat roof starts/ends, from the front bumper.
        nose_drop_m: how much lower the bonnet is at the front bumper than at the windscreen.
        roof_width_frac: roof width / body width (cabin taper); cabin_width_frac at the beltline.
    """

    model_id: int
    maker: str
    maker_id: int
    model: str
    maker_model_index: int
    body_type: str
    height_m: float
    width_m: float
    length_m: float
    clearance_m: float
    wheel_radius_m: float
    wheelbase_frac: float
    front_overhang_frac: float
    beltline_m: float
    hood_frac: float
    boot_frac: float
    roof_front_frac: float
    roof_rear_frac: float
    nose_drop_m: float
    roof_width_frac: float
    cabin_width_frac: float
    palette: tuple[str, ...]
    seats: int
    doors: int
    engine_size_l: float
    engine_power_bhp: int
    top_speed_mph: int
    average_mpg: float

    @property
    def genmodel_id(self) -> str:
        """DVM-CAR style model id ``"<maker_id>_<k>"``."""
        return f"{self.maker_id}_{self.maker_model_index}"

    @property
    def dims_m(self) -> tuple[float, float, float]:
        """(height, width, length) in metres."""
        return (self.height_m, self.width_m, self.length_m)

    @property
    def wheelbase_m(self) -> float:
        return self.wheelbase_frac * self.length_m

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["genmodel_id"] = self.genmodel_id
        d["palette"] = list(self.palette)
        return d


# (maker, [(model name, body type), ...]); fictional names.
_MAKERS: tuple[tuple[str, tuple[tuple[str, str], ...]], ...] = (
    (
        "Aurelia",
        (("Piccola", "city car"), ("Strada", "hatchback"), ("Veloce GT", "sports"), ("Tourer", "estate")),
    ),
    ("Borealis", (("Frost", "SUV"), ("Fjord", "estate"), ("Nord 5", "sedan"), ("Tundra", "pickup"))),
    ("Castellan", (("Keep", "SUV"), ("Rampart", "van"), ("Bastion", "MPV"), ("Turret", "hatchback"))),
    ("Dynamo", (("Spark", "city car"), ("Volt", "hatchback"), ("Current", "sedan"), ("Surge", "sports"))),
    ("Elan", (("Breeze", "city car"), ("Zephyr", "MPV"), ("Mistral", "sedan"), ("Sirocco", "estate"))),
    ("Fulcrum", (("Lever", "van"), ("Axle", "pickup"), ("Gear", "SUV"), ("Pivot", "hatchback"))),
    ("Garnet", (("Gem", "city car"), ("Facet", "sedan"), ("Prism", "MPV"), ("Lustre", "sports"))),
    ("Halcyon", (("Calm", "estate"), ("Serene", "sedan"), ("Tranquil", "SUV"))),
    ("Ironside", (("Anvil", "pickup"), ("Forge", "van"), ("Hammer", "SUV"), ("Rivet", "city car"))),
    ("Juniper", (("Sprig", "city car"), ("Grove", "estate"), ("Canopy", "MPV"), ("Thicket", "SUV"))),
    ("Kestrel", (("Hover", "hatchback"), ("Stoop", "sports"), ("Talon", "sedan"))),
    ("Lumen", (("Glow", "hatchback"), ("Beam", "van"), ("Flare", "sports"), ("Halo", "MPV"))),
    # Added after the first twelve makers (their ids and dimensions are unchanged).
    ("Meridian", (("Noon", "city car"), ("Zenith", "sedan"), ("Equinox", "SUV"), ("Solstice", "van"))),
    ("Nimbus", (("Drizzle", "SUV"), ("Cumulus", "van"), ("Stratus", "sports"), ("Cirrus", "hatchback"))),
    ("Obsidian", (("Shard", "sports"), ("Flint", "hatchback"), ("Basalt", "estate"), ("Onyx", "MPV"))),
    ("Pavona", (("Plume", "estate"), ("Quill", "MPV"), ("Crest", "pickup"), ("Strut", "city car"))),
    ("Quasar", (("Pulse", "pickup"), ("Nova", "city car"), ("Orbit", "sedan"), ("Vector", "SUV"))),
    ("Rosalind", (("Petal", "sedan"), ("Thorn", "SUV"), ("Bloom", "van"), ("Briar", "sports"))),
    ("Solano", (("Siesta", "van"), ("Mesa", "sports"), ("Sierra", "hatchback"), ("Pampa", "estate"))),
    ("Tessera", (("Tile", "hatchback"), ("Mosaic", "estate"), ("Grout", "MPV"), ("Inlay", "pickup"))),
    ("Umbra", (("Dusk", "MPV"), ("Eclipse", "pickup"), ("Shade", "city car"), ("Penumbra", "sedan"))),
    ("Valkyr", (("Rune", "hatchback"), ("Saga", "estate"), ("Shield", "MPV"), ("Raven", "pickup"))),
    ("Wexford", (("Harbour", "MPV"), ("Quay", "pickup"), ("Slipway", "city car"), ("Pier", "sedan"))),
    ("Xylo", (("Chime", "city car"), ("Mallet", "sedan"), ("Octave", "SUV"), ("Tremolo", "van"))),
    ("Yarrow", (("Meadow", "SUV"), ("Hedge", "van"), ("Furrow", "sports"), ("Paddock", "hatchback"))),
    ("Zentara", (("Koan", "sports"), ("Lotus", "hatchback"), ("Mantra", "estate"), ("Tempel", "MPV"))),
    ("Albion", (("Chalk", "estate"), ("Downs", "MPV"), ("Moor", "pickup"), ("Tor", "city car"))),
    ("Brisa", (("Soplo", "pickup"), ("Marea", "city car"), ("Oleaje", "sedan"), ("Rafaga", "SUV"))),
    ("Corvid", (("Rook", "sedan"), ("Jackdaw", "SUV"), ("Magpie", "van"), ("Jay", "sports"))),
    ("Delphin", (("Pod", "van"), ("Fin", "sports"), ("Wake", "hatchback"), ("Reef", "estate"))),
    ("Ember", (("Cinder", "sedan"), ("Kindle", "SUV"), ("Hearth", "van"), ("Blaze", "sports"))),
    ("Falkner", (("Jess", "van"), ("Lure", "sports"), ("Hood", "hatchback"), ("Perch", "estate"))),
    ("Glacier", (("Serac", "hatchback"), ("Moraine", "estate"), ("Crevasse", "MPV"), ("Cirque", "pickup"))),
    ("Harrow", (("Tine", "MPV"), ("Plough", "pickup"), ("Sickle", "city car"), ("Scythe", "sedan"))),
    ("Isola", (("Atoll", "city car"), ("Lagoon", "sedan"), ("Cove", "SUV"), ("Islet", "van"))),
    ("Jasper", (("Agate", "SUV"), ("Opal", "van"), ("Topaz", "sports"), ("Beryl", "hatchback"))),
    ("Kairos", (("Moment", "sports"), ("Epoch", "hatchback"), ("Era", "estate"), ("Instant", "MPV"))),
    ("Larkspur", (("Trill", "estate"), ("Warble", "MPV"), ("Lilt", "pickup"), ("Carol", "city car"))),
    ("Monolith", (("Slab", "pickup"), ("Pillar", "city car"), ("Plinth", "sedan"), ("Obelisk", "SUV"))),
)

_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    # body type: parameter -> (low, high)
    "city car": dict(
        h=(1.45, 1.56),
        w=(1.60, 1.70),
        l=(3.00, 3.70),
        r=(0.300, 0.315),
        clr=(0.13, 0.15),
        belt=(0.58, 0.62),
        hood=(0.14, 0.18),
        boot=(0.02, 0.04),
        rf=(0.36, 0.40),
        rr=(0.86, 0.92),
        nose=(0.10, 0.14),
        rw=(0.80, 0.84),
        wb=(0.64, 0.68),
    ),
    "hatchback": dict(
        h=(1.42, 1.52),
        w=(1.70, 1.82),
        l=(3.90, 4.40),
        r=(0.315, 0.330),
        clr=(0.13, 0.15),
        belt=(0.60, 0.64),
        hood=(0.20, 0.24),
        boot=(0.03, 0.05),
        rf=(0.40, 0.44),
        rr=(0.84, 0.90),
        nose=(0.12, 0.16),
        rw=(0.78, 0.82),
        wb=(0.61, 0.64),
    ),
    "sedan": dict(
        h=(1.40, 1.50),
        w=(1.75, 1.90),
        l=(4.40, 5.10),
        r=(0.320, 0.340),
        clr=(0.12, 0.14),
        belt=(0.62, 0.66),
        hood=(0.25, 0.29),
        boot=(0.16, 0.20),
        rf=(0.40, 0.44),
        rr=(0.66, 0.70),
        nose=(0.12, 0.16),
        rw=(0.76, 0.80),
        wb=(0.58, 0.61),
    ),
    "estate": dict(
        h=(1.45, 1.56),
        w=(1.78, 1.90),
        l=(4.50, 5.00),
        r=(0.320, 0.340),
        clr=(0.13, 0.15),
        belt=(0.62, 0.66),
        hood=(0.24, 0.28),
        boot=(0.02, 0.04),
        rf=(0.39, 0.43),
        rr=(0.88, 0.93),
        nose=(0.12, 0.16),
        rw=(0.78, 0.82),
        wb=(0.58, 0.61),
    ),
    "SUV": dict(
        h=(1.60, 1.85),
        w=(1.80, 2.05),
        l=(4.20, 5.00),
        r=(0.350, 0.370),
        clr=(0.19, 0.23),
        belt=(0.58, 0.62),
        hood=(0.22, 0.26),
        boot=(0.02, 0.04),
        rf=(0.36, 0.40),
        rr=(0.87, 0.92),
        nose=(0.06, 0.10),
        rw=(0.82, 0.86),
        wb=(0.59, 0.62),
    ),
    "MPV": dict(
        h=(1.60, 1.80),
        w=(1.75, 1.92),
        l=(4.30, 4.90),
        r=(0.330, 0.345),
        clr=(0.14, 0.17),
        belt=(0.55, 0.58),
        hood=(0.12, 0.16),
        boot=(0.02, 0.03),
        rf=(0.28, 0.32),
        rr=(0.90, 0.94),
        nose=(0.10, 0.14),
        rw=(0.84, 0.88),
        wb=(0.60, 0.63),
    ),
    "van": dict(
        h=(1.85, 2.00),
        w=(1.90, 2.10),
        l=(4.80, 5.50),
        r=(0.345, 0.360),
        clr=(0.17, 0.20),
        belt=(0.52, 0.56),
        hood=(0.08, 0.11),
        boot=(0.01, 0.02),
        rf=(0.20, 0.24),
        rr=(0.96, 0.98),
        nose=(0.08, 0.12),
        rw=(0.92, 0.95),
        wb=(0.60, 0.64),
    ),
    "pickup": dict(
        h=(1.75, 1.90),
        w=(1.85, 2.10),
        l=(5.00, 5.50),
        r=(0.370, 0.380),
        clr=(0.21, 0.25),
        belt=(0.56, 0.60),
        hood=(0.22, 0.26),
        boot=(0.36, 0.40),
        rf=(0.34, 0.37),
        rr=(0.52, 0.55),
        nose=(0.06, 0.09),
        rw=(0.86, 0.90),
        wb=(0.58, 0.62),
    ),
    "sports": dict(
        h=(1.20, 1.32),
        w=(1.80, 1.95),
        l=(4.00, 4.70),
        r=(0.330, 0.345),
        clr=(0.10, 0.12),
        belt=(0.66, 0.70),
        hood=(0.32, 0.36),
        boot=(0.14, 0.18),
        rf=(0.50, 0.54),
        rr=(0.70, 0.74),
        nose=(0.16, 0.20),
        rw=(0.66, 0.70),
        wb=(0.57, 0.60),
    ),
}

_SEATS = {
    "city car": 4,
    "hatchback": 5,
    "sedan": 5,
    "estate": 5,
    "SUV": 5,
    "MPV": 7,
    "van": 3,
    "pickup": 5,
    "sports": 2,
}
_DOORS = {
    "city car": 3,
    "hatchback": 5,
    "sedan": 4,
    "estate": 5,
    "SUV": 5,
    "MPV": 5,
    "van": 4,
    "pickup": 4,
    "sports": 2,
}


def _unit(key: str) -> float:
    """A fixed pseudo-random number in [0, 1) from a string (blake2b), independent of numpy."""
    digest = hashlib.blake2b(key.encode("utf-8"), digest_size=8).digest()
    return int.from_bytes(digest, "little") / 2.0**64


def _pick(key: str, lo_hi: tuple[float, float], ndigits: int = 3) -> float:
    lo, hi = lo_hi
    return round(lo + (hi - lo) * _unit(key), ndigits)


def _build_model(model_id: int, maker: str, maker_id: int, k: int, name: str, body: str) -> CarModel:
    rng = _RANGES[body]
    key = f"{maker}/{name}"
    height = _pick(key + "/h", rng["h"], 2)
    width = _pick(key + "/w", rng["w"], 2)
    length = _pick(key + "/l", rng["l"], 2)
    wheel_r = _pick(key + "/r", rng["r"])
    clearance = _pick(key + "/clr", rng["clr"])
    # The beltline is a fraction of the height, but always clears the wheel tops by a few centimetres.
    belt = max(_pick(key + "/belt", rng["belt"]) * height, 2 * wheel_r + 0.08)
    wheelbase = _pick(key + "/wb", rng["wb"])
    front_overhang = (1.0 - wheelbase) * (0.52 + 0.08 * _unit(key + "/foh"))
    colours = sorted(COLOURS)
    n_colours = 4 + int(4 * _unit(key + "/ncol"))
    start = int(len(colours) * _unit(key + "/col0"))
    palette = tuple(colours[(start + 3 * i) % len(colours)] for i in range(n_colours))
    size_factor = height * width * length / 12.0
    engine = round(1.0 + 2.0 * _unit(key + "/eng") * size_factor, 1)
    return CarModel(
        model_id=model_id,
        maker=maker,
        maker_id=maker_id,
        model=name,
        maker_model_index=k,
        body_type=body,
        height_m=height,
        width_m=width,
        length_m=length,
        clearance_m=clearance,
        wheel_radius_m=wheel_r,
        wheelbase_frac=wheelbase,
        front_overhang_frac=round(front_overhang, 3),
        beltline_m=round(belt, 3),
        hood_frac=_pick(key + "/hood", rng["hood"]),
        boot_frac=_pick(key + "/boot", rng["boot"]),
        roof_front_frac=_pick(key + "/rf", rng["rf"]),
        roof_rear_frac=_pick(key + "/rr", rng["rr"]),
        nose_drop_m=_pick(key + "/nose", rng["nose"]),
        roof_width_frac=_pick(key + "/rw", rng["rw"]),
        cabin_width_frac=0.96,
        palette=palette,
        seats=_SEATS[body],
        doors=_DOORS[body],
        engine_size_l=engine,
        engine_power_bhp=round(60 + 90 * engine * (1.6 if body == "sports" else 1.0)),
        top_speed_mph=round(95 + 25 * engine * (1.5 if body == "sports" else 1.0)),
        average_mpg=round(70.0 - 12.0 * engine, 1),
    )


#: The catalogue's editions (module docstring); each is a prefix of the next.
EDITIONS: tuple[int, ...] = (1, 2)
LATEST_EDITION = EDITIONS[-1]
#: Edition 2's later generations of every first-edition model, in this order.
_GENERATIONS: tuple[str, ...] = ("II", "III")


def check_edition(edition: int) -> int:
    """``edition`` if it is one of ``EDITIONS``; raises ValueError naming the valid ones otherwise."""
    if edition not in EDITIONS:
        raise ValueError(f"catalogue edition must be one of {', '.join(map(str, EDITIONS))}, got {edition!r}")
    return edition


@lru_cache(maxsize=len(EDITIONS))
def catalogue(edition: int = LATEST_EDITION) -> tuple[CarModel, ...]:
    """All models of ``edition``, in ``model_id`` order (ids 1..N). Same on every call and machine."""
    check_edition(edition)
    models: list[CarModel] = []
    for maker_id, (maker, entries) in enumerate(_MAKERS, start=1):
        for k, (name, body) in enumerate(entries, start=1):
            models.append(_build_model(len(models) + 1, maker, maker_id, k, name, body))
    if edition >= 2:
        # Appended after every first-edition model, so that no earlier id moves.
        for maker_id, (maker, entries) in enumerate(_MAKERS, start=1):
            k = len(entries)
            for generation in _GENERATIONS:
                for name, body in entries:
                    k += 1
                    name_k = f"{name} {generation}"
                    models.append(_build_model(len(models) + 1, maker, maker_id, k, name_k, body))
    return tuple(models)


#: The parts ``catalogue_part`` accepts.
PARTS: tuple[str, ...] = ("train", "test", "all")
#: Share of models (in expectation) that the name hash puts in the test part.
TEST_FRACTION = 0.25


def model_part(maker: str, model: str) -> str:
    """``"test"`` or ``"train"``: the held-out part of the model ``maker``/``model`` (name hash)."""
    return "test" if _unit(f"heldout/{maker}/{model}") < TEST_FRACTION else "train"


@lru_cache(maxsize=len(PARTS) * len(EDITIONS))
def catalogue_part(part: str, edition: int = LATEST_EDITION) -> tuple[CarModel, ...]:
    """The models of one part (``train``, ``test`` or ``all``) of ``edition``, in ``model_id`` order.

    Raises ValueError naming the valid parts (or editions) for any other value.
    """
    if part not in PARTS:
        raise ValueError(f"catalogue part must be one of {', '.join(PARTS)}, got {part!r}")
    models = catalogue(edition)
    if part == "all":
        return models
    return tuple(m for m in models if model_part(m.maker, m.model) == part)


def get_model(model_id: int) -> CarModel:
    """The model with this ``model_id`` (the same in every edition that holds it); raises KeyError
    naming the valid range."""
    models = catalogue()
    if not 1 <= model_id <= len(models):
        raise KeyError(f"model_id {model_id} not in the catalogue (1..{len(models)})")
    return models[model_id - 1]
