"""Thin lubricant films: the homogenised Reynolds equation with cavitation (docs/model.md 3.4, 3.5).

One finite-volume operator serves every film of the model: the two lands on the liner (sliding,
squeeze, rough-surface coefficients, a cavitation model) and the two groove flanks (squeeze
only, incompressible, negative pressures dropped: the half-Sommerfeld model at zero speed).

Conventions. Nodes x_0 < ... < x_{N-1} [m] along the film, pressure prescribed (gauge) at both
ends, unknowns at the N - 2 interior nodes. One surface slides at ``speed`` u toward +x. Per
unit width and divided by the full-film density rho0, the flux through the face between nodes
j and j+1 is

    q = -(a11 / (12 eta0))_face (p_{j+1} - p_j) / dx  +  (u / 2) b_face fill_upwind      [m^2/s]

and node i (control volume V_i between the neighbouring face midpoints) balances

    d/dt (V_i fill_i h_T,i) + q_{i} - q_{i-1} = 0.

``fill`` is rho / rho0: the Häggström factor (f(p) + alpha) / (1 + alpha), the LCP void
complement theta, or 1 for half-Sommerfeld. Only the fill is upwinded (the cell Péclet number of
the Häggström density front is ~20, docs/model.md 3.9); a11 and b are face averages, so a full film is
second order accurate and a cavitating one first order. Häggström scales density and viscosity
together, so the Poiseuille conductance rho a11 / (12 eta) keeps its full-film value rho0 a11 /
(12 eta0) everywhere: that is the paper's model, not a simplification. The squeeze term is
discretised on the product fill * h_T in conservative form; its time derivative is the
caller's (BDF weights, :mod:`hifi_solver.integration`): the residual takes the storage
coefficient ``rate`` and the history of the stored mass.

Couette coefficient. A smooth gap has b = h. For a rough liner moving under a smooth ring face
the homogenised coefficient is 2 h_T - b12 (docs/model.md 3.6); the gap object passed in gives b.

Cavitation models (``haggstrom``, ``lcp``, ``half_sommerfeld``) live behind one contract in
:mod:`hifi_solver.film.cavitation`; this module asks them for the fill, its derivative, the
complementarity rows and a continuation, never which model it holds.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_banded
from scipy.sparse import csc_matrix, diags_array, hstack, vstack
from scipy.sparse.linalg import splu

from hifi_solver.film.cavitation import Cavitation, HalfSommerfeld, cavitation_model

__all__ = [
    "ROUNDOFF_FACTOR",
    "FilmGrid",
    "FilmSystem",
    "GapCoefficients",
    "GivenCoefficients",
    "SmoothGap",
    "StationaryFilm",
    "TransientFilm",
    "assemble",
    "balance_magnitude",
    "flank_system",
    "load_pressure",
    "solve_stationary",
    "solve_transient",
    "tridiagonal_matrix",
]

# -- the gap: homogenised coefficients as functions of the local separation ---------------------


class GapCoefficients(Protocol):
    """Film coefficients of the local mean separation h [m] with their derivatives d/dh.

    Implemented by :class:`SmoothGap` and the rough-surface tables (``MixedLubrication``).
    """

    def poiseuille(self, h: NDArray) -> tuple[NDArray, NDArray]:
        """a11 [m^3] and da11/dh [m^2]."""
        ...

    def couette(self, h: NDArray) -> tuple[NDArray, NDArray]:
        """b [m] (2 h_T - b12 for a moving rough surface) and db/dh [-]."""
        ...

    def mean_gap(self, h: NDArray) -> tuple[NDArray, NDArray]:
        """Mean fluid gap h_T [m] and dh_T/dh [-]."""
        ...


class SmoothGap:
    """Two smooth surfaces: a11 = h^3, b = h_T = h."""

    def poiseuille(self, h: NDArray) -> tuple[NDArray, NDArray]:
        return h**3, 3.0 * h**2

    def couette(self, h: NDArray) -> tuple[NDArray, NDArray]:
        return h, np.ones_like(h)

    def mean_gap(self, h: NDArray) -> tuple[NDArray, NDArray]:
        return h, np.ones_like(h)


@dataclass(frozen=True)
class GivenCoefficients:
    """Coefficients fixed at the nodes (independent of h): ``solve_stationary``'s a11 and b12."""

    a11: NDArray
    b: NDArray
    h: NDArray

    def poiseuille(self, h: NDArray) -> tuple[NDArray, NDArray]:
        return self.a11, np.zeros_like(self.a11)

    def couette(self, h: NDArray) -> tuple[NDArray, NDArray]:
        return self.b, np.zeros_like(self.b)

    def mean_gap(self, h: NDArray) -> tuple[NDArray, NDArray]:
        return self.h, np.zeros_like(self.h)


