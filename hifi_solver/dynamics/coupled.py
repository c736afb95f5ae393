"""The coupled system of one time step: both land films, both flank films, the elastic land modes
and the ring's rigid motion in its groove, as one residual with its exact Jacobian (docs/model.md 3.9).

The unknowns

    y = [land films, flank_upper, flank_lower, a (elastic modal amplitudes), h_r, z_g, phi, v_r, v_z, omega]

hold the film pressures at the interior nodes (upper land first; for LCP each node's pressure
is followed by its fill theta, so that a film stays banded), then the bordering unknowns. The
Jacobian is kept in that structure: a band matrix over the films (tridiagonal, or bandwidths 2
and 3 for LCP) bordered by dense rows and columns for the modal and rigid unknowns. A Newton
step factors the band, eliminates the border through its Schur complement and so costs time
linear in the grid (the compiled :func:`_newton`). Unknowns and residuals are scaled as docs/model.md
3.9 says (:class:`Scales`).

Equations of motion per unit bore circumference, in the piston frame (ring.py for the signs):
    m v_r' = W_h + W_c - R_t
    m v_z' = F_h + F_c + F_flank_lower - F_flank_upper - m a_p + F_gas
    I omega' = M - K_phi phi
with h_r' = v_r, z_g' = v_z, phi' = omega. The liner slides at -U in the ring frame,
U = U_p + v_z. Negative film pressures are dropped from every load and moment. One definition
of the land gap serves every block: h = h_r + phi zeta + profile + Phi a (ring.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from hifi_solver import _kernels as kernels
from hifi_solver._kernels import _jit
from hifi_solver._numba_cache import compile_notice
from hifi_solver.case import SimulationCase
from hifi_solver.dynamics.ring import RingGeometry
from hifi_solver.engine.kinematics import CYCLE_DEG, angular_speed
from hifi_solver.film.cavitation import CAVITATION_MODELS, Haggstrom, HalfSommerfeld, cavitation_model
from hifi_solver.film.reynolds import FilmGrid
from hifi_solver.surface.mixed import ContactInterpolation, MixedLubrication

__all__ = [
    "OUTPUTS", "RIGID", "CoupledSystem", "Evaluation", "Forcing", "History", "Layout", "StepFailure", "StepInputs",
]  # fmt: skip

RIGID = ("h_r", "z_g", "phi", "v_r", "v_z", "omega")

# groove.flank_film -> the fill of the flank films: flooded (fill 1, negative pressures dropped:
# the paper's eq. 5) or cavitating with the lands' Häggström fill (docs/model.md 3.5).
FLANK_MODELS = {"flooded": HalfSommerfeld, "cavitating": Haggstrom}
H_R, Z_G, PHI, V_R, V_Z, OMEGA = range(6)  # positions of the rigid unknowns after the modes

# What an evaluation reports besides the residual (its ``outputs`` vector), in this order:
# per land (upper, lower) the minimum film [m], the viscous force [N/m], the fluxes through the
# first and last face [m^2/s], the stored film volume [m^2], the sum of the balance rows [m^2/s],
# the largest contact pressure [Pa], the hydrodynamic and contact loads [N/m]; then totals and
# the rigid state. All forces per unit bore circumference.
_PER_LAND = ("moft", "viscous", "flux_first", "flux_last", "stored", "balance", "contact_max", "hydrodynamic_load",
             "contact_load")  # fmt: skip
_TOTALS = ("viscous", "boundary", "contact_load", "flank_upper_force", "flank_lower_force", "flank_upper_gap_min",
           "flank_lower_gap_min", "radial_load", "moment", "sliding_speed", "friction")  # fmt: skip
OUTPUTS = (*(f"{name}_{land}" for name in _PER_LAND for land in ("upper", "lower")), *_TOTALS, *RIGID)
(MOFT, VISCOUS_LAND, FLUX_FIRST, FLUX_LAST, STORED, BALANCE, CONTACT_MAX, HYDRODYNAMIC_LOAD,
 CONTACT_LOAD_LAND) = range(0, 2 * len(_PER_LAND), 2)  # fmt: skip
(VISCOUS, BOUNDARY, CONTACT_LOAD, FLANK_FORCE, _FLANK_FORCE_LOWER, FLANK_GAP_MIN, _FLANK_GAP_MIN_LOWER, RADIAL_LOAD,
 MOMENT, SLIDING_SPEED, FRICTION) = range(2 * len(_PER_LAND), 2 * len(_PER_LAND) + len(_TOTALS))  # fmt: skip
RIGID_STATE = 2 * len(_PER_LAND) + len(_TOTALS)
OUTPUT_COUNT = len(OUTPUTS)

# Status of an evaluation or a Newton solve (the compiled code cannot raise).
OK, UPPER_LAND_CLOSED, LOWER_LAND_CLOSED, UPPER_FLANK_CLOSED, LOWER_FLANK_CLOSED = range(5)
SINGULAR, NOT_FINITE, NEWTON_CLOSES_GAP, NOT_CONVERGED = range(5, 9)
_FAILURES = {
    UPPER_LAND_CLOSED: "the upper land gap closed (min {:.3g} m)",
    LOWER_LAND_CLOSED: "the lower land gap closed (min {:.3g} m)",
    UPPER_FLANK_CLOSED: "the flank upper gap closed (min {:.3g} m)",
    LOWER_FLANK_CLOSED: "the flank lower gap closed (min {:.3g} m)",
    SINGULAR: "singular Jacobian",
    NOT_FINITE: "non-finite Newton update",
    NEWTON_CLOSES_GAP: "Newton steps close a gap",
    NOT_CONVERGED: "Newton did not converge in {iterations} iterations (residual {:.2g})",
}


class StepFailure(RuntimeError):
    """A step that cannot be evaluated or solved (a closed gap, no convergence): retried smaller."""


# -- the unknowns -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Layout:
    """Index ranges of the unknowns (and of their equations, which share them).

    ``slices[name]`` indexes y for p_upper, p_lower (and fill_upper, fill_lower for LCP, with
    step 2: pressure and fill alternate), flank_upper, flank_lower, modes and the rigid unknowns.
    """

    land_interior: int
    flank_interior: int
    modes: int
    lcp: bool
    slices: dict[str, slice] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        n, stride = self.land_interior, self.stride
        slices = {}
        for index, land in enumerate(("upper", "lower")):
            start = index * stride * n
            slices[f"p_{land}"] = slice(start, start + stride * n, stride)
            if self.lcp:
                slices[f"fill_{land}"] = slice(start + 1, start + stride * n, stride)
        start = 2 * stride * n
        slices["flank_upper"] = slice(start, start + self.flank_interior)
        slices["flank_lower"] = slice(start + self.flank_interior, start + 2 * self.flank_interior)
        slices["modes"] = slice(self.films, self.films + self.modes)
        for offset, name in enumerate(RIGID):
            start = self.films + self.modes + offset
            slices[name] = slice(start, start + 1)
        object.__setattr__(self, "slices", slices)

    @property
    def stride(self) -> int:
        """Unknowns per interior land node: the pressure, and the fill for LCP."""
        return 2 if self.lcp else 1

    @property
    def films(self) -> int:
        """The number of film unknowns (the banded block)."""
        return 2 * self.stride * self.land_interior + 2 * self.flank_interior

    @property
    def size(self) -> int:
        return self.films + self.modes + len(RIGID)

    def index(self, name: str) -> int:
        """The index of a rigid unknown."""
        return self.slices[name].start

    def count(self, name: str) -> int:
        """How many unknowns ``slices[name]`` holds."""
        return len(range(*self.slices[name].indices(self.size)))


# -- what the compiled system is given ---------------------------------------------------------------


class _Curves(NamedTuple):
    """Curves sharing knots in compiled form (mixed._CurveSet); ``present`` False: identically zero."""

    present: bool
    knots: NDArray
    origins: NDArray
    coefficients: NDArray


class SystemData(NamedTuple):
    """Everything of one design that the compiled system needs; lands stacked upper, lower."""

    land_interior: int
    flank_interior: int
    modes: int
    lcp: bool
    model: int  # kernels.HAGGSTROM, LCP or HALF_SOMMERFELD
    beta: float
    alpha: float
    flank_model: int  # the flank films' fill: HALF_SOMMERFELD (flooded, fill 1) or HAGGSTROM (cavitating)
    pressure_scale: float
    land_spacing: NDArray  # (2, N - 1) [m]
    land_volumes: NDArray  # (2, N) [m]
    zeta: NDArray  # (2, N) [m]
    profile: NDArray  # (2, N) [m]
    mode_shapes: NDArray  # (2, N, k) [m]
    mode_compliance: NDArray  # (k,)
    flank_spacing: NDArray  # (M - 1,) [m]
    flank_volumes: NDArray  # (M,) [m]
    flank_weight: NDArray  # (M,) [m]
    flank_arm: NDArray  # (M,) [m]
    clearance: float
    smooth: bool  # smooth liner: a11 = h^3, b = h_T = h, s_p = h / 2, s_c = 1 / h
    flow: _Curves  # a11, couette, mean gap, shear_p, shear_c
    contact: _Curves
    groove: _Curves
    mass: float
    inertia: float
    stiffness: float
    expander_load: float
    seat_zeta: float
    face_arm: float
    gas_area: float  # [m] gas pressure difference times this is the axial gas force per unit circumference
    mu_boundary: float
    u_lim: float
    ring_speed_friction: bool  # g of the boundary friction from the ring's sliding speed, not the piston's
    piston_sign_friction: bool  # the boundary friction opposes the piston's motion (eq. 8), not the ring's sliding
    unknown_scale: NDArray  # (size,)
    residual_scale: NDArray  # (size,)


class Forcing(NamedTuple):
    """The engine's forcing of the ring at one crank angle."""

    piston_speed: float  # U_p [m/s]
    piston_acceleration: float  # a_p [m/s2]
    viscosity: NDArray  # eta0 at the land nodes (2, N) [Pa s]
    viscosity_flank: NDArray  # eta0 at the flank nodes (M,) [Pa s]
    pressure_above: float  # gas pressures [Pa]
    pressure_below: float


