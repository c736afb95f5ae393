"""The loop's SQP on the solver's own values and gradients (``tlocr optimize --gradients``).

With ``LoopOptions.gradients`` and one objective, each round's first design is the next point
that scipy's SLSQP asks for when it minimises the objective on the solver from the default
design, with the solver's derivatives (every run's tangent, docs/model.md 3.9.8) for its
gradients: :func:`replay` runs SLSQP from its start on the verified designs of the loop's
record, each answered from the record (its values and gradients), until SLSQP asks for a point
the record does not hold: that point is the round's design. SLSQP is deterministic, so the
replay retraces its path exactly and a resumed loop asks for the same points; its state is the
record (points within MATCH of a verified design are taken as it, so that round-off in the
replay cannot fork the path). The other designs of a round are chosen by the region's model as
without gradients (expected improvement over the whole cube, Thompson draws), and a design of
theirs that SLSQP asks for later is answered from the record too. SLSQP finds the optimum of
its start's basin only: once it has converged, another starts (:func:`restart`) from the
model's design of least value plus violation (:func:`merit`) far from every earlier start and
end (the model's expected improvement over the whole cube is the loop's search for other
basins), up to MAX_STARTS; each
start is a design of the record, so the replay retraces them all. Once no design is left to
start from, the first design is the model mean's again.

The problem SLSQP sees is the one of the arm ``slsqp_sensitivities`` of
benchmarks/bench_optimize_efficiency.py: the unit cube of the ring variables (log units where
log-scaled), the objective over the default design's (its mean over the operating points, signed
so that lower is better), each constraint at each point as a margin -Constraint.violation >= 0.
A failed run is a poor, flat point (value 10, zero gradients, every margin -1) that SLSQP steps
back from.

With two objectives the loop walks the front (:func:`front_walk`): a sequence of SLSQPs, each a
:class:`Ray` (the Pascoletti-Serafini scalarisation: the farthest step from the default design's
objectives, the corner of the hypervolume's box, along a direction that lowers both), whose next
points fill the round's designs in order. The rays' weights bisect the directions in the order
1/2, 1/4, 3/4, 1/8, ... (van der Corput), so that the front is covered evenly at every budget;
the first three start from the default design, each other from where its parent in the
bisection ended, and is ready once that one has converged. Every ray's path is a function of
the record, as one SLSQP's: the walk is replayed from its start each round, and rays run side by
side.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipelines.optimization.members import SQP
from pipelines.optimization.record import LoopDesign

__all__ = [
    "MATCH",
    "MAX_ITERATIONS",
    "MAX_STARTS",
    "RESTART_DISTANCE",
    "STALL",
    "STALL_START",
    "Problem",
    "Ray",
    "front_walk",
    "merit",
    "replay",
    "restart",
    "slsqp_view",
    "unit_gradients",
]

# SLSQP's iterations at most and its tolerance on the objective's change (relative to the
# default's). The solver's FMEP carries 0.01-0.03 Pa of step-control noise (issue 31), 2e-6 to
# 5e-6 of the default's: a tolerance below it keeps SLSQP crawling along an active constraint
# (at 1e-9 the arm slsqp_sensitivities of docs/benchmarks/optimize-efficiency spent 70 runs
# from the default design, 3077.4 Pa after 25 and 3077.0 after 70),
# runs a restart could use. 1e-5 is 0.06 Pa, about a sixteenth of 0.03 % of the ring problem's optimum.
MAX_ITERATIONS, TOLERANCE = 100, 1e-5
# One objective's SLSQPs at most (the first from the default design, the others restarts), and
# how far (unit cube, Euclidean) a restart's design must lie from every earlier start and end:
# a quarter of a variable's range, where the ring problem's two basins found so far are some
# 0.6 apart (web solid fraction 0.49 against 0.8, radial width 2.67 against 2.20 mm).
MAX_STARTS, RESTART_DISTANCE = 8, 0.25
# A Problem's SLSQP has converged once STALL points in a row (solver runs) did not lower its
# best feasible value by its tolerance, once one has lowered its start's; STALL_START before that,
# while it crosses infeasible designs towards the constraints' boundary (6 steps in a row on the
# ring problem from the default design). SLSQP's own test also asks the constraints' violation
# below the tolerance, which the peak contact pressure's kinks (1e-4 relative) can deny for good:
# from the default design, in an ad hoc loop without this test, it took 9 steps (16 of the loop's
# runs) at 3078.0-3078.2 Pa, in and out of feasibility (by 1e-5 to 5e-4 of a constraint), which a
# restart can use.
STALL, STALL_START = 5, 15
# How far (unit cube, largest coordinate) a point SLSQP asks for may be from a verified design to
# be that design: far above the replay's round-off (1e-15 seen), far below any step it takes.
MATCH = 1e-10
# The walk's tolerance on each ray's step (a fraction of the default design's objectives): a front
# point 1e-3 short of its own along the ray shrinks the hypervolume's fraction of the default's box
# by about 1e-3 times the width of its stair (a few hundredths on the ring problem), some 1e-5 of
# a fraction of about 0.06, while each SLSQP iteration is a solver run.
WALK_TOLERANCE = 1e-3
# The walk's constraints are met by this margin (relative, as Constraint.violation): SLSQP stops
# once the constraints' violation is below its tolerance, so its converged point may lie that far
# beyond an active constraint, and a design beyond a constraint is no point of the front. (It is
# also above the kinked peak contact pressure's noise, about 1e-4 relative, issue 31.)
WALK_MARGIN = WALK_TOLERANCE
# The walk's rays at most: the bisection of the weights to a 64th.
WALK_RAYS = 63


class _Stalled(Exception):
    """SLSQP's last STALL points did not lower its best feasible value by its tolerance."""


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


