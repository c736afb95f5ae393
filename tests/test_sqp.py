"""The loop's SQP on the solver (pipelines.workflows.sqp): the front walk on an analytic problem."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipelines.workflows.search import Constraint, Objective
from pipelines.workflows.sqp import Problem, front_walk, replay

OBJECTIVES = (Objective("fmep_total"), Objective("oil_left_downstroke"))
# Two quadratic bowls in the unit cube of the ring variables: the front between their minima is
# the segment from A to B, where the objectives' gradients are opposite.
A, B, START = 0.3, 0.45, 0.95


def _ring():
    from pipelines.workflows.search import ring_space, ring_variables

    return ring_variables(ring_space())


def _solve(unit, ring, failed=()):
    """A verified design of the analytic problem at ``unit`` (r,), as the loop records one: both
    objectives (their unit's scale about 1) and their derivatives per unit of each variable."""
    unit = np.asarray(unit, dtype=float)
    at = np.array([v.from_unit(unit[k : k + 1])[0] for k, v in enumerate(ring)])
    slopes = np.array([x * math.log(v.high / v.low) if v.log_scale else v.high - v.low
                       for v, x in zip(ring, at, strict=True)])  # fmt: skip
    values = {"fmep_total": 1.0 + np.sum((unit - A) ** 2), "oil_left_downstroke": 1.0 + np.sum((unit - B) ** 2)}
    slopes_u = {"fmep_total": 2 * (unit - A), "oil_left_downstroke": 2 * (unit - B)}
    ok = not any(np.abs(unit - f).max() < 1e-12 for f in failed)
    return {"unit": unit.tolist(), "verified": {"ok": ok},
            "solver": {name: [float(value)] for name, value in values.items()},
            "gradients": {name: [list(slopes_u[name] / slopes)] for name in values}}  # fmt: skip


def _walk(start, ring, runs, count=2):
    """The walk driven to ``runs`` solves (or its end), a round of ``count`` points at a time: the
    designs, and per round the points asked."""
    reference = _solve(start, ring)
    designs, rounds = [reference], []
    objectives = [reference["solver"][o.name][0] for o in OBJECTIVES]
    while len(designs) - 1 < runs:
        points = front_walk(designs, start, OBJECTIVES, (), ring, objectives, count)
        if not points:
            break
        rounds.append(points)
        designs += [_solve(u, ring) | {"problem": p.label} for u, p in points]
    return designs, rounds, objectives


def test_the_front_walk_reaches_both_ends_and_levels_between_them_on_the_front():
    ring = _ring()
    start = np.full(len(ring), START)
    designs, rounds, reference = _walk(start, ring, 400)
    assert len(designs) - 1 < 400  # every problem converged: the walk ends
    # both ends side by side in the first rounds
    corner = f"oil_left_downstroke | fmep_total <= {reference[0]:.6g}"
    assert [p.label for _, p in rounds[0]] == ["fmep_total", corner]
    solved = {}
    for d in designs[1:]:
        solved[d["problem"]] = d  # the last point of each problem: where it converged
    levels = [label for label in solved if "oil_left_downstroke <=" in label and label.startswith("fmep_total |")]
    assert len(levels) == 63  # the bisection to a 64th of the span
    end = np.array(solved["fmep_total"]["unit"])
    np.testing.assert_allclose(end, A, atol=1e-4)  # SLSQP's tolerance 1e-6 on f, sqrt of it on u
    np.testing.assert_allclose(solved[corner]["unit"], B, atol=1e-4)  # f1(B) = 1.2 below the corner's 4.8
    for label in levels:
        unit = np.array(solved[label]["unit"])
        # on the front: the segment from A to B, and the second objective at its level
        along = np.mean(unit - A) / (B - A)
        np.testing.assert_allclose(unit, A + along * (B - A), atol=1e-3)
        level = float(label.rsplit("<= ", 1)[1])
        assert solved[label]["solver"]["oil_left_downstroke"][0] == pytest.approx(level, rel=1e-4)
    assert reference[0] > max(d["solver"]["fmep_total"][0] for d in solved.values())


def test_the_front_walk_is_replayed_from_the_record():
    """A resumed loop asks for the same points: each round's points are what the walk gives again
    on the designs before them, and one point at a time retraces the same problems' paths."""
    ring = _ring()
    start = np.full(len(ring), START)
    designs, rounds, reference = _walk(start, ring, 40)
    seen = 1
    for points in rounds:
        again = front_walk(designs[:seen], start, OBJECTIVES, (), ring, reference, 2)
        assert [(u.tolist(), p) for u, p in again] == [(u.tolist(), p) for u, p in points]
        seen += len(points)
    single, _, _ = _walk(start, ring, 40, count=1)
    by_problem = {}
    for d in single[1:]:
        by_problem.setdefault(d["problem"], []).append(d["unit"])
    for label, units in by_problem.items():  # the same path, only interleaved otherwise
        paired = [d["unit"] for d in designs[1:] if d["problem"] == label]
        assert units[: len(paired)] == paired[: len(units)]


def test_one_objective_walks_its_slsqp_alone_and_a_failed_run_is_stepped_back_from():
    ring = _ring()
    start = np.full(len(ring), START)
    reference = _solve(start, ring)
    designs, scale = [reference], reference["solver"]["fmep_total"][0]
    for _ in range(60):
        points = front_walk(designs, start, OBJECTIVES[:1], (), ring, [scale], 2)
        if not points:
            break
        assert len(points) == 1
        designs.append(_solve(points[0][0], ring))
    asked, final = replay(designs, Problem(OBJECTIVES[0], (), tuple(start), scale), ring)
    assert asked is None
    np.testing.assert_allclose(final["unit"], A, atol=1e-4)
    # a failed first step: SLSQP is answered a poor, flat point and asks for another
    first = front_walk(designs[:1], start, OBJECTIVES[:1], (), ring, [1.0], 1)[0][0]
    failed = [designs[0], _solve(first, ring, failed=[first])]
    second = front_walk(failed, start, OBJECTIVES[:1], (), ring, [1.0], 1)[0][0]
    assert np.abs(second - first).max() > 1e-6


def test_a_constraint_bounds_the_walk():
    """A constraint of the problem holds at every converged end: the first objective's end on the
    constraint's boundary where its bowl's minimum violates it."""
    ring = _ring()
    start = np.full(len(ring), START)
    reference = _solve(start, ring)
    bound = Constraint("oil_left_downstroke", 1.0 + len(ring) * 0.1**2, "max")  # A's, 1 + d 0.15^2, above
    designs = [reference]
    objectives = [reference["solver"][o.name][0] for o in OBJECTIVES]
    for _ in range(200):
        points = front_walk(designs, start, OBJECTIVES, (bound,), ring, objectives, 2)
        if not points:
            break
        designs += [_solve(u, ring) | {"problem": p.label} for u, p in points]
    finals = {}
    for d in designs[1:]:
        finals[d["problem"]] = d
    for d in finals.values():
        assert bound.violation(d["solver"]["oil_left_downstroke"][0]) <= 1e-6
    assert finals["fmep_total"]["solver"]["oil_left_downstroke"][0] == pytest.approx(bound.bound, rel=1e-5)