def load_pressure(pressure: ArrayLike) -> NDArray:
    """The pressure that loads the surfaces: negative (sub-ambient) pressures are dropped."""
    return np.maximum(np.asarray(pressure, dtype=float), 0.0)


# -- the grid and the operator --------------------------------------------------------------------


@dataclass(frozen=True)
class FilmGrid:
    """Film nodes [m], shape (N,), with face spacings (N-1,) and control volumes (N,).

    The end nodes own half cells, so sum(volumes * g) is the trapezoidal integral of g.
    """

    nodes: NDArray
    spacing: NDArray = field(init=False, repr=False)
    volumes: NDArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        nodes = np.asarray(self.nodes, dtype=float)
        _require(nodes.ndim == 1 and nodes.size >= 3, "x", f"shape {nodes.shape}", "at least 3 nodes in a 1D array")
        _require(np.all(np.isfinite(nodes)), "x", "non-finite values", "finite node positions")
        spacing = np.diff(nodes)
        _require(np.all(spacing > 0), "x", "not increasing", "strictly increasing node positions")
        volumes = np.zeros_like(nodes)
        volumes[:-1] += spacing / 2
        volumes[1:] += spacing / 2
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "spacing", spacing)
        object.__setattr__(self, "volumes", volumes)

    @property
    def size(self) -> int:
        return self.nodes.size

    def integrate(self, values: NDArray) -> float:
        """Trapezoidal integral over the film of nodal values."""
        return float(self.volumes @ values)


@dataclass(frozen=True)
class FilmSystem:
    """Residual of the interior nodes and its Jacobian blocks.

    Interior row k is node k + 1. ``d_pressure`` and ``d_fill`` are tridiagonals over the
    interior unknowns, as (lower, diag, upper) arrays of length n = N - 2 (lower[0] and
    upper[-1] unused); ``d_gap`` is the tridiagonal with respect to the nodal gaps of all N
    nodes, row k touching nodes k, k+1, k+2. For a model with a pressure-following fill,
    ``d_pressure`` already includes the fill's chain rule. ``flux`` holds the face fluxes
    (N-1,) [m^2/s] and ``stored`` the volumes of fluid V fill h_T (N,) [m^2].
    For LCP, ``complementarity`` holds the Fischer-Burmeister rows (n,) and their diagonal
    derivatives ``d_complementarity`` = (d/dp, d/dtheta).
    """

    residual: NDArray
    d_pressure: tuple[NDArray, NDArray, NDArray]
    d_fill: tuple[NDArray, NDArray, NDArray]
    d_gap: tuple[NDArray, NDArray, NDArray]
    d_speed: NDArray
    flux: NDArray
    stored: NDArray
    complementarity: NDArray | None = None
    d_complementarity: tuple[NDArray, NDArray] | None = None


def assemble(
    grid: FilmGrid,
    pressure: NDArray,
    h: NDArray,
    *,
    speed: float,
    viscosity: NDArray,
    gap: GapCoefficients,
    model: Cavitation,
    fill: NDArray | None = None,
    rate: float = 0.0,
    history: NDArray | float = 0.0,
) -> FilmSystem:
    """Residual and exact Jacobian of the film balance at the interior nodes.

    pressure, h, viscosity (eta0 [Pa s]) and, for LCP, fill: nodal arrays (N,), the end
    pressures being the boundary values. The storage term of interior node i is
    ``rate * stored_i + history_i`` [m^2/s]: the caller's time discretisation of d/dt(V fill h_T)
    (rate = w_0 of the BDF weights, history = sum_k>0 w_k stored^{n-k}); zero for a steady film.
    """
    from hifi_solver._kernels import film_balance

    if model.complementarity:
        if fill is None:
            raise ValueError("fill is required for the LCP model: it is an unknown of its own")
        fill = np.asarray(fill, dtype=float)
        dfill_dp = np.zeros_like(pressure)
    else:
        fill, dfill_dp = model.fill(pressure)
    a11, da11 = gap.poiseuille(h)
    b, db = gap.couette(h)
    h_t, dh_t = gap.mean_gap(h)
    nodal = np.broadcast_to(np.asarray(history, dtype=float), pressure.shape)
    residual, d_pressure, d_fill, d_gap, d_speed, flux, stored = film_balance(
        grid.spacing, grid.volumes, *(np.ascontiguousarray(a, dtype=float) for a in (
            pressure, fill, dfill_dp, a11, da11, b, db, h_t, dh_t, viscosity)),
        float(speed), float(rate), np.ascontiguousarray(nodal),
    )  # fmt: skip
    bands = (tuple(d_pressure), tuple(d_fill), tuple(d_gap))
    if not model.complementarity:
        return FilmSystem(residual, *bands, d_speed, flux, stored)
    interior = slice(1, -1)
    phi, dphi_dp, dphi_dfill = model.fischer_burmeister(pressure[interior], fill[interior])
    return FilmSystem(residual, *bands, d_speed, flux, stored, phi, (dphi_dp, dphi_dfill))


