"""Forward (tangent-linear) design sensitivities of a cycle run (docs/model.md 3.9.8).

For each case field x_k of a run, a *shadow* of the run: its states moved along the tangent
dy/dx_k by a small step h_k, carried through every accepted step of the run (the start-up
period included), beside the run and on its step angles. At each step, with the Jacobian J of
the step's residual R at its solution y (factorised once for all fields):

    J dy_k = -(R_k(y) - R(y)) / h_k,

where R_k is the step's residual for the system at x_k + h_k, its BDF histories taken from the
shadow's own past states: the change of R over h_k is its derivative with respect to the field
and to the past states along their tangents (a forward difference at a fixed y, error O(h_k);
subtracting R(y) cancels y's own Newton residual). R_k(y) takes the land films' surface curves to
first order from the run's at y (hifi_solver.dynamics.coupled._evaluate_near: the field moves the gaps by
O(h_k), so the error is O(h_k^2)), whose exponentials are then paid once a step, not once a field;
the fields that leave the engine as it is share one forcing, and one pass over the factors solves
every field's update. The shadow's outputs and stored volumes are
those of the moved solution y + h_k dy_k to first order: the field's at y plus the run's output
Jacobian at y times h_k dy_k (hifi_solver.dynamics.coupled._output_jacobian; NaN for the outputs no cycle
scalar reads). A summary scalar's derivative is then the difference
of the cycle metrics of the shadow's steps and the run's, over h_k: exact for the integrals up to
O(h_k), and a minimum or maximum over the cycle is taken at its step.

The steady state at TDC starts every shadow (its own tangent, by the same update), and each
period starts from the shadow's last state as the run does from its own: the tangent of the
periodic orbit converges with the state, period by period (``Sensitivities.periodicity``).

A field the section model reads moves the section by a forward difference of the FE model on the
base design's mesh moved onto the new profile, solved by the base section's factors
(hifi_solver.structure.section.build_section's ``reference``, relative step SECTION_RELATIVE_STEP), scaled
down to h_k; the surface tables do not move (such fields are refused,
hifi_solver.field_steps.check_paths).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hifi_solver import outputs
from hifi_solver._numba_cache import compile_notice
from hifi_solver.dynamics.coupled import (
    OK,
    CoupledSystem,
    History,
    _linearisation,
    _shadow,
    _tangent_step,
)
from hifi_solver.dynamics.metrics import StepRecord, cycle_metrics
from hifi_solver.field_steps import check_paths, field_step
from hifi_solver.results import Sensitivities

__all__ = ["SECTION_RELATIVE_STEP", "TANGENT_RELATIVE_STEP", "Shadows", "shadows_of"]

# h_k over |x_k|: the shadow's error is ~ h_k times the output's curvature over its slope, and
# its round-off ~1e-16 of the residual's terms over h_k. Where the slope is near zero the first
# matters: the default ring is symmetric in ring.land_offset (at 0), where forward differences
# at 1e-6 are 1 % off the central ones and at 1e-8 3e-4 (docs/benchmarks/sensitivities).
TANGENT_RELATIVE_STEP = 1e-8
# The section's forward difference: its error ~ this step (1e-4 gave 1e-4 of d FMEP / d radial
# width) against the round-off of a moved mesh (K_phi to ~2e-11 relative, so ~2e-6 here). Solved
# by the base's factors the moved section differs from its own factorisation's by ~3e-11
# (tests/hifi_solver/structure/test_section.py), the same round-off.
SECTION_RELATIVE_STEP = 1e-5


class Shadows:
    """The first-order shadows of one run, one per case field (module docstring).

    ``base``: the run's system; ``systems``: the system of each field at x_k + h_k (same layout),
    ``steps``: h_k [field unit]. The run calls :meth:`start` at its steady state, :meth:`advance`
    at each accepted step before it stores the step, and :meth:`new_period` where a period starts.
    A shadow whose update fails (a gap closes at the moved state, a singular Jacobian) stops, its
    reason in ``failures``.
    """

    def __init__(self, base: CoupledSystem, systems: Sequence[CoupledSystem], paths: Sequence[str],
                 steps: Sequence[float]) -> None:  # fmt: skip
        self.base = base
        self.systems = list(systems)
        self.paths = list(paths)
        self.steps = list(steps)
        # |x_k| (the ring height for a length at 0), the scale of a field's periodicity measure
        self.scales = [field_step(base.case, path, 1.0) for path in self.paths]
        count, size = len(self.systems), base.layout.size
        stored = 2 * base.layout.land_interior + 2 * base.layout.flank_interior
        # The last three states of every shadow, most recent last: (fields, rows, ...) C arrays,
        # so each field's (rows, ...) block is what the compiled step reads.
        self.states = np.zeros((count, 0, size))
        self.stored = np.zeros((count, 0, stored))
        # Time runs at each field's own speed (engine.speed_rpm moves it): the BDF weights of a
        # step of fixed crank angle scale with the speed.
        speeds = np.array([system.case.engine.speed_rpm for system in self.systems])
        self.speed_ratio = speeds / base.case.engine.speed_rpm
        self.seconds_per_degree = 1.0 / (6.0 * speeds)
        # What the shadows record of each step: its angle [deg], and for each field the piston
        # speed (p,) and the outputs (p, OUTPUT_COUNT) (hifi_solver.dynamics.metrics.StepRecord's fields).
        self.angles: list[float] = []
        self.speeds: list[NDArray] = []
        self.outputs: list[NDArray] = []
        # The compiled step reads the systems as typed lists, one type for any number of fields.
        from numba.typed import List

        self._datas = List([system.data for system in self.systems])
        self._engines = List([system.engine for system in self.systems])
        # The fields that leave the engine as it is (a ring load, a land opening) share one forcing.
        self._same_engine = np.array([_equal(system.engine, base.engine) for system in self.systems])
        self.failures: dict[str, str] = {}
        self._stepped = False  # advance() has been called (its first call compiles)

    def start(self, step: Any, y: NDArray) -> None:
        """The shadows of the steady state y at TDC, whose step inputs (no history) are ``step``."""
        # The first calls compile (or load) the tangent's compiled functions: say so if it takes long.
        with compile_notice(_tangent_step._cache.cache_path):
            self._start(step, y)

    def _start(self, step: Any, y: NDArray) -> None:
        linear = _linearisation(self.base.data, step, y)
        self._check(linear.status, "the steady state")
        count = len(self.systems)
        status, speeds = np.zeros(count, dtype=np.int64), np.empty(count)
        moved, values, stored = np.empty((count, y.size)), [], np.empty((count, self.stored.shape[2]))
        for k, system in enumerate(self.systems):
            steady = system.step_data(system.inputs(0.0, (0.0,), (), ()))
            status[k], moved[k], outputs_k, stored[k] = _shadow(system.data, steady, y, linear)
            values.append(outputs_k)
            speeds[k] = steady.forcing.piston_speed
        self.states, self.stored = np.ascontiguousarray(moved[:, None]), np.ascontiguousarray(stored[:, None])
        self._record(status, np.array(values), speeds, 0.0)

    def advance(self, weights: NDArray, history: History, target: float, y: NDArray) -> None:
        """The shadows of the solution y of the BDF step to ``target`` [deg] from ``history``."""
        # The first step compiles (or loads) the compiled step of all fields.
        first = contextlib.nullcontext() if self._stepped else compile_notice(_tangent_step._cache.cache_path)
        self._stepped = True
        base = self.base
        with first:
            linear_status, status, values, speeds, self.states, self.stored = _tangent_step(
                base.data, base.engine, self._datas, self._engines, self._same_engine, weights, self.speed_ratio,
                history.states, history.stored, self.states, self.stored, float(target), y,
            )  # fmt: skip
        self._check(linear_status, f"the step to {target:.4f} deg")
        self._record(status, values, speeds, target)

    def new_period(self) -> None:
        """A period starts: each shadow keeps only its last state, as the run does."""
        self.states = np.ascontiguousarray(self.states[:, -1:])
        self.stored = np.ascontiguousarray(self.stored[:, -1:])

    def derivatives(self, metrics: dict[str, float], first: int, last: int, plateau_height: float,
                    names: Sequence[str]) -> dict[str, dict[str, float]]:  # fmt: skip
        """{path: {name: d metric / d field}} of the run's cycle metrics ``metrics`` of its
        records first, ..., last - 1 (hifi_solver.dynamics.metrics.cycle_metrics), by the same metrics of
        the shadows' records; NaN for a failed shadow."""
        result = {}
        for k, (system, path, step) in enumerate(zip(self.systems, self.paths, self.steps, strict=True)):
            if path in self.failures:
                result[path] = dict.fromkeys(names, math.nan)
                continue
            moved = cycle_metrics(system.case, self._columns(k, first, last), plateau_height)
            result[path] = {name: (moved[name] - metrics[name]) / step for name in names}
        return result

    def sensitivities(self, metrics: dict[str, float], first: int, last: int,
                      period_metrics: Sequence[dict[str, float]], period_starts: Sequence[int],
                      plateau_height: float) -> Sensitivities:  # fmt: skip
        """The :class:`Sensitivities` of the run's scalars ``metrics`` over its records first, ...,
        last - 1 (the reported cycle). ``period_metrics`` and ``period_starts``: the metrics of
        each period and the index of its first record (hifi_solver.dynamics.cycle's periods), from which
        the tangent's periodicity: the largest change, between the last two periods, of the
        derivatives of the periodic scalars times the field's scale |x| over the scalar."""
        names = outputs.scalar_names()
        derivatives = self.derivatives(metrics, first, last, plateau_height, names)
        periodicity = dict.fromkeys(self.paths, math.inf)
        if len(period_metrics) >= 2:
            periodic = [output.name for output in outputs.scalars(periodic=True)]
            starts = period_starts
            now = self.derivatives(period_metrics[-1], starts[-2], starts[-1] + 1, plateau_height, periodic)
            before = self.derivatives(period_metrics[-2], starts[-3], starts[-2] + 1, plateau_height, periodic)
            value = period_metrics[-1]
            periodicity = {
                path: max(abs(now[path][name] - before[path][name]) * scale / max(abs(value[name]), 1e-300)
                          for name in periodic)
                for path, scale in zip(self.paths, self.scales, strict=True)
            }  # fmt: skip
        return Sensitivities(
            values={name: metrics[name] for name in names},
            derivatives=derivatives,
            steps=dict(zip(self.paths, self.steps, strict=True)),
            grid_steps=last - 1,
            failures=dict(self.failures),
            periodicity=periodicity,
            method="the run's tangent, carried through its steps (hifi_solver.dynamics.tangent)",
        )

    # -- internals ---------------------------------------------------------------------------

    def _check(self, status: int, where: str) -> None:
        if status != OK:
            for path in self.paths:
                self.failures.setdefault(path, f"the run's Jacobian failed at {where}")

    def _record(self, status: NDArray, values: NDArray, speeds: NDArray, angle: float) -> None:
        """Record each shadow's outputs (p, OUTPUT_COUNT) and piston speed (p,) at ``angle`` [deg],
        and the first failure of each whose ``status`` (p,) says so (its states are kept by
        :meth:`start` and the compiled step, hifi_solver.dynamics.coupled._tangent_step)."""
        if np.any(status != OK):
            for k, path in enumerate(self.paths):
                if status[k] != OK and path not in self.failures:
                    self.failures[path] = f"the shadow's update failed at {angle:.4f} deg (status {status[k]})"
        self.angles.append(angle)
        self.speeds.append(speeds)
        self.outputs.append(values)

    def _columns(self, k: int, first: int, last: int) -> StepRecord:
        """Field k's records first, ..., last - 1 as one StepRecord of arrays (as metrics.columns)."""
        angles = np.array(self.angles[first:last])
        values = np.array([row[k] for row in self.outputs[first:last]])
        speeds = np.array([row[k] for row in self.speeds[first:last]])
        return StepRecord(angles * self.seconds_per_degree[k], angles, speeds, *values.T)


