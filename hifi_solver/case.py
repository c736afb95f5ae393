"""The simulation case: every input of one TLOCR cycle simulation.

A case is a tree of frozen dataclasses, one per physical part (engine, oil, liner, surface,
ring, groove, interface, gas, numerics), held by :class:`SimulationCase`. Every field carries
its unit, its source ("paper" for values taken from Söderfjäll et al., "assumed" for ours,
typical of a 130 mm bore heavy duty diesel ring) and its allowed range in the dataclass field
metadata, so that validation, the TOML file and the documentation come from one place.

Fields are addressed by dotted paths, ``"ring.land_width_upper"``; these paths are public
names (docs/model.md 3.11). SI units throughout; crank angles carry ``_deg`` and engine speed
``_rpm``. Temperatures are in kelvin; the Vogel law is written ``eta0 = a exp(b / (T + c))``
with ``c`` in kelvin, so the offset of 104.2 degC (docs/model.md 3.2) appears as -168.95 K.

Invalid values raise :class:`ValueError` naming the field path, the value and the allowed
range, at construction: a case that exists is a valid case.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Self

from hifi_solver.files import write_atomic
from hifi_solver.film.cavitation import CAVITATION_MODELS, Haggstrom

__all__ = [
    "Engine",
    "Gas",
    "Groove",
    "Interface",
    "Liner",
    "Numerics",
    "Oil",
    "Ring",
    "SimulationCase",
    "Surface",
    "default_case",
    "parse_field_value",
]

ZERO_CELSIUS = 273.15  # [K]


@dataclass(frozen=True)
class Allowed:
    """The allowed values of one field: an interval, a collection of choices, or anything."""

    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    high_open: bool = False
    choices: Collection[str] = ()

    def admits(self, value: Any) -> bool:
        if self.choices:
            return value in self.choices
        if isinstance(value, tuple):
            return all(self.admits(v) for v in value)
        if not isinstance(value, (int, float)):
            return True
        above = value > self.low if self.low_open else value >= self.low
        below = value < self.high if self.high_open else value <= self.high
        return above and below

    def describe(self, unit: str) -> str:
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        unit = f" {unit}" if unit and unit != "-" else ""
        if math.isinf(self.low) and math.isinf(self.high):
            return "a finite number"
        if math.isinf(self.high):
            return f"{'>' if self.low_open else '>='} {self.low:g}{unit}"
        if math.isinf(self.low):
            return f"{'<' if self.high_open else '<='} {self.high:g}{unit}"
        left = "(" if self.low_open else "["
        right = ")" if self.high_open else "]"
        return f"in {left}{self.low:g}, {self.high:g}{right}{unit}"


def parameter(
    default: Any,
    *,
    unit: str,
    source: str,
    doc: str,
    kind: type | None = None,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    choices: Collection[str] = (),
    since: tuple[str, Any] | None = None,
) -> Any:
    """A dataclass field with its unit, source, description and allowed range.

    ``kind`` is the value type (float, int, str or tuple for an array of floats); it defaults
    to the type of ``default``. A field whose default is None is optional: None means "not
    set" (see its doc for what is used instead) and it is left out of TOML files. ``since``, for a
    field added after datasets were made: (the SOLVER_VERSION current when it was added, its
    neutral value, the one that keeps the results of the solver before it). A dataset's
    configuration digest leaves the field out while it holds that value, so the stores made
    before it still resume (dataset.store.solver_config); any other value, a later default
    included, enters the digest.
    """
    if source not in ("paper", "assumed", "paper, fitted", "numerics"):
        raise ValueError(f"unknown source {source!r}")
    low, low_open = (gt, True) if gt is not None else (ge, False) if ge is not None else (-math.inf, False)
    high, high_open = (lt, True) if lt is not None else (le, False) if le is not None else (math.inf, False)
    allowed = Allowed(low, high, low_open, high_open, choices)
    value_kind = kind if kind is not None else type(default)
    return field(
        default=default,
        metadata={
            "unit": unit,
            "source": source,
            "doc": doc,
            "allowed": allowed,
            "kind": value_kind,
            "optional": default is None,
            "since": since,
        },
    )


def _coerce(path: str, value: Any, meta: Mapping[str, Any]) -> Any:
    """Check one value's type, finiteness and range; return it in its canonical type."""
    kind, allowed, unit = meta["kind"], meta["allowed"], meta["unit"]
    expected = allowed.describe(unit)
    if value is None:
        if meta["optional"]:
            return None
        raise ValueError(f"{path} = None is not allowed: expected {expected}")

    def bad(what: str) -> ValueError:
        return ValueError(f"{path} = {value!r} is not allowed: {what}; expected {expected}")

    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad("not a number")
        value = float(value)
        if not math.isfinite(value):
            raise bad("not finite")
    elif kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad("not an integer")
    elif kind is str:
        if not isinstance(value, str):
            raise bad("not a string")
    elif kind is tuple:
        if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
            raise bad("not an array of numbers")
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
            raise bad("not an array of numbers")
        value = tuple(float(v) for v in value)
        if not all(math.isfinite(v) for v in value):
            raise bad("not finite")
    if not allowed.admits(value):
        raise bad("out of range")
    return value