class EngineData(NamedTuple):
    """What the compiled forcing needs of a case (:func:`_forcing`)."""

    stroke: float  # [m]
    rod_length: float  # [m]
    angular_speed: float  # [rad/s]
    liner_breaks: NDArray  # the liner temperature spline (lubricant.liner_temperature)
    liner_coefficients: NDArray
    node_positions: NDArray  # (2N + 1,) zeta of both lands' nodes, then 0 (the groove) [m]
    constant_viscosity: float  # [Pa s]; NaN: the Vogel law
    vogel_a: float
    vogel_b: float
    vogel_c: float
    viscosity_scale: float
    groove_viscosity: float  # [Pa s]; NaN: the oil at the liner temperature at the ring
    gas: bool
    gas_angles: NDArray  # (g,) [deg] over one period and wrapped at both ends, as numpy.interp(period=720)
    gas_above: NDArray  # (g,) [Pa]
    gas_below: NDArray


class StepData(NamedTuple):
    """What the compiled system needs at one instant besides the unknowns.

    ``rate`` is w_0 of the BDF weights [1/s]; the histories are sum_k>0 w_k x^{n-k} of the rigid
    unknowns (6,) and of the stored volumes of the interior film nodes (2n + 2m,: upper, lower,
    flank_upper, flank_lower, as Solution.stored); everything zero for the steady state.
    """

    forcing: Forcing
    rate: float
    rigid_history: NDArray
    stored_history: NDArray


class LandTables(NamedTuple):
    """The land films' surface curves at one state: its gaps (2, N) [m] and, at them, the flow
    curves' values and slopes (2, 2, 5, N) and the contact pressure's (2, 2, 1, N), per land
    [values, slopes]; 0-sized for none (:func:`_evaluate_near`)."""

    gap: NDArray
    flow: NDArray
    contact: NDArray


_NO_TABLES = LandTables(np.zeros((0, 0)), np.zeros((0, 2, 0, 0)), np.zeros((0, 2, 0, 0)))


# -- the compiled residual and Jacobian ---------------------------------------------------------------


@_jit
def _smooth_coefficients(h):
    """a11, couette b, h_T, s_p, s_c of a smooth gap (5, N) and their h-derivatives."""
    both = np.empty((2, 5, h.size))  # values and slopes in one allocation
    values, slopes = both[0], both[1]
    for i in range(h.size):
        g = h[i]
        values[0, i], slopes[0, i] = g * g * g, 3.0 * g * g
        values[1, i], slopes[1, i] = g, 1.0
        values[2, i], slopes[2, i] = g, 1.0
        values[3, i], slopes[3, i] = 0.5 * g, 0.5
        values[4, i], slopes[4, i] = 1.0 / g, -1.0 / (g * g)
    return values, slopes


@_jit
def _curves(curves, h):
    if not curves.present:
        count = curves.coefficients.shape[0]
        return np.zeros((count, h.size)), np.zeros((count, h.size))
    return kernels.curves_at(curves.knots, curves.origins, curves.coefficients, h)


@_jit
def _near(table, gap, h):
    """Curves (values, slopes), both (C, N), at the gaps h (N,) to first order from their values
    and slopes ``table`` (2, C, N) at the gaps ``gap`` (N,) [m]."""
    count = table.shape[1]
    both = np.empty((2, count, h.size))  # values and slopes in one allocation, as kernels.curves_at
    values, slopes = both[0], both[1]
    for c in range(count):
        for i in range(h.size):
            slopes[c, i] = table[1, c, i]
            values[c, i] = table[0, c, i] + table[1, c, i] * (h[i] - gap[i])
    return values, slopes


@_jit
def _film_unknowns(data):
    """The number of film unknowns, before the border's (the modes, then the rigid state): each
    land's pressures (with the LCP model each beside its fill), then both flanks' (Layout's order)."""
    return 2 * (2 if data.lcp else 1) * data.land_interior + 2 * data.flank_interior


@_jit
def _land_tables(data, y):
    """The :class:`LandTables` of the state y."""
    n, k = data.land_interior, data.modes
    films = _film_unknowns(data)
    amplitudes, rigid = y[films : films + k], y[films + k :]
    nodes = n + 2
    gap = np.empty((2, nodes))
    flow = np.empty((2, 2, data.flow.coefficients.shape[0], nodes))
    contact = np.empty((2, 2, data.contact.coefficients.shape[0], nodes))
    for land in range(2):
        h = kernels.land_gap(rigid[H_R], rigid[PHI], data.zeta[land], data.profile[land], data.mode_shapes[land],
                             amplitudes)  # fmt: skip
        values, slopes = _curves(data.flow, h)
        contact_values, contact_slopes = _curves(data.contact, h)
        for i in range(nodes):
            gap[land, i] = h[i]
            for c in range(values.shape[0]):
                flow[land, 0, c, i] = values[c, i]
                flow[land, 1, c, i] = slopes[c, i]
            for c in range(contact_values.shape[0]):
                contact[land, 0, c, i] = contact_values[c, i]
                contact[land, 1, c, i] = contact_slopes[c, i]
    return LandTables(gap, flow, contact)


@_jit
def _evaluate(data, step, y, with_jacobian):
    """Residual (physical units) and, if asked, the structured Jacobian at y.

    Returns (status, detail, residual (size,), band window (F, 2 lower + upper + 1), border
    columns (F, b), border rows (b, F), corner (b, b), outputs (OUTPUT_COUNT,), stored (2n + 2m,)):
    status OK, or a closed gap with its smallest value in ``detail``. The band window is the
    storage of kernels.band_factor; b = modes + 6.
    """
    return _evaluate_near(data, step, y, with_jacobian, _NO_TABLES)


