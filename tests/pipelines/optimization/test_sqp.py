"""The loop's SQP on the solver (pipelines.optimization.sqp): the front walk on an analytic problem."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from pipelines.optimization.members import SQP
from pipelines.optimization.problem import Constraint, Objective
from pipelines.optimization.record import LoopDesign, Proposal, Solve, Verdict
from pipelines.optimization.sqp import WALK_TOLERANCE, Problem, front_walk, merit, replay, restart

OBJECTIVES = (Objective("fmep_total"), Objective("oil_left_downstroke"))
# Two quadratic bowls in the unit cube of the ring variables: the front between their minima is
# the segment from A to B, where the objectives' gradients are opposite. The default design is
# the third corner of an equilateral triangle on that segment: each objective there is the other
# end's, so the front spans the default's box, as the ring problem's does.
A, B = 0.3, 0.45


def _start(dimension):
    start = np.full(dimension, (A + B) / 2)
    height = math.sqrt(3) / 2 * (B - A) * math.sqrt(dimension)
    start[:2] += height * np.array([1.0, -1.0]) / math.sqrt(2)
    return start


def _ring():
    from pipelines.optimization.problem import ring_space, ring_variables

    return ring_variables(ring_space())


def _design(unit, values, gradients, *, member=SQP, ok=True, problem=None, reference=False):
    """A verified design at ``unit`` (r,) of solver ``values`` {name: per point} and ``gradients``
    {name: per point, per variable}, as the loop records one; ``reference``: the default design's
    (no proposal)."""
    unit = tuple(float(u) for u in unit)
    proposal = None if reference else Proposal(unit, {}, member, problem=problem)
    verdict = Verdict({}, ok, ok, 0.0 if ok else math.inf)
    return LoopDesign(unit, Solve(ok, (), values, gradients), verdict, proposal, solved=not reference)


def _problem(design):
    """The label of the SQP problem that asked for ``design`` (None for the reference)."""
    return None if design.proposal is None else design.proposal.problem


def _solve(unit, ring, failed=(), problem=None, reference=False):
    """A verified design of the analytic problem at ``unit`` (r,), as the loop records one: both
    objectives (their unit's scale about 1) and their derivatives per unit of each variable."""
    unit = np.asarray(unit, dtype=float)
    at = np.array([v.from_unit(unit[k : k + 1])[0] for k, v in enumerate(ring)])
    slopes = np.array([x * math.log(v.high / v.low) if v.log_scale else v.high - v.low
                       for v, x in zip(ring, at, strict=True)])  # fmt: skip
    values = {"fmep_total": 1.0 + np.sum((unit - A) ** 2), "oil_left_downstroke": 1.0 + np.sum((unit - B) ** 2)}
    slopes_u = {"fmep_total": 2 * (unit - A), "oil_left_downstroke": 2 * (unit - B)}
    ok = not any(np.abs(unit - f).max() < 1e-12 for f in failed)
    return _design(unit, {name: [float(value)] for name, value in values.items()},
                   {name: [list(slopes_u[name] / slopes)] for name in values}, ok=ok, problem=problem,
                   reference=reference)  # fmt: skip


def _walk(start, ring, runs, count=2):
    """The walk driven to ``runs`` solves (or its end), a round of ``count`` points at a time: the
    designs, and per round the points asked."""
    reference = _solve(start, ring, reference=True)
    designs, rounds = [reference], []
    objectives = [reference.solve.values[o.name][0] for o in OBJECTIVES]
    while len(designs) - 1 < runs:
        points = front_walk(designs, start, OBJECTIVES, (), ring, objectives, count)
        if not points:
            break
        rounds.append(points)
        designs += [_solve(u, ring, problem=p.label) for u, p in points]
    return designs, rounds, objectives


def test_the_front_walk_s_rays_end_on_the_front_where_their_direction_meets_it():
    ring = _ring()
    start = _start(len(ring))
    designs, rounds, reference = _walk(start, ring, 600)
    assert len(designs) - 1 < 600  # every ray converged: the walk ends
    assert [p.label for _, p in rounds[0]] == ["ray 1/2", "ray 1/4"]  # from the default, side by side
    solved = {}
    for d in designs[1:]:
        solved[_problem(d)] = d  # the last point of each ray: where it converged
    places = []
    for label, design in solved.items():
        unit = np.array(design.unit)
        # on the front: the segment from A to B, to the square root of SLSQP's tolerance on the
        # step: the objectives are quadratic about the front
        along = np.mean(unit - A) / (B - A)
        np.testing.assert_allclose(unit, A + along * (B - A), atol=math.sqrt(WALK_TOLERANCE))
        assert -math.sqrt(WALK_TOLERANCE) <= along <= 1 + math.sqrt(WALK_TOLERANCE)
        places.append(along)
        # where the ray meets it: both objectives lowered by the same step times their weight, to
        # ten times SLSQP's tolerance on the step
        weight = float(Fraction(label.split()[1]))
        lowered = [1 - design.solve.values[o.name][0] / r for o, r in zip(OBJECTIVES, reference, strict=True)]
        assert lowered[0] / weight == pytest.approx(lowered[1] / (1 - weight), abs=10 * WALK_TOLERANCE)
    # the 63 rays (a ray may end where its parent did) cover the front: no gap over a 32nd, and
    # the ends within a 16th (the rays' weights stop a 64th short of 0 and 1)
    places = np.sort(places)
    assert np.diff(places).max() <= 1 / 32
    assert places[0] <= 1 / 16
    assert places[-1] >= 1 - 1 / 16
    # the rays' order of weight is their order along the front: more weight on the first, lower it
    ordered = sorted(solved.values(), key=lambda d: Fraction(_problem(d).split()[1]))
    first = [d.solve.values["fmep_total"][0] for d in ordered]
    assert all(np.diff(first) <= 1e-6)


def test_the_front_walk_is_replayed_from_the_record():
    """A resumed loop asks for the same points: each round's points are what the walk gives again
    on the designs before them, and one point at a time retraces the same problems' paths."""
    ring = _ring()
    start = _start(len(ring))
    designs, rounds, reference = _walk(start, ring, 40)
    seen = 1
    for points in rounds:
        again = front_walk(designs[:seen], start, OBJECTIVES, (), ring, reference, 2)
        assert [(u.tolist(), p) for u, p in again] == [(u.tolist(), p) for u, p in points]
        seen += len(points)
    single, _, _ = _walk(start, ring, 40, count=1)
    by_problem = {}
    for d in single[1:]:
        by_problem.setdefault(_problem(d), []).append(d.unit)
    for label, units in by_problem.items():  # the same path, only interleaved otherwise
        paired = [d.unit for d in designs[1:] if _problem(d) == label]
        assert units[: len(paired)] == paired[: len(units)]


def test_one_objective_walks_its_slsqp_alone_and_a_failed_run_is_stepped_back_from():
    ring = _ring()
    start = _start(len(ring))
    reference = _solve(start, ring, reference=True)
    designs, scale = [reference], reference.solve.values["fmep_total"][0]
    for _ in range(60):
        points = front_walk(designs, start, OBJECTIVES[:1], (), ring, [scale], 2)
        if not points:
            break
        assert len(points) == 1
        designs.append(_solve(points[0][0], ring))
    asked, final = replay(designs, Problem(OBJECTIVES[0], (), tuple(start), scale), ring)
    assert asked is None
    np.testing.assert_allclose(final.unit, A, atol=1e-4)
    # a failed first step: SLSQP is answered a poor, flat point and asks for another
    first = front_walk(designs[:1], start, OBJECTIVES[:1], (), ring, [1.0], 1)[0][0]
    failed = [designs[0], _solve(first, ring, failed=[first])]
    second = front_walk(failed, start, OBJECTIVES[:1], (), ring, [1.0], 1)[0][0]
    assert np.abs(second - first).max() > 1e-6


def test_a_constraint_bounds_the_walk_by_its_margin():
    """Every converged ray meets a constraint of the problem (its margin WALK_MARGIN, SLSQP's
    tolerance), and the rays whose point on the front lies beyond it end on it."""
    from pipelines.optimization.sqp import WALK_MARGIN

    ring = _ring()
    start = _start(len(ring))
    reference = _solve(start, ring, reference=True)
    bound = Constraint("oil_left_downstroke", 1.1, "max")  # mid-way along the front's 1 to 1.2025
    designs = [reference]
    objectives = [reference.solve.values[o.name][0] for o in OBJECTIVES]
    for _ in range(300):
        points = front_walk(designs, start, OBJECTIVES, (bound,), ring, objectives, 2)
        if not points:
            break
        designs += [_solve(u, ring, problem=p.label) for u, p in points]
    assert not points
    finals = {}
    for d in designs[1:]:
        finals[_problem(d)] = d
    violations = np.array([bound.violation(d.solve.values["oil_left_downstroke"][0]) for d in finals.values()])
    assert np.all(violations <= 0)  # SLSQP's converged points lie within its tolerance of the margin's bound
    # the rays of more weight on the first end on it
    assert np.any(violations >= -2 * WALK_MARGIN)


def _two_wells(unit, ring, member=SQP, ok=True, problem=None, reference=False):
    """A verified design of one objective with two wells: a shallow one at A (1.5 at its bottom)
    and a deep one at C (1.0), each a Gaussian dip of width WELL in the unit cube."""
    unit = np.asarray(unit, dtype=float)
    at = np.array([v.from_unit(unit[k : k + 1])[0] for k, v in enumerate(ring)])
    slopes = np.array([x * math.log(v.high / v.low) if v.log_scale else v.high - v.low
                       for v, x in zip(ring, at, strict=True)])  # fmt: skip
    value, gradient = 2.0, np.zeros(unit.size)
    for centre, depth in ((A, 0.5), (C, 1.0)):
        dip = depth * math.exp(-np.sum((unit - centre) ** 2) / WELL)
        value -= dip
        gradient += dip * 2 * (unit - centre) / WELL
    return _design(unit, {"fmep_total": [value]}, {"fmep_total": [list(gradient / slopes)]}, member=member, ok=ok,
                   problem=problem, reference=reference)  # fmt: skip


C, WELL = 0.7, 0.3


def test_one_objective_restarts_its_slsqp_from_the_best_model_design_far_from_the_basins_found():
    ring = _ring()
    start = np.full(len(ring), A + 0.05)
    reference = _two_wells(start, ring, reference=True)  # the reference carries no member: it is the first start
    near_first = _two_wells(np.full(len(ring), A + 0.02), ring, member="ei")  # in the first well: not a start
    far_worse = _two_wells(np.full(len(ring), 0.95), ring, member="ei")  # far, but above the next one
    far_better = _two_wells(np.full(len(ring), C - 0.2), ring, member=0)  # a Thompson draw on the deep well's side
    failed = _two_wells(np.full(len(ring), C), ring, member="ei", ok=False)  # the best point of all, but failed
    designs, scale = [reference, near_first, far_worse, far_better, failed], 2.0
    labels = []
    for _ in range(300):
        points = front_walk(designs, start, OBJECTIVES[:1], (), ring, [scale], 2)
        if not points:
            break
        ((unit, problem),) = points
        labels.append(problem.label)
        designs.append(_two_wells(unit, ring, problem=problem.label))
    assert not points  # no model design is left far from the starts and ends
    # from the default design to the shallow well, from the Thompson draw to the deep one, from
    # far_worse (0.75 from the deep well's bottom) there too
    assert list(dict.fromkeys(labels)) == ["fmep_total", "fmep_total, start 2", "fmep_total, start 3"]
    ends = {label: [d for d in designs if _problem(d) == label][-1].unit for label in labels}
    np.testing.assert_allclose(ends["fmep_total"], A, atol=1e-2)
    np.testing.assert_allclose(ends["fmep_total, start 2"], C, atol=1e-2)
    np.testing.assert_allclose(ends["fmep_total, start 3"], C, atol=1e-2)
    # the first restart's rule: not the failed design, not the one in the first well
    first = np.asarray(ends["fmep_total"])
    np.testing.assert_array_equal(restart(designs, [start], [first], OBJECTIVES[0], (), ring, scale),
                                  far_better.unit)  # fmt: skip
    # a model design found later, of less merit than far_better and far from every start and end,
    # takes its place as the first restart's start: the choice follows the record as it is
    later = _two_wells(np.full(len(ring), C + 0.1), ring, member="ei")
    ((unit, problem),) = front_walk([*designs, later], start, OBJECTIVES[:1], (), ring, [scale], 2)
    assert problem.label == "fmep_total, start 2"
    assert problem.start == later.unit


def test_an_slsqp_whose_best_feasible_value_stalls_has_converged_at_that_best(monkeypatch):
    """STALL points in a row that do not lower the best feasible value by the tolerance end the
    problem there (SLSQP's own test can be kept from passing by a constraint's noise)."""
    import scipy.optimize

    from pipelines.optimization.sqp import STALL, STALL_START

    ring = _ring()
    units = [np.full(len(ring), 0.1 + 0.05 * k) for k in range(STALL + 3)]
    values = [1.0, 0.9, 0.95, 0.9 - 1e-7, 0.92, 0.91, 0.93, 0.5]  # the last beyond the stall: never asked
    assert len(units) < STALL_START
    flat = [[0.0] * len(ring)]  # the gradients: SLSQP's asks are scripted here
    designs = [_design(u, {"fmep_total": [v]}, {"fmep_total": flat}) for u, v in zip(units, values, strict=True)]

    def scripted(fun, start, jac, **options):  # SLSQP asking for the points in order
        for u in units:
            fun(u)
        fun(units[-1] + 0.05)

    monkeypatch.setattr(scipy.optimize, "minimize", scripted)
    problem = Problem(OBJECTIVES[0], (), tuple(units[0]), 1.0, tolerance=1e-6)
    asked, final = replay(designs[: 2 + STALL], problem, ring)
    assert asked is None
    assert final is designs[1]  # 0.9 - 1e-7 is no gain of 1e-6
    asked, _ = replay(designs[: 1 + STALL], problem, ring)  # one point short of the stall: it asks for it
    np.testing.assert_array_equal(asked, units[1 + STALL])
    # no point lowered the start's value: STALL_START points, the SLSQP still on its way
    rising = [_design(d.unit, {"fmep_total": [1.0 + 0.01 * k]}, {"fmep_total": flat}) for k, d in enumerate(designs)]
    asked, _ = replay(rising, problem, ring)
    np.testing.assert_array_equal(asked, units[-1] + 0.05)  # past the script's points: it asked for more


def test_a_restart_ranks_the_model_designs_by_value_plus_violation():
    """:func:`restart`'s merit: the objective over its scale plus the constraints' total relative
    violation, so that a nearly feasible design of a low value starts before a feasible poor one."""
    ring = _ring()
    bound = Constraint("oil_left_downstroke", 1.0, "max")

    def design(at, value, oil, member="ei", ok=True):
        gradient = [[0.0] * len(ring)]
        return _design([at] * len(ring), {"fmep_total": [value], "oil_left_downstroke": [oil]},
                       {"fmep_total": gradient, "oil_left_downstroke": gradient}, member=member, ok=ok)  # fmt: skip

    feasible_poor = design(0.9, 1.5, 0.9)  # merit 1.5
    nearly = design(0.8, 1.2, 1.1)  # 1.2 + 0.1
    far_off = design(0.7, 1.0, 2.0)  # 1.0 + 1.0
    failed = design(0.6, 0.5, 0.5, ok=False)
    asked = design(0.5, 0.5, 0.5, member=SQP)  # the SQP's own point
    designs = [feasible_poor, nearly, far_off, failed, asked]
    assert merit(nearly, OBJECTIVES[0], (bound,), ring, 1.0) == pytest.approx(1.3)
    chosen = restart(designs, [np.zeros(len(ring))], [], OBJECTIVES[0], (bound,), ring, 1.0)
    np.testing.assert_array_equal(chosen, nearly.unit)
    # within RESTART_DISTANCE of a start or end it is not a start: the feasible one is next
    chosen = restart(designs, [np.zeros(len(ring))], [np.full(len(ring), 0.8)], OBJECTIVES[0], (bound,), ring, 1.0)
    np.testing.assert_array_equal(chosen, feasible_poor.unit)