# Folders (os.pathsep-separated) whose files any case file may reference, besides its own folder.
SURFACE_PATH_VARIABLE = "TLOCR_SURFACE_PATH"


def _referenced_file(case_file: Path, name: str) -> Path:
    """The surface file a case file names, resolved; ValueError unless it exists in an allowed place
    (SimulationCase.from_toml)."""
    target = (case_file.parent / name).resolve()
    allowed = [case_file.parent.resolve()]
    allowed += [Path(p).resolve() for p in os.environ.get(SURFACE_PATH_VARIABLE, "").split(os.pathsep) if p]
    if not any(target.is_relative_to(folder) for folder in allowed):
        raise _fail("surface.file", name, f"a case file may name files in its own folder or below it, or below a "
                    f"folder of ${SURFACE_PATH_VARIABLE}")  # fmt: skip
    if not target.is_file():
        raise _fail("surface.file", name, f"no such file ({target})")
    return target


def _fail(path: str, value: Any, what: str) -> ValueError:
    return ValueError(f"{path} = {value!r} is not allowed: {what}")


@dataclass(frozen=True)
class _Section:
    """Base of the case sections: field validation at construction and dotted field paths."""

    section: ClassVar[str]
    # The ring's own sections hold a ring designer's levers; every other section holds the
    # conditions the ring runs in (engine, oil, liner, gas, ...), which an optimisation holds at
    # operating points (dataset.design_space.Role).
    ring_design: ClassVar[bool] = False

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = _coerce(f"{self.section}.{f.name}", getattr(self, f.name), f.metadata)
            object.__setattr__(self, f.name, value)
        self._check()

    def _check(self) -> None:
        """Checks that involve several fields of this section (subclasses add theirs)."""

    def path(self, name: str) -> str:
        return f"{self.section}.{name}"


@dataclass(frozen=True)
class Engine(_Section):
    """Crank-slider geometry and speed (docs/model.md 3.1)."""

    section: ClassVar[str] = "engine"
    bore: float = parameter(0.130, unit="m", source="paper", doc="cylinder bore", gt=0.0)
    stroke: float = parameter(0.160, unit="m", source="paper", doc="piston stroke (twice the crank radius)", gt=0.0)
    rod_length: float = parameter(0.255, unit="m", source="paper", doc="connecting rod length, pin to pin", gt=0.0)
    speed_rpm: float = parameter(1200.0, unit="rpm", source="paper", doc="crankshaft speed", gt=0.0, le=10000.0)

    def _check(self) -> None:
        if self.rod_length <= self.stroke / 2:
            raise _fail(self.path("rod_length"), self.rod_length, f"must exceed the crank radius {self.stroke / 2:g} m")


@dataclass(frozen=True)
class Oil(_Section):
    """Lubricant: Vogel viscosity law and density (docs/model.md 3.2)."""

    section: ClassVar[str] = "oil"
    vogel_a: float = parameter(
        7.356e-5,
        unit="Pa s",
        source="paper, fitted",
        doc="Vogel prefactor a in eta0 = a exp(b / (T + c)); fitted to the paper's 0.0067 Pa s at "
        "115 degC and 0.0036 Pa s at 150 degC plus an assumed 0.070 Pa s at 40 degC (10W-30)",
        gt=0.0,
    )
    vogel_b: float = parameter(989.0, unit="K", source="paper, fitted", doc="Vogel exponent scale b", gt=0.0)
    vogel_c: float = parameter(
        104.2 - ZERO_CELSIUS,
        unit="K",
        source="paper, fitted",
        doc="Vogel temperature offset c (T + c must stay positive); 104.2 degC in the Celsius form",
    )
    viscosity_scale: float = parameter(
        1.0, unit="-", source="assumed", doc="factor on eta0, a design-space lever for other oils", gt=0.0
    )
    constant_viscosity: float | None = parameter(
        None,
        unit="Pa s",
        source="assumed",
        kind=float,
        gt=0.0,
        doc="if set, eta0 everywhere instead of the Vogel law (the paper's 0.03 Pa s study, Fig. 9)",
    )
    density: float = parameter(850.0, unit="kg/m3", source="assumed", doc="density rho0 of the full film", gt=0.0)