def tridiagonal_matrix(bands: tuple[NDArray, NDArray, NDArray], columns: str = "interior") -> csc_matrix:
    """A sparse matrix from (lower, diag, upper) bands: over the interior unknowns (n x n) or all nodes (n x N)."""
    lower, diag, upper = bands
    n = diag.size
    if columns == "interior":
        return csc_matrix(diags_array([lower[1:], diag, upper[:-1]], offsets=[-1, 0, 1], shape=(n, n)))
    return csc_matrix(diags_array([lower, diag, upper], offsets=[0, 1, 2], shape=(n, n + 2)))


def balance_magnitude(
    grid: FilmGrid,
    pressure: NDArray,
    fill: NDArray,
    h: NDArray,
    *,
    speed: float,
    viscosity: NDArray,
    gap: GapCoefficients,
    storage: NDArray | float = 0.0,
) -> NDArray:
    """The sum of the magnitudes of the terms of each interior balance row (n,) [m^2/s].

    Face j contributes (a11 / (12 eta0))_face (|p_j| + |p_{j+1}|) / dx_j, the Poiseuille term
    before its difference cancels (each pressure carries a rounding error of eps |p|, not of
    eps |p_{j+1} - p_j|), and |u / 2 b_face fill_upwind|; row i adds its two faces and
    ``storage`` (N,), the magnitudes |rate stored_i| + |history_i| of the squeeze terms. Nodal
    arrays (N,) as :func:`assemble` takes them, ``fill`` the nodal rho / rho0.
    """
    a11, _ = gap.poiseuille(h)
    b, _ = gap.couette(h)
    conductance = a11 / (12.0 * viscosity)
    upwind = fill[:-1] if speed >= 0 else fill[1:]
    face = 0.5 * (conductance[:-1] + conductance[1:]) * (np.abs(pressure[:-1]) + np.abs(pressure[1:])) / grid.spacing
    face += np.abs(0.25 * speed * (b[:-1] + b[1:]) * upwind)
    nodal = np.broadcast_to(np.abs(np.asarray(storage, dtype=float)), pressure.shape)
    return face[:-1] + face[1:] + nodal[1:-1]


# -- Newton on one film ---------------------------------------------------------------------------

# Newton cannot take a row's residual below the error of evaluating it (it stagnates there;
# Higham, Accuracy and Stability of Numerical Algorithms, 2002, ch. 25), and on fine grids with
# large pressures or gap ratios that error exceeds the tolerance. The bound is ROUNDOFF_FACTOR
# eps times the row's balance_magnitude: a face flux takes about four roundings on rounded
# pressures (the difference, the division by dx, the products, the sum) and the row three more,
# so 8 eps times the magnitudes bounds the evaluation error even when every rounding has the same
# sign. The stagnated rows of the issue-17 cases (10^4 to 4 10^4 nodes, gap ratios 10^3 to 10^4)
# sit at 0.43 to 0.78 eps times their magnitudes; a residual above the bound is unconverged.
ROUNDOFF_FACTOR = 8.0
_EPS = float(np.finfo(float).eps)


class _NotConverged(RuntimeError):
    pass


@dataclass(frozen=True)
class _FilmScales:
    """Flux [m^2/s] and pressure [Pa] scales of a film: residual scaling and FB argument scaling."""

    flux: float
    pressure: float

    @classmethod
    def of(cls, grid: FilmGrid, h: NDArray, speed: float, viscosity: NDArray, pressure_bound: float) -> _FilmScales:
        length = grid.nodes[-1] - grid.nodes[0]
        h_min, eta = float(h.min()), float(viscosity.mean())
        pressure = max(pressure_bound, 1.0)
        flux = max(abs(speed) * float(h.mean()) / 2, h_min**3 * pressure / (12 * eta * length))
        return cls(flux=flux, pressure=pressure)


