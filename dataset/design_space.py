"""Design spaces: named case fields with bounds, and the map between the unit cube and cases.

docs/model.md 3.11. A :class:`DesignVariable` names a case field by its dotted path (a public
name), with its unit, bounds, default and whether it is sampled on a log scale. A
:class:`DesignSpace` is an ordered tuple of them; a point of the unit cube [0, 1]^d maps to a
case by placing each coordinate between its variable's bounds (geometrically for log scale).
Bounds are checked against the case's own allowed ranges, so every point of the space is a
valid case (cross-field checks, such as lands that must fit the ring height, are checked at the
corners of the space by :meth:`DesignSpace.check_corners`).
"""

from __future__ import annotations

import enum
import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hifi_solver.case import SimulationCase, default_case

__all__ = ["DesignSpace", "DesignVariable", "Role", "default_design_space"]


class Role(enum.Enum):
    """What a design variable is to an optimisation: a ring designer's ``LEVER``, which it varies,
    or an ``OPERATING`` condition, held at operating points so that a design never "wins" by
    running slower or on thinner oil (docs/model.md 3.11)."""

    LEVER = "lever"
    OPERATING = "operating"

    @classmethod
    def of(cls, path: str) -> Role:
        """The role a field has unless a space says otherwise: a lever for the ring's own fields,
        an operating condition for the rest (hifi_solver.case: ``ring_design`` of its section)."""
        return cls.LEVER if SimulationCase.is_ring_design(path) else cls.OPERATING


@dataclass(frozen=True)
class DesignVariable:
    """One design variable: a case field (dotted path) between ``low`` and ``high`` [its unit],
    with its ``role`` (None: :meth:`Role.of` its path; a Role or its value)."""

    path: str
    low: float
    high: float
    default: float
    unit: str = ""
    log_scale: bool = False
    role: Role | str | None = None  # a Role after __post_init__

    def __post_init__(self) -> None:
        info = SimulationCase.field_info(self.path)  # raises for an unknown path
        try:
            object.__setattr__(self, "role", Role.of(self.path) if self.role is None else Role(self.role))
        except ValueError:
            raise ValueError(f"{self.path}.role = {self.role!r} is not allowed: expected "
                             f"{' or '.join(repr(r.value) for r in Role)}") from None  # fmt: skip
        if info["kind"] not in (float, int):
            raise ValueError(f"{self.path}: a design variable must be a numeric case field")
        for name in ("low", "high", "default"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"{self.path}.{name} = {value!r} is not allowed: expected a finite number")
            if not info["allowed"].admits(value):
                raise ValueError(
                    f"{self.path}.{name} = {value!r} is not allowed: outside the field's range "
                    f"{info['allowed'].describe(info['unit'])}"
                )
        if not self.low < self.high:
            raise ValueError(f"{self.path}: low = {self.low!r} must be below high = {self.high!r}")
        if not self.low <= self.default <= self.high:
            raise ValueError(f"{self.path}.default = {self.default!r} is not allowed: expected in [low, high]")
        if self.log_scale and self.low <= 0:
            raise ValueError(f"{self.path}: log_scale needs low > 0, got {self.low!r}")
        if not self.unit:
            object.__setattr__(self, "unit", info["unit"])

    def from_unit(self, u: NDArray) -> NDArray:
        """Values [unit] at unit-cube coordinates u in [0, 1]."""
        if self.log_scale:
            return self.low * (self.high / self.low) ** u
        return self.low + (self.high - self.low) * u

    def to_unit(self, values: NDArray) -> NDArray:
        """Unit-cube coordinates of values."""
        values = np.asarray(values, dtype=float)
        if self.log_scale:
            return np.log(values / self.low) / math.log(self.high / self.low)
        return (values - self.low) / (self.high - self.low)


