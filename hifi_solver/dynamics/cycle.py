"""The cycle solver: the coupled system of :mod:`hifi_solver.dynamics.coupled` stepped over engine cycles
until periodic (docs/model.md 3.9).

Time is variable-step BDF2 (backward Euler on the first step), the step ratio capped at 2, the
local error estimated from the difference between the solution and a quadratic predictor on the
ring's degrees of freedom and the stored film volumes. Each step is one compiled Newton solve
(:meth:`CoupledSystem.solve`). The run starts at TDC from the steady state (films at rest, the
ring on its asperities and a flank) and goes on period by period: a revolution when there are no
gas pressures (the forcing then repeats every revolution), else a 720 deg cycle. The start-up
period is never reported. The run is periodic when, between the last two periods, the ring's
state at the period boundary (rigid unknowns and stored film volumes, relative to their scales),
the friction work and both oil-left figures change by less than ``numerics.periodicity_tolerance``;
the result is the last 720 deg.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from hifi_solver import outputs
from hifi_solver.case import SimulationCase
from hifi_solver.dynamics.coupled import RIGID, CoupledSystem, History, Solution, StepFailure, StepInputs
from hifi_solver.dynamics.metrics import StepRecord, columns, cycle_metrics, cycle_result
from hifi_solver.dynamics.ring import RingGeometry, section_properties
from hifi_solver.engine.kinematics import CYCLE_DEG
from hifi_solver.integration import MAX_STEP_RATIO, bdf_weights
from hifi_solver.results import CycleResult

if TYPE_CHECKING:
    from hifi_solver.dynamics.tangent import Shadows
    from hifi_solver.structure.section import SectionModel

__all__ = ["RIGID", "CoupledSystem", "SolverFailure", "prepare", "run_cycle", "simulate_cycle"]

MILNE_BDF2 = 2.0 / 11.0  # local error of BDF2 over its difference from a quadratic predictor
FIRST_STEP_DEG = 0.01  # [deg] backward Euler from a period's start state: its error is negligible
# A replayed step (the step angles of the period before, see _integrate) stands while its local
# error is within this factor of numerics.step_tolerance: it was accepted one period earlier on a
# solution that has changed by less than the periodicity tolerance since, so its error is the
# same to that order; a strict threshold would redraw the grid on noise.
REPLAY_SLACK = 2.0


class SolverFailure(RuntimeError):
    """The run cannot go on (step size below its minimum, wall-clock limit, a closed gap)."""


class WallClockLimit(SolverFailure):
    """The run reached numerics.wall_time_limit."""


def simulate_cycle(
    case: SimulationCase,
    *,
    progress: Callable[[float], None] | None = None,
    section: SectionModel | None = None,
    sensitivities: Sequence[str] | None = None,
) -> CycleResult:
    """Simulate the ring over engine cycles until periodic; the result is the last cycle.

    ``progress``, if given, is called with the fraction of the largest number of periods done.
    ``section``: the ring's structural model, in place of the finite element model of the case's
    cross section (:func:`hifi_solver.structure.section.section_model`), e.g. one from another FE code. A
    run that fails (a step below numerics.min_step_deg, the wall-clock limit, a gap that closes
    on a smooth surface) or does not become periodic returns ``converged = False`` with the reason.
    ``sensitivities``: case fields (dotted paths, e.g. a design space's ``paths``) whose
    derivatives of every summary scalar the result carries (``result.sensitivities``), by the
    run's tangent (:mod:`hifi_solver.dynamics.tangent`); the run itself is the same to the bit. Raises
    ValueError for a field that cannot be differentiated (:func:`hifi_solver.field_steps.check_paths`).
    """
    started = time.perf_counter()
    try:
        return run_cycle(case, section=section, progress=progress, sensitivities=sensitivities)[0]
    except SolverFailure as failure:
        return CycleResult.failed(case.numerics.output_points, str(failure),
                                  {"wall_time": time.perf_counter() - started},
                                  timed_out=isinstance(failure, WallClockLimit))  # fmt: skip


def run_cycle(
    case: SimulationCase,
    *,
    section: SectionModel | None = None,
    grid: Sequence[float] | None = None,
    progress: Callable[[float], None] | None = None,
    sensitivities: Sequence[str] | None = None,
    sensitivity_step: float | None = None,
) -> tuple[CycleResult, list[float]]:
    """:func:`simulate_cycle`'s run, and its accepted step angles [deg] (every period's, the
    start-up's included); raises SolverFailure where simulate_cycle returns a failed result.

    ``grid``: the accepted angles of an earlier run of the case's periods, taken as they are (no
    step control; a Newton failure at one of them ends the run) and ending where they end: the
    discrete solution on one fixed grid, smooth in the case's fields (hifi_solver.dynamics.sensitivity).
    ``sensitivities`` as for simulate_cycle, ``sensitivity_step`` the tangent's relative step
    (default hifi_solver.dynamics.tangent.TANGENT_RELATIVE_STEP).
    """
    from hifi_solver.surface.mixed import groove_contact, mixed_lubrication
    from hifi_solver.threads import one_thread

    started = time.perf_counter()
    # One BLAS thread for everything a solve computes, the section's eigenvectors included:
    # results must not depend on where a design ran (docs/model.md 5), and small problems only contend.
    with one_thread():
        model, section_fe = section, None
        if sensitivities is not None and model is None:  # the tangent moves the case's own FE model
            from hifi_solver.structure.section import reads_field, section_and_model, section_model

            if any(reads_field(path) for path in sensitivities):
                section_fe, model = section_and_model(case)
            else:  # no field moves the section: its model alone, from the cache where it is there
                model = section_model(case)
        geometry = RingGeometry.from_case(case, section_properties(case, model))
        system = CoupledSystem(case, geometry, mixed_lubrication(case), groove_contact(case))
        shadows = None
        if sensitivities is not None:
            from hifi_solver.dynamics.tangent import shadows_of

            shadows = shadows_of(case, system, sensitivities, model, section_fe, relative_step=sensitivity_step)
        return _integrate(system, started, progress, grid, shadows)


# -- the section and surfaces of a case ---------------------------------------------------------------


def prepare(case: SimulationCase) -> None:
    """Fill the caches that a solve of ``case`` reads: its section model, its surface tables and
    the compiled kernels (compiled on the first call in a fresh environment, loaded after), by
    solving it once for a single cycle after the start-up period (its result is not needed)."""
    simulate_cycle(case.replace(**{"numerics.max_cycles": 1}))


# -- time integration -------------------------------------------------------------------------------


class _History:
    """The last accepted states (at most three, most recent last), in preallocated buffers.

    :meth:`CoupledSystem.step` reads them as one :class:`History` of consecutive rows: C-contiguous
    slices, so the compiled step's argument types stay those of ``CoupledSystem.compile``. The
    rows are a window that moves down the buffers, one row per accepted step, and moves back to
    the top when it reaches the bottom: a step writes its solution into one row instead of
    stacking four new arrays (or shifting three rows up). Buffers: angles (R,) [deg], unknowns
    (R, size), the interior stored volumes (R, 2n + 2m) and their land totals (R, 2).
    """

    ROWS = 64  # a copy back to the top every ROWS - 2 steps

    def __init__(self, size: int, stored: int) -> None:
        self.angles = np.zeros(self.ROWS)
        self.states = np.zeros((self.ROWS, size))
        self.stored = np.zeros((self.ROWS, stored))
        self.totals = np.zeros((self.ROWS, 2))
        self.first = 0  # the window's rows: first, ..., first + count - 1
        self.count = 0
        self.angle_list: list[float] = []  # the window's angles again, as floats for the step control
        self.view = self._window()

    def push(self, angle: float, solution: Solution, totals: NDArray) -> None:
        """Append an accepted state, dropping the oldest of three."""
        if self.count == 3:
            self.first += 1
            del self.angle_list[0]
        else:
            self.count += 1
        if self.first + self.count > self.ROWS:  # back to the top, with the two states kept
            self._move_to_top(self.count - 1)
        row = self.first + self.count - 1
        self.angles[row] = angle
        self.states[row] = solution.y
        self.stored[row] = solution.stored
        self.totals[row] = totals
        self.angle_list.append(angle)
        self.view = self._window()

    def keep_last(self) -> None:
        """Keep only the most recent state (a period's start)."""
        self.first += self.count - 1
        self.count = 1
        self.angle_list = self.angle_list[-1:]
        self.view = self._window()

    def _move_to_top(self, kept: int) -> None:
        """Copy the window's last ``kept`` rows to the top of the buffers, where the window restarts."""
        last = self.first + kept
        for buffer in (self.angles, self.states, self.stored, self.totals):
            buffer[:kept] = buffer[self.first : last]
        self.first = 0

    def _window(self) -> History:
        rows = slice(self.first, self.first + self.count)
        return History(self.angles[rows], self.states[rows], self.stored[rows], self.totals[rows])

    def boundary_state(self, rigid_index: NDArray) -> NDArray:
        """The rigid unknowns and the stored land volumes of the most recent state."""
        row = self.first + self.count - 1
        return np.concatenate([self.states[row, rigid_index], self.totals[row]])


@dataclass
class _Run:
    """Mutable bookkeeping of one simulation."""

    steps: int = 0
    rejected: int = 0
    failed_newton: int = 0
    newton: int = 0
    records: list[StepRecord] = field(default_factory=list)


def _integrate(system: CoupledSystem, started: float, progress: Callable[[float], None] | None,
               grid: Sequence[float] | None = None, shadows: Shadows | None = None
               ) -> tuple[CycleResult, list[float]]:  # fmt: skip
    """The run and its accepted step angles [deg], on ``grid`` if given (see :func:`run_cycle`),
    with the ``shadows`` of the tangent carried along if given (hifi_solver.dynamics.tangent)."""
    case = system.case
    numerics = case.numerics
    layout, scales = system.layout, system.scales
    rigid_index = np.array([layout.index(name) for name in RIGID])
    deadline = started + numerics.wall_time_limit
    seconds_per_degree = 1.0 / (6.0 * case.engine.speed_rpm)
    run = _Run()
    plateau = system.mixed.plateau_height
    history = _steady_start(system, shadows, run)
    stored_scale = np.array([case.ring.land_width_upper, case.ring.land_width_lower]) * scales.gap
    error_scale = np.concatenate([scales.unknowns[rigid_index], stored_scale])
    if system.data.inertia == 0.0:  # a quasi-static twist: omega is phi's rate, not a state, and may jump
        error_scale[RIGID.index("omega")] = math.inf
    angle = 0.0
    # Without gas pressures the forcing (kinematics, liner temperature) repeats every revolution,
    # so periodicity is checked revolution by revolution and the cycle is the last two of them.
    period = CYCLE_DEG / 2 if not case.gas.crank_angle_deg else CYCLE_DEG
    per_cycle = round(CYCLE_DEG / period)
    max_periods = 1 + numerics.max_cycles * per_cycle  # the start-up period, then the cycles
    periods = _Periods(per_cycle, error_scale, history.boundary_state(rigid_index))
    control = _StepControl(numerics, grid)
    taken: list[float] = []
    while True:
        period_start = len(periods.metrics) * period
        period_end = period_start + period
        target = control.target(angle, period_start, period_end, history, taken)
        if time.perf_counter() > deadline:
            raise WallClockLimit(f"wall-clock limit of {numerics.wall_time_limit:g} s reached at {angle:.2f} deg")
        previous = history.angle_list[-1] - history.angle_list[-2] if history.count >= 2 else None
        dt_previous = previous * seconds_per_degree if previous else None
        weights = np.array(bdf_weights(control.step_deg * seconds_per_degree, dt_previous))
        try:
            solution, totals, error, speed = system.step(
                weights, history.view, target, numerics.newton_tolerance, numerics.newton_max_iterations,
                error_scale,
            )  # fmt: skip
        except StepFailure as failure:
            control.failed(angle, failure)
            run.rejected += 1
            run.failed_newton += 1
            continue
        run.newton += solution.iterations
        # Local error ~ C |solution - predictor| with Milne's C = 2/11 for BDF2 and a quadratic
        # predictor (exact for constant steps; the step ratio stays within [0.2, 2]). The first
        # step of a period (backward Euler, FIRST_STEP_DEG) has no predictor to compare with.
        if not control.accepts(error * MILNE_BDF2 if history.count >= 2 else 0.0, angle):
            run.rejected += 1
            continue
        run.steps += 1
        angle = target
        taken.append(angle)
        if shadows is not None:
            shadows.advance(weights, history.view, target, solution.y)
        history.push(angle, solution, totals)
        control.advance(angle - period_start)
        run.records.append(_record(angle * seconds_per_degree, angle, speed, solution))
        if angle >= period_end - 1e-9:
            angle = period_end
            periods.close(cycle_metrics(case, columns(run.records[periods.starts[-1] :]), plateau),
                          history.boundary_state(rigid_index), len(run.records) - 1)  # fmt: skip
            # Each period starts afresh from its boundary state (backward Euler, the first step):
            # see _StepControl.new_period.
            history.keep_last()
            if shadows is not None:
                shadows.new_period()
            control.new_period(period, len(periods.metrics))
            if progress is not None:
                progress(len(periods.metrics) / max_periods)
            if grid is not None:
                if len(taken) == len(grid):
                    break
            elif periods.change < numerics.periodicity_tolerance or len(periods.metrics) >= max_periods:
                break
    return _outcome(system, run, periods, started, shadows), taken


def _steady_start(system: CoupledSystem, shadows: Shadows | None, run: _Run) -> _History:
    """The steady state at TDC (no storage terms, the ring at rest on its asperities and a flank),
    recorded in ``run`` and started in ``shadows``: the history a run steps from."""
    layout, numerics = system.layout, system.case.numerics
    steady = system.inputs(0.0, (0.0,), (), ())
    try:
        solution = system.solve(_initial_state(system, steady), system.step_data(steady), numerics.newton_tolerance,
                                4 * numerics.newton_max_iterations)  # fmt: skip
    except StepFailure as failure:
        raise SolverFailure(f"no steady state at TDC: {failure}") from None
    run.newton += solution.iterations
    if shadows is not None:
        shadows.start(system.step_data(steady), solution.y)
    history = _History(layout.size, 2 * layout.land_interior + 2 * layout.flank_interior)
    history.push(0.0, solution, _stored_totals(system, solution))
    run.records.append(_record(0.0, 0.0, steady.piston_speed, solution))
    return history


def _outcome(system: CoupledSystem, run: _Run, periods: _Periods, started: float, shadows: Shadows | None
             ) -> CycleResult:  # fmt: skip
    """The CycleResult of a finished run: the last cycle's figures and curves, the diagnostics and,
    with ``shadows``, the sensitivities."""
    case, plateau, per_cycle = system.case, system.mixed.plateau_height, periods.per_cycle
    steps = columns(run.records[periods.starts[-1 - per_cycle] :])
    metrics = cycle_metrics(case, steps, plateau)
    change = periods.change
    periodic = bool(change < case.numerics.periodicity_tolerance)
    cycles = len(periods.metrics) / per_cycle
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
    result = cycle_result(case, steps, metrics, diagnostics, periodic, reason, plateau)
    if shadows is not None:
        sensitivities = shadows.sensitivities(metrics, periods.starts[-1 - per_cycle], len(run.records),
                                              periods.metrics, periods.starts, plateau)  # fmt: skip
        result = dataclasses.replace(result, sensitivities=sensitivities)
    return result


class _StepControl:
    """The step controller of a run (docs/model.md 3.9): the size of the next step ``step_deg``,
    growth and rejection by the local error, and, once the start-up period is over, the replay of
    the period before's step angles. On a given ``grid`` it takes the grid's steps and judges none."""

    def __init__(self, numerics: Any, grid: Sequence[float] | None) -> None:
        self.numerics, self.grid = numerics, grid
        self.step_deg = FIRST_STEP_DEG
        # The step angles of the last period (offsets from its start), replayed by the next periods.
        self.template: list[float] = []
        self.offsets = [0.0]
        self.replay = False
        self.rejected_last = False
        self._factor = MAX_STEP_RATIO

    def target(self, angle: float, period_start: float, period_end: float, history: _History,
               taken: Sequence[float]) -> float:  # fmt: skip
        """The angle [deg] of the next step from ``angle``, whose size becomes ``step_deg``."""
        if self.grid is not None:
            if len(taken) == len(self.grid):
                raise SolverFailure(f"the step grid ends at {angle:.4f} deg, inside a period")
            target = self.grid[len(taken)]
            self.step_deg = target - angle
            return target
        if self.replay:
            target = period_start + self.template[len(self.offsets)]
            self.step_deg = target - angle
            return target
        step_deg = min(self.step_deg, self.numerics.max_step_deg)
        remaining = period_end - angle
        # Land on the period's end without a sliver of a step: split what is left in two.
        step_deg = remaining if remaining <= step_deg else min(step_deg, max(remaining / 2, remaining - step_deg))
        if history.count >= 2:
            step_deg = min(step_deg, MAX_STEP_RATIO * (history.angle_list[-1] - history.angle_list[-2]))
        self.step_deg = step_deg
        return angle + step_deg

    def failed(self, angle: float, failure: StepFailure) -> None:
        """Newton failed on the step from ``angle``: a quarter of it next (SolverFailure on a grid or
        below the least step)."""
        if self.grid is not None:
            raise SolverFailure(f"a step of the given grid failed at {angle:.4f} deg: {failure}") from None
        self.rejected_last, self.replay = True, False
        self.step_deg /= 4
        if self.step_deg < self.numerics.min_step_deg:
            raise SolverFailure(
                f"step below {self.numerics.min_step_deg:g} deg at {angle:.4f} deg: {failure}"
            ) from None

    def accepts(self, error: float, angle: float) -> bool:
        """Whether the step from ``angle`` of local ``error`` (relative to numerics.step_tolerance's
        scales) is kept; a rejected step is retried smaller (SolverFailure at the least step)."""
        tolerance = self.numerics.step_tolerance
        self._factor = 0.9 * (tolerance / error) ** (1 / 3) if error > 0 else MAX_STEP_RATIO
        if self.grid is not None or error <= tolerance * (REPLAY_SLACK if self.replay else 1.0):
            return True
        if self.step_deg <= self.numerics.min_step_deg:
            raise SolverFailure(
                f"local error {error:.2g} above numerics.step_tolerance at the minimum step, at {angle:.4f} deg"
            )
        self.rejected_last, self.replay = True, False
        self.step_deg = max(self.step_deg * max(0.2, self._factor), self.numerics.min_step_deg)
        return False

    def advance(self, offset: float) -> None:
        """A step was kept, ending ``offset`` [deg] into its period: the next one's size."""
        self.offsets.append(offset)
        # No growth right after a rejection: the controller would otherwise oscillate.
        self.step_deg *= min(1.0 if self.rejected_last else MAX_STEP_RATIO, max(0.5, self._factor))
        self.rejected_last = False

    def new_period(self, period: float, periods_done: int) -> None:
        """A period of ``period`` [deg] has ended, ``periods_done`` in all. The next starts afresh
        with backward Euler and, once the start-up period is over, on the step angles of the period
        before: the discrete map over a period is then one smooth function of the boundary state,
        whose fixed point the periods approach geometrically, rather than a new draw of
        step-control decisions each period (a step accepted at 0.999 of the tolerance in one period
        and rejected at 1.001 in the next makes periods differ by the local error)."""
        self.step_deg = FIRST_STEP_DEG
        self.template, self.offsets = self.offsets, [0.0]
        self.template[-1] = period
        self.replay = periods_done >= 2


class _Periods:
    """The periods a run has completed, and how much the last one changed from the one before.

    The change is the largest of: the ring's state at the period boundary (rigid unknowns and
    stored land film volumes, each relative to its scale), and the relative changes of the
    periodic scalars of hifi_solver.outputs (the friction work and both oil-left figures).
    """

    def __init__(self, per_cycle: int, state_scale: NDArray, initial_state: NDArray) -> None:
        self.per_cycle = per_cycle
        self.state_scale = state_scale
        self.metrics: list[dict[str, float]] = []
        self.states = [initial_state]
        self.starts = [0]  # record index where each period starts

    def close(self, metrics: dict[str, float], state: NDArray, next_start: int) -> None:
        self.metrics.append(metrics)
        self.states.append(state)
        self.starts.append(next_start)

    @property
    def change(self) -> float:
        """The change between the last two periods; infinite while the reported cycle (the last
        ``per_cycle`` periods) would include the start-up period."""
        if len(self.metrics) < self.per_cycle + 1:
            return math.inf
        last, before = self.metrics[-1], self.metrics[-2]
        state = float(np.max(np.abs(self.states[-1] - self.states[-2]) / self.state_scale))
        keys = [output.name for output in outputs.scalars(periodic=True)]
        return max(state, *(abs(last[k] - before[k]) / max(abs(last[k]), 1e-300) for k in keys))


def _stored_totals(system: CoupledSystem, solution: Solution) -> NDArray:
    n = system.layout.land_interior
    return np.array([solution.stored[:n].sum(), solution.stored[n : 2 * n].sum()])


def _record(time_s: float, crank_angle_deg: float, piston_speed: float, solution: Solution) -> StepRecord:
    return StepRecord(time_s, crank_angle_deg, piston_speed, *solution.outputs.tolist())


def _initial_state(system: CoupledSystem, inputs: StepInputs) -> NDArray:
    """A start for the steady-state Newton at TDC: films at ambient, the ring on its asperities and
    against the flank that the piston's acceleration presses it onto."""
    from scipy.optimize import brentq

    layout, geometry = system.layout, system.geometry
    y = np.zeros(layout.size)
    if layout.lcp:
        y[layout.slices["fill_upper"]] = y[layout.slices["fill_lower"]] = 1.0

    at_rest = np.zeros(layout.modes)

    def radial_balance(h_r: float) -> float:
        gaps = dict(zip(("upper", "lower"), geometry.land_gaps(h_r, 0.0, at_rest), strict=True))
        load = sum(system.land_grid[land].volumes @ system.mixed.contact_pressure(h)[0] for land, h in gaps.items())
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
