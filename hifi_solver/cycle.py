"""The coupled cycle solver: both land films, both flank films, the ring's rigid motion in the
groove and its elastic land deformation, solved together implicitly over the engine cycle.

DESIGN.md 3.3-3.9. Per time step one nonlinear system in the unknowns

    y = [p_upper, p_lower, (theta_upper, theta_lower for LCP), p_flank_upper, p_flank_lower,
         a (elastic modal amplitudes), h_r, z_g, phi, v_r, v_z, omega]

(film unknowns at the interior nodes) is solved by damped Newton with the exact Jacobian
(every block checked against finite differences in the tests), unknowns and residuals scaled
as DESIGN 3.9 says. Time is variable-step BDF2 (backward Euler on the first step), the step
ratio capped at 2, the local error estimated from the difference between the solution and a
quadratic predictor on the ring's degrees of freedom and the stored film volumes. The run
starts at TDC from the steady state (films at rest, the ring on its asperities and a flank),
and goes on cycle by cycle until friction work and MOFT repeat.

Equations of motion per unit bore circumference, in the piston frame (ring.py for the signs):
    m v_r' = W_h + W_c - R_t
    m v_z' = F_h + F_c + F_flank_lower - F_flank_upper - m a_p + F_gas
    I omega' = M - K_phi phi
with h_r' = v_r, z_g' = v_z, phi' = omega. The liner slides at -U in the ring frame,
U = U_p + v_z. Negative film pressures are dropped from every load and moment.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lu_factor, lu_solve

from hifi_solver.case import SimulationCase
from hifi_solver.friction import boundary_scaling, land_friction
from hifi_solver.integration import MAX_STEP_RATIO, bdf_weights
from hifi_solver.kinematics import (
    CYCLE_DEG,
    angular_speed,
    piston_acceleration,
    piston_speed,
    ring_travel,
)
from hifi_solver.lubricant import liner_temperature, oil_viscosity
from hifi_solver.results import CycleResult
from hifi_solver.reynolds import (
    FilmGrid,
    assemble,
    cavitation_model,
    flank_system,
    load_pressure,
)
from hifi_solver.ring import RingGeometry, SectionProperties

__all__ = ["CoupledSystem", "Layout", "SolverFailure", "StepInputs", "section_properties", "simulate_cycle"]

RIGID = ("h_r", "z_g", "phi", "v_r", "v_z", "omega")

MILNE_BDF2 = 2.0 / 11.0  # local error of BDF2 over its difference from a quadratic predictor


# -- the unknowns -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Layout:
    """Index ranges of the unknowns (and of their equations, which share them)."""

    land_interior: int
    flank_interior: int
    modes: int
    lcp: bool
    slices: dict[str, slice] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        sizes = [("p_upper", self.land_interior), ("p_lower", self.land_interior)]
        if self.lcp:
            sizes += [("fill_upper", self.land_interior), ("fill_lower", self.land_interior)]
        sizes += [("flank_upper", self.flank_interior), ("flank_lower", self.flank_interior), ("modes", self.modes)]
        sizes += [(name, 1) for name in RIGID]
        slices, start = {}, 0
        for name, size in sizes:
            slices[name] = slice(start, start + size)
            start += size
        object.__setattr__(self, "slices", slices)

    @property
    def size(self) -> int:
        return self.slices["omega"].stop

    def index(self, name: str) -> int:
        """The index of a rigid unknown."""
        return self.slices[name].start


@dataclass(frozen=True)
class StepInputs:
    """What the system needs at one instant besides the unknowns.

    weights: BDF weights (w_0, w_1[, w_2]) [1/s], all zero for the steady state; the histories
    hold the previous values (most recent first) of the rigid unknowns (6,) and of the stored
    film volumes of the interior nodes of each film.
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
    stored_history: dict[str, tuple[NDArray, ...]]


@dataclass(frozen=True)
class Evaluation:
    """Residual (physical units), Jacobian, and the quantities the cycle records."""

    residual: NDArray
    jacobian: NDArray
    outputs: dict[str, float]
    stored: dict[str, NDArray]