@dataclass(frozen=True)
class Liner(_Section):
    """Cylinder liner: temperatures at the ring's TDC, mid-stroke and BDC positions, material."""

    section: ClassVar[str] = "liner"
    temperature_tdc: float = parameter(
        150.0 + ZERO_CELSIUS, unit="K", source="paper", doc="liner temperature at the ring's TDC position", gt=0.0
    )
    temperature_mid: float = parameter(
        95.0 + ZERO_CELSIUS,
        unit="K",
        source="paper",
        doc="liner temperature at half the stroke from TDC (not 90 deg crank)",
        gt=0.0,
    )
    temperature_bdc: float = parameter(
        115.0 + ZERO_CELSIUS, unit="K", source="paper", doc="liner temperature at the ring's BDC position", gt=0.0
    )
    elastic_modulus: float = parameter(120e9, unit="Pa", source="assumed", doc="grey cast iron Young's modulus", gt=0.0)
    poisson_ratio: float = parameter(
        0.25, unit="-", source="assumed", doc="grey cast iron Poisson ratio", ge=0.0, lt=0.5
    )
    hardness: float = parameter(
        3e9, unit="Pa", source="assumed", doc="liner hardness, the plastic limit of contact", gt=0.0
    )


@dataclass(frozen=True)
class Surface(_Section):
    """Liner topography: a synthetic plateau-honed surface, a smooth one, or a measured file."""

    section: ClassVar[str] = "surface"
    kind: str = parameter(
        "synthetic",
        unit="-",
        source="assumed",
        choices=("synthetic", "smooth", "file"),
        doc="synthetic plateau-honed liner, smooth liner (no roughness, no contact), or a measured file",
    )
    file: str = parameter(
        "",
        unit="-",
        source="assumed",
        doc="height map readable by SurfaceTopography, when kind = 'file'; relative to the case file",
    )
    seed: int = parameter(0, unit="-", source="assumed", doc="seed of the synthetic surface", ge=0)
    patch_size: float = parameter(0.5e-3, unit="m", source="assumed", doc="side of the synthetic square patch", gt=0.0)
    pixels: int = parameter(
        256, unit="-", source="assumed", doc="grid points per side of the synthetic patch", ge=16, le=4096
    )
    rpk: float = parameter(
        0.2e-6, unit="m", source="assumed", doc="target reduced peak height Rpk (ISO 13565-2)", gt=0.0
    )
    rk: float = parameter(
        0.6e-6, unit="m", source="assumed", doc="target core roughness depth Rk (ISO 13565-2)", gt=0.0
    )
    rvk: float = parameter(
        1.5e-6, unit="m", source="assumed", doc="target reduced valley depth Rvk (ISO 13565-2)", gt=0.0
    )
    honing_angle_deg: float = parameter(
        40.0, unit="deg", source="assumed", doc="included cross-hatch angle of the honing valleys", gt=0.0, lt=180.0
    )
    separations: int = parameter(
        80,
        unit="-",
        source="numerics",
        doc="mean separations at which the contact and flow tables are computed (placed by "
        "hifi_solver.surface.tables.table_separations, docs/model.md 3.6)",
        ge=8,
        le=400,
    )

    def _check(self) -> None:
        if self.kind == "file" and not self.file:
            raise _fail(self.path("file"), self.file, "a file is needed when surface.kind = 'file'")


