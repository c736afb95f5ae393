"""The mixed-lubrication inputs of the film model: smooth interpolation of the rough-surface tables.

:func:`mixed_lubrication` gives the liner/land interface of a case, :func:`groove_contact` the
groove flank contact (docs/model.md 3.5, 3.6). Both are built once per surface from the contact
curve and the flow factors (:mod:`hifi_solver.surface.contact`, :mod:`hifi_solver.surface.flow_factors`) at the
table separations and cached on disk (:mod:`hifi_solver.disk_cache`), keyed by the hash of the
heights and of every parameter; the heights themselves are cached too, keyed by what determines
them (the synthetic generator's inputs, or a file's bytes), so a cached case loads without
regenerating or re-reading its surface.

Every function of the local mean separation h [m] (node arrays of any shape, h > 0) returns its
value and its derivative d/dh, and is C1 in h:
- inside the table, a monotone cubic (PCHIP) through the logarithm of the tabled values, so
  that the contact pressure P_c stays decreasing and a11, h_T increasing, as the data are;
- below the smallest separation (contact dominated), the logarithm continues linearly with its
  end slope: exponential growth of P_c, exponential decay of a11, all values stay positive;
- above the last separation in contact, P_c decays exponentially with the end slope of its
  logarithm (the contact curve itself is exactly zero above the highest asperity; the tail
  keeps P_c positive and C1, and is steep because log P_c falls fast toward that asperity);
- above the largest separation each flow factor tends to its smooth limit S(h) (h^3, h, h, h/2, 1/h)
  as S(h) (1 + c2 x^2 + c3 x^3), x = h_last / h, the two leading terms of its expansion in the
  roughness over the separation, with c2, c3 set by the value and slope at the last entry; the
  expansion is sampled on knots 10 % apart (cubic Hermite in log, within 1e-5 of it) out to
  1e4 h_last, beyond which no film goes (log Q then continues linearly).
So every call is one search among the knots and one cubic: no branches, no scipy objects.
a11 is floored at 1e-6 h^3 in the table, so a closed gap never makes the Jacobian singular.

The Couette coefficient returned to the film model is b = 2 h_T - b12 (the rough liner is the
moving surface; docs/model.md 3.4, 3.6), interpolated from its own tabled values.

Homogenisation assumes the roughness wavelength is small against the land width: honing
valleys ~0.1 mm apart on a 0.1 mm land are at that limit.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hifi_solver.disk_cache import cache_key, load_arrays, store_arrays
from hifi_solver.surface.contact import check_separations, composite_modulus, upside_down
from hifi_solver.surface.patches import PatchedTables, PatchLayout, patch_layout, patched_surface_tables
from hifi_solver.surface.tables import SurfaceTables, surface_tables, table_separations, table_steps
from hifi_solver.surface.topography import roughness_parameters

__all__ = [
    "A11_FLOOR",
    "ContactInterpolation",
    "MixedLubrication",
    "build_tables",
    "case_surface",
    "groove_contact",
    "liner_composite_modulus",
    "liner_tables",
    "mixed_lubrication",
    "scan_of",
    "table_layout",
    "table_work",
]

# The flow curves in the order the compiled film model reads them (hifi_solver.dynamics.coupled).
FLOW_CURVES = ("a11", "couette", "mean_gap", "shear_p", "shear_c")

# a11 >= A11_FLOOR h^3 in the table (docs/model.md 3.6): a closed gap keeps a tiny conductance.
A11_FLOOR = 1e-6


# -- smooth interpolation -------------------------------------------------------------------------------


# The smooth-limit tail is sampled on knots this ratio apart (cubic Hermite in log Q with its
# exact slopes: relative error ~ (ratio - 1)^4 n / 64, below 1e-5) out to this many times the
# last separation (28 mm at the defaults, far thicker than any film); beyond, log Q goes on
# linearly with the power law's end slope.
_TAIL_RATIO = 1.1
_TAIL_REACH = 1e4


def _hermite(x: NDArray, y: NDArray, slope: NDArray) -> NDArray:
    """Rows (c0, c1, c2, c3) of the cubic Hermite pieces through (x, y) with the given slopes, in t = h - x[j]."""
    step = np.diff(x)
    secant = np.diff(y) / step
    c2 = (3 * secant - 2 * slope[:-1] - slope[1:]) / step
    c3 = (slope[:-1] + slope[1:] - 2 * secant) / step**2
    return np.column_stack([y[:-1], slope[:-1], c2, c3])


@dataclass(frozen=True, eq=False)
class _Curve:
    """A C1 positive function of h: Q = exp(piecewise cubic in h).

    Segment 0 is h <= knots[0], segment j the interval (knots[j-1], knots[j]], the last one
    h > knots[-1]; ``coefficients[s]`` are (c0, c1, c2, c3) of log Q in t = h - ``origins[s]``;
    the two end segments are linear in log Q. ``table_end`` is the last tabled separation;
    with ``limit`` = (n, f, c2, c3) the knots above it sample the smooth-limit expansion
    f h^n (1 + c2 x^2 + c3 x^3), x = table_end / h.
    """

    knots: NDArray
    origins: NDArray
    coefficients: NDArray
    table_end: float
    limit: tuple[float, float, float, float] | None = None

    @classmethod
    def build(cls, x: NDArray, values: NDArray, name: str, limit: tuple[float, float] | None = None) -> _Curve:
        """From positive ``values`` at increasing ``x``; ``limit`` = (n, f) for a tail to f h^n."""
        from scipy.interpolate import PchipInterpolator

        if x.size < 2:
            raise ValueError(f"{name}: at least two table entries are needed, got {x.size}")
        if not np.all(values > 0) or not np.all(np.isfinite(values)):
            raise ValueError(f"{name}: the tabled values must be finite and > 0, got {values.tolist()}")
        log_q = np.log(values)
        slopes = PchipInterpolator(x, log_q).derivative()(x)  # monotone (Fritsch-Carlson) slopes
        knots, logs = x.copy(), log_q
        expansion = None
        if limit is not None:
            power, factor = limit
            length = float(x[-1])
            ratio = values[-1] / (factor * length**power) - 1  # c2 + c3
            scaled_slope = slopes[-1] * length * (1 + ratio)  # L Q'(L) / (f L^n)
            c3 = power * (1 + ratio) - scaled_slope - 2 * ratio
            c2 = ratio - c3
            expansion = (float(power), float(factor), float(c2), float(c3))
            count = int(np.ceil(np.log(_TAIL_REACH) / np.log(_TAIL_RATIO)))
            tail = length * _TAIL_RATIO ** np.arange(1, count + 1)
            tail_values, tail_slopes = _expansion(expansion, length, tail)
            if not np.all(tail_values > 0):
                raise ValueError(f"{name}: the smooth-limit tail fitted to the last entries is not positive")
            knots = np.concatenate([x, tail])
            logs = np.concatenate([log_q, np.log(tail_values)])
            slopes = np.concatenate([slopes, tail_slopes / tail_values])
        pieces = _hermite(knots, logs, slopes)
        start = [logs[0], slopes[0], 0.0, 0.0]
        end = [logs[-1], slopes[-1], 0.0, 0.0]
        coefficients = np.vstack([start, pieces, end])
        origins = np.concatenate([[knots[0]], knots[:-1], [knots[-1]]])
        return cls(knots, origins, np.ascontiguousarray(coefficients), float(x[-1]), expansion)

    def __call__(self, h: ArrayLike) -> tuple[NDArray, NDArray]:
        values, slopes = _evaluate(self.knots, self.origins, self.coefficients[None], h)
        return values[0], slopes[0]

    def shifted(self, offset: float, scale: float) -> _Curve:
        """The curve scale * Q(h - offset) [offset in m, scale > 0], exactly: the knots move by the
        offset and log Q gains log(scale)."""
        if self.limit is not None:  # its tail samples f h^n, which a shift does not keep
            raise ValueError("a curve with a smooth-limit tail cannot be shifted")
        coefficients = self.coefficients.copy()
        coefficients[:, 0] += math.log(scale)
        return _Curve(self.knots + offset, self.origins + offset, coefficients, self.table_end + offset)

    def expansion(self, h: ArrayLike) -> tuple[NDArray, NDArray]:
        """The smooth-limit expansion the tail samples, and its derivative, at h > table_end."""
        return _expansion(self.limit, self.table_end, np.asarray(h, dtype=float))

    def tail_slope_factor(self, x: NDArray) -> NDArray:
        """h Q'(h) / (f h^n) of the expansion as a function of x = table_end / h (its sign is the slope's)."""
        power, _, c2, c3 = self.limit
        return power * (1 + x * x * (c2 + c3 * x)) - x * x * (2 * c2 + 3 * c3 * x)


def _expansion(limit: tuple[float, float, float, float], length: float, h: NDArray) -> tuple[NDArray, NDArray]:
    """f h^n (1 + c2 x^2 + c3 x^3) and its derivative, x = length / h."""
    power, factor, c2, c3 = limit
    x = length / h
    base = factor * h**power
    shape = 1 + x * x * (c2 + c3 * x)
    return base * shape, base / h * (power * shape - x * x * (2 * c2 + 3 * c3 * x))


def _check_monotone(name: str, values: NDArray, increasing: bool) -> None:
    steps = np.diff(values)
    bad = steps < 0 if increasing else steps > 0
    if np.any(bad):
        k = int(np.argmax(bad))
        raise ValueError(
            f"{name} table is not {'increasing' if increasing else 'decreasing'} in separation: "
            f"{values[k]:.6g} then {values[k + 1]:.6g} at entries {k}, {k + 1}"
        )


def _evaluate(knots: NDArray, origins: NDArray, coefficients: NDArray, h: ArrayLike) -> tuple[NDArray, NDArray]:
    """Values and slopes (C, *h.shape) of C curves sharing knots: one compiled search per h."""
    from hifi_solver._kernels import curves_at

    h = np.asarray(h, dtype=float)
    values, slopes = curves_at(knots, origins, coefficients, np.ascontiguousarray(h.ravel()))
    shape = (coefficients.shape[0], *h.shape)
    return values.reshape(shape), slopes.reshape(shape)


@dataclass(frozen=True, eq=False)
class _CurveSet:
    """Curves with the same knots (the five flow curves of a surface), evaluated with one search per h.

    ``coefficients`` (C, K + 1, 4): those of each _Curve, stacked in ``names`` order.
    """

    names: tuple[str, ...]
    knots: NDArray
    origins: NDArray
    coefficients: NDArray

    @classmethod
    def of(cls, curves: dict[str, _Curve]) -> _CurveSet:
        first = next(iter(curves.values()))
        for name, curve in curves.items():
            if not (np.array_equal(curve.knots, first.knots) and np.array_equal(curve.origins, first.origins)):
                raise ValueError(f"{name}: the curve's knots differ from the others' (built from other separations)")
        coefficients = np.ascontiguousarray(np.stack([curve.coefficients for curve in curves.values()]))
        return cls(tuple(curves), first.knots, first.origins, coefficients)


@dataclass(frozen=True, eq=False)
class ContactInterpolation:
    """Mean asperity contact pressure P_c(h) [Pa] and dP_c/dh [Pa/m]; zero everywhere for a smooth surface."""

    curve: _Curve | None

    @classmethod
    def from_table(cls, separation: ArrayLike, pressure: ArrayLike) -> ContactInterpolation:
        """From a contact curve; entries with zero pressure (above the highest asperity) are left out."""
        d = check_separations(separation)
        p = np.asarray(pressure, dtype=float)
        _check_monotone("contact pressure", p, increasing=False)
        touching = p > 0
        return cls(_Curve.build(d[touching], p[touching], "contact pressure"))

    def contact_pressure(self, h: ArrayLike) -> tuple[NDArray, NDArray]:
        """(P_c [Pa], dP_c/dh [Pa/m]) at mean separations h [m]; decreasing, positive, C1."""
        if self.curve is None:
            zero = np.zeros(np.shape(h))
            return zero, zero.copy()
        return self.curve(h)

    def shifted(self, offset: float, scale: float) -> ContactInterpolation:
        """scale * P_c(h - offset): contact starting ``offset`` [m] earlier, ``scale`` [-] times as hard."""
        if offset == 0.0 and scale == 1.0:
            return self
        return ContactInterpolation(None if self.curve is None else self.curve.shifted(offset, scale))


@dataclass(frozen=True, eq=False)
class MixedLubrication:
    """Contact pressure and homogenised film coefficients versus local mean separation (module docstring).

    Build with :func:`mixed_lubrication` (a case), :meth:`from_tables` or :meth:`smooth`. Every
    method takes h [m] (any shape, > 0) and returns (value, d value / dh).
    """

    contact: ContactInterpolation
    curves: dict[str, _Curve] | None = field(default=None)
    flow: _CurveSet | None = field(default=None, repr=False)  # the curves in FLOW_CURVES order, for the kernels
    # [m] the liner's plateau above its mean plane: the core profile's upper limit (ISO 13565-2),
    # from which the film above the plateau is measured (0 for a smooth liner).
    plateau_height: float = 0.0

    def __post_init__(self) -> None:
        if self.curves is not None and self.flow is None:
            object.__setattr__(self, "flow", _CurveSet.of({name: self.curves[name] for name in FLOW_CURVES}))

    @classmethod
    def smooth(cls) -> MixedLubrication:
        """The smooth gap: a11 = h^3, b = b12 = h_T = h, s_p = h/2, s_c = 1/h, no contact."""
        return cls(ContactInterpolation(None), None)

    @classmethod
    def from_tables(cls, tables: SurfaceTables, *, plateau_height: float = 0.0) -> MixedLubrication:
        """From the tables of a rough surface (module docstring for the extrapolation); ``plateau_height`` [m]."""
        d = check_separations(tables.separation)
        a11 = np.maximum(np.asarray(tables.a11, dtype=float), A11_FLOOR * d**3)
        _check_monotone("a11", a11, increasing=True)
        _check_monotone("mean gap", np.asarray(tables.mean_gap, dtype=float), increasing=True)
        couette = 2 * np.asarray(tables.mean_gap) - np.asarray(tables.b12)
        curves = {
            "a11": _Curve.build(d, a11, "a11", (3, 1.0)),
            "couette": _Curve.build(d, couette, "couette coefficient 2 h_T - b12", (1, 1.0)),
            "mean_gap": _Curve.build(d, np.asarray(tables.mean_gap, dtype=float), "mean gap", (1, 1.0)),
            "shear_p": _Curve.build(d, np.asarray(tables.shear_p, dtype=float), "shear_p", (1, 0.5)),
            "shear_c": _Curve.build(d, np.asarray(tables.shear_c, dtype=float), "shear_c", (-1, 1.0)),
        }
        x = np.linspace(1e-3, 1.0, 1000)
        for name in ("a11", "mean_gap"):
            if np.any(curves[name].tail_slope_factor(x) < 0):
                raise ValueError(
                    f"{name}: the table's last entries do not lead monotonically to the smooth limit; "
                    "extend the separations beyond the highest asperity"
                )
        return cls(ContactInterpolation.from_table(d, tables.pressure), curves, plateau_height=float(plateau_height))

    @property
    def is_smooth(self) -> bool:
        return self.curves is None

    def contact_pressure(self, h: ArrayLike) -> tuple[NDArray, NDArray]:
        """(P_c [Pa], dP_c/dh [Pa/m]): mean asperity contact pressure."""
        return self.contact.contact_pressure(h)

    def poiseuille(self, h: ArrayLike) -> tuple[NDArray, NDArray]:
        """(a11 [m^3], da11/dh [m^2]): the Poiseuille coefficient along the sliding direction."""
        if self.curves is None:
            h = np.asarray(h, dtype=float)
            return h**3, 3 * h**2
        return self.curves["a11"](h)

    def couette(self, h: ArrayLike) -> tuple[NDArray, NDArray]:
        """(b [m], db/dh [-]): the moving-roughness Couette coefficient b = 2 h_T - b12."""
        if self.curves is None:
            h = np.asarray(h, dtype=float)
            return h.copy(), np.ones_like(h)
        return self.curves["couette"](h)

    def mean_gap(self, h: ArrayLike) -> tuple[NDArray, NDArray]:
        """(h_T [m], dh_T/dh [-]): the mean fluid gap (film volume per area)."""
        if self.curves is None:
            h = np.asarray(h, dtype=float)
            return h.copy(), np.ones_like(h)
        return self.curves["mean_gap"](h)

    def shear_poiseuille(self, h: ArrayLike) -> tuple[NDArray, NDArray]:
        """(s_p [m], ds_p/dh [-]): mean ring-face shear per unit pressure gradient."""
        if self.curves is None:
            h = np.asarray(h, dtype=float)
            return h / 2, np.full_like(h, 0.5)
        return self.curves["shear_p"](h)

    def shear_couette(self, h: ArrayLike) -> tuple[NDArray, NDArray]:
        """(s_c [1/m], ds_c/dh [1/m^2]): mean ring-face shear per unit eta U."""
        if self.curves is None:
            h = np.asarray(h, dtype=float)
            return 1 / h, -1 / h**2
        return self.curves["shear_c"](h)


# -- from a case ----------------------------------------------------------------------------------------


def _file_digest(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def case_surface(
    case: Any, *, use_cache: bool = True, pixel_size: float | None = None, unit: str | None = None
) -> tuple[NDArray, tuple[float, float]]:
    """The liner heights [m] (periodic, mean zero, [i_x, i_y]) and pixel size [m] of a rough case surface.

    Synthetic surfaces are generated from ``case.surface``; files are read with
    :func:`hifi_solver.surface.topography.read_height_map` (``pixel_size`` [m] and ``unit`` for a format
    that does not store them, such as a plain matrix of heights). Both are cached, keyed by the
    generator's inputs or the file's bytes (and those two). Raises ValueError for kind "smooth"
    (no heights).
    """
    from hifi_solver.surface.topography import read_height_map, synthetic_liner

    surface = case.surface
    if surface.kind == "smooth":
        raise ValueError("surface.kind = 'smooth' has no heights")
    if surface.kind == "synthetic":
        inputs: dict[str, Any] = {
            name: getattr(surface, name) for name in ("seed", "patch_size", "pixels", "rpk", "rk", "rvk")
        }
        inputs["honing_angle_deg"] = surface.honing_angle_deg
        key = cache_key("surface-heights", [], source="synthetic", **inputs)
    else:
        path = Path(surface.file)
        if not path.is_file():
            raise ValueError(f"surface.file = {surface.file!r} does not exist")
        # A size or unit from the command line is part of what the heights are (absent: the key as before).
        given = {name: value for name, value in (("pixel_size", pixel_size), ("unit", unit)) if value is not None}
        key = cache_key("surface-heights", [], source="file", digest=_file_digest(path), **given)
    if use_cache and (stored := load_arrays("surface-heights", key)) is not None:
        return stored["heights"], (float(stored["pixel_size"][0]), float(stored["pixel_size"][1]))
    if surface.kind == "synthetic":
        made = synthetic_liner(**inputs)
        heights, pixel = made.heights, made.pixel_size
    else:
        measured = read_height_map(surface.file, pixel_size=pixel_size, unit=unit)
        heights, pixel = measured.heights, measured.pixel_size
    if use_cache:
        store_arrays("surface-heights", key, {"heights": heights, "pixel_size": np.array(pixel)})
    return heights, pixel


def scan_of(case: Any, heights: NDArray) -> NDArray | None:
    """The measured scan inside the mirrored ``heights`` of a file surface (their first quarter), else None."""
    if case.surface.kind != "file":
        return None
    return heights[: heights.shape[0] // 2, : heights.shape[1] // 2]


def table_layout(case: Any, heights: NDArray) -> PatchLayout:
    """The patches the tables of a case's surface are built on: a scan's (:mod:`hifi_solver.surface.patches`), or
    the whole periodic patch of a synthetic surface."""
    scan = scan_of(case, heights)
    if scan is None:
        return PatchLayout(heights.shape, heights.shape, ((0, 0),), 1)
    return patch_layout(scan.shape)


def _case_tables(
    case: Any,
    heights: NDArray,
    pixel: tuple[float, float],
    *,
    e_star: float,
    hardness: float,
    flow: bool,
    use_cache: bool,
    progress: Callable[[int], None] | None,
) -> PatchedTables:
    """The tables of ``heights`` (the liner's or the groove's counterface) of a case, on :func:`table_layout`."""
    separations = table_separations(heights, case.surface.separations)
    scan = scan_of(case, heights)
    if scan is None:
        tables = surface_tables(heights, pixel, separations, e_star=e_star, hardness=hardness, flow=flow,
                                use_cache=use_cache, progress=progress)  # fmt: skip
        return PatchedTables(tables, None, table_layout(case, heights))
    return patched_surface_tables(scan, pixel, separations, e_star=e_star, hardness=hardness, flow=flow,
                                  use_cache=use_cache, progress=progress)  # fmt: skip


def liner_tables(
    case: Any,
    *,
    use_cache: bool = True,
    progress: Callable[[int], None] | None = None,
    surface: tuple[NDArray, tuple[float, float]] | None = None,
) -> PatchedTables:
    """The contact and flow tables of a case's liner against the ring, with their error over patches.

    ``surface`` (heights [m], pixel size [m]) if already read (:func:`case_surface`);
    ``progress`` as in :func:`surface_tables`, :func:`table_work` steps in all.
    """
    heights, pixel = surface if surface is not None else case_surface(case, use_cache=use_cache)
    return _case_tables(case, heights, pixel, e_star=liner_composite_modulus(case), hardness=case.liner.hardness,
                        flow=True, use_cache=use_cache, progress=progress)  # fmt: skip


def _groove_material(case: Any) -> tuple[float, float]:
    """E* [Pa] and hardness [Pa] of the groove flank against the ring (docs/model.md 3.5)."""
    modulus = case.groove.elastic_modulus if case.groove.elastic_modulus is not None else case.liner.elastic_modulus
    hardness = case.groove.hardness if case.groove.hardness is not None else case.liner.hardness
    e_star = composite_modulus(modulus, case.liner.poisson_ratio, case.ring.elastic_modulus, case.ring.poisson_ratio)
    return e_star, hardness


def table_work(case: Any, heights: NDArray, *, groove: bool = True) -> int:
    """The solves ``progress`` counts while the case's liner tables (and, with ``groove``, the groove
    contact's) are built: contact and flow solves at every separation of every patch."""
    patches = table_layout(case, heights).count
    steps = patches * table_steps(case.surface.separations, flow=True)
    return steps + (patches * table_steps(case.surface.separations, flow=False) if groove else 0)


