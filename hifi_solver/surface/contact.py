"""Rough-surface contact: elastic-perfectly-plastic FFT half-space contact against a flat (docs/model.md 3.6).

The rough surface (heights [m], indexed [i_x, i_y], mean plane at zero) is pressed against a
flat at mean separation d: the undeformed gap is ``d - heights``. Both bodies' elasticity is
lumped into the composite modulus E* = 1 / ((1 - nu1^2) / E1 + (1 - nu2^2) / E2) on the rough
side, the flat rigid; the local pressure is capped at the hardness H (a perfectly plastic
pixel), and where the cap is reached the rough surface is flattened (the penetration of the
rigid-plastic model), so the deformed gap is max(d - heights + u, 0) with u the elastic
deflection. ContactMechanics' constrained conjugate gradient (Polonsky & Keer, with Almqvist's
plastic extension) solves each separation.

On the periodic patch the elastic deflection has zero mean: a uniform deflection is a
macro-scale displacement (the liner bulk, the ring section), not part of the roughness cell.
So d is the separation of the flat from the rough surface's mean plane, and without plastic
flow the mean gap (fluid volume per area, zeros in contact included) is exactly d; plastic
flattening raises it above d. (ContactMechanics' periodic half space gives the mean mode a
finite stiffness, the lowest wavevector's, because its solver stalls on some loads without;
:func:`solve_contact` moves the rigid offset by a secant until the mean gap, plastic
penetrations included, is d, which removes that uniform deflection.) Each separation is a
first loading of the virgin surface, so a table entry does not depend on which other
separations are in the table.

The groove flank contact uses the liner surface turned upside down (docs/model.md 3.5):
:func:`upside_down` gives its heights; its honing valleys become the first asperities, softer
contact than the liner's.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hifi_solver.surface.topography import validate_heights

__all__ = [
    "ContactCurve",
    "ContactSolution",
    "check_separations",
    "composite_modulus",
    "contact_curve",
    "solve_contact",
    "upside_down",
]

# Convergence of the constrained conjugate gradient, separate from any discretisation error:
# the penetration tolerance is this share of the peak-to-valley height, the pressure tolerance
# this share of E* (about 80 kPa at the defaults, far below the GPa pixel pressures in contact).
PENETRATION_TOLERANCE = 1e-5
PRESSURE_TOLERANCE = 1e-6

# The constrained conjugate gradient can stall from a warm start far from the answer (seen on
# measured scans after a large secant step of the offset): its rms penetration stays above the
# tolerance and stops moving (1e-15 relative per 250 iterations) until maxiter, 5000 iterations
# later. A solve whose rms penetration has moved by less than STALL_CHANGE (relative) over
# STALL_ITERATIONS iterations is abandoned and restarted cold at the same offset, which
# converges in tens of iterations. A converging solve moves it by far more than that.
STALL_ITERATIONS = 100
STALL_CHANGE = 1e-9


class _Stalled(Exception):
    """Raised from the solver's callback when the iteration has stopped moving."""


def _stall_watch(tolerance: float) -> Any:
    """A callback for constrained_conjugate_gradients that raises _Stalled (see STALL_ITERATIONS)."""
    history: list[float] = []

    def watch(iteration: int, forces: Any, scalars: dict[str, float]) -> None:
        rms = scalars["rms_penetration"]
        history.append(rms)
        if rms <= tolerance or len(history) <= STALL_ITERATIONS:
            return
        before = history[-1 - STALL_ITERATIONS]
        if abs(rms - before) <= STALL_CHANGE * before:
            raise _Stalled

    return watch


def composite_modulus(e1: float, nu1: float, e2: float, nu2: float) -> float:
    """E* [Pa] = 1 / ((1 - nu1^2) / E1 + (1 - nu2^2) / E2) of two bodies in contact."""
    for name, value in (("e1", e1), ("e2", e2)):
        if not value > 0:
            raise ValueError(f"{name} = {value!r} is not allowed: Young's modulus must be > 0 [Pa]")
    for name, value in (("nu1", nu1), ("nu2", nu2)):
        if not 0 <= value < 0.5:
            raise ValueError(f"{name} = {value!r} is not allowed: Poisson ratio in [0, 0.5)")
    return 1.0 / ((1 - nu1**2) / e1 + (1 - nu2**2) / e2)