class CoupledSystem:
    """The monolithic residual and Jacobian of one design (DESIGN 3.9)."""

    def __init__(self, case: SimulationCase, geometry: RingGeometry, mixed, groove_contact) -> None:
        self.case = case
        self.geometry = geometry
        self.mixed = mixed
        self.groove_contact = groove_contact
        interface = case.interface
        self.model = cavitation_model(interface.cavitation, beta=interface.beta, alpha=interface.alpha)
        self.land_grid = {"upper": FilmGrid(geometry.zeta_upper), "lower": FilmGrid(geometry.zeta_lower)}
        self.flank_grid = FilmGrid(geometry.flank_radius)
        modes = geometry.section.modes
        self.layout = Layout(
            land_interior=geometry.zeta_upper.size - 2,
            flank_interior=geometry.flank_radius.size - 2,
            modes=modes,
            lcp=self.model.complementarity,
        )
        n = geometry.zeta_upper.size
        shapes = geometry.section.mode_shapes
        self.mode_shapes = {"upper": shapes[:n], "lower": shapes[n:]} if modes else None
        self.zeta = {"upper": geometry.zeta_upper, "lower": geometry.zeta_lower}
        self.profile = {"upper": geometry.profile_upper, "lower": geometry.profile_lower}
        self.scales = self._scales()
        if self.model.complementarity:
            from hifi_solver.reynolds import LinearComplementarity

            self.model = LinearComplementarity(pressure_scale=self.scales.pressure)

    # -- scaling ---------------------------------------------------------------------------

    @dataclass(frozen=True)
    class Scales:
        unknowns: NDArray
        residuals: NDArray
        pressure: float
        gap: float

    def _scales(self) -> CoupledSystem.Scales:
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
        return CoupledSystem.Scales(unknowns, residuals, pressure, gap)

    # -- inputs at an instant ----------------------------------------------------------------

    def inputs(self, crank_angle_deg: float, weights, rigid_history, stored_history) -> StepInputs:
        case, geometry = self.case, self.geometry
        engine = case.engine
        travel = float(ring_travel(crank_angle_deg, engine))
        viscosity = {
            land: oil_viscosity(liner_temperature(travel - self.zeta[land], case.liner, engine), case.oil)
            for land in ("upper", "lower")
        }
        if case.groove.oil_viscosity is not None:
            groove = case.groove.oil_viscosity
        else:
            groove = float(oil_viscosity(liner_temperature(travel, case.liner, engine), case.oil))
        above, below = self._gas(crank_angle_deg)
        return StepInputs(
            time=crank_angle_deg / (6.0 * engine.speed_rpm),
            crank_angle_deg=crank_angle_deg,
            piston_speed=float(piston_speed(crank_angle_deg, engine)),
            piston_acceleration=float(piston_acceleration(crank_angle_deg, engine)),
            viscosity_upper=viscosity["upper"],
            viscosity_lower=viscosity["lower"],
            viscosity_flank=np.full(geometry.flank_radius.size, groove),
            pressure_above=above,
            pressure_below=below,
            weights=weights,
            rigid_history=rigid_history,
            stored_history=stored_history,
        )

    def _gas(self, crank_angle_deg: float) -> tuple[float, float]:
        gas = self.case.gas
        if not gas.crank_angle_deg:
            return 0.0, 0.0
        angle = crank_angle_deg % CYCLE_DEG
        return (
            float(np.interp(angle, gas.crank_angle_deg, gas.pressure_above, period=CYCLE_DEG)),
            float(np.interp(angle, gas.crank_angle_deg, gas.pressure_below, period=CYCLE_DEG)),
        )

    # -- the residual and Jacobian ---------------------------------------------------------------

    def evaluate(self, y: NDArray, inputs: StepInputs) -> Evaluation:
        case, geometry, layout, model = self.case, self.geometry, self.layout, self.model
        s = layout.slices
        size = layout.size
        residual = np.zeros(size)
        jacobian = np.zeros((size, size))
        rigid = {name: float(y[layout.index(name)]) for name in RIGID}
        weights = inputs.weights
        w0 = weights[0]
        amplitudes = y[s["modes"]]
        sliding = inputs.piston_speed + rigid["v_z"]  # U, the ring's speed on the liner
        col = {name: layout.index(name) for name in RIGID}

        def gap_bands(rows, bands, land):
            """Add the gap tridiagonal (rows x N nodes, row k on nodes k..k+2) through the chain rule."""
            lower, diag, upper = bands
            zeta = self.zeta[land]
            jacobian[rows, col["h_r"]] += lower + diag + upper
            jacobian[rows, col["phi"]] += lower * zeta[:-2] + diag * zeta[1:-1] + upper * zeta[2:]
            if layout.modes:
                shapes = self.mode_shapes[land]
                jacobian[rows, s["modes"]] += (
                    lower[:, None] * shapes[:-2] + diag[:, None] * shapes[1:-1] + upper[:, None] * shapes[2:]
                )

        def gap_chain(rows, d_gap_nodes, land):
            """Add d(rows)/d(nodal land gaps) (rows x N) through h = h_r + phi zeta + Phi a."""
            jacobian[rows, col["h_r"]] += d_gap_nodes.sum(axis=-1)
            jacobian[rows, col["phi"]] += d_gap_nodes @ self.zeta[land]
            if layout.modes:
                jacobian[rows, s["modes"]] += d_gap_nodes @ self.mode_shapes[land]

        outputs: dict[str, float] = {}
        stored: dict[str, NDArray] = {}
        pressures: dict[str, NDArray] = {}
        land_loads: dict[str, NDArray] = {}
        d_load_d_gap: dict[str, NDArray] = {}
        friction_total = 0.0
        d_friction = np.zeros(size)  # d(F_h + F_c)/dy
        contact_load = 0.0
        ends = {"upper": (0.0, inputs.pressure_above), "lower": (inputs.pressure_below, 0.0)}
        viscosities = {"upper": inputs.viscosity_upper, "lower": inputs.viscosity_lower}

        for land in ("upper", "lower"):
            grid = self.land_grid[land]
            pressure = np.empty(grid.size)
            pressure[[0, -1]] = ends[land]
            pressure[1:-1] = y[s[f"p_{land}"]]
            fill = None
            if model.complementarity:
                fill = np.ones(grid.size)
                fill[1:-1] = y[s[f"fill_{land}"]]
            u_el = self.mode_shapes[land] @ amplitudes if layout.modes else 0.0
            h = rigid["h_r"] + rigid["phi"] * self.zeta[land] + self.profile[land] + u_el
            if np.any(h <= 0):
                raise _StepFailure(f"the {land} land gap closed (min {h.min():.3g} m)")
            history = np.zeros(grid.size)
            history[1:-1] = sum(w * m for w, m in zip(weights[1:], inputs.stored_history[land], strict=False))
            system = assemble(grid, pressure, h, speed=-sliding, viscosity=viscosities[land], gap=self.mixed,
                              model=model, fill=fill, rate=w0, history=history)  # fmt: skip
            rows = s[f"p_{land}"]
            residual[rows] = system.residual
            _add_tridiagonal(jacobian, rows, rows, system.d_pressure)
            gap_bands(rows, system.d_gap, land)
            jacobian[rows, col["v_z"]] = -system.d_speed
            if model.complementarity:
                fill_rows = s[f"fill_{land}"]
                _add_tridiagonal(jacobian, rows, fill_rows, system.d_fill)
                residual[fill_rows] = system.complementarity
                dphi_dp, dphi_dfill = system.d_complementarity
                _add_diagonal(jacobian, fill_rows, rows, dphi_dp)
                _add_diagonal(jacobian, fill_rows, fill_rows, dphi_dfill)
                viscosity_factor, d_factor_dp = fill, np.zeros(grid.size)
            else:
                fill_nodes, d_factor_dp = model.fill(pressure)
                viscosity_factor = model.viscosity_factor(pressure, fill_nodes)
                if model.name == "half_sommerfeld":
                    d_factor_dp = np.zeros(grid.size)  # the full-film viscosity everywhere
            stored[land] = system.stored[1:-1]

            contact, d_contact = self.mixed.contact_pressure(h)
            load = grid.volumes * (load_pressure(pressure) + contact)  # nodal radial loads [N/m]
            land_loads[land] = load
            d_load_d_gap[land] = grid.volumes * d_contact
            contact_load += float(grid.volumes @ contact)

            viscous = land_friction(
                grid, pressure, h, speed=sliding, viscosity=viscosities[land], viscosity_factor=viscosity_factor,
                d_viscosity_factor_dp=d_factor_dp, shear_poiseuille=self.mixed.shear_poiseuille(h),
                shear_couette=self.mixed.shear_couette(h),
            )  # fmt: skip
            friction_total += viscous.force
            d_friction[rows] += viscous.d_pressure[1:-1]
            if model.complementarity:
                d_friction[s[f"fill_{land}"]] += viscous.d_viscosity_factor[1:-1]
            d_friction[col["h_r"]] += viscous.d_gap.sum()
            d_friction[col["phi"]] += viscous.d_gap @ self.zeta[land]
            if layout.modes:
                d_friction[s["modes"]] += viscous.d_gap @ self.mode_shapes[land]
            d_friction[col["v_z"]] += viscous.d_speed

            pressures[land] = pressure
            outputs[f"moft_{land}"] = float(h.min())
            outputs[f"viscous_{land}"] = viscous.force
            outputs[f"flux_first_{land}"] = float(system.flux[0])
            outputs[f"flux_last_{land}"] = float(system.flux[-1])
            outputs[f"stored_{land}"] = float(stored[land].sum())
            # sum of the land's rows: the discrete balance d/dt(stored) + outflow - inflow with the BDF weights
            outputs[f"balance_{land}"] = float(system.residual.sum())
            outputs[f"contact_max_{land}"] = float(contact.max())
            outputs[f"hydrodynamic_load_{land}"] = float(grid.volumes @ load_pressure(pressure))
            outputs[f"contact_load_{land}"] = float(grid.volumes @ contact)

        # Boundary friction F_c = -mu_b W_c g.
        interface = case.interface
        g_speed = inputs.piston_speed if interface.friction_speed == "piston" else sliding
        g, dg = boundary_scaling(g_speed, interface.u_lim)
        boundary = -interface.mu_boundary * contact_load * g
        for land in ("upper", "lower"):
            d_nodes = -interface.mu_boundary * g * d_load_d_gap[land]
            d_friction[col["h_r"]] += d_nodes.sum()
            d_friction[col["phi"]] += d_nodes @ self.zeta[land]
            if layout.modes:
                d_friction[s["modes"]] += d_nodes @ self.mode_shapes[land]
        if interface.friction_speed == "ring":
            d_friction[col["v_z"]] += -interface.mu_boundary * contact_load * dg
        friction = friction_total + boundary
        outputs["viscous"] = friction_total
        outputs["boundary"] = boundary
        outputs["contact_load"] = contact_load

        # Flank films and flank contact.
        gap_upper, gap_lower = geometry.flank_gaps(rigid["z_g"], rigid["phi"])
        arm = geometry.flank_arm
        flank_force, flank_moment = {}, {}
        for name, gap, sign in (("flank_upper", gap_upper, -1.0), ("flank_lower", gap_lower, 1.0)):
            # sign: d gap / d z_g; the gap's phi derivative is sign * arm
            if np.any(gap <= 0):
                raise _StepFailure(f"the {name.replace('_', ' ')} gap closed (min {gap.min():.3g} m)")
            grid = self.flank_grid
            pressure = np.zeros(grid.size)
            pressure[1:-1] = y[s[name]]
            history = np.zeros(grid.size)
            history[1:-1] = sum(w * m for w, m in zip(weights[1:], inputs.stored_history[name], strict=False))
            system = flank_system(grid, pressure, gap, viscosity=inputs.viscosity_flank, rate=w0, history=history)
            rows = s[name]
            residual[rows] = system.residual
            _add_tridiagonal(jacobian, rows, rows, system.d_pressure)
            lower, diag, upper = system.d_gap
            jacobian[rows, col["z_g"]] += sign * (lower + diag + upper)
            jacobian[rows, col["phi"]] += sign * (lower * arm[:-2] + diag * arm[1:-1] + upper * arm[2:])
            stored[name] = system.stored[1:-1]
            contact, d_contact = self.groove_contact.contact_pressure(gap)
            weight = geometry.flank_weight
            positive = pressure > 0
            flank_force[name] = float(weight @ (load_pressure(pressure) + contact))
            flank_moment[name] = float((weight * arm) @ (load_pressure(pressure) + contact))
            # Derivatives of the flank force (d_force) and its moment (d_moment) w.r.t. y.
            d_force = np.zeros(size)
            d_force[rows] = (weight * positive)[1:-1]
            d_force[col["z_g"]] = sign * float(weight @ d_contact)
            d_force[col["phi"]] = sign * float((weight * d_contact) @ arm)
            d_moment = np.zeros(size)
            d_moment[rows] = (weight * arm * positive)[1:-1]
            d_moment[col["z_g"]] = sign * float((weight * arm) @ d_contact)
            d_moment[col["phi"]] = sign * float((weight * arm * d_contact) @ arm)
            flank_force[name + "_d"] = d_force
            flank_moment[name + "_d"] = d_moment
            outputs[f"{name}_force"] = flank_force[name]
            outputs[f"{name}_gap_min"] = float(gap.min())

        # Elastic land modes: a = lambda * Phi^T f.
        if layout.modes:
            rows = s["modes"]
            compliance = geometry.section.mode_compliance
            projected = sum(self.mode_shapes[land].T @ land_loads[land] for land in ("upper", "lower"))
            residual[rows] = amplitudes - compliance * projected
            jacobian[rows, rows] += np.eye(layout.modes)
            for land in ("upper", "lower"):
                shapes = self.mode_shapes[land]
                positive = (pressures[land] > 0) * self.land_grid[land].volumes
                jacobian[rows, s[f"p_{land}"]] -= compliance[:, None] * (shapes.T * positive)[:, 1:-1]
                gap_chain(rows, -compliance[:, None] * (shapes.T * d_load_d_gap[land]), land)

        # Rigid-body equations.
        m, inertia, stiffness = geometry.mass, geometry.polar_inertia, geometry.twist_stiffness
        history = inputs.rigid_history
        rate = {name: w0 * rigid[name] + sum(w * past[i] for w, past in zip(weights[1:], history, strict=False))
                for i, name in enumerate(RIGID)}  # fmt: skip
        radial_load = sum(float(land_loads[land].sum()) for land in ("upper", "lower"))
        moment = sum(float(self.zeta[land] @ land_loads[land]) for land in ("upper", "lower"))
        moment += -geometry.expander_load * geometry.seat_zeta + friction * geometry.face_arm
        moment += flank_moment["flank_lower"] - flank_moment["flank_upper"]
        # Gas on the ring's flat sides, per unit bore circumference (area weighted by r / (bore / 2)).
        mean_radius = case.engine.bore / 2 - case.ring.radial_width / 2
        gas_force = (
            (inputs.pressure_below - inputs.pressure_above)
            * case.ring.radial_width
            * mean_radius
            / (case.engine.bore / 2)
        )
        axial = friction + flank_force["flank_lower"] - flank_force["flank_upper"] + gas_force
        axial -= m * inputs.piston_acceleration
        for position, velocity in (("h_r", "v_r"), ("z_g", "v_z"), ("phi", "omega")):
            row = col[position]
            residual[row] = rate[position] - rigid[velocity]
            jacobian[row, row] = w0
            jacobian[row, col[velocity]] = -1.0
        residual[col["v_r"]] = m * rate["v_r"] - (radial_load - geometry.expander_load)
        residual[col["v_z"]] = m * rate["v_z"] - axial
        residual[col["omega"]] = inertia * rate["omega"] - (moment - stiffness * rigid["phi"])
        jacobian[col["v_r"], col["v_r"]] += m * w0
        jacobian[col["v_z"], col["v_z"]] += m * w0
        jacobian[col["omega"], col["omega"]] += inertia * w0
        jacobian[col["omega"], col["phi"]] += stiffness
        for land in ("upper", "lower"):
            rows = s[f"p_{land}"]
            positive = ((pressures[land] > 0) * self.land_grid[land].volumes)[1:-1]
            jacobian[col["v_r"], rows] -= positive
            jacobian[col["omega"], rows] -= (self.zeta[land][1:-1]) * positive
            gap_chain(col["v_r"], -d_load_d_gap[land], land)
            gap_chain(col["omega"], -d_load_d_gap[land] * self.zeta[land], land)
        jacobian[col["v_z"]] -= d_friction + flank_force["flank_lower_d"] - flank_force["flank_upper_d"]
        jacobian[col["omega"]] -= geometry.face_arm * d_friction
        jacobian[col["omega"]] -= flank_moment["flank_lower_d"] - flank_moment["flank_upper_d"]

        outputs.update(radial_load=radial_load, moment=moment, sliding_speed=sliding, friction=friction)
        outputs.update({name: rigid[name] for name in RIGID})
        return Evaluation(residual, jacobian, outputs, stored)