@dataclass(frozen=True)
class Ring(_Section):
    """Twin land oil control ring: cross section, lands, material and expander (docs/model.md 3.3, 3.10).

    Axial positions are measured up from the section's mid-height; the lands run on the liner
    side. ``land_spacing`` is centre to centre, ``land_offset`` moves the pair up.
    """

    section: ClassVar[str] = "ring"
    ring_design: ClassVar[bool] = True
    height: float = parameter(4.0e-3, unit="m", source="assumed", doc="axial height of the ring body", gt=0.0)
    radial_width: float = parameter(
        2.8e-3, unit="m", source="assumed", doc="radial width from the land faces to the inner side", gt=0.0
    )
    land_width_upper: float = parameter(
        0.25e-3, unit="m", source="assumed", doc="axial width of the upper land", gt=0.0
    )
    land_width_lower: float = parameter(
        0.25e-3, unit="m", source="assumed", doc="axial width of the lower land", gt=0.0
    )
    land_height: float = parameter(
        0.25e-3, unit="m", source="assumed", doc="radial height of each land above the ring's outer face", gt=0.0
    )
    land_opening_upper: float = parameter(
        1.2e-6, unit="m", source="paper", doc="upper land edge height above its centre (parabolic profile)", ge=0.0
    )
    land_opening_lower: float = parameter(
        1.2e-6, unit="m", source="paper", doc="lower land edge height above its centre (parabolic profile)", ge=0.0
    )
    land_spacing: float = parameter(
        1.8e-3, unit="m", source="assumed", doc="axial distance between the land centres", gt=0.0
    )
    land_offset: float = parameter(
        0.0, unit="m", source="assumed", doc="height of the land pair midpoint above mid-height"
    )
    inter_land_depth: float = parameter(
        0.8e-3,
        unit="m",
        source="assumed",
        doc="radial depth of the groove between the lands, from the land faces",
        gt=0.0,
    )
    expander_seat_radius: float = parameter(
        1.0e-3, unit="m", source="assumed", doc="radius of the semicircular expander seat on the inner side", gt=0.0
    )
    web_solid_fraction: float = parameter(
        0.5, unit="-", source="assumed", doc="solid share of the web left by the drain slots", gt=0.0, le=1.0
    )
    chamfer: float = parameter(
        0.0, unit="m", source="assumed", doc="45 deg chamfer on the body's outer corners", ge=0.0
    )
    elastic_modulus: float = parameter(200e9, unit="Pa", source="assumed", doc="steel Young's modulus", gt=0.0)
    poisson_ratio: float = parameter(0.3, unit="-", source="assumed", doc="steel Poisson ratio", ge=0.0, lt=0.5)
    density: float = parameter(7850.0, unit="kg/m3", source="assumed", doc="steel density", gt=0.0)
    expander_load: float = parameter(
        750.0,
        unit="N/m",
        source="assumed",
        doc="expander force per unit bore circumference R_t (~49 N tangential)",
        gt=0.0,
    )
    expander_mass: float = parameter(
        0.012, unit="kg/m", source="assumed", doc="expander mass per unit circumference, moving with the ring", ge=0.0
    )
    # Overrides of what the section model gives the twist (docs/model.md 3.8.4, 6.6): for studies of
    # the twist's own dynamics, e.g. the paper's reversal bump (hifi_solver.presets).
    twist_stiffness: float | None = parameter(
        None, since=("0.3.0", None), unit="N m/m per rad", source="assumed", kind=float, gt=0.0,
        doc="twist stiffness K_phi per unit bore circumference; default the section model's",
    )  # fmt: skip
    twist_inertia: float | None = parameter(
        None, since=("0.3.0", None), unit="kg m", source="assumed", kind=float, ge=0.0,
        doc="polar inertia of the section per unit bore circumference about its centroid; default the section "
        "model's; 0 is a quasi-static twist (the moment balance holds at every instant)",
    )  # fmt: skip

    def land_centre(self, land: str) -> float:
        """Axial position [m] of a land's centre ("upper" or "lower") above mid-height."""
        sign = {"upper": 1.0, "lower": -1.0}[land]
        return self.land_offset + sign * self.land_spacing / 2

    def _check(self) -> None:
        half = self.height / 2
        top = self.land_centre("upper") + self.land_width_upper / 2
        bottom = self.land_centre("lower") - self.land_width_lower / 2
        if top > half - self.chamfer:
            raise _fail(
                self.path("land_spacing"),
                self.land_spacing,
                f"the upper land reaches {top:g} m, above the ring's top {half - self.chamfer:g} m "
                "(height/2 less the chamfer); reduce land_spacing, land_offset or land_width_upper",
            )
        if bottom < -half + self.chamfer:
            raise _fail(
                self.path("land_spacing"),
                self.land_spacing,
                f"the lower land reaches {bottom:g} m, below the ring's bottom {-half + self.chamfer:g} m "
                "(height/2 less the chamfer); reduce land_spacing, raise land_offset or reduce land_width_lower",
            )
        gap = self.land_spacing - (self.land_width_upper + self.land_width_lower) / 2
        if gap <= 0:
            raise _fail(
                self.path("land_spacing"),
                self.land_spacing,
                f"the lands overlap (gap {gap:g} m); land_spacing must exceed the mean land width "
                f"{(self.land_width_upper + self.land_width_lower) / 2:g} m",
            )
        if self.inter_land_depth >= self.radial_width:
            raise _fail(
                self.path("inter_land_depth"),
                self.inter_land_depth,
                f"must be less than ring.radial_width = {self.radial_width:g} m",
            )
        if self.land_height >= self.inter_land_depth:
            raise _fail(
                self.path("land_height"),
                self.land_height,
                f"must be less than ring.inter_land_depth = {self.inter_land_depth:g} m",
            )
        if self.expander_seat_radius >= min(half, self.radial_width - self.inter_land_depth):
            raise _fail(
                self.path("expander_seat_radius"),
                self.expander_seat_radius,
                "must be less than half the height and less than the web left behind the inter-land groove "
                f"({min(half, self.radial_width - self.inter_land_depth):g} m)",
            )
        if self.chamfer >= min(half, self.radial_width) / 2:
            raise _fail(self.path("chamfer"), self.chamfer, f"must be less than {min(half, self.radial_width) / 2:g} m")