@dataclass(frozen=True)
class _FilmProblem:
    """One film's nonlinear system at one instant: everything but the unknowns."""

    grid: FilmGrid
    h: NDArray
    speed: float
    viscosity: NDArray
    gap: GapCoefficients
    model: Cavitation
    scales: _FilmScales
    rate: float = 0.0
    history: NDArray | float = 0.0

    def assemble(self, pressure: NDArray, fill: NDArray | None) -> FilmSystem:
        return assemble(
            self.grid, pressure, self.h, speed=self.speed, viscosity=self.viscosity, gap=self.gap,
            model=self.model, fill=fill, rate=self.rate, history=self.history,
        )  # fmt: skip

    def scaled_residual(self, system: FilmSystem) -> NDArray:
        if system.complementarity is None:
            return system.residual / self.scales.flux
        return np.concatenate([system.residual / self.scales.flux, system.complementarity])

    def roundoff(self, system: FilmSystem, pressure: NDArray, fill: NDArray) -> NDArray:
        """The scaled residual that float64 cannot resolve, row by row (the layout of ``scaled_residual``).

        ROUNDOFF_FACTOR eps times the sum of the magnitudes of the terms that cancel in each row
        (:func:`balance_magnitude` for the flux rows; |a| + |b| + sqrt(a^2 + b^2) for the
        Fischer-Burmeister rows), in the units of the scaled residual. ``fill`` is read for LCP
        only; the other models' fill follows the pressure.
        """
        nodal_fill = fill if self.model.complementarity else self.model.fill(pressure)[0]
        storage = np.abs(self.rate * system.stored) + np.abs(np.broadcast_to(self.history, pressure.shape))
        magnitude = balance_magnitude(self.grid, pressure, nodal_fill, self.h, speed=self.speed,
                                      viscosity=self.viscosity, gap=self.gap, storage=storage)  # fmt: skip
        flux_rows = ROUNDOFF_FACTOR * _EPS * magnitude / self.scales.flux
        if system.complementarity is None:
            return flux_rows
        magnitude = self.model.complementarity_magnitude(pressure[1:-1], fill[1:-1])
        return np.concatenate([flux_rows, ROUNDOFF_FACTOR * _EPS * magnitude])

    def newton_step(self, system: FilmSystem) -> NDArray:
        """The Newton update of the interior unknowns ([p] or [p; theta]) for the scaled residual."""
        if system.complementarity is None:
            return _solve_tridiagonal(system.d_pressure, system.residual)
        dphi_dp, dphi_dfill = system.d_complementarity
        flux = self.scales.flux
        jacobian = vstack([
            hstack([tridiagonal_matrix(system.d_pressure) / flux, tridiagonal_matrix(system.d_fill) / flux]),
            hstack([diags_array(dphi_dp), diags_array(dphi_dfill)]),
        ]).tocsc()  # fmt: skip
        return splu(jacobian).solve(self.scaled_residual(system))

    def solve(self, pressure: NDArray, fill: NDArray, tolerance: float, max_iterations: int):
        """Damped (semismooth) Newton with backtracking on the scaled residual's 2-norm.

        Returns (pressure, fill, iterations); raises _NotConverged. Converged means every
        scaled residual (flux rows relative to the film's flux scale) below ``tolerance``, or,
        where float64 cannot resolve that (fine grids with large pressures or gap ratios, whose
        rows' terms cancel to ~1e-11 of the flux scale), every row within its round-off bound
        (:meth:`roundoff`) after a Newton step from an iterate that was already within it. That
        one step at round-off is iterative refinement: the first iterate within the bound
        carries a coherent error whose rows add up (the face fluxes of a 40 000-node inclined
        slider of gap ratio 1e4 then differ by 1e-6 of the flow); the step leaves rows of random
        sign (1e-8), and further steps change nothing.
        """
        n = self.grid.size - 2
        pressure, fill = pressure.copy(), fill.copy()
        lcp = self.model.complementarity

        def evaluate(p, theta):
            system = self.assemble(p, theta if lcp else None)
            vector = self.scaled_residual(system)
            return system, vector, float(vector @ vector)

        system, vector, merit = evaluate(pressure, fill)
        refining = False  # the previous iterate was within its round-off bound
        for iteration in range(max_iterations + 1):
            size = np.abs(vector)
            below = bool(np.max(size) < tolerance)
            at_roundoff = below or bool(np.all(size <= np.maximum(tolerance, self.roundoff(system, pressure, fill))))
            if below or (at_roundoff and refining):
                if not lcp:
                    fill = self.model.fill(pressure)[0]
                return pressure, fill, iteration
            refining = at_roundoff
            if iteration == max_iterations:
                break
            update = self.newton_step(system)
            step = 1.0
            while True:
                trial_p, trial_fill = pressure.copy(), fill.copy()
                trial_p[1:-1] -= step * update[:n]
                if lcp:
                    trial_fill[1:-1] -= step * update[n:]
                trial = evaluate(trial_p, trial_fill)
                if trial[2] < (1 - 1e-4 * step) * merit or step < 1e-4:
                    break
                step *= 0.5
            pressure, fill = trial_p, trial_fill
            system, vector, merit = trial
        bound = self.roundoff(system, pressure, fill)
        raise _NotConverged(
            f"{self.model.name} Newton did not converge in {max_iterations} iterations "
            f"(scaled residual {np.max(np.abs(vector)):.3g}; tolerance {tolerance:.3g}, round-off bound "
            f"{np.max(bound):.3g})"
        )