def upside_down(heights: ArrayLike) -> NDArray:
    """The surface turned over (heights negated), mean plane kept at zero: the groove flank's counterface."""
    flipped = -np.asarray(heights, dtype=float)
    return flipped - flipped.mean()


@dataclass(frozen=True)
class ContactSolution:
    """One contact state: ``pressure`` [Pa] and deformed ``gap`` [m] (>= 0) fields, shape of the heights.

    The gap is zero wherever the pressure is positive. ``plastic`` marks the pixels at the
    hardness; ``iterations`` of the solver.
    """

    separation: float
    pressure: NDArray
    gap: NDArray
    plastic: NDArray
    iterations: int

    @property
    def mean_pressure(self) -> float:
        """Mean contact pressure over the whole patch [Pa]."""
        return float(self.pressure.mean())

    @property
    def area_fraction(self) -> float:
        """Share of the patch in contact (pressure > 0) [-]."""
        return float(np.mean(self.pressure > 0))


def _check_material(e_star: float, hardness: float | None) -> None:
    if not (isinstance(e_star, (int, float)) and np.isfinite(e_star) and e_star > 0):
        raise ValueError(f"e_star = {e_star!r} is not allowed: the composite modulus must be > 0 [Pa]")
    if hardness is not None and not (isinstance(hardness, (int, float)) and np.isfinite(hardness) and hardness > 0):
        raise ValueError(f"hardness = {hardness!r} is not allowed: must be > 0 [Pa] (or None for elastic contact)")


def _substrate(shape: tuple[int, int], pixel: tuple[float, float], e_star: float, boundary: str):
    from ContactMechanics import FreeFFTElasticHalfSpace, PeriodicFFTElasticHalfSpace

    sizes = (shape[0] * pixel[0], shape[1] * pixel[1])
    if boundary == "periodic":
        # A finite stiffness of the mean mode (the library's default, the lowest wavevector's):
        # the solver stalls on some loads with a zero one. solve_contact removes the mean
        # deflection afterwards by adjusting the rigid offset (module docstring).
        return PeriodicFFTElasticHalfSpace(shape, e_star, physical_sizes=sizes)
    if boundary == "free":
        return FreeFFTElasticHalfSpace(shape, e_star, physical_sizes=sizes)
    raise ValueError(f"boundary = {boundary!r} is not allowed: 'periodic' or 'free'")


@dataclass(frozen=True)
class _ContactProblem:
    """The checked inputs of one :func:`solve_contact` call, shared by its solver runs.

    ``heights`` [m] (n_x, n_y); ``area`` [m^2] of one pixel; ``hardness`` [Pa] or None;
    ``tolerance`` [m] the penetration tolerance (None for a flat surface); ``separation`` [m] as
    requested; ``solver`` ContactMechanics' constrained_conjugate_gradients.
    """

    heights: NDArray
    substrate: Any
    e_star: float
    hardness: float | None
    area: float
    tolerance: float | None
    separation: float
    solver: Callable[..., Any]


def _contact_problem(
    heights: ArrayLike,
    pixel_size: float | tuple[float, float],
    separation: float,
    *,
    e_star: float,
    hardness: float | None,
    boundary: str,
    substrate: object | None,
) -> _ContactProblem:
    """Checks the inputs of :func:`solve_contact` and builds the substrate unless one is given."""
    from ContactMechanics.Optimization import constrained_conjugate_gradients

    h, pixel = validate_heights(heights, pixel_size)
    _check_material(e_star, hardness)
    substrate = substrate if substrate is not None else _substrate(h.shape, pixel, e_star, boundary)
    relief = float(h.max() - h.min())
    return _ContactProblem(
        heights=h,
        substrate=substrate,
        e_star=e_star,
        hardness=hardness,
        area=pixel[0] * pixel[1],
        tolerance=PENETRATION_TOLERANCE * relief if relief > 0 else None,
        separation=separation,
        solver=constrained_conjugate_gradients,
    )


def _run_solver(problem: _ContactProblem, offset: float, initial: NDArray | None) -> Any:
    """One constrained conjugate gradient run at the rigid ``offset`` [m]; raises _Stalled if it stops moving."""
    tolerance, area = problem.tolerance, problem.area
    return problem.solver(
        problem.substrate,
        problem.heights,
        hardness=None if problem.hardness is None else problem.hardness * area,
        offset=offset,
        initial_displacements=initial,
        pentol=tolerance,
        forcetol=PRESSURE_TOLERANCE * problem.e_star * area,
        maxiter=5000,
        callback=None if tolerance is None else _stall_watch(tolerance),
    )