def liner_composite_modulus(case: Any) -> float:
    """E* [Pa] of the liner against the ring (80.9 GPa at the defaults)."""
    return composite_modulus(
        case.liner.elastic_modulus, case.liner.poisson_ratio, case.ring.elastic_modulus, case.ring.poisson_ratio
    )


# The case fields the surface tables are built from, beside the surface itself (the materials of
# liner_tables and _groove_material); a change of any of them builds new tables (minutes), where a
# change of any other field reuses the cached ones.
_TABLE_MATERIALS = ("liner.elastic_modulus", "liner.poisson_ratio", "liner.hardness", "ring.elastic_modulus",
                    "ring.poisson_ratio", "groove.elastic_modulus", "groove.hardness")  # fmt: skip


def reads_tables(path: str) -> bool:
    """Whether the surface tables of a case depend on its field at ``path``."""
    return path.startswith("surface.") or path in _TABLE_MATERIALS


def mixed_lubrication(
    case: Any, *, use_cache: bool = True, progress: Callable[[int], None] | None = None
) -> MixedLubrication:
    """The liner/land interface of a case: smooth for surface.kind = 'smooth', else from the cached tables.

    Composite modulus of liner and ring, the liner's hardness, ``case.surface.separations``
    table entries (:func:`table_separations`); a scan's tables are the mean over its patches
    (:mod:`hifi_solver.surface.patches`). ``progress`` as in :func:`surface_tables`.
    """
    if case.surface.kind == "smooth":
        return MixedLubrication.smooth()
    ring = case.ring
    key = ("mixed", case.surface, case.liner, ring.elastic_modulus, ring.poisson_ratio)
    if use_cache and (built := _built(key)) is not None:
        return built
    heights, pixel = case_surface(case, use_cache=use_cache)
    tables = liner_tables(case, use_cache=use_cache, progress=progress, surface=(heights, pixel)).tables
    plateau_height = roughness_parameters(heights).core_upper_limit
    return _remember(key, MixedLubrication.from_tables(tables, plateau_height=plateau_height), use_cache)