@_jit
def _evaluate_near(data, step, y, with_jacobian, tables):
    """:func:`_evaluate`, the land films' surface curves taken to first order from ``tables``
    (:class:`LandTables` of a state whose land gaps differ from y's by O(h), as a shadow's from its
    run's: an error O(h^2), that of the shadow's own difference) unless they are empty."""
    n, m, k, lcp = data.land_interior, data.flank_interior, data.modes, data.lcp
    stride = 2 if lcp else 1
    nodes, flank_nodes = n + 2, m + 2
    lands = 2 * stride * n
    films = _film_unknowns(data)
    border = k + 6
    lower, upper = (2, 3) if lcp else (1, 1)
    residual = np.zeros(films + border)
    outputs = np.zeros(OUTPUT_COUNT)
    stored = np.empty(2 * n + 2 * m)
    shape = (films, 2 * lower + upper + 1, border) if with_jacobian else (0, 0, 0)
    window = np.zeros((shape[0], shape[1]))
    columns = np.zeros((shape[0], shape[2]))
    rows = np.zeros((shape[2], shape[0]))
    corner = np.zeros((shape[2], shape[2]))
    amplitudes = y[films : films + k]
    rigid = y[films + k :]
    h_r, z_g, phi, v_z = rigid[H_R], rigid[Z_G], rigid[PHI], rigid[V_Z]
    sliding = step.forcing.piston_speed + v_z  # U, the ring's speed on the liner
    d_friction_films = np.zeros(films)  # d(F_h + F_c)/dy
    d_friction_border = np.zeros(border)
    land_loads = np.empty((2, nodes))  # nodal radial loads [N/m]
    d_load_d_gap = np.empty((2, nodes))
    positive_volumes = np.empty((2, nodes))
    viscous_total = 0.0
    contact_load = 0.0
    no_fill_derivative = np.zeros(nodes)
    # Nodal pressures and BDF histories of a film, refilled for each land (and each flank):
    # every kernel below returns new arrays, so nothing keeps these past its own film.
    pressure = np.empty(nodes)
    history = np.zeros(nodes)  # zero at the end nodes, which store nothing

    for land in range(2):
        zeta, shapes, volumes = data.zeta[land], data.mode_shapes[land], data.land_volumes[land]
        start = land * stride * n
        pressure[0] = step.forcing.pressure_below if land == 1 else 0.0
        pressure[-1] = step.forcing.pressure_above if land == 0 else 0.0
        for q in range(n):
            pressure[q + 1] = y[start + stride * q]
            history[q + 1] = step.stored_history[land * n + q]
        h = kernels.land_gap(h_r, phi, zeta, data.profile[land], shapes, amplitudes)
        h_min = kernels.smallest(h)
        if h_min <= 0.0:
            return (UPPER_LAND_CLOSED + land, h_min, residual, window, columns, rows, corner, outputs, stored)
        if lcp:
            fill = np.ones(nodes)
            for q in range(n):
                fill[q + 1] = y[start + 2 * q + 1]
            d_fill_dp, factor, d_factor_dp = no_fill_derivative, fill, no_fill_derivative
        else:
            fill, d_fill_dp = kernels.pressure_fill(data.model, pressure, data.beta, data.alpha)
            factor, d_factor_dp = fill, d_fill_dp
        near = tables.gap.shape[0] > 0
        if data.smooth:
            values, slopes = _smooth_coefficients(h)
        elif near:
            values, slopes = _near(tables.flow[land], tables.gap[land], h)
        else:
            values, slopes = _curves(data.flow, h)
        if with_jacobian:
            balances, d_pressure, d_fill, d_gap, d_speed, flux, stored_nodes = kernels.film_balance(
                data.land_spacing[land], volumes, pressure, fill, d_fill_dp, values[0], slopes[0], values[1],
                slopes[1], values[2], slopes[2], step.forcing.viscosity[land], -sliding, step.rate, history,
            )  # fmt: skip
        else:  # the residual alone (the same bits); the bands below are read only with the Jacobian
            balances, flux, stored_nodes = kernels.film_residual(
                data.land_spacing[land], volumes, pressure, fill, values[0], values[1], values[2],
                step.forcing.viscosity[land], -sliding, step.rate, history,
            )  # fmt: skip
        balance = 0.0
        for q in range(n):
            residual[start + stride * q] = balances[q]
            balance += balances[q]
            stored[land * n + q] = stored_nodes[q + 1]
        if near:
            contact, d_contact = _near(tables.contact[land], tables.gap[land], h)
        else:
            contact, d_contact = _curves(data.contact, h)
        hydrodynamic = 0.0
        contact_on_land = 0.0
        for i in range(nodes):
            p_load = max(pressure[i], 0.0)
            land_loads[land, i] = volumes[i] * (p_load + contact[0, i])
            d_load_d_gap[land, i] = volumes[i] * d_contact[0, i]
            positive_volumes[land, i] = volumes[i] if pressure[i] > 0.0 else 0.0
            hydrodynamic += volumes[i] * p_load
            contact_on_land += volumes[i] * contact[0, i]
        contact_load += contact_on_land
        if with_jacobian:
            poiseuille, couette, push, f_pressure, f_factor, f_gap, f_speed = kernels.land_friction(
                volumes, pressure, h, sliding, step.forcing.viscosity[land], factor, d_factor_dp, values[3],
                slopes[3], values[4], slopes[4],
            )  # fmt: skip
        else:
            poiseuille, couette, push = kernels.land_friction_forces(
                volumes, pressure, h, sliding, step.forcing.viscosity[land], factor, values[3], values[4]
            )
        viscous = poiseuille + couette + push
        viscous_total += viscous

        if with_jacobian:
            for q in range(n):
                row = start + stride * q
                if q > 0:
                    window[row, lower - stride] += d_pressure[0, q]
                window[row, lower] += d_pressure[1, q]
                if q < n - 1:
                    window[row, lower + stride] += d_pressure[2, q]
                band_lower, band_diag, band_upper = d_gap[0, q], d_gap[1, q], d_gap[2, q]
                columns[row, k + H_R] += band_lower + band_diag + band_upper
                columns[row, k + PHI] += band_lower * zeta[q] + band_diag * zeta[q + 1] + band_upper * zeta[q + 2]
                for j in range(k):
                    columns[row, j] += (
                        band_lower * shapes[q, j] + band_diag * shapes[q + 1, j] + band_upper * shapes[q + 2, j]
                    )
                columns[row, k + V_Z] = -d_speed[q]  # the film sees the speed -U
                d_friction_films[row] += f_pressure[q + 1]
                if lcp:
                    if q > 0:
                        window[row, lower - 1] += d_fill[0, q]
                    window[row, lower + 1] += d_fill[1, q]
                    if q < n - 1:
                        window[row, lower + 3] += d_fill[2, q]
                    d_friction_films[row + 1] += f_factor[q + 1]
            for i in range(nodes):
                d_friction_border[k + H_R] += f_gap[i]
                d_friction_border[k + PHI] += f_gap[i] * zeta[i]
                for j in range(k):
                    d_friction_border[j] += f_gap[i] * shapes[i, j]
            d_friction_border[k + V_Z] += f_speed
        if lcp:
            fb, d_fb_pressure, d_fb_fill = kernels.fischer_burmeister(pressure[1:-1], fill[1:-1], data.pressure_scale)
            for q in range(n):
                row = start + 2 * q + 1
                residual[row] = fb[q]
                if with_jacobian:
                    window[row, lower - 1] += d_fb_pressure[q]
                    window[row, lower] += d_fb_fill[q]
        outputs[MOFT + land] = h_min
        outputs[VISCOUS_LAND + land] = viscous
        outputs[FLUX_FIRST + land] = flux[0]
        outputs[FLUX_LAST + land] = flux[-1]
        outputs[STORED + land] = stored_nodes[1:-1].sum()
        outputs[BALANCE + land] = balance  # d/dt(stored) + outflow - inflow with the BDF weights
        outputs[CONTACT_MAX + land] = kernels.largest(contact[0])
        outputs[HYDRODYNAMIC_LOAD + land] = hydrodynamic
        outputs[CONTACT_LOAD_LAND + land] = contact_on_land

    # Boundary friction F_c = -mu_b W_c g.
    g, dg = kernels.boundary_scaling(
        step.forcing.piston_speed, sliding, data.u_lim, data.ring_speed_friction, data.piston_sign_friction
    )
    boundary = -data.mu_boundary * contact_load * g
    if with_jacobian:
        for land in range(2):
            for i in range(nodes):
                d_node = -data.mu_boundary * g * d_load_d_gap[land, i]
                d_friction_border[k + H_R] += d_node
                d_friction_border[k + PHI] += d_node * data.zeta[land, i]
                for j in range(k):
                    d_friction_border[j] += d_node * data.mode_shapes[land, i, j]
        d_friction_border[k + V_Z] += -data.mu_boundary * contact_load * dg
    friction = viscous_total + boundary

    # Flank films and flank contact (0 upper, 1 lower).
    arm, weight = data.flank_arm, data.flank_weight
    flank_force = np.zeros(2)
    flank_moment = np.zeros(2)
    pressure = np.zeros(flank_nodes)  # ambient at both ends
    history = np.zeros(flank_nodes)
    for flank in range(2):
        gap_sign = -1.0 if flank == 0 else 1.0  # d gap / d z_g; d gap / d phi is gap_sign * arm
        axial_sign = -1.0 if flank == 0 else 1.0  # the upper flank pushes the ring down
        gap = kernels.flank_gap(z_g, phi, arm, data.clearance, flank == 0)
        gap_min = kernels.smallest(gap)
        if gap_min <= 0.0:
            return (UPPER_FLANK_CLOSED + flank, gap_min, residual, window, columns, rows, corner, outputs, stored)
        start = lands + flank * m
        for q in range(m):
            pressure[q + 1] = y[start + q]
            history[q + 1] = step.stored_history[2 * n + flank * m + q]
        # Smooth and squeeze only (reynolds.flank_system), oil at ambient pressure at both ends;
        # flooded (fill 1, the paper's) or with the Häggström fill, so that a film drawn apart
        # cavitates instead of sucking in oil, and must refill before it carries load again.
        fill, d_fill_dp = kernels.pressure_fill(data.flank_model, pressure, data.beta, data.alpha)
        values, slopes = _smooth_coefficients(gap)
        if with_jacobian:
            balances, d_pressure, _, d_gap, _, _, stored_nodes = kernels.film_balance(
                data.flank_spacing, data.flank_volumes, pressure, fill, d_fill_dp, values[0], slopes[0], values[1],
                slopes[1], values[2], slopes[2], step.forcing.viscosity_flank, 0.0, step.rate, history,
            )  # fmt: skip
        else:
            balances, _, stored_nodes = kernels.film_residual(
                data.flank_spacing, data.flank_volumes, pressure, fill, values[0], values[1], values[2],
                step.forcing.viscosity_flank, 0.0, step.rate, history,
            )  # fmt: skip
        for q in range(m):
            residual[start + q] = balances[q]
            stored[2 * n + flank * m + q] = stored_nodes[q + 1]
        contact, d_contact = _curves(data.groove, gap)
        force = 0.0
        moment = 0.0
        for i in range(flank_nodes):
            load = max(pressure[i], 0.0) + contact[0, i]
            force += weight[i] * load
            moment += weight[i] * arm[i] * load
        flank_force[flank], flank_moment[flank] = force, moment
        outputs[FLANK_FORCE + flank] = force
        outputs[FLANK_GAP_MIN + flank] = gap_min
        if with_jacobian:
            for q in range(m):
                row = start + q
                if q > 0:
                    window[row, lower - 1] += d_pressure[0, q]
                window[row, lower] += d_pressure[1, q]
                if q < m - 1:
                    window[row, lower + 1] += d_pressure[2, q]
                columns[row, k + Z_G] += gap_sign * (d_gap[0, q] + d_gap[1, q] + d_gap[2, q])
                columns[row, k + PHI] += gap_sign * (d_gap[0, q] * arm[q] + d_gap[1, q] * arm[q + 1]
                                                     + d_gap[2, q] * arm[q + 2])  # fmt: skip
                if pressure[q + 1] > 0.0:
                    rows[k + V_Z, row] -= axial_sign * weight[q + 1]
                    rows[k + OMEGA, row] -= axial_sign * weight[q + 1] * arm[q + 1]
            d_force_z, d_force_phi, d_moment_z, d_moment_phi = 0.0, 0.0, 0.0, 0.0
            for i in range(flank_nodes):
                d_force_z += weight[i] * d_contact[0, i]
                d_force_phi += weight[i] * d_contact[0, i] * arm[i]
                d_moment_z += weight[i] * arm[i] * d_contact[0, i]
                d_moment_phi += weight[i] * arm[i] * d_contact[0, i] * arm[i]
            corner[k + V_Z, k + Z_G] -= axial_sign * gap_sign * d_force_z
            corner[k + V_Z, k + PHI] -= axial_sign * gap_sign * d_force_phi
            corner[k + OMEGA, k + Z_G] -= axial_sign * gap_sign * d_moment_z
            corner[k + OMEGA, k + PHI] -= axial_sign * gap_sign * d_moment_phi

    # Elastic land modes: a = lambda * Phi^T f.
    compliance = data.mode_compliance
    for j in range(k):
        projected = 0.0
        for land in range(2):
            for i in range(nodes):
                projected += data.mode_shapes[land, i, j] * land_loads[land, i]
        residual[films + j] = amplitudes[j] - compliance[j] * projected
        if with_jacobian:
            corner[j, j] += 1.0
            for land in range(2):
                shapes, zeta = data.mode_shapes[land], data.zeta[land]
                for q in range(n):
                    rows[j, land * stride * n + stride * q] -= (
                        compliance[j] * shapes[q + 1, j] * positive_volumes[land, q + 1]
                    )
                for i in range(nodes):
                    d_node = -compliance[j] * shapes[i, j] * d_load_d_gap[land, i]
                    corner[j, k + H_R] += d_node
                    corner[j, k + PHI] += d_node * zeta[i]
                    for other in range(k):
                        corner[j, other] += d_node * shapes[i, other]

    # Rigid-body equations.
    rates = step.rate * rigid + step.rigid_history
    radial_load = 0.0
    moment = 0.0
    for land in range(2):
        for i in range(nodes):
            radial_load += land_loads[land, i]
            moment += data.zeta[land, i] * land_loads[land, i]
    moment += -data.expander_load * data.seat_zeta + friction * data.face_arm
    moment += flank_moment[1] - flank_moment[0]
    gas_force = (step.forcing.pressure_below - step.forcing.pressure_above) * data.gas_area
    axial = friction + flank_force[1] - flank_force[0] + gas_force
    axial -= data.mass * step.forcing.piston_acceleration
    rigid_rows = films + k
    for position, velocity in ((H_R, V_R), (Z_G, V_Z), (PHI, OMEGA)):
        residual[rigid_rows + position] = rates[position] - rigid[velocity]
    residual[rigid_rows + V_R] = data.mass * rates[V_R] - (radial_load - data.expander_load)
    residual[rigid_rows + V_Z] = data.mass * rates[V_Z] - axial
    residual[rigid_rows + OMEGA] = data.inertia * rates[OMEGA] - (moment - data.stiffness * phi)
    if with_jacobian:
        for position, velocity in ((H_R, V_R), (Z_G, V_Z), (PHI, OMEGA)):
            corner[k + position, k + position] = step.rate
            corner[k + position, k + velocity] = -1.0
        corner[k + V_R, k + V_R] += data.mass * step.rate
        corner[k + V_Z, k + V_Z] += data.mass * step.rate
        corner[k + OMEGA, k + OMEGA] += data.inertia * step.rate
        corner[k + OMEGA, k + PHI] += data.stiffness
        for land in range(2):
            shapes, zeta = data.mode_shapes[land], data.zeta[land]
            for q in range(n):
                column = land * stride * n + stride * q
                rows[k + V_R, column] -= positive_volumes[land, q + 1]
                rows[k + OMEGA, column] -= zeta[q + 1] * positive_volumes[land, q + 1]
            for i in range(nodes):
                d_node = -d_load_d_gap[land, i]
                corner[k + V_R, k + H_R] += d_node
                corner[k + V_R, k + PHI] += d_node * zeta[i]
                corner[k + OMEGA, k + H_R] += d_node * zeta[i]
                corner[k + OMEGA, k + PHI] += d_node * zeta[i] * zeta[i]
                for j in range(k):
                    corner[k + V_R, j] += d_node * shapes[i, j]
                    corner[k + OMEGA, j] += d_node * zeta[i] * shapes[i, j]
        for c in range(films):
            rows[k + V_Z, c] -= d_friction_films[c]
            rows[k + OMEGA, c] -= data.face_arm * d_friction_films[c]
        for c in range(border):
            corner[k + V_Z, c] -= d_friction_border[c]
            corner[k + OMEGA, c] -= data.face_arm * d_friction_border[c]

    outputs[VISCOUS] = viscous_total
    outputs[BOUNDARY] = boundary
    outputs[CONTACT_LOAD] = contact_load
    outputs[RADIAL_LOAD] = radial_load
    outputs[MOMENT] = moment
    outputs[SLIDING_SPEED] = sliding
    outputs[FRICTION] = friction
    for i in range(6):
        outputs[RIGID_STATE + i] = rigid[i]
    return (OK, 0.0, residual, window, columns, rows, corner, outputs, stored)