@dataclass(frozen=True)
class Problem:
    """One SLSQP on the solver: ``objective`` at its best from ``start`` (unit cube (r,)) subject
    to ``constraints``; the objective over ``scale`` [its unit] (the default design's), SLSQP's
    ``tolerance`` on its change; ``label`` names the problem in the loop's record."""

    objective: Any
    constraints: tuple[Any, ...]
    start: tuple[float, ...]
    scale: float
    tolerance: float = TOLERANCE
    label: str = ""


@dataclass(frozen=True)
class Ray:
    """One SLSQP of the front walk (Pascoletti and Serafini 1984): the farthest step ``t`` from the
    ``reference`` design's objectives (m,) [their units] along the direction that lowers each
    signed objective over its reference's magnitude by ``weights`` (m,) per unit of ``t``, subject
    to ``constraints`` met by WALK_MARGIN, from ``start`` (unit cube (r,)); every Pareto point lies
    on some ray, and the ray's step at its end is a fraction of the default's objectives."""

    objectives: tuple[Any, ...]
    weights: tuple[float, ...]
    reference: tuple[float, ...]
    constraints: tuple[Any, ...]
    start: tuple[float, ...]
    tolerance: float = WALK_TOLERANCE
    margin: float = WALK_MARGIN
    label: str = ""


