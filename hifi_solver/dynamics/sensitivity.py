"""Design sensitivities of the cycle's summary scalars: the run's tangent, and its reference,
central differences on one step grid.

:func:`tangent_sensitivities` (simulate_cycle's ``sensitivities``, :mod:`hifi_solver.dynamics.tangent`) is
what the product computes: about five plain runs for eleven fields. :func:`finite_difference_sensitivities`
is the reference it is measured against (docs/model.md 3.9.7, 3.9.8): for each case field, the
derivative of every summary scalar (:func:`hifi_solver.outputs.scalars`) by central differences
of two cycles at the field's value x +- h. Plain differences of two :func:`simulate_cycle` runs
are noise: each run draws its own step grid (step control, periodicity), and a perturbation of
1e-9 already moves the upper MOFT minimum by 7e-4 (docs/model.md 3.8.1). Here both runs take
the step grid of the base run (every accepted angle of every period, the start-up's included,
no step control), Newton is converged far below its default tolerance, and a field the
section model reads moves the base design's mesh onto the new profile instead of meshing it
anew (:func:`hifi_solver.structure.section.build_section`'s ``mesh_of``): the discrete solution is then a
smooth function of the field and its differences reach a plateau in h (tests/hifi_solver/dynamics/test_sensitivity.py,
validation/sensitivity_study.py).
A minimum over the cycle is differentiated at its step, which holds while the step of the
minimum does not change between x - h and x + h.

Cost of the differences: two cycles per field (22 for the default space's 11 variables), each at
the tighter Newton tolerance, or one with forward differences.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from hifi_solver.field_steps import DEFAULT_RELATIVE_STEP, check_paths, field_step
from hifi_solver.results import Sensitivities

__all__ = ["DEFAULT_NEWTON_TOLERANCE", "DEFAULT_RELATIVE_STEP", "Sensitivities", "check_paths", "column_name",
           "display_step", "field_step", "finite_difference_sensitivities", "tangent_sensitivities"]  # fmt: skip

DEFAULT_NEWTON_TOLERANCE = 1e-10


def column_name(output: str, path: str) -> str:
    """The dataset column of d ``output`` / d ``path`` [output unit per field unit]."""
    return f"d({output})/d({path})"


def display_step(case: Any, path: str) -> tuple[float, str]:
    """The change of a case field that its sensitivities are shown per, [field unit] and in words:
    0.01 mm of a length (0.1 um of one below 0.1 mm, such as a land opening), else 1 % of its value."""
    from hifi_solver.case import SimulationCase

    value = case.get(path)
    if SimulationCase.field_info(path)["unit"] == "m":
        return (1e-5, "0.01 mm") if value == 0 or abs(value) >= 1e-4 else (1e-7, "0.1 um")
    return 0.01 * abs(value), f"1 % ({0.01 * abs(value):.4g} {SimulationCase.field_info(path)['unit']})"


def tangent_sensitivities(case: Any, paths: Sequence[str], *, relative_step: float | None = None) -> Sensitivities:
    """The derivatives of the case's summary scalars with respect to the case fields ``paths`` by
    the run's tangent (:mod:`hifi_solver.dynamics.tangent`): :func:`hifi_solver.dynamics.cycle.simulate_cycle`'s
    ``sensitivities``, with the tangent's relative step ``relative_step`` in (0, 0.01] (default
    hifi_solver.dynamics.tangent.TANGENT_RELATIVE_STEP). Raises ValueError for a bad argument and
    SolverFailure when the run fails or does not become periodic."""
    from hifi_solver.dynamics.cycle import SolverFailure, run_cycle

    result = run_cycle(case, sensitivities=paths, sensitivity_step=relative_step)[0]
    if not result.converged:
        raise SolverFailure(f"the run did not converge: {result.reason}")
    return result.sensitivities


def finite_difference_sensitivities(
    case: Any,
    paths: Sequence[str],
    *,
    relative_step: float = DEFAULT_RELATIVE_STEP,
    newton_tolerance: float = DEFAULT_NEWTON_TOLERANCE,
    scheme: str = "central",
) -> Sensitivities:
    """The derivatives of the case's summary scalars with respect to the case fields ``paths``
    (dotted, e.g. a design space's ``paths``) by central differences on the base run's step grid
    (see the module docstring).

    ``relative_step``: h over |x| (over the ring height for a length at 0), in (0, 0.01].
    ``newton_tolerance``: the scaled Newton tolerance of every run, in (0, 1e-6].
    ``scheme``: "central" (x +- h, two runs a field, error O(h^2)) or "forward" (x + h, one run a
    field, error O(h): within 1.4e-3 of a central derivative on the default case,
    tests/hifi_solver/dynamics/test_sensitivity.py, an optimiser's gradient at half the cost).
    Raises ValueError for a bad argument and SolverFailure when the base run does not converge;
    a field whose perturbed run fails on the grid has NaN derivatives and its reason in
    ``failures``.
    """
    from hifi_solver.threads import one_thread

    steps = check_paths(case, paths, relative_step)
    if scheme not in ("central", "forward"):
        raise ValueError(f"scheme = {scheme!r} is not allowed: expected 'central' or 'forward'")
    if not (isinstance(newton_tolerance, (int, float)) and 0 < newton_tolerance <= 1e-6):
        raise ValueError(f"newton_tolerance = {newton_tolerance!r} is not allowed: expected in (0, 1e-6]")
    # One BLAS thread for all of it, the moved sections' products included: as simulate_cycle,
    # the bits must not depend on where it ran.
    with one_thread():
        return _differences(case.replace(**{"numerics.newton_tolerance": float(newton_tolerance)}), steps, scheme)


def _differences(base: Any, steps: dict[str, float], scheme: str) -> Sensitivities:
    from hifi_solver import outputs
    from hifi_solver.dynamics.cycle import SolverFailure, run_cycle
    from hifi_solver.structure.section import (
        build_section,
        default_mesh_size,
        model_from_section,
        reads_field,
        ring_profile,
    )

    names = [scalar.name for scalar in outputs.scalars()]
    result, grid = run_cycle(base)
    if not result.converged:
        raise SolverFailure(f"the base run did not converge: {result.reason}")
    mesh_size = default_mesh_size(ring_profile(base))
    summary = result.summary()
    derivatives, failures = {}, {}
    for path, step in steps.items():
        sides = []
        try:
            for sign in (1.0, -1.0) if scheme == "central" else (1.0,):
                other = base.replace(**{path: base.get(path) + sign * step})
                section = None
                if reads_field(path):
                    section = model_from_section(build_section(other, mesh_size=mesh_size, mesh_of=base), mesh_size)
                sides.append(run_cycle(other, section=section, grid=grid)[0].summary())
        except SolverFailure as failure:
            failures[path] = str(failure)
            derivatives[path] = dict.fromkeys(names, math.nan)
            continue
        low, width = (sides[1], 2 * step) if scheme == "central" else (summary, step)
        derivatives[path] = {name: (sides[0][name] - low[name]) / width for name in names}
    return Sensitivities({name: summary[name] for name in names}, derivatives, steps, len(grid), failures)