def groove_contact(
    case: Any, *, use_cache: bool = True, progress: Callable[[int], None] | None = None
) -> ContactInterpolation:
    """The groove flank contact P_c(h) of a case, from the liner surface turned upside down (docs/model.md 3.5).

    Modulus and hardness are the liner's unless ``case.groove`` sets others (the Poisson ratio
    is the liner's), composed with the ring's; zero pressure for a smooth surface. The curve is
    shifted by ``groove.contact_offset`` and scaled by ``groove.contact_scale``. ``progress`` as
    in :func:`surface_tables`.
    """
    if case.surface.kind == "smooth":
        return ContactInterpolation(None)
    ring = case.ring
    key = ("groove", case.surface, case.liner, case.groove, ring.elastic_modulus, ring.poisson_ratio)
    if use_cache and (built := _built(key)) is not None:
        return built
    heights, pixel = case_surface(case, use_cache=use_cache)
    e_star, hardness = _groove_material(case)
    tables = _case_tables(case, upside_down(heights), pixel, e_star=e_star, hardness=hardness, flow=False,
                          use_cache=use_cache, progress=progress).tables  # fmt: skip
    curve = ContactInterpolation.from_table(tables.separation, tables.pressure)
    return _remember(key, curve.shifted(case.groove.contact_offset, case.groove.contact_scale), use_cache)