def _add_tridiagonal(matrix: NDArray, rows: slice, columns: slice, bands) -> None:
    """Add (lower, diag, upper) bands over interior unknowns as an n x n block."""
    lower, diag, upper = bands
    index = np.arange(diag.size)
    r, c = rows.start + index, columns.start + index
    matrix[r, c] += diag
    matrix[r[1:], c[:-1]] += lower[1:]
    matrix[r[:-1], c[1:]] += upper[:-1]


def _add_diagonal(matrix: NDArray, rows: slice, columns: slice, values: NDArray) -> None:
    index = np.arange(values.size)
    matrix[rows.start + index, columns.start + index] += values


class _StepFailure(RuntimeError):
    """A step that cannot be evaluated (a closed gap): the step is rejected and retried smaller."""


# -- the section and surfaces of a case ---------------------------------------------------------------


def section_properties(case: SimulationCase) -> SectionProperties:
    """The cycle solver's view of the FE section model: rigid properties and the largest land modes.

    The land-face compliance C (symmetric) is reduced to its ``numerics.elastic_modes`` largest
    eigenpairs, C ~ V diag(lambda) V^T; the flank compliance is not used (flank faces are taken
    rigid: the flank films are 2-100 um thick, against sub-micron deformation).
    """
    from hifi_solver.section import section_model

    model = section_model(case)
    lands = slice(0, model.land_upper_z.size + model.land_lower_z.size)
    compliance = model.compliance[lands, lands]
    values, vectors = np.linalg.eigh(0.5 * (compliance + compliance.T))
    keep = np.argsort(values)[::-1][: case.numerics.elastic_modes]
    return SectionProperties(
        mass=model.mass_per_length,
        polar_inertia=model.polar_inertia_per_length,
        twist_stiffness=model.twist_stiffness,
        centroid_axial=model.centroid_axial,
        centroid_radius=model.centroid_radius,
        face_radius=case.engine.bore / 2,
        mode_shapes=vectors[:, keep],
        mode_compliance=values[keep],
    )


