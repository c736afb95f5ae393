"""What a cycle simulation reports, defined once: every summary scalar and every curve.

Each :class:`Scalar` carries its SI unit, how people read it (label, display scale and unit),
which way it is better, whether the surrogate learns it and whether the cycle solver's
periodicity check watches it; each :class:`Curve` its unit, label and whether the surrogate
learns it. Everything downstream reads these registries: the result's summary, failed rows, the
dataset store, the surrogate's outputs, the commands' displays, the optimiser's directions and
default constraints. A new summary output is its entry here and its computation in
:func:`hifi_solver.dynamics.metrics.cycle_metrics`.

The registries are ordered mappings (name -> entry): the order is the order of every table,
column block and surrogate output. Read them through :func:`scalars` and :func:`curves` at the
time of use rather than copying them at import, so that an output added at run time (a plug-in,
a test) is seen everywhere.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

__all__ = [
    "CURVE_REGISTRY",
    "SCALAR_REGISTRY",
    "Curve",
    "Direction",
    "Scalar",
    "curve_names",
    "curves",
    "display",
    "scalar",
    "scalar_names",
    "scalars",
]


class Direction(enum.Enum):
    """Which way a quantity is better (an output) or is pushed (an objective)."""

    MINIMIZE = "minimize"
    MAXIMIZE = "maximize"

    @property
    def sign(self) -> float:
        """+1 to minimise, -1 to maximise: ``sign * value`` is lower when better."""
        return 1.0 if self is Direction.MINIMIZE else -1.0

    @property
    def verb(self) -> str:
        return "minimise" if self is Direction.MINIMIZE else "maximise"


@dataclass(frozen=True)
class Scalar:
    """One summary scalar of a cycle: ``name`` (the summary key and the dataset column), ``unit``
    (SI), ``label`` and ``display_scale``/``display_unit`` for people (value * display_scale in
    display_unit), ``better``, ``learned`` (the surrogate predicts it), ``periodic`` (the change of
    its value from one period to the next is part of the solver's periodicity check) and
    ``shown`` (`tlocr simulate` and `dataset info` show it)."""

    name: str
    unit: str
    label: str
    better: Direction
    display_scale: float = 1.0
    display_unit: str = ""
    learned: bool = True
    periodic: bool = False
    shown: bool = True

    def __post_init__(self) -> None:
        if not self.display_unit:  # shown in its SI unit
            object.__setattr__(self, "display_unit", self.unit)


@dataclass(frozen=True)
class Curve:
    """One array over crank angle on the output grid: ``name``, ``unit`` (SI), ``label``,
    ``display_scale``/``display_unit``, ``learned`` (the surrogate predicts it) and ``may_be_nan``
    (undefined at some angles of a converged run)."""

    name: str
    unit: str
    label: str
    display_scale: float = 1.0
    display_unit: str = ""
    learned: bool = False
    may_be_nan: bool = False

    def __post_init__(self) -> None:
        if not self.display_unit:  # shown in its SI unit
            object.__setattr__(self, "display_unit", self.unit)


_LOWER, _HIGHER = Direction.MINIMIZE, Direction.MAXIMIZE
_KPA, _UM, _MPA = (1e-3, "kPa"), (1e6, "um"), (1e-6, "MPa")


def _scalar(name: str, unit: str, label: str, better: Direction, display: tuple[float, str] = (1.0, ""),
            **flags: bool) -> tuple[str, Scalar]:  # fmt: skip
    return name, Scalar(name, unit, label, better, *display, **flags)


# MOFT is measured from the liner's mean plane, the plateau MOFT from its plateau (the core
# profile's upper limit, ISO 13565-2): how close the ring runs to the asperity tops. More film is
# better (less boundary friction and wear), less oil left is better (oil consumption).
SCALAR_REGISTRY: dict[str, Scalar] = dict([
    _scalar("fmep_total", "Pa", "FMEP total", _LOWER, _KPA),
    _scalar("fmep_viscous", "Pa", "FMEP viscous", _LOWER, _KPA),
    _scalar("fmep_boundary", "Pa", "FMEP boundary", _LOWER, _KPA),
    # fmep_total times the (fixed) swept volume: the surrogate would only learn it twice.
    _scalar("friction_work", "J", "friction work per cycle", _LOWER, learned=False, periodic=True, shown=False),
    _scalar("moft_min_upper", "m", "minimum MOFT upper land", _HIGHER, _UM),
    _scalar("moft_min_lower", "m", "minimum MOFT lower land", _HIGHER, _UM),
    _scalar("moft_plateau_min_upper", "m", "minimum plateau MOFT upper", _HIGHER, _UM),
    _scalar("moft_plateau_min_lower", "m", "minimum plateau MOFT lower", _HIGHER, _UM),
    _scalar("moft_mean_upper", "m", "mean MOFT upper land", _HIGHER, _UM, shown=False),
    _scalar("moft_mean_lower", "m", "mean MOFT lower land", _HIGHER, _UM, shown=False),
    _scalar("oil_left_downstroke", "m", "oil left, down-strokes", _LOWER, _UM, periodic=True),
    _scalar("oil_left_upstroke", "m", "oil left, up-strokes", _LOWER, _UM, periodic=True),
    _scalar("contact_pressure_max", "Pa", "peak asperity pressure", _LOWER, _MPA),
])  # fmt: skip

# The learned curves in this order are the blocks of the surrogate's curve ensemble.
CURVE_REGISTRY: dict[str, Curve] = {
    curve.name: curve
    for curve in (
        Curve("crank_angle_deg", "deg", "crank angle"),
        Curve("piston_speed", "m/s", "piston speed U_p, positive up"),
        Curve("sliding_speed", "m/s", "sliding speed U = U_p + dz_g/dt"),
        # whole ring, the axial force on the ring, positive up
        Curve("friction_total", "N", "friction force", learned=True),
        Curve("friction_viscous", "N", "viscous friction force"),
        Curve("friction_boundary", "N", "boundary friction force"),
        Curve("moft_upper", "m", "MOFT upper land", *_UM, learned=True),
        Curve("moft_lower", "m", "MOFT lower land", *_UM, learned=True),
        Curve("moft_plateau_upper", "m", "plateau MOFT upper land", *_UM),
        Curve("moft_plateau_lower", "m", "plateau MOFT lower land", *_UM),
        Curve("twist", "rad", "twist"),
        Curve("groove_position", "m", "groove position z_g, 0 on the lower flank", *_UM),
        # undefined where |U| is near zero
        Curve("oil_left", "m", "oil left", *_UM, learned=True, may_be_nan=True),
    )
}


def scalars(*, learned: bool | None = None, periodic: bool | None = None,
            shown: bool | None = None) -> tuple[Scalar, ...]:  # fmt: skip
    """The registered scalars in order; a flag given keeps those with that value of it."""
    wanted = {"learned": learned, "periodic": periodic, "shown": shown}
    return tuple(s for s in SCALAR_REGISTRY.values()
                 if all(value is None or getattr(s, flag) is value for flag, value in wanted.items()))  # fmt: skip


def scalar_names(*, learned: bool | None = None) -> tuple[str, ...]:
    """The registered scalars' names in order (only the learned ones, or the others, if asked)."""
    return tuple(s.name for s in scalars(learned=learned))


def scalar(name: str) -> Scalar:
    """The registered scalar ``name``; ValueError naming the allowed ones otherwise."""
    try:
        return SCALAR_REGISTRY[name]
    except KeyError:
        raise ValueError(f"{name!r} is not a summary output: expected one of {', '.join(SCALAR_REGISTRY)}") from None


def display(name: str, *, curve: bool = False) -> tuple[str, float, str]:
    """(label, display scale, display unit) of output ``name``; for an output that is not
    registered (a model trained with another), its name, 1 and no unit."""
    entry = (CURVE_REGISTRY if curve else SCALAR_REGISTRY).get(name)
    return (entry.label, entry.display_scale, entry.display_unit) if entry else (name, 1.0, "")


def curves(*, learned: bool | None = None) -> tuple[Curve, ...]:
    """The registered curves in order (only the learned ones, or the others, if asked)."""
    return tuple(c for c in CURVE_REGISTRY.values() if learned is None or c.learned is learned)


def curve_names(*, learned: bool | None = None) -> tuple[str, ...]:
    return tuple(c.name for c in curves(learned=learned))