def build_tables(case: Any, *, progress: Callable[[int], None] | None = None) -> None:
    """Build (or load) the liner and groove tables of a case into this process, as simulate_cycle would.

    Under one BLAS thread, as in :func:`hifi_solver.dynamics.cycle.simulate_cycle`, so the tables do not
    depend on who built them; ``progress`` counts :func:`table_work` steps.
    """
    from hifi_solver.threads import one_thread

    if case.surface.kind == "smooth":
        return
    with one_thread():
        mixed_lubrication(case, progress=progress)
        groove_contact(case, progress=progress)


# The interpolations built in this process, by the case sections that determine them: the designs
# of a dataset share one surface, and a worker that solves many of them builds it once. A surface
# read from a file is keyed by the file's size and modification time as well.
_BUILT: dict[tuple, Any] = {}
_BUILT_LIMIT = 8


def _file_stamp(surface: Any) -> tuple:
    if surface.kind != "file":
        return ()
    path = Path(surface.file)
    if not path.is_file():
        return ("missing",)  # case_surface says so
    status = path.stat()
    return (status.st_size, status.st_mtime_ns)


def _built(key: tuple) -> Any:
    return _BUILT.get((*key, *_file_stamp(key[1])))


def _remember(key: tuple, value: Any, use_cache: bool) -> Any:
    if use_cache:
        if len(_BUILT) >= _BUILT_LIMIT:
            _BUILT.clear()
        _BUILT[(*key, *_file_stamp(key[1]))] = value
    return value