@dataclass(frozen=True)
class Groove(_Section):
    """Piston ring groove: clearance, flank overlap and the flank interface (docs/model.md 3.5)."""

    section: ClassVar[str] = "groove"
    clearance: float = parameter(100e-6, unit="m", source="paper", doc="groove height minus ring height, c_g", gt=0.0)
    flank_overlap_reduction: float = parameter(
        0.3e-3,
        unit="m",
        source="assumed",
        doc="ring radial width minus the radial overlap of ring and groove flank",
        ge=0.0,
    )
    elastic_modulus: float | None = parameter(
        None, unit="Pa", source="assumed", kind=float, gt=0.0, doc="flank contact modulus; default the liner's"
    )
    hardness: float | None = parameter(
        None, unit="Pa", source="assumed", kind=float, gt=0.0, doc="flank contact hardness; default the liner's"
    )
    oil_viscosity: float | None = parameter(
        None,
        unit="Pa s",
        source="assumed",
        kind=float,
        gt=0.0,
        doc="groove oil viscosity; default the local liner value",
    )
    contact_offset: float = parameter(
        0.0, since=("0.3.0", 0.0), unit="m", source="assumed", ge=-20e-6, le=20e-6,
        doc="shift of the flank contact curve: P_c(g - offset), so that contact starts this much earlier "
        "(negative: later) than the upside-down liner's curve says",
    )  # fmt: skip
    contact_scale: float = parameter(
        1.0, since=("0.3.0", 1.0), unit="-", source="assumed", gt=0.0, le=1e3,
        doc="factor on the flank contact pressure of the upside-down liner's curve",
    )  # fmt: skip
    flank_film: str = parameter(
        "flooded",
        unit="-",
        source="paper",
        choices=("flooded", "cavitating"),
        doc="flank squeeze films: always full of oil (the paper's), or partly filled with the Häggström "
        "mass-conserving cavitation (interface.beta, alpha) and oil at ambient pressure at both ends",
    )