# -- time integration -------------------------------------------------------------------------------


@dataclass
class _Run:
    """Mutable bookkeeping of one simulation."""

    steps: int = 0
    rejected: int = 0
    failed_newton: int = 0
    newton: int = 0
    records: list[dict[str, float]] = field(default_factory=list)


class SolverFailure(RuntimeError):
    """The run cannot go on (step size below its minimum, wall-clock limit, a closed gap)."""


def _newton(system: CoupledSystem, y: NDArray, inputs: StepInputs, tolerance: float, max_iterations: int):
    """Damped Newton on the scaled system; returns (y, evaluation, iterations) or raises _StepFailure."""
    scales = system.scales
    evaluation = system.evaluate(y, inputs)
    scaled = evaluation.residual / scales.residuals
    merit = float(scaled @ scaled)
    for iteration in range(1, max_iterations + 1):
        matrix = evaluation.jacobian * (scales.unknowns[None, :] / scales.residuals[:, None])
        try:
            update = lu_solve(lu_factor(matrix, check_finite=False), scaled, check_finite=False)
        except (ValueError, np.linalg.LinAlgError) as error:
            raise _StepFailure(f"singular Jacobian: {error}") from None
        if not np.all(np.isfinite(update)):
            raise _StepFailure("non-finite Newton update")
        step = 1.0
        while True:
            trial = y - step * update * scales.unknowns
            try:
                trial_evaluation = system.evaluate(trial, inputs)
            except _StepFailure:
                trial_evaluation = None
            if trial_evaluation is not None:
                trial_scaled = trial_evaluation.residual / scales.residuals
                trial_merit = float(trial_scaled @ trial_scaled)
                if trial_merit <= (1 - 1e-4 * step) * merit or trial_merit < tolerance**2:
                    break
            step *= 0.5
            if step < 1.0 / 64:
                if trial_evaluation is None:
                    raise _StepFailure("Newton steps close a gap")
                break
        y, evaluation, scaled, merit = trial, trial_evaluation, trial_scaled, trial_merit
        # Converged: the residual after a full, small update is below tolerance (in Newton's
        # quadratic range an update of 1e-2 of the scales leaves an error of ~1e-4 of that).
        if np.max(np.abs(scaled)) < tolerance and step == 1.0 and np.max(np.abs(update)) < 1e-2:
            return y, evaluation, iteration
    raise _StepFailure(
        f"Newton did not converge in {max_iterations} iterations (residual {np.max(np.abs(scaled)):.2g})"
    )