def _solve_with_continuation(problem: _FilmProblem, pressure, fill, tolerance, max_iterations):
    """Newton; if it fails, the model's continuation (Cavitation.continuation), each step starting
    from the previous solution. Returns (pressure, fill, iterations, steps), the iterations
    including those of a failed first attempt."""
    try:
        return (*problem.solve(pressure, fill, tolerance, max_iterations), 0)
    except _NotConverged:
        steps = problem.model.continuation(problem.scales.pressure)
        if not steps:
            raise
    total = max_iterations  # the failed attempt counts
    for model in steps:
        pressure, fill, iterations = dataclasses.replace(problem, model=model).solve(
            pressure, fill, tolerance, max_iterations
        )
        total += iterations
    return pressure, fill, total, len(steps)


def _solve_tridiagonal(bands: tuple[NDArray, NDArray, NDArray], rhs: NDArray) -> NDArray:
    lower, diag, upper = bands
    banded = np.zeros((3, diag.size))
    banded[0, 1:] = upper[:-1]
    banded[1] = diag
    banded[2, :-1] = lower[1:]
    return solve_banded((1, 1), banded, rhs, check_finite=False)


def _full_film(grid, h, speed, viscosity, gap, p_start, p_end) -> NDArray:
    """The full-film (linear) pressure: one Newton step from the linear ramp is exact."""
    pressure = np.interp(grid.nodes, grid.nodes[[0, -1]], [p_start, p_end])
    system = assemble(grid, pressure, h, speed=speed, viscosity=viscosity, gap=gap, model=HalfSommerfeld())
    pressure[1:-1] -= _solve_tridiagonal(system.d_pressure, system.residual)
    return pressure


# -- the stationary solver ----------------------------------------------------------------------


@dataclass(frozen=True)
class StationaryFilm:
    """A steady film.

    pressure [Pa] and fill [-] at the nodes (N,); load [N/m], the integral of max(p, 0); flow
    [m^2/s], the volume flux per unit width of full-density fluid (the mean over the faces, which
    all carry it to the solver tolerance or round-off); face_flux (N-1,); the Newton iterations
    and beta continuation steps it took.
    """

    x: NDArray
    pressure: NDArray
    fill: NDArray
    load: float
    flow: float
    face_flux: NDArray
    iterations: int
    continuation_steps: int
    cavitation: str


def solve_stationary(
    x: ArrayLike,
    h: ArrayLike,
    *,
    speed: float,
    viscosity: float | ArrayLike,
    cavitation: str = "haggstrom",
    beta: float = 2e5,
    alpha: float = 0.01,
    p_start: float = 0.0,
    p_end: float = 0.0,
    a11: ArrayLike | None = None,
    b12: ArrayLike | None = None,
    tolerance: float = 1e-12,
    max_iterations: int = 60,
) -> StationaryFilm:
    """Steady film between a lower surface sliding at ``speed`` [m/s] toward +x and an upper one at rest.

    x: increasing nodes [m] (N,); h: gap at the nodes [m] (N,); viscosity: full-film eta0 [Pa s],
    a scalar or one value per node; p_start, p_end: gauge pressures at x[0] and x[-1] [Pa];
    a11 [m^3] and b12 [m]: the Poiseuille and Couette coefficients at the nodes, used as given
    (default h^3 and h). ``tolerance`` bounds the flux residual relative to the film's flux
    scale (that Newton converged, not that the grid is fine enough); a row whose terms cancel
    to more than that in float64 (fine grids, large gap ratios) need only reach its round-off
    bound (``ROUNDOFF_FACTOR`` eps times the magnitudes of its terms). Raises ValueError for
    bad input and RuntimeError if Newton does not converge.
    """
    grid, h, viscosity, gap, model = _checked_film(x, h, speed, viscosity, cavitation, beta, alpha, a11, b12)
    for name, value in (("p_start", p_start), ("p_end", p_end)):
        _require(math.isfinite(value), name, value, "a finite pressure")
    if model.complementarity:
        _require(min(p_start, p_end) >= 0, "p_start/p_end", (p_start, p_end), "non-negative pressures for LCP")
    full_film = _full_film(grid, h, speed, viscosity, gap, p_start, p_end)
    scales = _FilmScales.of(grid, h, speed, viscosity, float(np.max(np.abs(full_film))))
    model = cavitation_model(cavitation, _film_parameters(beta, alpha), pressure_scale=scales.pressure)
    problem = _FilmProblem(grid, h, speed, viscosity, gap, model, scales)
    ambient = np.interp(grid.nodes, grid.nodes[[0, -1]], [p_start, p_end])
    # Ambient pressure is a better start than the full-film solution, whose sub-ambient
    # pressures lie far below -beta, where the Häggström fill is alpha and flat in p.
    start = full_film if model.starts_full_film else ambient
    try:
        pressure, fill, iterations, steps = _solve_with_continuation(
            problem, start, np.ones(grid.size), tolerance, max_iterations
        )
    except _NotConverged as error:
        raise RuntimeError(str(error)) from None
    flux = problem.assemble(pressure, fill if model.complementarity else None).flux
    return StationaryFilm(
        x=grid.nodes,
        pressure=pressure,
        fill=fill,
        load=grid.integrate(load_pressure(pressure)),
        flow=float(flux.mean()),
        face_flux=flux,
        iterations=iterations,
        continuation_steps=steps,
        cavitation=model.name,
    )


