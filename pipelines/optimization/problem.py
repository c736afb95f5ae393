"""The optimisation problem: the ring variables searched and the operating points they are held
at, the objectives and the constraints (with the default constraints of issue 9), and the design
matrix of ring values at operating points."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hifi_solver import outputs
from hifi_solver.outputs import Direction

if TYPE_CHECKING:
    from dataset.design_space import DesignSpace, DesignVariable


__all__ = [
    "DEFAULT_CONSTRAINED",
    "DEFAULT_CONSTRAINT_KINDS",
    "DEFAULT_OBJECTIVES",
    "Constraint",
    "Objective",
    "OperatingPoint",
    "check_outputs",
    "check_search_inputs",
    "default_constraints",
    "default_reference",
    "design_matrix",
    "operating_variables",
    "parse_operating",
    "ring_space",
    "ring_variables",
    "split_conditions",
    "worst",
]

# The default constraints of issue 9, each against the default design's value in the direction
# its output is better: the thinnest film of each land no thinner, the peak asperity pressure and
# the oil left on the down-strokes no larger.
DEFAULT_CONSTRAINED = ("moft_min_upper", "moft_min_lower", "contact_pressure_max", "oil_left_downstroke")


DEFAULT_CONSTRAINT_KINDS = tuple(
    (name, "min" if outputs.scalar(name).better is Direction.MAXIMIZE else "max") for name in DEFAULT_CONSTRAINED
)


def ring_variables(space: DesignSpace) -> tuple[DesignVariable, ...]:
    """The variables optimisation may vary, the levers (dataset.design_space.Role), in the space's order."""
    from dataset.design_space import Role

    return space.with_role(Role.LEVER)


def ring_space(space: DesignSpace | None = None) -> DesignSpace:
    """The ring variables of ``space`` (default: the default design space) as a space of their own."""
    from dataset.design_space import DesignSpace, default_design_space

    return DesignSpace(ring_variables(default_design_space() if space is None else space))


def operating_variables(space: DesignSpace) -> tuple[DesignVariable, ...]:
    """The operating conditions of the space (dataset.design_space.Role), in its order."""
    from dataset.design_space import Role

    return space.with_role(Role.OPERATING)


@dataclass(frozen=True)
class OperatingPoint:
    """Values of all operating variables of a space: ``values`` ((path, value [its unit]), ...) in
    the space's order."""

    values: tuple[tuple[str, float], ...]

    def as_dict(self) -> dict[str, float]:
        return dict(self.values)

    def __str__(self) -> str:
        return " ".join(f"{path}={value:g}" for path, value in self.values)


def split_conditions(items: Sequence[str], space: DesignSpace) -> tuple[list[str], dict[str, Any]]:
    """The ``items`` of :func:`parse_operating` less the assignments of case fields that are no
    variable of ``space`` (conditions the dataset holds fixed, e.g. engine.speed_rpm in a ring-only
    space): (the rest, in order and with their ``;`` points, {path: value} of those conditions).

    A condition holds for every point, so it must have one value wherever it is given; its value
    is read and checked as ``--set`` reads it (hifi_solver.case.parse_field_value). Raises
    ValueError naming the path otherwise.
    """
    from hifi_solver.case import SimulationCase, default_case, parse_field_value

    variables, fields = set(space.paths), set(SimulationCase.field_paths())
    rest: list[str] = []
    conditions: dict[str, Any] = {}
    for item in items:
        kept = []
        for token in item.replace(";", " ; ").replace(",", " ").split():
            path, sep, text = token.partition("=")
            if not sep or path in variables or path not in fields:
                kept.append(token)  # parse_operating's to judge
                continue
            value = parse_field_value(path, text)
            if conditions.get(path, value) != value:
                raise ValueError(f"operating {path} = {text!r} is not allowed: {path} is no variable of the dataset's "
                                 f"space, a condition of every point, and is already {conditions[path]!r}")  # fmt: skip
            conditions[path] = value
        rest.append(" ".join(kept))
    if conditions:
        default_case().replace(**conditions)  # ValueError naming a field whose value the case refuses
    return rest, conditions