def _initial_state(system: CoupledSystem, inputs: StepInputs) -> NDArray:
    """A start for the steady-state Newton at TDC: films at ambient, the ring on its asperities and
    against the flank that the piston's acceleration presses it onto."""
    from scipy.optimize import brentq

    layout, geometry = system.layout, system.geometry
    y = np.zeros(layout.size)
    if layout.lcp:
        y[layout.slices["fill_upper"]] = y[layout.slices["fill_lower"]] = 1.0

    def radial_balance(h_r: float) -> float:
        load = 0.0
        for land in ("upper", "lower"):
            h = h_r + system.profile[land]
            load += system.land_grid[land].volumes @ system.mixed.contact_pressure(h)[0]
        return load - geometry.expander_load

    low, high = 1e-9, 1e-4
    if radial_balance(low) < 0:
        raise SolverFailure("the land contact curve cannot carry the expander load (smooth surface?)")
    y[layout.index("h_r")] = brentq(radial_balance, low, high, xtol=1e-13)
    axial = -geometry.mass * inputs.piston_acceleration  # the ring's weight in the piston frame
    weight_sum = geometry.flank_weight.sum()

    def flank_balance(gap: float) -> float:
        return weight_sum * float(system.groove_contact.contact_pressure(np.array([gap]))[0][0]) - abs(axial)

    if axial == 0:
        gap = geometry.clearance / 2
    elif flank_balance(1e-9) < 0:
        raise SolverFailure("the groove contact curve cannot carry the ring's inertia at TDC (smooth surface?)")
    else:
        gap = brentq(flank_balance, 1e-9, geometry.clearance / 2, xtol=1e-13)
    y[layout.index("z_g")] = geometry.clearance - gap if axial > 0 else gap
    return y