def _solve_at_offset(problem: _ContactProblem, offset: float, start: NDArray | None) -> tuple[Any, float]:
    """The solver's converged result at the rigid ``offset`` [m] and the mean separation [m] it reaches.

    ``start`` is a warm start (the solver's displacement field) or None; raises RuntimeError if
    the solver stalls (also cold) or does not converge.
    """
    separation, h = problem.separation, problem.heights
    try:
        result = _run_solver(problem, offset, start)
    except _Stalled:
        result = None
    if result is None and start is not None:
        with contextlib.suppress(_Stalled):  # a stalled warm start (STALL_ITERATIONS): again, cold
            result = _run_solver(problem, offset, None)
    if result is None:
        raise RuntimeError(f"contact solver stalled at separation {separation:g} m, also from a cold start")
    if not result.success:
        raise RuntimeError(
            f"contact solver did not converge at separation {separation:g} m: {result.message} (max "
            f"penetration {result.maxcv['max_pen']:.3g} m, pressure residual {result.maxcv['max_pres']:.3g} N)"
        )
    window = tuple(slice(0, n) for n in h.shape)
    # The separation this state has: the mean of the gap, penetrations (plastic) included.
    return result, float(np.mean(np.asarray(result.x)[window] - h - offset) + h.mean())


def _remove_mean_deflection(problem: _ContactProblem, offset: float, result: Any, reached: float) -> tuple[float, Any]:
    """The rigid offset [m] whose mean separation is the requested one, by a secant, and its solver result.

    ``offset``, ``result`` and ``reached`` [m] are the first solve's; raises RuntimeError if 50
    secant steps do not get there.
    """
    separation = problem.separation
    # The solver's own accuracy: a mean gap is known to about the penetration tolerance.
    step_tolerance = problem.tolerance if problem.tolerance else 1e-15
    previous: tuple[float, float] | None = None
    for _ in range(50):
        error = reached - separation
        if abs(error) <= step_tolerance:
            break
        if previous is None or previous[1] == error:
            new_offset = offset + error
        else:
            new_offset = offset - error * (offset - previous[0]) / (error - previous[1])
        previous = (offset, error)
        offset = new_offset
        result, reached = _solve_at_offset(problem, offset, np.asarray(result.x))
    else:
        raise RuntimeError(f"contact solver: mean deflection not removed at separation {separation:g} m")
    return offset, result


def _contact_solution(problem: _ContactProblem, result: Any, displacement: NDArray, offset: float) -> ContactSolution:
    """The pressure [Pa], gap [m] and plastic fields of a converged solver result at the rigid ``offset`` [m]."""
    h, hardness = problem.heights, problem.hardness
    window = tuple(slice(0, n) for n in h.shape)  # the topography inside the free solver's padding
    pressure = np.asarray(result.jac)[window] / problem.area
    # A pixel that carries pressure is closed: the solver leaves it a gap of the order of its
    # penetration tolerance (pm), either sign, which the flow factors would take for an open film
    # (in s_c, at MIN_FILM thickness: half the contact pixels so, at random).
    gap = np.where(pressure > 0, 0.0, np.clip(displacement[window] - h - offset, 0.0, None))
    plastic = np.zeros(h.shape, dtype=bool) if hardness is None else pressure >= hardness * (1 - 1e-12)
    return ContactSolution(
        separation=float(problem.separation),
        pressure=np.clip(pressure, 0.0, None),
        gap=gap,
        plastic=plastic,
        iterations=int(result.nit),
    )