def parse_operating(items: Sequence[str], space: DesignSpace) -> tuple[OperatingPoint, ...]:
    """Operating points from ``path=value`` assignments.

    ``items`` are tokens as a command line gives them; a token may hold several assignments
    separated by spaces or commas, and ``;`` (inside a token or as a token of its own) ends one
    point and starts the next. So ``["engine.speed_rpm=1200", "oil.viscosity_scale=1.0"]`` is one
    point and ``["engine.speed_rpm=1200; engine.speed_rpm=1800"]`` two; a command that takes the
    option repeatedly joins the repeats with ``;``. An operating variable a point does not name
    takes the space's default; no assignments at all give the one default point. Empty groups
    (a trailing ``;``) are skipped.

    Raises ValueError for an unknown path, a ring variable, a path given twice in one point, a
    value that is not a finite number or lies outside the variable's bounds, a malformed token, and
    a point given twice.
    """
    operating = {v.path: v for v in operating_variables(space)}
    ring = {v.path for v in ring_variables(space)}
    groups = " ".join(items).split(";")
    points: list[OperatingPoint] = []
    for group in groups:
        assignments = group.replace(",", " ").split()
        if not assignments:
            continue
        values = {path: v.default for path, v in operating.items()}
        named: set[str] = set()
        for assignment in assignments:
            path, sep, text = assignment.partition("=")
            if not sep or not path:
                raise ValueError(
                    f"operating {assignment!r} is not allowed: expected path=value such as engine.speed_rpm=1200"
                )
            if path in ring:
                raise ValueError(
                    f"operating {path} = {text!r} is not allowed: {path} is a ring variable, which the search varies; "
                    f"operating variables are {', '.join(operating) or 'none in this space'}"
                )
            if path not in operating:
                raise ValueError(
                    f"operating {path} = {text!r} is not allowed: unknown operating variable; "
                    f"expected one of {', '.join(operating) or 'none in this space'}"
                )
            if path in named:
                raise ValueError(f"operating {path} is given twice in the point {group.strip()!r}")
            variable = operating[path]
            try:
                value = float(text)
            except ValueError:
                value = math.nan
            if not (math.isfinite(value) and variable.low <= value <= variable.high):
                raise ValueError(
                    f"operating {path} = {text!r} is not allowed: expected a number in "
                    f"[{variable.low:g}, {variable.high:g}] {variable.unit}".rstrip()
                )
            values[path] = value
            named.add(path)
        point = OperatingPoint(tuple(values.items()))
        if point in points:
            raise ValueError(f"operating point {point} is given twice")
        points.append(point)
    if not points:
        points.append(OperatingPoint(tuple((path, v.default) for path, v in operating.items())))
    return tuple(points)


def design_matrix(space: DesignSpace, ring_values: ArrayLike, operating: Sequence[OperatingPoint]) -> NDArray:
    """Design values (p * n, d) in the space's variable order [their units] of n ring designs
    ``ring_values`` (n, r) (the :func:`ring_variables` order) at each of the p operating points:
    rows k * n ... (k + 1) * n - 1 are all designs at point k."""
    ring = ring_variables(space)
    ring_values = np.atleast_2d(np.asarray(ring_values, dtype=float))
    if ring_values.shape[1] != len(ring):
        raise ValueError(
            f"ring_values has {ring_values.shape[1]} columns; expected {len(ring)} ({', '.join(v.path for v in ring)})"
        )
    if not operating:
        raise ValueError("operating is empty: expected at least one operating point")
    n = len(ring_values)
    column = {path: k for k, path in enumerate(space.paths)}
    values = np.empty((len(operating) * n, space.dimension))
    ring_columns = [column[v.path] for v in ring]
    for k, point in enumerate(operating):
        block = values[k * n : (k + 1) * n]
        block[:, ring_columns] = ring_values
        for path, value in point.values:
            block[:, column[path]] = value
    return values


@dataclass(frozen=True)
class Objective:
    """A scalar output pushed in ``direction`` (a Direction, or its value "minimize"/"maximize");
    None takes the way the output is better (hifi_solver.outputs)."""

    name: str
    direction: Direction | str | None = None  # a Direction after __post_init__

    def __post_init__(self) -> None:
        if self.direction is None:
            direction = outputs.scalar(self.name).better
        else:
            try:
                direction = Direction(self.direction)
            except ValueError:
                raise ValueError(f"objective {self.name} direction = {self.direction!r} is not allowed: "
                                 "expected 'minimize' or 'maximize'") from None  # fmt: skip
        object.__setattr__(self, "direction", direction)

    @classmethod
    def parse(cls, text: str) -> Objective:
        """``NAME`` (the way the output is better), ``min:NAME`` or ``max:NAME``, as the command line writes them."""
        direction, sep, name = text.strip().rpartition(":")
        if not sep:
            return cls(name)
        if direction not in ("min", "max"):
            raise ValueError(f"objective {text!r} is not allowed: expected NAME, min:NAME or max:NAME")
        return cls(name, Direction.MINIMIZE if direction == "min" else Direction.MAXIMIZE)

    @property
    def sign(self) -> float:
        """+1 to minimise, -1 to maximise: ``sign * value`` is lower when better."""
        return self.direction.sign

    def describe(self) -> str:
        return f"{self.direction.verb} {self.name}"


DEFAULT_OBJECTIVES = (Objective("fmep_total"), Objective("oil_left_downstroke"))