def _record(evaluation: Evaluation, inputs: StepInputs) -> dict[str, float]:
    return {
        **evaluation.outputs,
        "time": inputs.time,
        "crank_angle_deg": inputs.crank_angle_deg,
        "piston_speed": inputs.piston_speed,
    }


def _stored_totals(evaluation: Evaluation) -> NDArray:
    return np.array([evaluation.stored[name].sum() for name in ("upper", "lower")])


def simulate_cycle(case: SimulationCase, *, progress: Callable[[float], None] | None = None) -> CycleResult:
    """Simulate the ring over engine cycles until periodic; the result is the last cycle.

    ``progress``, if given, is called with the fraction of ``numerics.max_cycles`` done. A run
    that fails (a step below numerics.min_step_deg, the wall-clock limit, a gap that closes on
    a smooth surface) or does not become periodic returns ``converged = False`` with the reason.
    """
    from threadpoolctl import threadpool_limits

    from hifi_solver.mixed import groove_contact, mixed_lubrication

    started = time.perf_counter()
    try:
        geometry = RingGeometry.from_case(case, section_properties(case))
        system = CoupledSystem(case, geometry, mixed_lubrication(case), groove_contact(case))
        # One BLAS thread: the dense LU per Newton step is small, and threads only contend (and
        # results must not depend on where a design ran, DESIGN 5).
        with threadpool_limits(limits=1):
            return _integrate(system, started, progress)
    except SolverFailure as failure:
        return CycleResult.failed(
            case.numerics.output_points, str(failure), {"wall_time": time.perf_counter() - started}
        )