@dataclass(frozen=True)
class DesignSpace:
    """Ordered design variables over a base case."""

    variables: tuple[DesignVariable, ...]

    def __post_init__(self) -> None:
        paths = [v.path for v in self.variables]
        if not paths:
            raise ValueError("a design space needs at least one variable")
        duplicates = sorted({p for p in paths if paths.count(p) > 1})
        if duplicates:
            raise ValueError(f"design variables repeat {', '.join(duplicates)}")

    @property
    def paths(self) -> tuple[str, ...]:
        return tuple(v.path for v in self.variables)

    @property
    def dimension(self) -> int:
        return len(self.variables)

    def values(self, unit_points: ArrayLike) -> NDArray:
        """Physical values (n, d) of unit-cube points (n, d)."""
        points = np.atleast_2d(np.asarray(unit_points, dtype=float))
        if points.shape[1] != self.dimension:
            raise ValueError(f"unit_points has {points.shape[1]} columns; the space has {self.dimension} variables")
        if np.any(points < 0) or np.any(points > 1):
            raise ValueError("unit_points must lie in [0, 1]")
        return np.column_stack([v.from_unit(points[:, k]) for k, v in enumerate(self.variables)])

    def case(self, values: Sequence[float], base: SimulationCase | None = None) -> SimulationCase:
        """The base case (default: the default case) with the variables set to ``values``."""
        base = default_case() if base is None else base
        changes = {}
        for variable, value in zip(self.variables, values, strict=True):
            kind = SimulationCase.field_info(variable.path)["kind"]
            changes[variable.path] = round(value) if kind is int else float(value)
        return base.replace(**changes)

    def check_corners(self, base: SimulationCase | None = None) -> None:
        """Build the case at every corner of the space (2^d); raises the first invalid one's error."""
        for corner in itertools.product((0.0, 1.0), repeat=self.dimension):
            try:
                self.case(self.values([corner])[0], base)
            except ValueError as error:
                raise ValueError(f"the design space corner {corner} is not a valid case: {error}") from None

    def to_dict(self) -> dict[str, Any]:
        """Plain values; a role is written only where it differs from its path's own (Role.of), so
        that the spaces of earlier versions, which had no roles, read and compare the same."""
        fields = ("path", "unit", "low", "high", "default", "log_scale")
        entries = []
        for v in self.variables:
            entry = {name: getattr(v, name) for name in fields}
            if v.role is not Role.of(v.path):
                entry["role"] = v.role.value
            entries.append(entry)
        return {"variable": entries}

    def with_role(self, role: Role) -> tuple[DesignVariable, ...]:
        """The variables of that role, in the space's order."""
        return tuple(v for v in self.variables if v.role is role)

    def to_toml(self) -> str:
        """TOML text that :meth:`from_toml` reads back to an equal space."""
        lines = []
        for entry in self.to_dict()["variable"]:
            lines.append("[[variable]]")
            for key, value in entry.items():
                text = (
                    f'"{value}"'
                    if isinstance(value, str)
                    else str(value).lower()
                    if isinstance(value, bool)
                    else repr(value)
                )
                lines.append(f"{key} = {text}")
            lines.append("")
        return "\n".join(lines)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DesignSpace:
        unknown = set(data) - {"variable"}
        if unknown:
            raise ValueError(f"design space: unknown key(s) {', '.join(sorted(unknown))}; expected [[variable]] tables")
        allowed = {"path", "unit", "low", "high", "default", "log_scale", "role"}
        variables = []
        for entry in data.get("variable", []):
            name = entry.get("path", "?")
            extra = set(entry) - allowed
            if extra:
                raise ValueError(f"design variable {name}: unknown key(s) {', '.join(sorted(extra))}")
            missing = [key for key in ("path", "low", "high", "default") if key not in entry]
            if missing:
                raise ValueError(f"design variable {name}: missing key(s) {', '.join(missing)}; each [[variable]] "
                                 "needs path, low, high and default")  # fmt: skip
            for key in ("low", "high", "default"):
                value = entry[key]
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise ValueError(f"{name}.{key} = {value!r} is not allowed: expected a number")
            for key, kind in (("path", str), ("unit", str), ("log_scale", bool)):
                if key in entry and not isinstance(entry[key], kind):
                    raise ValueError(f"{name}.{key} = {entry[key]!r} is not allowed: expected a {kind.__name__}")
            variables.append(DesignVariable(**entry))
        return cls(tuple(variables))

    @classmethod
    def from_toml(cls, path: str | Path) -> DesignSpace:
        from hifi_solver.files import read_toml

        return cls.from_dict(read_toml(path, "design space file"))


def default_design_space() -> DesignSpace:
    """The eleven variables of docs/model.md 3.11: nine ring levers and two operating conditions."""
    rows = (
        ("ring.land_width_upper", 0.10e-3, 0.40e-3, 0.25e-3),
        ("ring.land_width_lower", 0.10e-3, 0.40e-3, 0.25e-3),
        ("ring.land_opening_upper", 0.2e-6, 3.0e-6, 1.2e-6),
        ("ring.land_opening_lower", 0.2e-6, 3.0e-6, 1.2e-6),
        ("ring.land_spacing", 1.2e-3, 2.6e-3, 1.8e-3),
        ("ring.land_offset", -0.3e-3, 0.3e-3, 0.0),
        ("ring.expander_load", 400.0, 1400.0, 750.0),
        ("ring.radial_width", 2.0e-3, 3.5e-3, 2.8e-3),
        ("ring.web_solid_fraction", 0.3, 0.8, 0.5),
        ("engine.speed_rpm", 800.0, 2000.0, 1200.0),
        ("oil.viscosity_scale", 0.6, 1.5, 1.0),
    )
    return DesignSpace(tuple(DesignVariable(path, low, high, default) for path, low, high, default in rows))