def replay(designs: Sequence[LoopDesign], problem: Problem | Ray, ring: Sequence[Any]
           ) -> tuple[NDArray | None, LoopDesign | None]:  # fmt: skip
    """SLSQP on ``problem`` replayed on the verified ``designs`` (their unit points, their solves'
    values and gradients, their verdicts' ``ok``; those without gradients are not read): (the next
    point it asks for (r,), None), or (None, the verified design of its last
    point) once it has converged or spent MAX_ITERATIONS; a :class:`Problem`'s SLSQP has also
    converged once STALL points in a row did not lower its best feasible value by its tolerance,
    and its design is then that best one."""
    from scipy.optimize import minimize

    known = [d for d in designs if d.solve.gradients]
    units = np.array([d.unit for d in known], dtype=float).reshape(len(known), len(ring))

    def index_of(u: NDArray) -> int:
        u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
        # The replay's arithmetic may differ from the first pass's in its last bits (another BLAS
        # or thread count under SLSQP's least squares): a point within MATCH of a known one is it.
        distance = np.abs(units - u).max(axis=1) if len(known) else np.zeros(0)
        if not len(known) or distance.min() > MATCH:
            raise _Asked(u)
        return int(np.argmin(distance))

    if isinstance(problem, Ray):
        return _replay_ray(problem, known, index_of, ring)
    answers: dict[int, dict[str, NDArray | float]] = {}
    # The best feasible point so far, its value, the points answered since, and whether a point
    # after the start (the first answered) has lowered it.
    best = {"index": None, "value": math.inf, "since": 0, "moved": False}

    def at(u: NDArray) -> dict[str, Any]:
        index = index_of(u)
        if index not in answers:
            view = slsqp_view(known[index], problem.objective, problem.constraints, ring, problem.scale)
            if _value_if_feasible(view) < best["value"] - problem.tolerance:
                best.update(index=index, value=view["value"], since=0, moved=bool(answers))
            else:
                best["since"] += 1
                if best["since"] >= (STALL if best["moved"] else STALL_START):
                    raise _Stalled
            answers[index] = view
        return answers[index]

    try:
        result = minimize(lambda u: at(u)["value"], np.asarray(problem.start, dtype=float),
                          jac=lambda u: at(u)["gradient"], method="SLSQP", bounds=[(0.0, 1.0)] * len(ring),
                          constraints=[{"type": "ineq", "fun": lambda u: at(u)["margins"],
                                        "jac": lambda u: at(u)["jacobian"]}],
                          options={"maxiter": MAX_ITERATIONS, "ftol": problem.tolerance})  # fmt: skip
        return None, known[index_of(result.x)]  # its last iterate, solved (else it is asked for)
    except _Asked as asked:
        return asked.unit, None
    except _Stalled:
        return None, known[best["index"] if best["index"] is not None else next(iter(answers))]


def _replay_ray(ray: Ray, known: Sequence[LoopDesign], index_of: Any, ring: Sequence[Any]
                ) -> tuple[NDArray | None, LoopDesign | None]:  # fmt: skip
    """:func:`replay` of a :class:`Ray`: SLSQP on (u, t), maximising t subject to each signed,
    scaled objective at most its reference's less ``t`` times its weight, and the constraints."""
    from scipy.optimize import minimize

    r, weights = len(ring), np.asarray(ray.weights, dtype=float)
    scales = [abs(float(value)) for value in ray.reference]
    reference = np.array([o.sign * float(value) / scale
                          for o, value, scale in zip(ray.objectives, ray.reference, scales, strict=True)])  # fmt: skip
    answers: dict[int, dict[str, NDArray]] = {}

    def at(z: NDArray) -> dict[str, NDArray]:
        index = index_of(z[:r])
        if index not in answers:
            views = [slsqp_view(known[index], o, ray.constraints, ring, scale)
                     for o, scale in zip(ray.objectives, scales, strict=True)]  # fmt: skip
            answers[index] = {"values": np.array([v["value"] for v in views]),
                              "gradients": np.array([v["gradient"] for v in views]),
                              "margins": views[0]["margins"] - ray.margin,
                              "jacobian": views[0]["jacobian"]}  # fmt: skip
        return answers[index]

    def margins(z: NDArray) -> NDArray:
        view = at(z)
        return np.concatenate([reference - view["values"] - z[r] * weights, view["margins"]])

    def jacobian(z: NDArray) -> NDArray:
        view = at(z)
        along = np.column_stack([-view["gradients"], -weights])
        return np.vstack([along, np.column_stack([view["jacobian"], np.zeros(len(view["margins"]))])])

    goal = np.zeros(r + 1)
    goal[r] = -1.0
    try:
        start = np.asarray(ray.start, dtype=float)
        # the start's step: the farthest its objectives allow (0 at the reference design itself)
        step = float(np.min((reference - at(start)["values"]) / weights))
        result = minimize(lambda z: -z[r], np.append(start, step), jac=lambda z: goal, method="SLSQP",
                          bounds=[(0.0, 1.0)] * r + [(None, None)],
                          constraints=[{"type": "ineq", "fun": margins, "jac": jacobian}],
                          options={"maxiter": MAX_ITERATIONS, "ftol": ray.tolerance})  # fmt: skip
        return None, known[index_of(result.x[:r])]
    except _Asked as asked:
        return asked.unit, None