# The outputs :func:`_output_jacobian` differentiates: those the cycle's scalars read
# (hifi_solver.dynamics.metrics.cycle_metrics), the stored volumes and the rigid state. The others (the
# balance rows' sum, a Newton residual; the loads, flank forces and gaps, the moment) are not.
LINEARISED_OUTPUTS = tuple(
    OUTPUTS.index(f"{name}_{land}") for name in ("moft", "viscous", "flux_first", "flux_last", "stored", "contact_max")
    for land in ("upper", "lower")
) + tuple(OUTPUTS.index(name) for name in ("viscous", "boundary", "friction", "sliding_speed", *RIGID))  # fmt: skip


@_jit
def _add_land_gap(row, coefficient, films, k, zeta, shapes, i):
    """row += coefficient * d h_i / dy for the land gap h_i = h_r + phi zeta_i + profile_i + Phi_i a."""
    row[films + k + H_R] += coefficient
    row[films + k + PHI] += coefficient * zeta[i]
    for j in range(k):
        row[films + j] += coefficient * shapes[i, j]


@_jit
def _output_jacobian(data, step, y, tables):
    """The derivatives at y of the outputs of :data:`LINEARISED_OUTPUTS` and of the stored volumes
    (:func:`_evaluate`'s), for the Häggström and half-Sommerfeld models (not LCP).

    Returns (d_outputs (OUTPUT_COUNT, size): d output / dy, rows of NaN for the outputs not
    linearised; d_stored_pressure (2n + 2m,): each stored volume's derivative with respect to its
    node's pressure, the film unknown of the same index; d_stored_border (2n + 2m, b): with
    respect to the border unknowns, through its node's gap). A minimum or maximum over the nodes
    (MOFT, the largest contact pressure) is differentiated at its node. ``tables``: the
    :class:`LandTables` of y.
    """
    n, m, k = data.land_interior, data.flank_interior, data.modes
    nodes, flank_nodes = n + 2, m + 2
    films = 2 * n + 2 * m
    border = k + 6
    size = films + border
    d_outputs = np.zeros((OUTPUT_COUNT, size))
    d_stored_pressure = np.zeros(films)
    d_stored_border = np.zeros((films, border))
    amplitudes = y[films : films + k]
    rigid = y[films + k :]
    h_r, z_g, phi, v_z = rigid[H_R], rigid[Z_G], rigid[PHI], rigid[V_Z]
    sliding = step.forcing.piston_speed + v_z
    contact_load = 0.0
    d_contact_load = np.zeros(size)
    pressure = np.empty(nodes)
    for land in range(2):
        zeta, shapes, volumes = data.zeta[land], data.mode_shapes[land], data.land_volumes[land]
        start = land * n
        pressure[0] = step.forcing.pressure_below if land == 1 else 0.0
        pressure[-1] = step.forcing.pressure_above if land == 0 else 0.0
        for q in range(n):
            pressure[q + 1] = y[start + q]
        h = kernels.land_gap(h_r, phi, zeta, data.profile[land], shapes, amplitudes)
        fill, d_fill_dp = kernels.pressure_fill(data.model, pressure, data.beta, data.alpha)
        if data.smooth:
            values, slopes = _smooth_coefficients(h)
        else:
            values, slopes = tables.flow[land, 0], tables.flow[land, 1]
        # The minimum film at its node.
        lowest = 0
        for i in range(nodes):
            if h[i] < h[lowest]:
                lowest = i
        _add_land_gap(d_outputs[MOFT + land], 1.0, films, k, zeta, shapes, lowest)
        # The stored volumes volumes * fill * h_T of the interior nodes, and their sum.
        row = d_outputs[STORED + land]
        for q in range(n):
            i = q + 1
            d_stored_pressure[start + q] = volumes[i] * d_fill_dp[i] * values[2, i]
            d_gap = volumes[i] * fill[i] * slopes[2, i]
            d_stored_border[start + q, k + H_R] = d_gap
            d_stored_border[start + q, k + PHI] = d_gap * zeta[i]
            for j in range(k):
                d_stored_border[start + q, j] = d_gap * shapes[i, j]
            row[start + q] += d_stored_pressure[start + q]
            _add_land_gap(row, d_gap, films, k, zeta, shapes, i)
        # The fluxes through the first and last faces; the film sees the liner at -U.
        for output, face in ((FLUX_FIRST, 0), (FLUX_LAST, nodes - 2)):
            _, dq_dp, dq_dfill_left, dq_dfill_right, dq_dh_left, dq_dh_right, dq_dspeed = kernels.face_flux(
                face, data.land_spacing[land], pressure, fill, values[0], slopes[0], values[1], slopes[1],
                step.forcing.viscosity[land], -sliding,
            )  # fmt: skip
            row = d_outputs[output + land]
            if face > 0:  # its left node is interior
                row[start + face - 1] += dq_dp + dq_dfill_left * d_fill_dp[face]
            if face + 1 < nodes - 1:  # its right node is interior
                row[start + face] += -dq_dp + dq_dfill_right * d_fill_dp[face + 1]
            _add_land_gap(row, dq_dh_left, films, k, zeta, shapes, face)
            _add_land_gap(row, dq_dh_right, films, k, zeta, shapes, face + 1)
            row[films + k + V_Z] -= dq_dspeed
        # The viscous force.
        _, _, _, f_pressure, _, f_gap, f_speed = kernels.land_friction(
            volumes, pressure, h, sliding, step.forcing.viscosity[land], fill, d_fill_dp, values[3], slopes[3],
            values[4], slopes[4],
        )  # fmt: skip
        row = d_outputs[VISCOUS_LAND + land]
        for q in range(n):
            row[start + q] += f_pressure[q + 1]
        for i in range(nodes):
            _add_land_gap(row, f_gap[i], films, k, zeta, shapes, i)
        row[films + k + V_Z] += f_speed
        for c in range(size):
            d_outputs[VISCOUS, c] += row[c]
        # The asperity contact: its largest pressure at its node, and its load.
        contact, d_contact = tables.contact[land, 0], tables.contact[land, 1]
        highest = 0
        for i in range(nodes):
            if contact[0, i] > contact[0, highest]:
                highest = i
        _add_land_gap(d_outputs[CONTACT_MAX + land], d_contact[0, highest], films, k, zeta, shapes, highest)
        for i in range(nodes):
            contact_load += volumes[i] * contact[0, i]
            _add_land_gap(d_contact_load, volumes[i] * d_contact[0, i], films, k, zeta, shapes, i)
    # Boundary friction F_c = -mu_b W_c g.
    g, dg = kernels.boundary_scaling(
        step.forcing.piston_speed, sliding, data.u_lim, data.ring_speed_friction, data.piston_sign_friction
    )
    for c in range(size):
        d_outputs[BOUNDARY, c] = -data.mu_boundary * g * d_contact_load[c]
    d_outputs[BOUNDARY, films + k + V_Z] += -data.mu_boundary * contact_load * dg
    for c in range(size):
        d_outputs[FRICTION, c] = d_outputs[VISCOUS, c] + d_outputs[BOUNDARY, c]
    d_outputs[SLIDING_SPEED, films + k + V_Z] = 1.0
    for i in range(6):
        d_outputs[RIGID_STATE + i, films + k + i] = 1.0
    # The flanks' stored volumes; their gaps move with z_g and phi (kernels.flank_gap).
    arm = data.flank_arm
    pressure = np.zeros(flank_nodes)
    for flank in range(2):
        gap_sign = -1.0 if flank == 0 else 1.0
        gap = kernels.flank_gap(z_g, phi, arm, data.clearance, flank == 0)
        start = 2 * n + flank * m
        for q in range(m):
            pressure[q + 1] = y[start + q]
        fill, d_fill_dp = kernels.pressure_fill(data.flank_model, pressure, data.beta, data.alpha)
        values, slopes = _smooth_coefficients(gap)
        for q in range(m):
            i = q + 1
            d_stored_pressure[start + q] = data.flank_volumes[i] * d_fill_dp[i] * values[2, i]
            d_gap = data.flank_volumes[i] * fill[i] * slopes[2, i]
            d_stored_border[start + q, k + Z_G] = gap_sign * d_gap
            d_stored_border[start + q, k + PHI] = gap_sign * d_gap * arm[i]
    linearised = np.zeros(OUTPUT_COUNT, dtype=np.bool_)
    for o in LINEARISED_OUTPUTS:
        linearised[o] = True
    for o in range(OUTPUT_COUNT):
        if not linearised[o]:
            for c in range(size):
                d_outputs[o, c] = math.nan
    return d_outputs, d_stored_pressure, d_stored_border