@dataclass(frozen=True)
class Interface(_Section):
    """Liner/land interface: cavitation model and boundary friction (docs/model.md 3.4, 3.7)."""

    section: ClassVar[str] = "interface"
    cavitation: str = parameter(
        "haggstrom",
        unit="-",
        source="paper",
        choices=CAVITATION_MODELS.keys(),  # a live view: a model registered later is a choice too
        doc="cavitation model: Häggström density/viscosity scaling (the paper's), LCP, or half-Sommerfeld",
    )
    beta: float = parameter(Haggstrom.beta, unit="Pa", source="paper", doc="Häggström transition width", gt=0.0)
    alpha: float = parameter(
        Haggstrom.alpha, unit="-", source="paper", doc="Häggström residual density and viscosity", gt=0.0, lt=1.0
    )
    mu_boundary: float = parameter(0.1, unit="-", source="paper", doc="boundary friction coefficient mu_b", ge=0.0)
    u_lim: float = parameter(
        0.4, unit="m/s", source="paper", doc="boundary friction ramp speed; 0 means g = sign(speed)", ge=0.0
    )
    friction_speed: str = parameter(
        "piston",
        unit="-",
        source="paper",
        choices=("piston", "ring"),
        doc="speed whose ramp over u_lim scales the boundary friction: the piston's (as the paper) or the ring's "
        "on the liner",
    )
    friction_sign: str = parameter(
        "sliding",
        since=("0.3.0", "sliding"),
        unit="-",
        source="assumed",
        choices=("sliding", "piston"),
        doc="direction of the boundary friction: against the ring's sliding on the liner (never does positive "
        "work), or against the piston's motion (the paper's eq. 8: does positive work while the ring crosses "
        "its groove against the piston near a dead centre)",
    )

    def _check(self) -> None:
        if self.friction_speed == "ring" and self.u_lim < 1e-3:
            raise _fail(
                self.path("u_lim"),
                self.u_lim,
                "must be at least 1e-3 m/s when interface.friction_speed = 'ring' (stick-slip defeats Newton)",
            )
        if CAVITATION_MODELS[self.cavitation].kernel_code is None:
            raise _fail(self.path("cavitation"), self.cavitation,
                        "the model has no compiled kernel, so the cycle solver cannot run it")  # fmt: skip


@dataclass(frozen=True)
class Gas(_Section):
    """Optional inter-ring gas pressures above and below the ring, over crank angle (gauge)."""

    section: ClassVar[str] = "gas"
    crank_angle_deg: tuple[float, ...] = parameter(
        (),
        unit="deg",
        source="assumed",
        kind=tuple,
        ge=0.0,
        le=720.0,
        doc="increasing crank angles of the pressure curves; empty means zero gauge pressure",
    )
    pressure_above: tuple[float, ...] = parameter(
        (), unit="Pa", source="assumed", kind=tuple, doc="gauge pressure above the ring"
    )
    pressure_below: tuple[float, ...] = parameter(
        (), unit="Pa", source="assumed", kind=tuple, doc="gauge pressure below the ring"
    )

    def _check(self) -> None:
        n = len(self.crank_angle_deg)
        for name in ("pressure_above", "pressure_below"):
            if len(getattr(self, name)) != n:
                raise _fail(self.path(name), getattr(self, name), f"needs one value per crank angle ({n})")
        if n == 1 or any(b <= a for a, b in zip(self.crank_angle_deg, self.crank_angle_deg[1:], strict=False)):
            raise _fail(
                self.path("crank_angle_deg"), self.crank_angle_deg, "must be empty or at least two increasing angles"
            )


@dataclass(frozen=True)
class Numerics(_Section):
    """Discretisation, tolerances, step control and cycle count of the solver (docs/model.md 3.9)."""

    section: ClassVar[str] = "numerics"
    land_nodes: int = parameter(81, unit="-", source="numerics", doc="film nodes across each land", ge=5, le=5001)
    flank_nodes: int = parameter(
        21, unit="-", source="numerics", doc="film nodes across each groove flank", ge=5, le=2001
    )
    output_points: int = parameter(
        721, unit="-", source="numerics", doc="points of the fixed output grid over the 720 deg cycle", ge=9, le=100001
    )
    newton_tolerance: float = parameter(
        1e-6,
        unit="-",
        source="numerics",
        doc="Newton stop: largest scaled residual (flux rows relative to U h / 2, force rows to R_t); "
        "1e-6 keeps the cycle mass balance near 1e-5 and FMEP within 2e-5 of 1e-8; below 1e-10 the "
        "rows' round-off is reached first on some steps (1e-12 fails the default case)",
        ge=1e-10,
        lt=1e-2,
    )
    newton_max_iterations: int = parameter(
        30, unit="-", source="numerics", doc="Newton iterations per step", ge=2, le=1000
    )
    step_tolerance: float = parameter(
        5e-2,
        unit="-",
        source="numerics",
        doc="local time error per step on the ring's degrees of freedom and stored film volumes, relative to "
        "their scales (1 um, the groove clearance, 1 um / land spacing)",
        gt=0.0,
        lt=1.0,
    )
    max_step_deg: float = parameter(
        2.0, unit="deg", source="numerics", doc="largest time step in crank angle", gt=0.0, le=90.0
    )
    min_step_deg: float = parameter(
        1e-7, unit="deg", source="numerics", doc="smallest time step before the run is declared failed", gt=0.0
    )
    elastic_modes: int = parameter(
        8,
        unit="-",
        source="numerics",
        ge=0,
        le=64,
        doc="land-face compliance modes kept (largest eigenvalues of the FE compliance); 0 is a rigid section",
    )
    max_cycles: int = parameter(
        8,
        unit="-",
        source="numerics",
        doc="cycles after the start-up period before giving up on periodicity",
        ge=1,
        le=100,
    )
    periodicity_tolerance: float = parameter(
        1e-3,
        unit="-",
        source="numerics",
        doc="largest change between the last two periods of the ring's state at the period boundary (relative "
        "to its scales), the friction work and the oil left (relative)",
        gt=0.0,
        lt=1.0,
    )
    wall_time_limit: float = parameter(
        600.0, unit="s", source="numerics", doc="wall-clock limit of one simulation", gt=0.0
    )

    def _check(self) -> None:
        if self.min_step_deg >= self.max_step_deg:
            raise _fail(
                self.path("min_step_deg"),
                self.min_step_deg,
                f"must be below numerics.max_step_deg = {self.max_step_deg:g}",
            )


