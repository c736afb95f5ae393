"""The loop's SQP on the solver's own values and gradients (``tlocr optimize --gradients``).

With ``LoopOptions.gradients`` (one objective), each round's first design is the next point
that scipy's SLSQP asks for when it minimises the objective on the solver from the default
design, with the solver's derivatives (every run's tangent, docs/model.md 3.9.8) for its
gradients: :func:`next_point` replays SLSQP from its start on the verified designs of the loop's
record, each answered from the record (its values and gradients), until SLSQP asks for a point
the record does not hold: that point is the round's design. SLSQP is deterministic, so the
replay retraces its path exactly and a resumed loop asks for the same points; its state is the
record (points within MATCH of a verified design are taken as it, so that round-off in the
replay cannot fork the path). The other designs of a round are chosen by the region's model as
without gradients (expected improvement over the whole cube, Thompson draws), and a design of
theirs that SLSQP asks for later is answered from the record too. Once SLSQP has converged, the first design is the
model mean's again.

The problem SLSQP sees is the one of the arm ``slsqp_sensitivities`` of
benchmarks/bench_optimize_efficiency.py: the unit cube of the ring variables (log units where
log-scaled), the objective over the default design's (its mean over the operating points, signed
so that lower is better), each constraint at each point as a margin -Constraint.violation >= 0.
A failed run is a poor, flat point (value 10, zero gradients, every margin -1) that SLSQP steps
back from.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["MATCH", "MAX_ITERATIONS", "SQP", "next_point", "slsqp_view", "unit_gradients"]

# What the loop's designs chosen by the SQP are recorded as (their ``member``).
SQP = "sqp"
# SLSQP's iterations at most and its tolerance on the objective's change (relative to the default's).
MAX_ITERATIONS, TOLERANCE = 100, 1e-9
# How far (unit cube, largest coordinate) a point SLSQP asks for may be from a verified design to
# be that design: far above the replay's round-off (1e-15 seen), far below any step it takes.
MATCH = 1e-10


class _Asked(Exception):
    """SLSQP asked for a point the record does not hold."""

    def __init__(self, unit: NDArray) -> None:
        super().__init__("a new point")
        self.unit = unit


def unit_gradients(ring: Sequence[Any], unit: NDArray, gradients: Sequence[Sequence[float]]) -> NDArray:
    """Per point, d output / du (points, r) of the derivatives ``gradients`` (points, r) [per unit of
    each variable] at the design ``unit`` (r,): times dx/du, x log(high / low) for a log-scaled
    variable, high - low for another."""
    unit = np.asarray(unit, dtype=float)
    at = np.array([v.from_unit(unit[k : k + 1])[0] for k, v in enumerate(ring)])
    slopes = np.array([x * math.log(v.high / v.low) if v.log_scale else v.high - v.low
                       for v, x in zip(ring, at, strict=True)])  # fmt: skip
    return np.asarray(gradients, dtype=float) * slopes


def next_point(designs: Sequence[dict[str, Any]], start: NDArray, objective: Any, constraints: Sequence[Any],
               ring: Sequence[Any], scale: float) -> NDArray | None:  # fmt: skip
    """The next point (unit cube (r,)) SLSQP asks for from ``start`` (module docstring), or None
    when it has converged (or spent MAX_ITERATIONS) on the points it asked for.

    ``designs``: the verified designs (each with ``unit``, ``verified`` (its ``ok``), ``solver``
    {name: per point} and ``gradients`` {name: per point, per variable}); ``scale`` [the
    objective's unit] the objective's scale (the default design's)."""
    from scipy.optimize import minimize

    known = [d for d in designs if d.get("gradients")]
    units = np.array([d["unit"] for d in known], dtype=float).reshape(len(known), len(ring))
    answers: dict[int, dict[str, NDArray | float]] = {}

    def at(u: NDArray) -> dict[str, Any]:
        u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
        # The replay's arithmetic may differ from the first pass's in its last bits (another BLAS
        # or thread count under SLSQP's least squares): a point within MATCH of a known one is it.
        distance = np.abs(units - u).max(axis=1) if len(known) else np.zeros(0)
        if not len(known) or distance.min() > MATCH:
            raise _Asked(u)
        index = int(np.argmin(distance))
        if index not in answers:
            answers[index] = slsqp_view(known[index], objective, constraints, ring, scale)
        return answers[index]

    try:
        minimize(lambda u: at(u)["value"], np.asarray(start, dtype=float), jac=lambda u: at(u)["gradient"],
                 method="SLSQP", bounds=[(0.0, 1.0)] * len(ring),
                 constraints=[{"type": "ineq", "fun": lambda u: at(u)["margins"], "jac": lambda u: at(u)["jacobian"]}],
                 options={"maxiter": MAX_ITERATIONS, "ftol": TOLERANCE})  # fmt: skip
    except _Asked as asked:
        return asked.unit
    return None


def slsqp_view(design: dict[str, Any], objective: Any, constraints: Sequence[Any], ring: Sequence[Any],
            scale: float) -> dict[str, Any]:  # fmt: skip
    """SLSQP's view of a verified design (as :func:`next_point` reads one): {"value": the signed
    objective over ``scale``, "gradient" (r,) of it, "margins" (c p,) -Constraint.violation of each
    constraint at each point, "jacobian" (c p, r) of them}, in the unit cube; a failed design's is
    poor and flat (value 10, zero gradients, every margin -1)."""
    unit, solver, gradients = np.asarray(design["unit"], dtype=float), design["solver"], design["gradients"]
    points = len(solver[objective.name])
    value = objective.sign * float(np.mean(solver[objective.name])) / scale
    gradient = objective.sign * unit_gradients(ring, unit, gradients[objective.name]).mean(axis=0) / scale
    margins, jacobian = [], []
    for c in constraints:
        values, slopes = np.asarray(solver[c.name], dtype=float), unit_gradients(ring, unit, gradients[c.name])
        margins.extend(-c.violation(values))
        # the violation is linear in the value: its slope is that of a unit change of the value
        slope = c.violation(np.ones(1))[0] - c.violation(np.zeros(1))[0]
        jacobian.extend(-slope * slopes)
    margins, jacobian = np.asarray(margins, dtype=float), np.asarray(jacobian, dtype=float).reshape(-1, len(ring))
    finite = math.isfinite(value) and np.all(np.isfinite(gradient)) and np.all(np.isfinite(margins)) \
        and np.all(np.isfinite(jacobian))  # fmt: skip
    if not (design["verified"]["ok"] and finite):
        count = len(constraints) * points
        return {"value": 10.0, "gradient": np.zeros(len(ring)), "margins": -np.ones(count),
                "jacobian": np.zeros((count, len(ring)))}  # fmt: skip
    return {"value": value, "gradient": gradient, "margins": margins, "jacobian": jacobian}