@_jit
def _scale_jacobian(window, columns, rows, corner, lower, unknown_scale, inverse):
    """The scaled Jacobian, in place: entry (r, c) times unknown_scale[c] / residual_scale[r]
    (``inverse`` = 1 / residual_scale)."""
    films = window.shape[0]
    for r in range(films):
        for offset in range(window.shape[1]):
            c = r + offset - lower
            if 0 <= c < films:
                window[r, offset] *= unknown_scale[c] * inverse[r]
        for b in range(columns.shape[1]):
            columns[r, b] *= unknown_scale[films + b] * inverse[r]
    for b in range(rows.shape[0]):
        for c in range(films):
            rows[b, c] *= unknown_scale[c] * inverse[films + b]
        for c in range(corner.shape[1]):
            corner[b, c] *= unknown_scale[films + c] * inverse[films + b]


@_jit
def _newton(data, step, y, tolerance, max_iterations):
    """Damped Newton on the scaled system from y.

    Returns (status, detail, y, iterations, outputs, stored): status OK with the solution, or
    why it failed (detail: the smallest gap of a closed one, or the last scaled residual).
    A Jacobian is built only where a Newton step will read it: with the residual of a full step
    that cannot end the iteration, else at the accepted point (shortened line-search trials
    evaluate the residual alone).
    """
    unknown_scale = data.unknown_scale
    inverse = 1.0 / data.residual_scale
    lower, upper = (2, 3) if data.lcp else (1, 1)
    # A plain bool, not the literal True: numba compiles a callee once per argument type, and a
    # literal is a type of its own, so `_evaluate(..., True)` beside `_evaluate(..., with_jacobian)`
    # compiled the largest function twice (7 s of a cold start's 49 s).
    build = np.bool_(True)
    status, detail, residual, window, columns, rows, corner, outputs, stored = _evaluate(data, step, y, build)
    if status != OK:
        return status, detail, y, 0, outputs, stored
    scaled = residual * inverse
    merit = scaled @ scaled
    for iteration in range(1, max_iterations + 1):
        _scale_jacobian(window, columns, rows, corner, lower, unknown_scale, inverse)
        update, solved = kernels.bordered_solve(window, lower, upper, columns, rows, corner, scaled)
        if not solved:
            return SINGULAR, 0.0, y, iteration, outputs, stored
        if not kernels.all_finite(update):
            return NOT_FINITE, 0.0, y, iteration, outputs, stored
        length = 1.0
        trial_scaled, trial_merit = scaled, merit
        # An update of 1e-2 of the scales or more cannot end the iteration (the convergence test
        # below), so a full step then builds the Jacobian that the next iteration needs with its
        # residual; it goes unused only when the line search shortens the step.
        needs_jacobian = kernels.largest_magnitude(update) >= 1e-2 and iteration < max_iterations
        while True:
            trial = np.empty(y.size)
            for i in range(y.size):  # y - length * update * unknown_scale, without its two temporaries
                trial[i] = y[i] - length * update[i] * unknown_scale[i]
            with_jacobian = needs_jacobian and length == 1.0
            status, detail, residual, trial_window, trial_columns, trial_rows, trial_corner, trial_outputs, \
                trial_stored = _evaluate(data, step, trial, with_jacobian)  # fmt: skip
            if status == OK:
                trial_scaled = residual * inverse
                trial_merit = trial_scaled @ trial_scaled
                if trial_merit <= (1 - 1e-4 * length) * merit or trial_merit < tolerance**2:
                    break
            length *= 0.5
            if length < 1.0 / 64:
                if status != OK:
                    return NEWTON_CLOSES_GAP, detail, y, iteration, outputs, stored
                break
        y, scaled, merit, outputs, stored = trial, trial_scaled, trial_merit, trial_outputs, trial_stored
        # Converged: the residual after a full, small update is below tolerance (in Newton's
        # quadratic range an update of 1e-2 of the scales leaves an error of ~1e-4 of that).
        if kernels.largest_magnitude(scaled) < tolerance and length == 1.0 and kernels.largest_magnitude(update) < 1e-2:
            return OK, 0.0, y, iteration, outputs, stored
        if with_jacobian:
            window, columns, rows, corner = trial_window, trial_columns, trial_rows, trial_corner
        elif iteration < max_iterations:
            _, _, _, window, columns, rows, corner, _, _ = _evaluate(data, step, y, build)
    return NOT_CONVERGED, kernels.largest_magnitude(scaled), y, max_iterations, outputs, stored


@_jit
def _lagrange(nodes, values, at):
    """The polynomial through values (c, ...) at nodes (c,), evaluated at ``at``."""
    result = np.zeros_like(values[0])
    for j in range(nodes.size):
        basis = 1.0
        for other in range(nodes.size):
            if other != j:
                basis *= (at - nodes[other]) / (nodes[j] - nodes[other])
        result += basis * values[j]
    return result


@_jit
def _forcing(engine, flank_nodes, crank_angle_deg):
    """The :class:`Forcing` at a crank angle [deg]."""
    position, speed, acceleration = kernels.crank_slider(
        np.array([crank_angle_deg]), engine.stroke, engine.rod_length, engine.angular_speed
    )
    travel = engine.stroke / 2 + engine.rod_length - position[0]
    temperature = kernels.spline_linear_ends(engine.liner_breaks, engine.liner_coefficients,
                                             travel - engine.node_positions)  # fmt: skip
    viscosity = kernels.oil_viscosity(temperature, engine.constant_viscosity, engine.vogel_a, engine.vogel_b,
                                      engine.vogel_c, engine.viscosity_scale)  # fmt: skip
    nodes = (viscosity.size - 1) // 2
    groove = viscosity[-1] if math.isnan(engine.groove_viscosity) else engine.groove_viscosity
    above, below = 0.0, 0.0
    if engine.gas:
        angle = crank_angle_deg % CYCLE_DEG
        above = kernels.interp(angle, engine.gas_angles, engine.gas_above)
        below = kernels.interp(angle, engine.gas_angles, engine.gas_below)
    land_viscosity = np.empty((2, nodes))
    for i in range(nodes):  # loops, not slice assignments (kernels.smallest says why)
        land_viscosity[0, i] = viscosity[i]
        land_viscosity[1, i] = viscosity[nodes + i]
    return Forcing(speed[0], acceleration[0], land_viscosity, np.full(flank_nodes, groove), above, below)


@_jit
def _step_data(engine, flank_nodes, weights, states, stored, target):
    """The :class:`StepData` of a BDF step to ``target`` [deg] from accepted states (as :func:`_step`)."""
    return _step_data_with(_forcing(engine, flank_nodes, target), weights, states, stored)


@_jit
def _step_data_with(forcing, weights, states, stored):
    """:func:`_step_data` with its :class:`Forcing` given."""
    rigid_start = states.shape[1] - 6
    rigid_history = np.zeros(6)
    stored_history = np.zeros(stored.shape[1])
    for k in range(1, weights.size):
        rigid_history += weights[k] * states[-k, rigid_start:]
        stored_history += weights[k] * stored[-k]
    return StepData(forcing, weights[0], rigid_history, stored_history)


@_jit
def _step(data, engine, weights, angles, states, stored, totals, target, tolerance, max_iterations, error_scale):
    """One BDF step to ``target`` [deg] from the accepted states (most recent last).

    angles (c,) [deg], states (c, size), stored (c, 2n + 2m) and their land totals (c, 2);
    weights (w_0, w_1[, w_2]) [1/s] of the newest states. Newton starts from the polynomial
    predictor through the states. Returns (status, detail, y, iterations, outputs, stored,
    stored totals (2,), error, piston speed): the error is max |estimate| / error_scale, where
    the estimate (8,) is the solution minus the predictor on the rigid unknowns and the stored
    land totals, the measure of the local error (numpy.max's value, NaN included).
    """
    step = _step_data(engine, data.flank_interior + 2, weights, states, stored, target)
    forcing = step.forcing
    n, size = data.land_interior, states.shape[1]
    rigid_start = size - 6
    predicted = _lagrange(angles, states, target)
    status, detail, y, iterations, outputs, solved = _newton(data, step, predicted, tolerance, max_iterations)
    new_totals = np.array([solved[:n].sum(), solved[n : 2 * n].sum()])
    estimate = np.empty(8)
    predicted_totals = _lagrange(angles, totals, target)
    for i in range(6):
        estimate[i] = y[rigid_start + i] - predicted[rigid_start + i]
    for i in range(2):
        estimate[6 + i] = new_totals[i] - predicted_totals[i]
    for i in range(8):
        estimate[i] = abs(estimate[i]) / error_scale[i]
    error = kernels.largest(estimate)
    return status, detail, y, iterations, outputs, solved, new_totals, error, forcing.piston_speed