def front_walk(designs: Sequence[LoopDesign], start: NDArray, objectives: Sequence[Any],
               constraints: Sequence[Any], ring: Sequence[Any], reference: Sequence[float], count: int
               ) -> list[tuple[NDArray, Problem | Ray]]:  # fmt: skip
    """The next points of the walk (module docstring) on the verified ``designs``: up to ``count``
    (unit cube (r,), the problem that asks for it), one per problem, in the walk's order; none once
    every problem has converged. ``start`` (r,): the default design's point; ``reference`` (m,)
    [the objectives' units]: its objectives. One objective: its one SLSQP (a :class:`Problem`)."""
    start, constraints = tuple(float(u) for u in start), tuple(constraints)
    if len(objectives) == 1:
        return _restarted(designs, start, objectives[0], constraints, ring, abs(float(reference[0])))[:count]
    points: list[tuple[NDArray, Problem | Ray]] = []
    solved: dict[Fraction, LoopDesign] = {}  # a ray's converged design, by its first weight
    for k in range(1, WALK_RAYS + 1):
        if len(points) >= count:
            break
        weight = _van_der_corput(k)
        parent = _parent(weight)
        if parent is not None and parent not in solved:
            continue  # it starts where its parent ended
        origin = start if parent is None else solved[parent].unit
        ray = Ray(tuple(objectives), (float(weight), float(1 - weight)), tuple(float(v) for v in reference),
                  constraints, origin, label=f"ray {weight}")  # fmt: skip
        unit, design = replay(designs, ray, ring)
        if design is not None:
            solved[weight] = design
        elif all(np.abs(unit - u).max() > MATCH for u, _ in points):
            points.append((unit, ray))
    return points


def _restarted(designs: Sequence[LoopDesign], start: tuple[float, ...], objective: Any,
               constraints: tuple[Any, ...], ring: Sequence[Any], scale: float
               ) -> list[tuple[NDArray, Problem]]:  # fmt: skip
    """One objective's next point: its SLSQP from the default design ``start`` (r,), then, each
    time the last one has converged, another from :func:`restart`'s design, up to MAX_STARTS;
    [(point (r,), its problem)], or [] once every start is spent or no design is left to start from."""
    starts, ends = [np.asarray(start, dtype=float)], []
    for k in range(MAX_STARTS):
        label = objective.name if k == 0 else f"{objective.name}, start {k + 1}"
        problem = Problem(objective, constraints, tuple(float(u) for u in starts[-1]), scale, label=label)
        unit, end = replay(designs, problem, ring)
        if unit is not None:
            return [(unit, problem)]
        ends.append(np.asarray(end.unit, dtype=float))
        following = restart(designs, starts, ends, objective, constraints, ring, scale)
        if following is None:
            return []
        starts.append(following)
    return []