@dataclass(frozen=True)
class Constraint:
    """A surrogate scalar output ``name`` held at most (``kind`` "max") or at least ("min") at
    ``bound`` [the output's unit], on the pessimistic value mean +- k std at the worst operating
    point (module docstring)."""

    name: str
    bound: float
    kind: str

    def __post_init__(self) -> None:
        if self.kind not in ("max", "min"):
            raise ValueError(f"constraint {self.name} kind = {self.kind!r} is not allowed: expected 'max' or 'min'")
        # A zero bound would leave the relative violation without a scale.
        if not (math.isfinite(self.bound) and self.bound != 0):
            raise ValueError(
                f"constraint {self.name} bound = {self.bound!r} is not allowed: expected a finite non-zero number "
                "(violations are measured relative to |bound|)"
            )

    @property
    def label(self) -> str:
        """Its key in trial constraints and in result columns, e.g. ``moft_min_upper_min``."""
        return f"{self.name}_{self.kind}"

    def describe(self) -> str:
        return f"{self.name} {'<=' if self.kind == 'max' else '>='} {self.bound:.6g}"

    def violation(self, value: ArrayLike) -> NDArray | float:
        """Relative violation of ``value`` [the output's unit], (value - bound) / |bound| for "max"
        and the reverse for "min": <= 0 met. Relative, so that MOFT [m] and pressure [Pa] weigh alike."""
        excess = np.asarray(value, dtype=float) - self.bound
        return (excess if self.kind == "max" else -excess) / abs(self.bound)


def default_constraints(reference: Mapping[str, float]) -> tuple[Constraint, ...]:
    """Issue 9's constraints against the default design's values ``reference`` (output name ->
    value, predicted or verified, the worst over the operating points): each land's minimum MOFT
    at least, contact_pressure_max and oil_left_downstroke at most the reference."""
    missing = [name for name, _ in DEFAULT_CONSTRAINT_KINDS if name not in reference]
    if missing:
        raise ValueError(f"reference lacks {', '.join(missing)}: the default constraints need a value for each")
    return tuple(Constraint(name, float(reference[name]), kind) for name, kind in DEFAULT_CONSTRAINT_KINDS)


def worst(name: str, values: ArrayLike) -> float:
    """The worst of an output's values (over operating points, say) [its unit]: the smallest of an
    output better high, the largest of one better low (hifi_solver.outputs)."""
    values = np.asarray(values, dtype=float)
    return float(values.min() if outputs.scalar(name).better is Direction.MAXIMIZE else values.max())


def default_reference(surrogate: Any, *, operating: Sequence[OperatingPoint]) -> dict[str, float]:
    """The default design's predicted means for :func:`default_constraints`: per output of
    DEFAULT_CONSTRAINED its :func:`worst` over the points."""
    space = surrogate.space
    default = np.array([[v.default for v in ring_variables(space)]])
    prediction = surrogate.predict(design_matrix(space, default, operating))
    check_outputs(surrogate, list(DEFAULT_CONSTRAINED))
    return {name: worst(name, prediction.mean[name]) for name in DEFAULT_CONSTRAINED}


def check_outputs(surrogate: Any, names: Sequence[str]) -> None:
    unknown = sorted({n for n in names if n not in surrogate.scalar_names})
    if unknown:
        predicted = ", ".join(surrogate.scalar_names)
        raise ValueError(f"output(s) {', '.join(unknown)} are not allowed: the surrogate predicts {predicted}")


def check_search_inputs(
    surrogate: Any,
    operating: Sequence[OperatingPoint],
    objectives: Sequence[Objective],
    constraints: Sequence[Constraint],
    k_sigma: float,
    max_failure_probability: float,
) -> None:
    if not objectives:
        raise ValueError("objectives is empty: expected one or two objectives")
    if len(objectives) > 2:
        raise ValueError(f"{len(objectives)} objectives are not allowed: expected one or two")
    names = [o.name for o in objectives]
    if len(set(names)) != len(names):
        raise ValueError(f"objectives repeat an output: {', '.join(names)}")
    labels = [c.label for c in constraints]
    if len(set(labels)) != len(labels):
        raise ValueError(f"constraints repeat a bound: {', '.join(labels)}")
    check_outputs(surrogate, [*names, *(c.name for c in constraints)])
    if not (math.isfinite(k_sigma) and k_sigma >= 0):
        raise ValueError(f"k_sigma = {k_sigma!r} is not allowed: expected a finite number >= 0")
    if not 0 < max_failure_probability < 1:
        raise ValueError(f"max_failure_probability = {max_failure_probability!r} is not allowed: expected in (0, 1)")
    if not operating:
        raise ValueError("operating is empty: expected at least one operating point")
    expected = {v.path for v in operating_variables(surrogate.space)}
    for point in operating:
        if set(point.as_dict()) != expected:
            raise ValueError(f"operating point {point} does not set exactly the space's operating variables "
                             f"{', '.join(sorted(expected))}; build points with parse_operating")  # fmt: skip