# -- the tangent of a step (hifi_solver.dynamics.tangent) ------------------------------------------------------


class Linearisation(NamedTuple):
    """A step's residual at its solution y and the factors of its scaled Jacobian there
    (kernels.bordered_factor), with the scales they were built with."""

    status: int
    residual: NDArray  # (size,) [physical units]
    window: NDArray
    pivots: NDArray
    multipliers: NDArray
    solved_columns: NDArray
    rows: NDArray
    schur: NDArray
    unknown_scale: NDArray
    inverse_scale: NDArray  # 1 / residual_scale
    # :func:`_output_jacobian` at y (empty arrays for the LCP model, whose shadows evaluate their outputs)
    d_outputs: NDArray
    d_stored_pressure: NDArray
    d_stored_border: NDArray
    tables: LandTables  # at y, for the shadows' evaluations (:func:`_evaluate_near`)


@_jit
def _linearisation(data, step, y):
    """The :class:`Linearisation` of ``data``'s system at y for the step inputs ``step``."""
    lower, upper = (2, 3) if data.lcp else (1, 1)
    inverse = 1.0 / data.residual_scale
    # The tables at y give the evaluation at y its own bits (its gaps are theirs), once for it, the
    # output Jacobian and every shadow.
    tables = _land_tables(data, y)
    status, _, residual, window, columns, rows, corner, _, _ = _evaluate_near(data, step, y, np.bool_(True), tables)
    if status == OK:
        _scale_jacobian(window, columns, rows, corner, lower, data.unknown_scale, inverse)
    pivots, multipliers, solved_columns, schur, ok = kernels.bordered_factor(window, lower, upper, columns, rows,
                                                                             corner)  # fmt: skip
    if status == OK and not ok:
        status = SINGULAR
    if data.lcp or status != OK:
        d_outputs, d_stored_pressure, d_stored_border = np.zeros((0, 0)), np.zeros(0), np.zeros((0, 0))
    else:
        d_outputs, d_stored_pressure, d_stored_border = _output_jacobian(data, step, y, tables)
    return Linearisation(status, residual, window, pivots, multipliers, solved_columns, rows, schur,
                         data.unknown_scale, inverse, d_outputs, d_stored_pressure, d_stored_border,
                         tables)  # fmt: skip


@_jit
def _linearisation_step(data, engine, weights, states, stored, target, y):
    """:func:`_linearisation` at the solution y of the BDF step of :func:`_step`'s arguments."""
    return _linearisation(data, _step_data(engine, data.flank_interior + 2, weights, states, stored, target), y)


@_jit
def _shadow(data, step, y, linear):
    """The solution y of a step, moved to first order by the change from the system and step
    inputs it was solved with (``linear``) to ``data`` and ``step``: one Newton update from y with
    the Jacobian at y, on the change of the residual there, so y's own Newton residual cancels.
    The outputs and stored volumes move with the Jacobian of :func:`_output_jacobian` (one
    evaluation, at y), NaN for the outputs it does not linearise; with the LCP model they are
    evaluated at the moved state.

    Returns (status, moved y (size,), its outputs (OUTPUT_COUNT,), stored volumes (2n + 2m,)).
    """
    status, change, outputs, stored = _shadow_change(data, step, y, linear)
    if status != OK:
        return status, y, outputs, stored
    lower, upper = (2, 3) if data.lcp else (1, 1)
    update, ok = kernels.bordered_back(linear.window, lower, upper, linear.pivots, linear.multipliers,
                                       linear.solved_columns, linear.rows, linear.schur, change)  # fmt: skip
    statuses, moved, moved_outputs, moved_stored = _shadows_moved(
        y, linear, np.array([status]), np.array([ok]), update.reshape((1, y.size)),
        outputs.reshape((1, outputs.size)), stored.reshape((1, stored.size)), data.lcp,
    )  # fmt: skip
    if data.lcp and statuses[0] == OK:
        statuses[0], moved_outputs[0], moved_stored[0] = _evaluated_at(data, step, moved[0], linear.tables)
    return statuses[0], moved[0], moved_outputs[0], moved_stored[0]


@_jit
def _shadow_change(data, step, y, linear):
    """:func:`_shadow`'s first part: (status, the scaled change of the residual at y (size,), the
    outputs (OUTPUT_COUNT,) and stored volumes (2n + 2m,) at y), ``data``'s evaluation near the
    run's surface curves (``linear.tables``)."""
    status, _, residual, _, _, _, _, outputs, stored = _evaluate_near(data, step, y, np.bool_(False), linear.tables)
    if linear.status != OK:
        status = linear.status
    change = np.zeros(y.size)
    if status == OK:
        for i in range(y.size):
            change[i] = (residual[i] - linear.residual[i]) * linear.inverse_scale[i]
    return status, change, outputs, stored


@_jit
def _shadows_moved(y, linear, status, solved, updates, outputs, stored, lcp):
    """:func:`_shadow`'s last part for p shadows at once, from their :func:`_shadow_change`'s
    ``status`` (p,), ``outputs`` (p, OUTPUT_COUNT) and ``stored`` (p, 2n + 2m) and the Newton
    ``updates`` (p, size) of their changes (``solved`` (p,): the solve succeeded).

    Returns (status (p,), moved y (p, size), outputs, stored volumes): a failed shadow's state
    stays y, its outputs and stored volumes those given; with the LCP model (``lcp``) the outputs
    and stored volumes are the given ones, for the caller to evaluate at the moved states.
    """
    count, size = updates.shape
    status = status.copy()
    moved = np.empty((count, size))
    delta = np.zeros((size, count))  # the shadows along the contiguous axis, as every loop below reads it
    for p in range(count):
        if status[p] == OK and not solved[p]:
            status[p] = SINGULAR
        for i in range(size):
            if status[p] == OK:
                delta[i, p] = -updates[p, i] * linear.unknown_scale[i]
            moved[p, i] = y[i] + delta[i, p]
    if lcp:
        return status, moved, outputs.copy(), stored.copy()
    # The outputs and stored volumes at the moved states, to first order from those at y: the
    # Jacobian at y of the run's system, not the field's, differs from the field's by O(h_k),
    # so the error is O(h_k^2), that of the residual's own difference. Each sum runs over the
    # same terms in the same order for every shadow; its zero terms (most: an output reads a few
    # unknowns) are left out, which leaves every sum as it was.
    moved_outputs = outputs.copy()
    value = np.empty(count)
    for o in range(outputs.shape[1]):
        if math.isnan(linear.d_outputs[o, 0]):  # not linearised
            for p in range(count):
                if status[p] == OK:
                    moved_outputs[p, o] = math.nan
            continue
        for p in range(count):
            value[p] = outputs[p, o]
        for i in range(size):
            slope = linear.d_outputs[o, i]
            if slope != 0.0:
                for p in range(count):
                    value[p] += slope * delta[i, p]
        for p in range(count):
            if status[p] == OK:
                moved_outputs[p, o] = value[p]
    films = linear.d_stored_pressure.size
    border = linear.d_stored_border.shape[1]
    moved_stored = stored.copy()
    for i in range(stored.shape[1]):
        for p in range(count):
            value[p] = stored[p, i] + linear.d_stored_pressure[i] * delta[i, p]
        for c in range(border):
            slope = linear.d_stored_border[i, c]
            if slope != 0.0:
                for p in range(count):
                    value[p] += slope * delta[films + c, p]
        for p in range(count):
            if status[p] == OK:
                moved_stored[p, i] = value[p]
    return status, moved, moved_outputs, moved_stored


@_jit
def _evaluated_at(data, step, y, tables):
    """(status, outputs, stored volumes) of ``data``'s evaluation at y near ``tables``."""
    status, _, _, _, _, _, _, outputs, stored = _evaluate_near(data, step, y, np.bool_(False), tables)
    return status, outputs, stored


@_jit
def _shadow_steps(datas, engines, same_engine, weights, speed_ratios, states, stored, target, y, linear):
    """:func:`_shadow` of the BDF step to ``target`` [deg] for each system of ``datas`` (a typed
    list, with its ``engines``) from its own accepted states ``states`` (p, c, size) and stored
    volumes ``stored`` (p, c, 2n + 2m); the BDF weights are ``weights`` times each system's
    ``speed_ratios`` (p,) (its time runs at its own speed). The systems whose ``same_engine``
    (p,) is True share the forcing of the first such one (their engines are equal).

    Returns (status (p,), moved y (p, size), outputs (p, OUTPUT_COUNT), stored volumes
    (p, 2n + 2m), piston speeds (p,) [m/s]).
    """
    count = len(datas)
    status = np.zeros(count, dtype=np.int64)
    moved = np.empty((count, y.size))
    outputs = np.empty((count, OUTPUT_COUNT))
    moved_stored = np.empty((count, stored.shape[2]))
    speeds = np.empty(count)
    first = 0
    for k in range(count):
        if same_engine[k]:
            first = k
            break
    shared = _forcing(engines[first], datas[first].flank_interior + 2, target)
    # The changes of every field first, then one pass over the factors for all (kernels.bordered_back_many).
    changes = np.empty((count, y.size))
    steps = []
    for k in range(count):
        data = datas[k]
        forcing = shared if same_engine[k] else _forcing(engines[k], data.flank_interior + 2, target)
        step = _step_data_with(forcing, weights * speed_ratios[k], states[k], stored[k])
        status[k], changes[k], outputs[k], moved_stored[k] = _shadow_change(data, step, y, linear)
        speeds[k] = step.forcing.piston_speed
        steps.append(step)
    if linear.status != OK:  # no factors to solve with: each status says so, each state stays y
        for k in range(count):
            moved[k] = y
        return status, moved, outputs, moved_stored, speeds
    lower, upper = (2, 3) if datas[0].lcp else (1, 1)
    updates, solved = kernels.bordered_back_many(linear.window, lower, upper, linear.pivots, linear.multipliers,
                                                 linear.solved_columns, linear.rows, linear.schur, changes)  # fmt: skip
    lcp = datas[0].lcp
    status, moved, outputs, moved_stored = _shadows_moved(y, linear, status, solved, updates, outputs, moved_stored,
                                                          lcp)  # fmt: skip
    if lcp:
        for k in range(count):
            if status[k] == OK:
                status[k], outputs[k], moved_stored[k] = _evaluated_at(datas[k], steps[k], moved[k], linear.tables)
    return status, moved, outputs, moved_stored, speeds