def _integrate(system: CoupledSystem, started: float, progress: Callable[[float], None] | None) -> CycleResult:
    case = system.case
    numerics = case.numerics
    layout, scales = system.layout, system.scales
    rigid_index = np.array([layout.index(name) for name in RIGID])
    film_names = ("upper", "lower", "flank_upper", "flank_lower")
    deadline = started + numerics.wall_time_limit
    seconds_per_degree = 1.0 / (6.0 * case.engine.speed_rpm)
    run = _Run()

    # Steady state at TDC: no storage terms, the ring at rest on its asperities and a flank.
    steady_inputs = system.inputs(0.0, (0.0,), (), dict.fromkeys(film_names, ()))
    try:
        y, evaluation, iterations = _newton(
            system, _initial_state(system, steady_inputs), steady_inputs, numerics.newton_tolerance,
            4 * numerics.newton_max_iterations,
        )  # fmt: skip
    except _StepFailure as failure:
        raise SolverFailure(f"no steady state at TDC: {failure}") from None
    run.newton += iterations
    history = [(0.0, y, evaluation)]  # accepted states, most recent last (3 kept)
    run.records.append(_record(evaluation, steady_inputs))

    stored_scale = np.array([case.ring.land_width_upper, case.ring.land_width_lower]) * scales.gap
    error_scale = np.concatenate([scales.unknowns[rigid_index], stored_scale])
    step_deg = min(0.01, numerics.max_step_deg)
    angle = 0.0
    # Without gas pressures the forcing (kinematics, liner temperature) repeats every revolution,
    # so periodicity is checked revolution by revolution and the cycle is the last two of them.
    period = CYCLE_DEG / 2 if not case.gas.crank_angle_deg else CYCLE_DEG
    per_cycle = round(CYCLE_DEG / period)
    max_periods = numerics.max_cycles * per_cycle
    period_metrics: list[dict[str, float]] = []
    period_starts = [0]
    rejected_last = False
    while True:
        period_end = (len(period_metrics) + 1) * period
        step_deg = min(step_deg, numerics.max_step_deg)
        remaining = period_end - angle
        # Land on the period's end without a sliver of a step: split what is left in two.
        step_deg = remaining if remaining <= step_deg else min(step_deg, max(remaining / 2, remaining - step_deg))
        if len(history) >= 2:
            step_deg = min(step_deg, MAX_STEP_RATIO * (history[-1][0] - history[-2][0]))
        if time.perf_counter() > deadline:
            raise SolverFailure(f"wall-clock limit of {numerics.wall_time_limit:g} s reached at {angle:.2f} deg")
        target = angle + step_deg
        previous = history[-1][0] - history[-2][0] if len(history) >= 2 else None
        weights = bdf_weights(step_deg * seconds_per_degree, previous * seconds_per_degree if previous else None)
        past = history[::-1][: len(weights) - 1]
        inputs = system.inputs(
            target, weights, tuple(state[1][rigid_index] for state in past),
            {name: tuple(state[2].stored[name] for state in past) for name in film_names},
        )  # fmt: skip
        predicted = _extrapolate(history, target)
        try:
            y_new, evaluation, iterations = _newton(
                system, predicted, inputs, numerics.newton_tolerance, numerics.newton_max_iterations
            )
        except _StepFailure as failure:
            run.rejected += 1
            run.failed_newton += 1
            rejected_last = True
            step_deg /= 4
            if step_deg < numerics.min_step_deg:
                raise SolverFailure(f"step below {numerics.min_step_deg:g} deg at {angle:.4f} deg: {failure}") from None
            continue
        run.newton += iterations
        estimate = np.concatenate([y_new[rigid_index] - predicted[rigid_index],
                                   _stored_totals(evaluation) - _predicted_stored(history, target)])  # fmt: skip
        # Local error ~ C |solution - predictor| with Milne's C = 2/11 for BDF2 and a quadratic
        # predictor (exact for constant steps; the step ratio stays within [0.2, 2]). The first
        # step (backward Euler from the steady state, 0.01 deg) has no predictor to compare with.
        error = float(np.max(np.abs(estimate) / error_scale)) * MILNE_BDF2 if len(history) >= 2 else 0.0
        factor = 0.9 * (numerics.step_tolerance / error) ** (1 / 3) if error > 0 else MAX_STEP_RATIO
        if error > numerics.step_tolerance:
            if step_deg <= numerics.min_step_deg:
                raise SolverFailure(
                    f"local error {error:.2g} above numerics.step_tolerance at the minimum step, at {angle:.4f} deg"
                )
            run.rejected += 1
            rejected_last = True
            step_deg = max(step_deg * max(0.2, factor), numerics.min_step_deg)
            continue
        run.steps += 1
        angle = target
        history = [*history[-2:], (angle, y_new, evaluation)]
        run.records.append(_record(evaluation, inputs))
        # No growth right after a rejection: the controller would otherwise oscillate.
        step_deg *= min(1.0 if rejected_last else MAX_STEP_RATIO, max(0.5, factor))
        rejected_last = False
        if angle >= period_end - 1e-9:
            angle = period_end
            period_metrics.append(_cycle_metrics(case, run.records[period_starts[-1] :]))
            period_starts.append(len(run.records) - 1)
            if progress is not None:
                progress(len(period_metrics) / max_periods)
            change = _periodicity_change(period_metrics)
            if (change < numerics.periodicity_tolerance and len(period_metrics) >= per_cycle) or len(
                period_metrics
            ) >= max_periods:
                break
    last = run.records[period_starts[-1 - per_cycle] :]
    metrics = _cycle_metrics(case, last)
    change = _periodicity_change(period_metrics)
    periodic = bool(change < numerics.periodicity_tolerance)
    cycles = len(period_metrics) / per_cycle
    diagnostics = {
        "cycles": cycles,
        "steps": float(run.steps),
        "rejected_steps": float(run.rejected),
        "failed_newton_steps": float(run.failed_newton),
        "newton_iterations": float(run.newton),
        "periodicity_error": change,
        "wall_time": time.perf_counter() - started,
        **{
            f"{kind}_error_{land}": metrics[f"{kind}_error_{land}"]
            for kind in ("mass_balance", "step_balance")
            for land in ("upper", "lower")
        },
    }
    reason = "" if periodic else f"not periodic after {cycles:g} cycles (change {change:.2g})"
    result = _result(case, last, metrics, diagnostics, periodic, reason)
    result.extra["step_angles"] = _column(last, "crank_angle_deg") - last[0]["crank_angle_deg"]
    return result


def _extrapolate(history, target: float) -> NDArray:
    """Polynomial extrapolation of the accepted states to ``target`` (quadratic with three points)."""
    angles = np.array([state[0] for state in history])
    states = np.array([state[1] for state in history])
    if len(history) == 1:
        return states[0].copy()
    return _lagrange(angles, states, target)


def _predicted_stored(history, target: float) -> NDArray:
    angles = np.array([state[0] for state in history])
    stored = np.array([_stored_totals(state[2]) for state in history])
    return stored[0] if len(history) == 1 else _lagrange(angles, stored, target)


def _lagrange(nodes: NDArray, values: NDArray, at: float) -> NDArray:
    result = np.zeros(values.shape[1:])
    for j, node in enumerate(nodes):
        basis = np.prod([(at - other) / (node - other) for k, other in enumerate(nodes) if k != j])
        result = result + basis * values[j]
    return result


def _trapezoid(values: NDArray, times: NDArray) -> float:
    return float(np.sum(0.5 * (values[1:] + values[:-1]) * np.diff(times)))


def _column(records: list[dict[str, float]], key: str) -> NDArray:
    return np.array([record[key] for record in records])


def _trailing_outflow(records: list[dict[str, float]]) -> NDArray:
    """|flux| leaving the trailing land at its trailing edge [m^2/s]: the upper land's top face on
    the down-stroke (U < 0, oil carried up past the ring), the lower land's bottom face on the up-stroke."""
    sliding = _column(records, "sliding_speed")
    upper = np.abs(_column(records, "flux_last_upper"))
    lower = np.abs(_column(records, "flux_first_lower"))
    return np.where(sliding < 0, upper, lower)