def _equal(first: tuple, second: tuple) -> bool:
    """Whether two NamedTuples of numbers and arrays hold the same values (NaN equal to NaN)."""
    return all(np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True) for a, b in zip(first, second, strict=True))


def shadows_of(case: Any, system: CoupledSystem, paths: Sequence[str], section_model: Any, section: Any = None, *,
               relative_step: float | None = None) -> Shadows:  # fmt: skip
    """The :class:`Shadows` of a run of ``case`` by ``system``, whose SectionModel is
    ``section_model``, that of the FE section ``section`` (hifi_solver.structure.section.section_and_model;
    None: the user's model, not the case's FE model), for the case fields ``paths`` (checked by
    hifi_solver.field_steps.check_paths: ValueError), each at ``relative_step`` (default
    TANGENT_RELATIVE_STEP) of its value (hifi_solver.field_steps.field_step)."""
    steps = check_paths(case, paths, TANGENT_RELATIVE_STEP if relative_step is None else relative_step)
    systems = shadow_systems(case, system, list(steps), list(steps.values()), section_model, section)
    return Shadows(system, systems, list(steps), list(steps.values()))


def shadow_systems(case: Any, base: CoupledSystem, paths: Sequence[str], steps: Sequence[float],
                   section_model: Any, section: Any = None) -> list[CoupledSystem]:  # fmt: skip
    """The system of ``case`` at each field x_k + h_k (``steps``), the base run's ``base`` and its
    SectionModel ``section_model`` given, that of the FE section ``section``: the section moved
    by a forward difference on its own mesh and factors (module docstring), its modes' signs kept
    those of the base. ValueError for a field the section reads when ``section`` is None (a
    user's model, of another FE code, cannot be moved here)."""
    from hifi_solver.dynamics.ring import RingGeometry, section_properties
    from hifi_solver.structure.section import build_section, model_from_section, reads_field
    from hifi_solver.surface.mixed import groove_contact, mixed_lubrication

    mesh_size = section_model.mesh_size
    base_arrays = section_model.to_arrays()
    base_shapes = base.geometry.section.mode_shapes
    systems = []
    for path, step in zip(paths, steps, strict=True):
        other = case.replace(**{path: case.get(path) + step})
        model = section_model
        if reads_field(path):
            if section is None:
                raise ValueError(f"sensitivities: {path} is not allowed with a given section model: only the "
                                 "case's own FE section moves with the field")  # fmt: skip
            section_step = field_step(case, path, SECTION_RELATIVE_STEP)
            far = case.replace(**{path: case.get(path) + section_step})
            moved = model_from_section(build_section(far, reference=section), mesh_size).to_arrays()
            fraction = step / section_step
            model = type(section_model).from_arrays(
                {name: base + fraction * (moved[name] - base) for name, base in base_arrays.items()}
            )
        # A field that leaves the section as it is leaves its modes too (the eigenpairs of the same compliance).
        same = model is section_model and other.numerics.elastic_modes == case.numerics.elastic_modes
        properties = section_properties(other, model, modes=base.geometry.section if same else None)
        if properties.modes and not same:
            # eigh's sign of each mode is arbitrary: a flipped mode would flip its amplitude's meaning.
            overlap = np.sum(properties.mode_shapes * base_shapes, axis=0)
            if np.any(np.abs(overlap) < 0.99):
                raise ValueError(f"sensitivities: {path} is not allowed here: a step of it reorders the section's "
                                 "land modes (two compliances nearly equal)")  # fmt: skip
            properties = dataclasses.replace(properties, mode_shapes=properties.mode_shapes * np.sign(overlap))
        geometry = RingGeometry.from_case(other, properties)
        systems.append(CoupledSystem(other, geometry, mixed_lubrication(other), groove_contact(other)))
    return systems