def restart(designs: Sequence[LoopDesign], starts: Sequence[NDArray], ends: Sequence[NDArray],
            objective: Any, constraints: Sequence[Any], ring: Sequence[Any], scale: float
            ) -> NDArray | None:  # fmt: skip
    """Where the next SLSQP starts (unit cube (r,)), after SLSQPs from ``starts`` that ended at
    ``ends``: of the designs the SQP did not ask for (the model's: expected improvement over the
    whole cube, Thompson draws, the initial sample), solved with gradients and RESTART_DISTANCE
    or more from every start and end, the one of the least :func:`merit`; None if there is none.
    SLSQP finds the optimum of its start's basin; the model's designs far from the basins found
    are the loop's evidence of others, and its expected improvement's best lie where the
    constraints are nearly met, on either side. The choice is made again in every round, on the
    record as it is: a model design of less merit found while a restarted SLSQP runs takes its
    start's place (on the ring problem, 2 of 5 seeds reached f* + 0.1 % in 100 runs so; none of
    4 in an ad hoc run with each start kept from the designs known when its predecessor ended)."""
    visited = [*starts, *ends]
    far = [(merit(design, objective, constraints, ring, scale), k) for k, design in enumerate(designs)
           if _may_start(design, visited)]  # fmt: skip
    return np.asarray(designs[min(far)[1]].unit, dtype=float) if far else None


def _may_start(design: LoopDesign, visited: Sequence[NDArray]) -> bool:
    """Whether :func:`restart` may start from a design: the model's (the reference carries no
    member: it is the first start), solved with gradients, RESTART_DISTANCE or more from every
    ``visited`` point (r,)."""
    unit = np.asarray(design.unit, dtype=float)
    return (design.proposal is not None and design.member != SQP and bool(design.solve.gradients) and design.verdict.ok
            and all(np.linalg.norm(unit - u) >= RESTART_DISTANCE for u in visited))  # fmt: skip


def merit(design: LoopDesign, objective: Any, constraints: Sequence[Any], ring: Sequence[Any],
          scale: float) -> float:  # fmt: skip
    """SLSQP's value of a solved design (:func:`slsqp_view`: the objective over the default's)
    plus its constraints' total relative violation: the exact penalty's ranking of starts, one
    relative unit of violation for one of the objective."""
    view = slsqp_view(design, objective, constraints, ring, scale)
    return float(view["value"] + np.sum(np.maximum(-view["margins"], 0.0)))


def _value_if_feasible(view: dict[str, Any]) -> float:
    """A :func:`slsqp_view`'s value where every margin is met (a failed solve's never is), else inf."""
    return float(view["value"]) if np.all(view["margins"] >= 0.0) else math.inf


def _parent(weight: Fraction) -> Fraction | None:
    """The ray ``weight`` (2 i + 1) / 2^m starts from: its parent in the bisection's tree, the end
    of its interval of denominator 2^(m - 1); None for the first three (1/2, 1/4, 3/4), which start
    from the default design, so that two rays run side by side from the first round."""
    half = weight.denominator // 2
    if half <= 2:
        return None
    below, above = Fraction(weight.numerator // 2, half), Fraction(weight.numerator // 2 + 1, half)
    return below if below.denominator == half else above


def _van_der_corput(k: int) -> Fraction:
    """The k-th (k >= 1) point of the base-2 van der Corput sequence: 1/2, 1/4, 3/4, 1/8, 5/8, ..."""
    value, denominator = Fraction(0), 1
    while k:
        denominator *= 2
        k, bit = divmod(k, 2)
        value += Fraction(bit, denominator)
    return value


def slsqp_view(design: LoopDesign, objective: Any, constraints: Sequence[Any], ring: Sequence[Any],
            scale: float) -> dict[str, Any]:  # fmt: skip
    """SLSQP's view of a verified design (as :func:`replay` reads one): {"value": the signed
    objective over ``scale``, "gradient" (r,) of it, "margins" (c p,) -Constraint.violation of each
    constraint at each point, "jacobian" (c p, r) of them}, in the unit cube; a failed design's is
    poor and flat (value 10, zero gradients, every margin -1)."""
    unit, solver, gradients = np.asarray(design.unit, dtype=float), design.solve.values, design.solve.gradients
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
    if not (design.verdict.ok and finite):
        count = len(constraints) * points
        return {"value": 10.0, "gradient": np.zeros(len(ring)), "margins": -np.ones(count),
                "jacobian": np.zeros((count, len(ring)))}  # fmt: skip
    return {"value": value, "gradient": gradient, "margins": margins, "jacobian": jacobian}