def _film_parameters(beta: float, alpha: float) -> SimpleNamespace:
    """What a model's ``from_parameters`` reads: the case's interface fields at their defaults,
    with the film solvers' ``beta`` and ``alpha`` (a model with fields of its own finds them too)."""
    from hifi_solver.case import Interface

    defaults = Interface()
    fields = {f.name: getattr(defaults, f.name) for f in dataclasses.fields(defaults)}
    return SimpleNamespace(**(fields | {"beta": beta, "alpha": alpha}))


def _checked_film(x, h, speed, viscosity, cavitation, beta, alpha, a11, b12):
    """Validated grid, gap, viscosity, coefficients and model of a film (ValueError naming the argument)."""
    grid = FilmGrid(np.asarray(x, dtype=float))
    n = grid.size
    h = _node_array("h", h, n)
    _require(bool(np.all(h > 0)), "h", f"min {h.min():g}", "a positive gap at every node")
    viscosity = _node_array("viscosity", viscosity, n)
    _require(bool(np.all(viscosity > 0)), "viscosity", f"min {viscosity.min():g}", "positive values")
    _require(isinstance(speed, (int, float)) and math.isfinite(speed), "speed", speed, "a finite speed [m/s]")
    model = cavitation_model(cavitation, _film_parameters(beta, alpha))  # checks the name and parameters
    if a11 is None and b12 is None:
        return grid, h, viscosity, SmoothGap(), model
    a11 = h**3 if a11 is None else _node_array("a11", a11, n)
    b12 = h if b12 is None else _node_array("b12", b12, n)
    _require(bool(np.all(a11 > 0)), "a11", f"min {a11.min():g}", "positive values")
    return grid, h, viscosity, GivenCoefficients(a11=a11, b=b12, h=h), model


# -- a transient film with prescribed motion --------------------------------------------------------


@dataclass(frozen=True)
class TransientFilm:
    """A film integrated in time with variable-step BDF2 for a prescribed gap h(t).

    times (T,) [s]; pressure and fill (T, N); stored (T,) the fluid volume per unit width of the
    interior control volumes [m^2]; inflow and outflow (T,) the fluxes through the first and
    last interior faces [m^2/s]; mass_error (T,) the discrete balance
    sum_k w_k stored^{n-k} + outflow - inflow of each step (0 at the start), in m^2/s.
    """

    times: NDArray
    pressure: NDArray
    fill: NDArray
    stored: NDArray
    inflow: NDArray
    outflow: NDArray
    mass_error: NDArray


def _check_times(times: ArrayLike) -> tuple[NDArray, NDArray]:
    """The ``times`` [s] of :func:`solve_transient` as floats (T,) and their steps (T - 1,) [s]; ValueError if bad."""
    from hifi_solver.integration import MAX_STEP_RATIO

    times = np.asarray(times, dtype=float)
    steps = np.diff(times)
    _require(times.ndim == 1 and times.size >= 2 and bool(np.all(steps > 0)), "times", "not increasing",
             "at least two increasing times")  # fmt: skip
    _require(bool(np.all(steps[1:] / steps[:-1] <= MAX_STEP_RATIO)), "times", "step ratio above 2",
             "step ratios at most 2 (BDF2 stability)")  # fmt: skip
    return times, steps