def _cycle_metrics(case: SimulationCase, records: list[dict[str, float]]) -> dict[str, float]:
    """Friction work, FMEP, MOFT, oil left and mass balance of one cycle, on the solver's steps."""
    engine = case.engine
    times = _column(records, "time")
    circumference = math.pi * engine.bore
    swept = math.pi / 4 * engine.bore**2 * engine.stroke
    sliding = _column(records, "sliding_speed")
    metrics: dict[str, float] = {}
    for part in ("friction", "viscous", "boundary"):
        work = -_trapezoid(_column(records, part) * circumference * sliding, times)
        metrics[f"work_{part}"] = work
    metrics["friction_work"] = metrics["work_friction"]
    metrics["fmep_total"] = metrics["work_friction"] / swept
    metrics["fmep_viscous"] = metrics["work_viscous"] / swept
    metrics["fmep_boundary"] = metrics["work_boundary"] / swept
    for land in ("upper", "lower"):
        moft = _column(records, f"moft_{land}")
        metrics[f"moft_min_{land}"] = float(moft.min())
        metrics[f"moft_mean_{land}"] = _trapezoid(moft, times) / (times[-1] - times[0])
        net_in = _trapezoid(_column(records, f"flux_first_{land}") - _column(records, f"flux_last_{land}"), times)
        through = _trapezoid(np.maximum(np.abs(_column(records, f"flux_first_{land}")),
                                        np.abs(_column(records, f"flux_last_{land}"))), times)  # fmt: skip
        stored = _column(records, f"stored_{land}")
        metrics[f"mass_balance_error_{land}"] = abs(net_in - (stored[-1] - stored[0])) / through
        # The same balance step by step with the time scheme's own weights (the Newton tolerance
        # bounds it), relative to the largest flux through the land's edges.
        edge_flux = np.maximum(
            np.abs(_column(records, f"flux_first_{land}")), np.abs(_column(records, f"flux_last_{land}"))
        )
        metrics[f"step_balance_error_{land}"] = float(
            np.max(np.abs(_column(records, f"balance_{land}"))) / edge_flux.max()
        )
    outflow = _trailing_outflow(records)
    for stroke, mask in (("downstroke", sliding < 0), ("upstroke", sliding > 0)):
        carried = _trapezoid(np.where(mask, outflow, 0.0), times)
        swept_length = _trapezoid(np.where(mask, np.abs(sliding), 0.0), times)
        metrics[f"oil_left_{stroke}"] = carried / swept_length
    metrics["contact_pressure_max"] = float(
        max(_column(records, "contact_max_upper").max(), _column(records, "contact_max_lower").max())
    )
    return metrics


def _periodicity_change(cycles: list[dict[str, float]]) -> float:
    """Largest relative change of friction work, MOFT (minimum and mean, both lands) and oil left between the
    last two periods."""
    if len(cycles) < 2:
        return math.inf
    last, before = cycles[-1], cycles[-2]
    keys = ("friction_work", "moft_min_upper", "moft_min_lower", "moft_mean_upper", "moft_mean_lower",
            "oil_left_downstroke", "oil_left_upstroke")  # fmt: skip
    return float(max(abs(last[k] - before[k]) / max(abs(last[k]), 1e-300) for k in keys))


def _result(case, records, metrics, diagnostics, converged: bool, reason: str) -> CycleResult:
    points = case.numerics.output_points
    start = records[0]["crank_angle_deg"]
    angles = _column(records, "crank_angle_deg") - start
    grid = np.linspace(0.0, CYCLE_DEG, points)
    circumference = math.pi * case.engine.bore

    def on_grid(values: NDArray) -> NDArray:
        return np.interp(grid, angles, values)

    sliding = _column(records, "sliding_speed")
    speed_floor = 0.01 * float(np.max(np.abs(_column(records, "piston_speed"))))
    oil = _trailing_outflow(records) / np.maximum(np.abs(sliding), 1e-300)
    oil_on_grid = on_grid(oil)
    oil_on_grid[np.abs(on_grid(sliding)) < speed_floor] = math.nan
    curves = {
        "crank_angle_deg": grid,
        "piston_speed": np.asarray(piston_speed(grid, case.engine)),
        "sliding_speed": on_grid(sliding),
        "moft_upper": on_grid(_column(records, "moft_upper")),
        "moft_lower": on_grid(_column(records, "moft_lower")),
        "friction_total": on_grid(_column(records, "friction")) * circumference,
        "friction_viscous": on_grid(_column(records, "viscous")) * circumference,
        "friction_boundary": on_grid(_column(records, "boundary")) * circumference,
        "twist": on_grid(_column(records, "phi")),
        "groove_position": on_grid(_column(records, "z_g")),
        "oil_left": oil_on_grid,
    }
    scalars = {key: value for key, value in metrics.items() if not key.startswith("work_")}
    for key in ("mass_balance_error_upper", "mass_balance_error_lower", "step_balance_error_upper",
                "step_balance_error_lower"):  # fmt: skip
        scalars.pop(key, None)
    return CycleResult(curves=curves, scalars=scalars, diagnostics=diagnostics, converged=converged, reason=reason)