SECTIONS: tuple[type[_Section], ...] = (Engine, Oil, Liner, Surface, Ring, Groove, Interface, Gas, Numerics)


# The largest ring radial width and height, as a fraction 1 / RING_SIZE_PER_BORE of the bore.
RING_SIZE_PER_BORE = 10.0


@dataclass(frozen=True)
class SimulationCase:
    """All inputs of one simulation; build with :func:`default_case` and :meth:`replace`."""

    engine: Engine = field(default_factory=Engine)
    oil: Oil = field(default_factory=Oil)
    liner: Liner = field(default_factory=Liner)
    surface: Surface = field(default_factory=Surface)
    ring: Ring = field(default_factory=Ring)
    groove: Groove = field(default_factory=Groove)
    interface: Interface = field(default_factory=Interface)
    gas: Gas = field(default_factory=Gas)
    numerics: Numerics = field(default_factory=Numerics)

    def __post_init__(self) -> None:
        for cls in SECTIONS:
            if not isinstance(getattr(self, cls.section), cls):
                raise ValueError(
                    f"{cls.section} must be a {cls.__name__}, got {type(getattr(self, cls.section)).__name__}"
                )
        # An oil control ring's radial wall and height are a few percent of the bore (2.8 and 4 mm on
        # the default 130 mm); a tenth of the bore for either is several times any real ring, and
        # keeps the cross section (and so its mesh) within what a solve can hold (section_cost).
        for name in ("radial_width", "height"):
            if getattr(self.ring, name) > self.engine.bore / RING_SIZE_PER_BORE:
                raise _fail(
                    f"ring.{name}",
                    getattr(self.ring, name),
                    f"must be at most engine.bore / {RING_SIZE_PER_BORE:g} = "
                    f"{self.engine.bore / RING_SIZE_PER_BORE:g} m (a ring that bore can hold)",
                )
        coldest = min(self.liner.temperature_tdc, self.liner.temperature_mid, self.liner.temperature_bdc)
        if coldest + self.oil.vogel_c <= 0 and self.oil.constant_viscosity is None:
            raise _fail(
                "oil.vogel_c",
                self.oil.vogel_c,
                f"T + c must be positive at every liner temperature; the coldest is {coldest:g} K",
            )

    # -- dotted paths -------------------------------------------------------------------------

    @staticmethod
    def field_paths() -> tuple[str, ...]:
        """Every public dotted path, section by section."""
        return tuple(f"{cls.section}.{f.name}" for cls in SECTIONS for f in dataclasses.fields(cls))

    @staticmethod
    def field_info(path: str) -> Mapping[str, Any]:
        """Unit, source, doc, allowed range, kind, whether optional and ``since`` (see :func:`parameter`)
        of the field at a dotted path."""
        section, name = _split(path)
        return next(f for f in dataclasses.fields(section) if f.name == name).metadata

    @staticmethod
    def is_ring_design(path: str) -> bool:
        """Whether the field at a dotted path is part of the ring's design (a lever) rather than
        of the conditions it runs in."""
        return _split(path)[0].ring_design

    def get(self, path: str) -> Any:
        section, name = _split(path)
        return getattr(getattr(self, section.section), name)

    def replace(self, **changes: Any) -> Self:
        """A new case with fields changed by dotted path: ``case.replace(**{"ring.height": 4e-3})``."""
        grouped: dict[str, dict[str, Any]] = {}
        for path, value in changes.items():
            section, name = _split(path)
            grouped.setdefault(section.section, {})[name] = value
        parts = {key: dataclasses.replace(getattr(self, key), **values) for key, values in grouped.items()}
        return dataclasses.replace(self, **parts)

    # -- TOML ---------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Nested plain values, optional fields that are not set left out."""
        out: dict[str, dict[str, Any]] = {}
        for cls in SECTIONS:
            part = getattr(self, cls.section)
            values = {f.name: getattr(part, f.name) for f in dataclasses.fields(part)}
            out[cls.section] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in values.items() if v is not None}
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, origin: str = "case") -> Self:
        """A case from nested values; missing fields keep their defaults, unknown keys are errors."""
        sections = {c.section: c for c in SECTIONS}
        parts: dict[str, _Section] = {}
        for key, values in data.items():
            if key not in sections:
                raise ValueError(f"{origin}: unknown section [{key}]; known sections: {', '.join(sections)}")
            if not isinstance(values, Mapping):
                raise ValueError(f"{origin}: {key} must be a table of fields, got {values!r}")
            names = {f.name for f in dataclasses.fields(sections[key])}
            for name in values:
                if name not in names:
                    raise ValueError(
                        f"{origin}: unknown field {key}.{name}; fields of [{key}]: {', '.join(sorted(names))}"
                    )
            parts[key] = sections[key](**values)
        return cls(**parts)

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str]) -> Self:
        """Read a case file; a relative surface file is taken relative to the case file.

        A case file may come from someone else, so the surface file it names must exist and lie
        in the case file's folder or below it, or below a folder of ``$TLOCR_SURFACE_PATH``
        (folders separated by ``os.pathsep``): a case file cannot make the solver read anything
        else. Symbolic links are followed before the check.
        """
        from hifi_solver.files import read_toml

        path = Path(path)
        data = read_toml(path, "case file")
        surface = data.get("surface")
        if isinstance(surface, dict) and isinstance(surface.get("file"), str) and surface["file"]:
            surface["file"] = str(_referenced_file(path, surface["file"]))
        return cls.from_dict(data, origin=str(path))

    def to_toml(self, path: str | os.PathLike[str] | None = None, *, comments: bool = True) -> str:
        """The case as TOML text (every field, with unit and source as comments); written if a path is given.

        The file is written atomically (temporary file, then rename), so a crash never leaves half a case.
        """
        lines: list[str] = []
        for cls in SECTIONS:
            part = getattr(self, cls.section)
            lines.append(f"[{cls.section}]")
            for f in dataclasses.fields(part):
                value = getattr(part, f.name)
                meta = f.metadata
                note = f"  # [{meta['unit']}] {meta['doc']} ({meta['source']})" if comments else ""
                if value is None:
                    lines.append(f"# {f.name} = (not set){note}")
                else:
                    lines.append(f"{f.name} = {_toml_value(value)}{note}")
            lines.append("")
        text = "\n".join(lines)
        if path is not None:
            write_atomic(Path(path), text)
        return text