def _initial_film(
    x: ArrayLike,
    t: float,
    gap_at: Callable[[float], NDArray],
    *,
    speed: Callable[[float], float],
    viscosity: float | ArrayLike,
    cavitation: str,
    beta: float,
    alpha: float,
    pressure_ends: Callable[[float], tuple[float, float]],
    tolerance: float,
    max_iterations: int,
) -> tuple[StationaryFilm, FilmGrid, NDArray, Cavitation]:
    """The steady film at the first time ``t`` [s], the grid, the viscosity (N,) [Pa s] and the steps' model."""
    p_start, p_end = pressure_ends(t)
    first = solve_stationary(x, gap_at(t), speed=speed(t), viscosity=viscosity, cavitation=cavitation, beta=beta,
                             alpha=alpha, p_start=p_start, p_end=p_end, tolerance=tolerance,
                             max_iterations=max_iterations)  # fmt: skip
    grid = FilmGrid(np.asarray(x, dtype=float))
    viscosity = _node_array("viscosity", viscosity, grid.size)
    model = cavitation_model(cavitation, _film_parameters(beta, alpha),
                             pressure_scale=max(float(np.max(first.pressure)), 1.0))  # fmt: skip
    return first, grid, viscosity, model


def _bdf_history(weights: tuple[float, ...], stored_history: list[NDArray], size: int) -> NDArray:
    """The past times' part sum_{k >= 1} w_k stored^{n-k} of the BDF storage rate (N,) [m^2/s], zero at the ends."""
    history = np.zeros(size)
    history[1:-1] = sum(w * m for w, m in zip(weights[1:], stored_history[::-1], strict=False))
    return history


def _step_problem(
    grid: FilmGrid,
    t: float,
    h: NDArray,
    pressure: NDArray,
    fill: NDArray,
    rate: float,
    history: NDArray,
    *,
    speed: Callable[[float], float],
    viscosity: NDArray,
    gap: GapCoefficients,
    model: Cavitation,
) -> _FilmProblem:
    """The film's system at the step's time ``t`` [s] and gap ``h`` (N,) [m], scaled for its start.

    ``pressure`` (N,) [Pa] (the new end pressures, the previous step inside) and the previous
    ``fill`` (N,) set the scales; ``rate`` [1/s] is the BDF weight w_0, ``history`` as
    :func:`_bdf_history`.
    """
    scales = _FilmScales.of(grid, h, speed(t), viscosity, max(float(np.max(np.abs(pressure))), 1.0))
    # With little sliding the squeeze sets the flux scale: the storage rate at the new gap
    # with the previous fill.
    squeeze = rate * grid.volumes * fill * h + history
    scales = dataclasses.replace(scales, flux=max(scales.flux, float(np.max(np.abs(squeeze[1:-1])))))
    return _FilmProblem(grid, h, speed(t), viscosity, gap, model, scales, rate=rate, history=history)


@dataclass
class _TransientRecord:
    """What :func:`solve_transient` keeps of the times solved so far, one entry per time.

    ``pressures`` [Pa] and ``fills`` [-], each (N,); ``inflow`` and ``outflow`` [m^2/s] the first
    and last face fluxes; ``errors`` [m^2/s] the steps' mass balances (0 at the start);
    ``stored_history`` the interior stored volumes (N - 2,) [m^2] of the last two times, oldest
    first: all that BDF2 reads.
    """

    pressures: list[NDArray]
    fills: list[NDArray]
    stored_history: list[NDArray]
    inflow: list[float]
    outflow: list[float]
    errors: list[float]

    def add(self, system: FilmSystem, pressure: NDArray, fill: NDArray, rate: float, history: NDArray) -> None:
        """Append a solved step: its assembled ``system``, ``pressure`` and ``fill``, BDF ``rate`` and ``history``."""
        interior = slice(1, -1)
        stored = system.stored[interior]
        rate_of_storage = rate * stored + history[interior]
        self.errors.append(float(rate_of_storage.sum() + system.flux[-1] - system.flux[0]))
        self.pressures.append(pressure)
        self.fills.append(fill)
        self.stored_history = [*self.stored_history[-1:], stored]
        self.inflow.append(system.flux[0])
        self.outflow.append(system.flux[-1])

    def film(self, times: NDArray, grid: FilmGrid, gap_at: Callable[[float], NDArray]) -> TransientFilm:
        """The :class:`TransientFilm` of all the ``times`` [s] (T,)."""
        interior = slice(1, -1)
        stored = [
            grid.volumes[interior] @ (f[interior] * gap_at(t)[interior]) for f, t in zip(self.fills, times, strict=True)
        ]
        return TransientFilm(
            times=times,
            pressure=np.array(self.pressures),
            fill=np.array(self.fills),
            stored=np.array(stored),
            inflow=np.array(self.inflow),
            outflow=np.array(self.outflow),
            mass_error=np.array(self.errors),
        )