@_jit
def _tangent_step(data, engine, datas, engines, same_engine, weights, speed_ratios, run_states, run_stored, states,
                  stored, target, y):  # fmt: skip
    """One step of the tangent: the run's :func:`_linearisation_step` at its solution y of the BDF
    step to ``target`` [deg] from its accepted ``run_states`` and ``run_stored``, then
    :func:`_shadow_steps` of the shadows' ``states`` and ``stored`` with it, in one call (the
    linearisation's arrays never become Python objects). Returns (the linearisation's status,
    :func:`_shadow_steps`'s status (p,), outputs (p, OUTPUT_COUNT) and piston speeds (p,), then
    the shadows' last three states and stored volumes, the moved ones last: (p, c', size) and
    (p, c', 2n + 2m), c' = min(c, 2) + 1)."""
    linear = _linearisation_step(data, engine, weights, run_states, run_stored, target, y)
    status, moved, outputs, moved_stored, speeds = _shadow_steps(datas, engines, same_engine, weights, speed_ratios,
                                                                 states, stored, target, y, linear)  # fmt: skip
    return linear.status, status, outputs, speeds, _pushed(states, moved), _pushed(stored, moved_stored)


@_jit
def _pushed(rows, newest):
    """The last two of ``rows`` (p, c, w) (fewer if c < 2) and then ``newest`` (p, w): (p, min(c, 2) + 1, w)."""
    count, kept, width = rows.shape[0], min(rows.shape[1], 2), rows.shape[2]
    result = np.empty((count, kept + 1, width))
    for p in range(count):
        for r in range(kept):
            for i in range(width):
                result[p, r, i] = rows[p, rows.shape[1] - kept + r, i]
        for i in range(width):
            result[p, kept, i] = newest[p, i]
    return result


# -- the system of one design ---------------------------------------------------------------------


@dataclass(frozen=True)
class Scales:
    """Scales of the unknowns and residuals (size,) and the pressure [Pa] and gap [m] scales (docs/model.md 3.9)."""

    unknowns: NDArray
    residuals: NDArray
    pressure: float
    gap: float


@dataclass(frozen=True)
class StepInputs:
    """What the system needs at one instant besides the unknowns.

    weights: BDF weights (w_0, w_1[, w_2]) [1/s], (0,) for the steady state; the histories hold
    the previous values (most recent first) of the rigid unknowns (6,) and of the stored film
    volumes of the interior film nodes (2n + 2m,: upper, lower, flank_upper, flank_lower, as
    Solution.stored).
    """

    time: float
    crank_angle_deg: float
    piston_speed: float
    piston_acceleration: float
    viscosity_upper: NDArray
    viscosity_lower: NDArray
    viscosity_flank: NDArray
    pressure_above: float
    pressure_below: float
    weights: tuple[float, ...]
    rigid_history: tuple[NDArray, ...]
    stored_history: tuple[NDArray, ...]


@dataclass(frozen=True)
class Evaluation:
    """Residual (physical units) and dense Jacobian at a state, with the quantities the cycle records.

    For inspection and tests: the time stepping solves with the structured Jacobian directly.
    """

    residual: NDArray
    jacobian: NDArray
    outputs: dict[str, float]
    stored: dict[str, NDArray]


@dataclass(frozen=True)
class Solution:
    """A converged step: the unknowns (size,), the outputs (OUTPUTS order), the stored volumes of the
    interior film nodes (upper, lower, flank_upper, flank_lower concatenated) and the iterations."""

    y: NDArray
    outputs: NDArray
    stored: NDArray
    iterations: int