def _split(path: str) -> tuple[type[_Section], str]:
    sections = {c.section: c for c in SECTIONS}
    head, _, name = path.partition(".")
    if head not in sections or name not in {f.name for f in dataclasses.fields(sections[head])}:
        raise ValueError(f"unknown case field {path!r}; fields are section.name, e.g. 'ring.land_width_upper'")
    return sections[head], name


def _toml_value(value: Any) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        return repr(value)  # shortest text that reads back to the same float
    if isinstance(value, tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return str(value)


def default_case() -> SimulationCase:
    """The paper's engine and a typical 130 mm bore TLOCR (docs/model.md 3.10)."""
    return SimulationCase()


def parse_field_value(path: str, text: str) -> Any:
    """The value of a ``--set path=value`` assignment, typed by the field at ``path``.

    Numbers are read as numbers, arrays as comma-separated numbers, ``none`` clears an optional
    field; the result is checked when the case is built.
    """
    _split(path)
    meta = SimulationCase.field_info(path)
    kind = meta["kind"]
    if meta["optional"] and text.strip().lower() == "none":
        return None
    try:
        if kind is float:
            return float(text)
        if kind is int:
            return int(text)
        if kind is tuple:
            return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        what = {float: "a number", int: "an integer", tuple: "comma-separated numbers"}[kind]
        raise ValueError(f"{path} = {text!r} is not allowed: expected {what}") from None
    return text