def solve_transient(
    x: ArrayLike,
    times: ArrayLike,
    gap_at: Callable[[float], NDArray],
    *,
    speed: Callable[[float], float],
    viscosity: float | ArrayLike,
    cavitation: str = "haggstrom",
    beta: float = 2e5,
    alpha: float = 0.01,
    pressure_ends: Callable[[float], tuple[float, float]] = lambda t: (0.0, 0.0),
    tolerance: float = 1e-12,
    max_iterations: int = 60,
) -> TransientFilm:
    """Integrate a smooth-surface film over ``times`` (increasing, step ratios below 2).

    gap_at(t) -> h at the nodes [m]; speed(t) [m/s]; pressure_ends(t) -> (p_start, p_end) [Pa].
    Starts from the steady film at times[0]; the squeeze term is BDF2 on the stored volume
    V fill h (backward Euler on the first step). The test of mass conservation and the cycle
    solver use the same weights (hifi_solver.integration.bdf_weights). ``tolerance`` and
    ``max_iterations`` hold for every step's Newton solve, as in :func:`solve_stationary`.
    """
    from hifi_solver.integration import bdf_weights

    times, steps = _check_times(times)
    first, grid, viscosity, model = _initial_film(
        x, times[0], gap_at, speed=speed, viscosity=viscosity, cavitation=cavitation, beta=beta, alpha=alpha,
        pressure_ends=pressure_ends, tolerance=tolerance, max_iterations=max_iterations,
    )  # fmt: skip
    gap = SmoothGap()
    interior = slice(1, -1)
    record = _TransientRecord(
        pressures=[first.pressure],
        fills=[first.fill],
        stored_history=[grid.volumes[interior] * first.fill[interior] * gap_at(times[0])[interior]],
        inflow=[first.face_flux[0]],
        outflow=[first.face_flux[-1]],
        errors=[0.0],
    )
    for n in range(1, times.size):
        t = times[n]
        weights = bdf_weights(steps[n - 1], steps[n - 2] if n >= 2 else None)
        history = _bdf_history(weights, record.stored_history, grid.size)
        h = gap_at(t)
        pressure = record.pressures[-1].copy()
        pressure[0], pressure[-1] = pressure_ends(t)
        fill = record.fills[-1]
        problem = _step_problem(
            grid, t, h, pressure, fill, weights[0], history, speed=speed, viscosity=viscosity, gap=gap, model=model
        )
        try:
            pressure, fill, _, _ = _solve_with_continuation(problem, pressure, fill, tolerance, max_iterations)
        except _NotConverged as error:
            raise RuntimeError(f"step {n} at t = {t:g} s: {error}") from None
        system = problem.assemble(pressure, fill if model.complementarity else None)
        record.add(system, pressure, fill, weights[0], history)
    return record.film(times, grid, gap_at)


# -- the groove flank squeeze film ------------------------------------------------------------------


def flank_system(grid: FilmGrid, pressure: NDArray, h: NDArray, *, viscosity: NDArray, rate: float,
                 history: NDArray | float) -> FilmSystem:  # fmt: skip
    """The groove flank film (docs/model.md 3.5, paper eq. 5): squeeze only, incompressible, oil-filled.

    d/dy(h^3 / (12 eta) dp/dy) = dh/dt across the flank overlap y, p = 0 at both ends: the land
    operator with no sliding and the half-Sommerfeld model, whose loads drop negative pressures
    (``load_pressure``). Same residual and Jacobian form as the lands, so the cycle solver
    couples it the same way.
    """
    return assemble(grid, pressure, h, speed=0.0, viscosity=viscosity, gap=SmoothGap(), model=HalfSommerfeld(),
                    rate=rate, history=history)  # fmt: skip


# -- input checks -------------------------------------------------------------------------------


def _require(condition: bool, name: str, value: object, allowed: str) -> None:
    if not condition:
        raise ValueError(f"{name} = {value!r} is not allowed: expected {allowed}")


def _node_array(name: str, values: ArrayLike, n: int) -> NDArray:
    array = np.asarray(values, dtype=float)
    if array.ndim == 0:
        array = np.full(n, float(array))
    _require(array.shape == (n,), name, f"shape {array.shape}", f"a scalar or shape ({n},) like x")
    _require(bool(np.all(np.isfinite(array))), name, "non-finite values", "finite values")
    return array