class CoupledSystem:
    """The monolithic residual, Jacobian and Newton solve of one design (module docstring)."""

    def __init__(self, case: SimulationCase, geometry: RingGeometry, mixed: MixedLubrication,
                 groove_contact: ContactInterpolation) -> None:  # fmt: skip
        self.case = case
        self.geometry = geometry
        interface = case.interface
        model_class = CAVITATION_MODELS[interface.cavitation]
        self.land_grid = {"upper": FilmGrid(geometry.zeta_upper), "lower": FilmGrid(geometry.zeta_lower)}
        self.flank_grid = FilmGrid(geometry.flank_radius)
        section = geometry.section
        self.layout = Layout(
            land_interior=geometry.zeta_upper.size - 2,
            flank_interior=geometry.flank_radius.size - 2,
            modes=section.modes,
            lcp=model_class.complementarity,
        )
        n = geometry.zeta_upper.size
        self.zeta = {"upper": geometry.zeta_upper, "lower": geometry.zeta_lower}
        self.profile = {"upper": geometry.profile_upper, "lower": geometry.profile_lower}
        self.mixed = mixed
        self.groove_contact = groove_contact
        self.engine = _engine_data(case, geometry)
        self._compiled = False  # the compiled step for these argument types is loaded (compile())
        self._step_entry = None  # its machine code's entry point (compile() says why)
        self.scales = self._scales()
        self.model = model = cavitation_model(interface.cavitation, interface, pressure_scale=self.scales.pressure)
        shapes = section.mode_shapes if section.modes else np.zeros((2 * n, 0))
        ring = case.ring
        mean_radius = case.engine.bore / 2 - ring.radial_width / 2
        self.data = SystemData(
            land_interior=self.layout.land_interior,
            flank_interior=self.layout.flank_interior,
            modes=self.layout.modes,
            lcp=self.layout.lcp,
            model=model.kernel_code,
            beta=float(interface.beta),
            alpha=float(interface.alpha),
            flank_model=FLANK_MODELS[case.groove.flank_film].kernel_code,
            pressure_scale=float(self.scales.pressure),  # read by complementarity models only
            land_spacing=_stack(grid.spacing for grid in self.land_grid.values()),
            land_volumes=_stack(grid.volumes for grid in self.land_grid.values()),
            zeta=_stack(self.zeta.values()),
            profile=_stack(self.profile.values()),
            mode_shapes=np.ascontiguousarray(np.stack([shapes[:n], shapes[n:]]), dtype=float),
            mode_compliance=np.ascontiguousarray(section.mode_compliance, dtype=float),
            flank_spacing=self.flank_grid.spacing,
            flank_volumes=self.flank_grid.volumes,
            flank_weight=np.ascontiguousarray(geometry.flank_weight, dtype=float),
            flank_arm=np.ascontiguousarray(geometry.flank_arm, dtype=float),
            clearance=float(geometry.clearance),
            smooth=mixed.is_smooth,
            flow=_compiled(mixed.flow, 5),
            contact=_compiled(mixed.contact.curve, 1),
            groove=_compiled(groove_contact.curve, 1),
            mass=float(geometry.mass),
            inertia=float(geometry.polar_inertia),
            stiffness=float(geometry.twist_stiffness),
            expander_load=float(geometry.expander_load),
            seat_zeta=float(geometry.seat_zeta),
            face_arm=float(geometry.face_arm),
            gas_area=ring.radial_width * mean_radius / (case.engine.bore / 2),
            mu_boundary=float(interface.mu_boundary),
            u_lim=float(interface.u_lim),
            ring_speed_friction=interface.friction_speed == "ring",
            piston_sign_friction=interface.friction_sign == "piston",
            unknown_scale=self.scales.unknowns,
            residual_scale=self.scales.residuals,
        )

    # -- scaling ---------------------------------------------------------------------------

    def _scales(self) -> Scales:
        case, geometry, layout = self.case, self.geometry, self.layout
        ring = case.ring
        width = 0.5 * (ring.land_width_upper + ring.land_width_lower)
        pressure = ring.expander_load / width
        gap = 1e-6  # [m] the film and roughness scale (Sq ~ 0.5 um)
        omega_crank = angular_speed(case.engine)
        speed = 2 * case.engine.stroke * case.engine.speed_rpm / 60  # mean piston speed [m/s]
        flux = speed * gap / 2
        spacing = ring.land_spacing
        unknowns = np.ones(layout.size)
        residuals = np.ones(layout.size)
        s = layout.slices
        for name in ("p_upper", "p_lower", "flank_upper", "flank_lower"):
            unknowns[s[name]] = pressure
            residuals[s[name]] = flux
        if layout.modes:
            compliance = float(np.max(np.abs(geometry.section.mode_compliance)))
            unknowns[s["modes"]] = residuals[s["modes"]] = max(compliance * ring.expander_load, 1e-30)
        rigid = {("h_r", "v_r"): gap, ("z_g", "v_z"): geometry.clearance, ("phi", "omega"): gap / spacing}
        for (name, rate), scale in rigid.items():
            unknowns[s[name]] = scale
            unknowns[s[rate]] = scale * omega_crank
            residuals[s[name]] = scale * omega_crank
        residuals[s["v_r"]] = residuals[s["v_z"]] = ring.expander_load
        residuals[s["omega"]] = ring.expander_load * spacing
        return Scales(unknowns, residuals, pressure, gap)

    # -- the compiled code -------------------------------------------------------------------

    def compile(self) -> None:
        """Compile (or load from numba's cache) the compiled step for this system's argument types.

        :func:`_step` calls :func:`_forcing` and :func:`_newton` with the types that :meth:`forcing`
        and :meth:`solve` pass from Python, so compiling it first compiles a whole solve in one go:
        a cold cache then shows one notice on stderr (``compile_notice``) instead of three silent
        pauses. Called by forcing, solve and step before their compiled call; a no-op once done.
        """
        if self._compiled:
            return
        from numba import typeof

        layout = self.layout
        stored = 2 * layout.land_interior + 2 * layout.flank_interior
        # The types of what step() passes: the BDF weights, the history's angles, states, stored
        # volumes and land totals (rows of cycle._History's buffers), target, tolerance,
        # iterations, the error scales.
        arguments = (self.data, self.engine, np.zeros(3), np.zeros(3), np.zeros((3, layout.size)),
                     np.zeros((3, stored)), np.zeros((3, 2)), 0.0, 1e-8, 1, np.ones(8))  # fmt: skip
        signature = tuple(typeof(argument) for argument in arguments)
        with compile_notice(_step._cache.cache_path):
            _step.compile(signature)
        # step() calls this signature's entry point, not the dispatcher: the dispatcher types
        # every argument on every call, and typing the ~50 fields of ``data`` and ``engine``
        # cost 9 of the 12 us that a call of _step spent outside its machine code (one call per
        # step, about 1150 per default cycle). The arguments' types are fixed by step() itself
        # (float64 C arrays of History, Python floats and an int), as compiled here.
        self._step_entry = _step.overloads[signature].entry_point
        self._compiled = True

    # -- inputs at an instant ----------------------------------------------------------------

    def forcing(self, crank_angle_deg: float) -> Forcing:
        """Piston motion, film viscosities and gas pressures at a crank angle [deg] (compiled)."""
        self.compile()
        return _forcing(self.engine, self.layout.flank_interior + 2, float(crank_angle_deg))

    def inputs(self, crank_angle_deg: float, weights, rigid_history, stored_history) -> StepInputs:
        """The forcing at a crank angle [deg] with the BDF weights and histories of :class:`StepInputs`."""
        forcing = self.forcing(crank_angle_deg)
        return StepInputs(
            time=crank_angle_deg / (6.0 * self.case.engine.speed_rpm),
            crank_angle_deg=crank_angle_deg,
            piston_speed=forcing.piston_speed,
            piston_acceleration=forcing.piston_acceleration,
            viscosity_upper=forcing.viscosity[0],
            viscosity_lower=forcing.viscosity[1],
            viscosity_flank=forcing.viscosity_flank,
            pressure_above=forcing.pressure_above,
            pressure_below=forcing.pressure_below,
            weights=weights,
            rigid_history=rigid_history,
            stored_history=stored_history,
        )

    def step_data(self, inputs: StepInputs) -> StepData:
        """The compiled form of :class:`StepInputs`: the BDF histories summed with their weights."""
        weights = inputs.weights
        rigid = np.zeros(len(RIGID))
        stored = np.zeros(2 * self.layout.land_interior + 2 * self.layout.flank_interior)
        for w, past_rigid, past_stored in zip(weights[1:], inputs.rigid_history, inputs.stored_history, strict=False):
            rigid += w * past_rigid
            stored += w * past_stored
        forcing = Forcing(
            piston_speed=inputs.piston_speed,
            piston_acceleration=inputs.piston_acceleration,
            viscosity=np.stack([inputs.viscosity_upper, inputs.viscosity_lower]),
            viscosity_flank=np.ascontiguousarray(inputs.viscosity_flank, dtype=float),
            pressure_above=float(inputs.pressure_above),
            pressure_below=float(inputs.pressure_below),
        )
        return StepData(forcing, float(weights[0]), rigid, stored)

    # -- residual, Jacobian and Newton ---------------------------------------------------------

    def evaluate(self, y: NDArray, inputs: StepInputs) -> Evaluation:
        """Residual, dense Jacobian, outputs and stored volumes at y; raises StepFailure for a closed gap."""
        status, detail, residual, window, columns, rows, corner, outputs, stored = _evaluate(
            self.data, self.step_data(inputs), np.asarray(y, dtype=float), True
        )
        if status != OK:
            raise StepFailure(_FAILURES[status].format(detail))
        films = self.layout.films
        lower = 2 if self.layout.lcp else 1
        jacobian = np.zeros((self.layout.size, self.layout.size))
        for offset in range(window.shape[1]):
            r = np.arange(films)
            c = r + offset - lower
            inside = (c >= 0) & (c < films)
            jacobian[r[inside], c[inside]] = window[inside, offset]
        jacobian[:films, films:] = columns
        jacobian[films:, :films] = rows
        jacobian[films:, films:] = corner
        return Evaluation(residual, jacobian, dict(zip(OUTPUTS, outputs.tolist(), strict=True)),
                          self.split_stored(stored))  # fmt: skip

    def split_stored(self, stored: NDArray) -> dict[str, NDArray]:
        """The stored volumes of :class:`Solution` by film."""
        n, m = self.layout.land_interior, self.layout.flank_interior
        bounds = {"upper": (0, n), "lower": (n, 2 * n), "flank_upper": (2 * n, 2 * n + m),
                  "flank_lower": (2 * n + m, 2 * n + 2 * m)}  # fmt: skip
        return {name: stored[start:stop] for name, (start, stop) in bounds.items()}

    def solve(self, y: NDArray, step: StepData, tolerance: float, max_iterations: int) -> Solution:
        """Damped Newton from y (the compiled :func:`_newton`); raises StepFailure if it fails."""
        self.compile()
        status, detail, y, iterations, outputs, stored = _newton(self.data, step, y, tolerance, max_iterations)
        _raise_failure(status, detail, iterations)
        return Solution(y, outputs, stored, iterations)

    def step(self, weights: NDArray, history: History, target: float, tolerance: float, max_iterations: int,
             error_scale: NDArray) -> tuple[Solution, NDArray, float, float]:  # fmt: skip
        """One BDF step to ``target`` [deg] from the accepted states of ``history`` (the compiled
        :func:`_step`): the solution, its stored land totals (2,), the local error norm
        max |estimate| / error_scale (the estimate (8,): solution minus predictor, rigid unknowns
        then stored land totals) and the piston speed [m/s] at the target. Raises StepFailure.

        ``weights``, ``error_scale`` and the arrays of ``history`` are float64 and C-contiguous
        (rows of a C array qualify): the compiled entry point is called without numba's
        conversion of its arguments, which checks only their item size: an array of another
        dtype, rank or layout would be misread, so it is refused here (TypeError)."""
        if not self._compiled:
            self.compile()
        arrays = (weights, history.angles, history.states, history.stored, history.totals, error_scale)
        for array, rank in zip(arrays, (1, 1, 2, 2, 2, 1), strict=True):
            if not (isinstance(array, np.ndarray) and array.dtype == np.float64 and array.ndim == rank
                    and array.flags.c_contiguous):  # fmt: skip
                raise TypeError(f"step() takes float64 C-contiguous arrays of rank {rank}, got {array!r:.80}")
        status, detail, y, iterations, outputs, stored, totals, error, speed = self._step_entry(
            self.data, self.engine, weights, history.angles, history.states, history.stored, history.totals,
            float(target), float(tolerance), int(max_iterations), error_scale,
        )  # fmt: skip
        _raise_failure(status, detail, iterations)
        return Solution(y, outputs, stored, iterations), totals, error, speed


class History(NamedTuple):
    """Accepted states, most recent last: angles (c,) [deg], unknowns (c, size), stored volumes of
    the interior film nodes (c, 2n + 2m) and their land totals (c, 2)."""

    angles: NDArray
    states: NDArray
    stored: NDArray
    totals: NDArray


def _raise_failure(status: int, detail: float, iterations: int) -> None:
    if status != OK:
        raise StepFailure(_FAILURES[status].format(detail, iterations=iterations))


def _engine_data(case: SimulationCase, geometry: RingGeometry) -> EngineData:
    from hifi_solver.engine.lubricant import _liner_spline

    engine, oil, gas = case.engine, case.oil, case.gas
    breaks, coefficients = _liner_spline(case.liner, engine)
    angles, above, below = (np.zeros(1) for _ in range(3))
    if gas.crank_angle_deg:
        # numpy.interp's periodic form: the table taken modulo the period, sorted, one point wrapped at each end.
        angles = np.asarray(gas.crank_angle_deg, dtype=float) % CYCLE_DEG
        order = np.argsort(angles)
        angles = angles[order]
        above, below = (np.asarray(values, dtype=float)[order] for values in (gas.pressure_above, gas.pressure_below))
        angles = np.concatenate([[angles[-1] - CYCLE_DEG], angles, [angles[0] + CYCLE_DEG]])
        above, below = (np.concatenate([[v[-1]], v, [v[0]]]) for v in (above, below))
    nan = float("nan")
    return EngineData(
        stroke=float(engine.stroke),
        rod_length=float(engine.rod_length),
        angular_speed=float(angular_speed(engine)),
        liner_breaks=breaks,
        liner_coefficients=coefficients,
        node_positions=np.concatenate([geometry.zeta_upper, geometry.zeta_lower, [0.0]]),
        constant_viscosity=nan if oil.constant_viscosity is None else float(oil.constant_viscosity),
        vogel_a=float(oil.vogel_a),
        vogel_b=float(oil.vogel_b),
        vogel_c=float(oil.vogel_c),
        viscosity_scale=float(oil.viscosity_scale),
        groove_viscosity=nan if case.groove.oil_viscosity is None else float(case.groove.oil_viscosity),
        gas=bool(gas.crank_angle_deg),
        gas_angles=np.ascontiguousarray(angles),
        gas_above=np.ascontiguousarray(above),
        gas_below=np.ascontiguousarray(below),
    )


def _stack(arrays) -> NDArray:
    return np.ascontiguousarray(np.stack(list(arrays)), dtype=float)


def _compiled(curves, count: int) -> _Curves:
    """A mixed._CurveSet (or a single _Curve, or None: no curve) in the form the kernels take."""
    if curves is None:
        return _Curves(False, np.zeros(1), np.zeros(2), np.zeros((count, 2, 4)))
    coefficients = curves.coefficients
    if coefficients.ndim == 2:
        coefficients = coefficients[None]
    return _Curves(True, curves.knots, curves.origins, np.ascontiguousarray(coefficients, dtype=float))
