"""The rough-surface tables of one surface: its contact curve and flow factors at the table
separations (docs/model.md 3.6), computed by :mod:`hifi_solver.surface.contact` and
:mod:`hifi_solver.surface.flow_factors` and cached on disk (:mod:`hifi_solver.disk_cache`), keyed by the hash
of the heights and of every parameter. :mod:`hifi_solver.surface.patches` averages the tables of a
scan's patches; :mod:`hifi_solver.surface.mixed` interpolates them and wires them to a case.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hifi_solver.disk_cache import cache_key, load_arrays, store_arrays
from hifi_solver.surface.contact import check_separations, contact_curve
from hifi_solver.surface.flow_factors import MIN_FILM, compute_flow_factors
from hifi_solver.surface.topography import validate_heights

__all__ = ["SurfaceTables", "surface_tables", "table_separations", "table_steps"]

# The table spans from the height with 30 % rigid bearing area (heavy, mostly plastic-free
# contact) to this many Sq above the highest asperity (well into the smooth-limit expansion).
_TOP_MARGIN_SQ = 3.0
_BEARING_AREA_AT_SMALLEST = 0.30
# Where the entries go (table_separations): _CONTACT_SHARE of them lie below the highest
# asperity, their density growing linearly from the smallest separation to
# 1 + _CONTACT_DENSITY_GROWTH times that at the top.
# log P_c is nearly straight in heavy contact and bends ever faster toward the highest
# asperities, which is also where the rings run (the default MOFT, 0.68 um, is above 99.2 % of
# the liner's heights). Geometric spacing over the whole range, as before, put half the entries
# in contact, densest in heavy contact: doubling its 40 entries moved the default boundary FMEP
# by -0.95 %. Above the top the flow factors are smooth functions of Sq / h: geometric steps.
_CONTACT_SHARE = 0.6
_CONTACT_DENSITY_GROWTH = 2.0

_TABLE_VERSION = "2"  # bump when the table contents change for the same inputs


@dataclass(frozen=True)
class SurfaceTables:
    """Contact and flow tables of one surface over ``separation`` [m] (n,), increasing.

    ``pressure`` mean contact pressure [Pa], ``area_fraction`` and ``plastic_fraction`` [-],
    ``a11``, ``a22`` [m^3], ``b12``, ``mean_gap``, ``shear_p`` [m], ``shear_c`` [1/m].
    """

    separation: NDArray
    pressure: NDArray
    area_fraction: NDArray
    plastic_fraction: NDArray
    a11: NDArray
    a22: NDArray
    b12: NDArray
    mean_gap: NDArray
    shear_p: NDArray
    shear_c: NDArray

    def as_arrays(self) -> dict[str, NDArray]:
        return {name: np.asarray(getattr(self, name)) for name in self.__dataclass_fields__}


def table_separations(heights: ArrayLike, count: int) -> NDArray:
    """``count`` separations [m] (count,), increasing, for the tables of a surface (heights [m], mean zero).

    From the height with 30 % rigid bearing area (at least 0.1 Sq above the mean plane) to the
    highest asperity plus 3 Sq. 60 % of the entries lie below the highest asperity, their density
    growing linearly to three times its value at the smallest separation; the rest are in
    geometric progression from the highest asperity (the first of them, where P_c = 0) to the end.
    """
    h = np.asarray(heights, dtype=float)
    h = h - h.mean()
    if not (isinstance(count, (int, np.integer)) and count >= 4):
        raise ValueError(f"count = {count!r} is not allowed: an integer >= 4")
    sq = float(np.sqrt(np.mean(h**2)))
    if sq == 0.0:
        raise ValueError("heights are all equal: a smooth surface needs no tables (use surface.kind = 'smooth')")
    low = max(float(np.quantile(h, 1 - _BEARING_AREA_AT_SMALLEST)), 0.1 * sq)
    top = float(h.max())
    high = top + _TOP_MARGIN_SQ * sq
    if not top > low:
        raise ValueError(
            f"the highest asperity ({top:.3g} m above the mean plane) is not above the smallest table "
            f"separation ({low:.3g} m, 0.1 Sq or the {_BEARING_AREA_AT_SMALLEST:.0%} bearing-area height): "
            "such a surface has no contact range to tabulate"
        )
    below = min(max(round(_CONTACT_SHARE * count), 2), count - 2)
    # Density 1 + g u over u = (d - low) / (top - low) in [0, 1): entry k at the (k / below)-th
    # share of its integral u + g u^2 / 2.
    growth = _CONTACT_DENSITY_GROWTH
    level = np.arange(below) / below * (1 + growth / 2)
    contact = low + (np.sqrt(1 + 2 * growth * level) - 1) / growth * (top - low)
    # Above the top the flow factors depend on Sq / h: geometric steps, the first entry on the top.
    return np.concatenate([contact, np.geomspace(top, high, count - below)])


def table_steps(separations: int, flow: bool = True) -> int:
    """The solves of one surface's tables that ``progress`` counts: a contact solve per separation, and a flow one."""
    return separations * (2 if flow else 1)


def surface_tables(
    heights: ArrayLike,
    pixel_size: float | tuple[float, float],
    separations: ArrayLike,
    *,
    e_star: float,
    hardness: float,
    flow: bool = True,
    use_cache: bool = True,
    progress: Callable[[int], None] | None = None,
) -> SurfaceTables:
    """Contact curve and (if ``flow``) flow factors of a surface at ``separations`` [m], from the disk cache if there.

    Without ``flow`` the flow-factor columns are NaN (the groove contact needs only P_c).
    ``progress``, if given, is called with the number of solves done as they are done (one per
    separation for the contact, one more for the flow factors; all of them at once from the
    cache): :func:`table_steps` in all.
    """
    h, pixel = validate_heights(heights, pixel_size)
    h = h - h.mean()
    d = check_separations(separations)
    if not (isinstance(hardness, (int, float)) and math.isfinite(hardness) and hardness > 0):
        raise ValueError(f"hardness = {hardness!r} is not allowed: must be > 0 [Pa]")
    key = cache_key(
        "surface-tables",
        [h, d],
        pixel_size=pixel,
        e_star=float(e_star),
        hardness=float(hardness),
        flow=flow,
        min_film=MIN_FILM,
        version=_TABLE_VERSION,
    )
    if use_cache and (stored := load_arrays("surface-tables", key)) is not None:
        if progress is not None:
            progress(table_steps(d.size, flow))
        return SurfaceTables(**stored)
    contact = contact_curve(h, pixel, d, e_star=e_star, hardness=hardness, progress=progress)
    if flow:
        factors = compute_flow_factors(h, pixel, d, contact=contact, progress=progress)
        columns = {name: getattr(factors, name) for name in ("a11", "a22", "b12", "mean_gap", "shear_p", "shear_c")}
    else:
        columns = dict.fromkeys(("a11", "a22", "b12", "shear_p", "shear_c"), np.full(d.size, np.nan))
        columns["mean_gap"] = contact.mean_gap
    tables = SurfaceTables(
        separation=d,
        pressure=contact.pressure,
        area_fraction=contact.area_fraction,
        plastic_fraction=contact.plastic_fraction,
        **columns,
    )
    if use_cache:
        store_arrays("surface-tables", key, tables.as_arrays())
    return tables