def solve_contact(
    heights: ArrayLike,
    pixel_size: float | tuple[float, float],
    separation: float,
    *,
    e_star: float,
    hardness: float | None,
    boundary: str = "periodic",
    warm_start: tuple[NDArray, float] | None = None,
    _substrate_cache: object | None = None,
) -> tuple[ContactSolution, tuple[NDArray, float]]:
    """The contact of the rough ``heights`` [m] against a flat at ``separation`` [m].

    ``boundary`` "periodic" (the patch repeats; zero-mean deflection) or "free" (a finite
    patch on an infinite half space, zero-padded FFT: the heights are used as given, no mean
    removed, and the deflection's mean is physical). Returns the solution and a warm start
    for a nearby separation (the solver's displacement field and the mean deflection of the
    library's mean mode). Raises RuntimeError if the solver does not converge.
    """
    problem = _contact_problem(
        heights, pixel_size, separation, e_star=e_star, hardness=hardness, boundary=boundary, substrate=_substrate_cache
    )
    # Periodic: the library's mean-mode stiffness adds a uniform deflection u0 to the zero-mean
    # solution, which is that solution at separation u0 - offset; a secant on the offset finds
    # the one whose separation is the requested one (the mean deflection is smooth in it).
    start, mean_deflection = warm_start if warm_start is not None else (None, 0.0)
    offset = mean_deflection - separation
    result, reached = _solve_at_offset(problem, offset, start)
    if boundary == "periodic":
        offset, result = _remove_mean_deflection(problem, offset, result, reached)
    displacement = np.asarray(result.x)
    return _contact_solution(problem, result, displacement, offset), (displacement, offset + separation)


@dataclass(frozen=True)
class ContactCurve:
    """Contact versus mean separation (docs/model.md 3.6); arrays over the n separations.

    ``separation`` [m] increasing; ``pressure`` mean contact pressure [Pa]; ``area_fraction``
    [-]; ``plastic_fraction`` [-] share of the patch at the hardness; ``max_pressure`` [Pa]
    largest pixel pressure; ``mean_gap`` [m] mean deformed gap (>= separation); ``gaps`` [m],
    shape (n, n_x, n_y), the deformed gap fields that the flow factors are computed on;
    ``pixel_size`` (dx, dy) [m].
    """

    separation: NDArray
    pressure: NDArray
    area_fraction: NDArray
    plastic_fraction: NDArray
    max_pressure: NDArray
    mean_gap: NDArray
    gaps: NDArray
    pixel_size: tuple[float, float]


def check_separations(separations: ArrayLike) -> NDArray:
    """Separations [m] as a 1D float array, finite and strictly increasing; ValueError otherwise."""
    d = np.asarray(separations, dtype=float)
    if d.ndim != 1 or d.size < 1 or not np.all(np.isfinite(d)):
        raise ValueError(f"separations = {separations!r} is not allowed: a 1D array of finite lengths [m]")
    if np.any(np.diff(d) <= 0):
        raise ValueError(f"separations = {d.tolist()!r} is not allowed: they must be strictly increasing")
    return d


def contact_curve(
    heights: ArrayLike,
    pixel_size: float | tuple[float, float],
    separations: ArrayLike,
    *,
    e_star: float,
    hardness: float | None,
    progress: Callable[[int], None] | None = None,
) -> ContactCurve:
    """Mean contact pressure, contact area and deformed gaps of a periodic rough surface versus separation.

    ``heights`` [m] (n_x, n_y), periodic, mean removed here; ``separations`` [m] strictly
    increasing (between the flat and the mean plane); ``e_star`` composite modulus [Pa];
    ``hardness`` [Pa] the pressure cap (None: purely elastic). Separations are solved from the
    largest down, each warm-started from the previous one (the answer does not depend on it).
    Above the highest asperity the pressure is exactly zero and the gap is ``d - heights``.
    ``progress``, if given, is called with 1 after each separation.
    """
    h, pixel = validate_heights(heights, pixel_size)
    h = h - h.mean()
    d = check_separations(separations)
    _check_material(e_star, hardness)
    substrate = _substrate(h.shape, pixel, e_star, "periodic")
    n = d.size
    pressure, area, plastic, peak, mean_gap = (np.zeros(n) for _ in range(5))
    gaps = np.empty((n, *h.shape))
    warm: tuple[NDArray, float] | None = None
    for k in range(n - 1, -1, -1):
        solution, warm = solve_contact(
            h, pixel, d[k], e_star=e_star, hardness=hardness, warm_start=warm, _substrate_cache=substrate
        )
        pressure[k] = solution.mean_pressure
        area[k] = solution.area_fraction
        plastic[k] = float(np.mean(solution.plastic))
        peak[k] = float(solution.pressure.max())
        gaps[k] = solution.gap
        mean_gap[k] = float(solution.gap.mean())
        if progress is not None:
            progress(1)
    return ContactCurve(d, pressure, area, plastic, peak, mean_gap, gaps, pixel)
