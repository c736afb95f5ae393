"""The loop's verdicts on its verified designs: their values per operating point, feasibility
and violation, the scalarised objectives, the best design, the front's hypervolume, whether a
round improved, and the calibration of the model's spread on the designs it predicted
(pipelines.optimization.loop)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from pipelines.optimization.problem import Constraint, Objective
from pipelines.optimization.record import LoopDesign, Solve, Verdict

__all__ = [
    "AUGMENTATION",
    "IMPROVEMENT",
    "best_design",
    "front_volume",
    "improves",
    "judge",
    "progress_score",
    "scalarise",
    "spread_scale",
    "verified_entries",
]

# An improvement smaller than this fraction of the best value is no improvement (TuRBO's 1e-3).
IMPROVEMENT = 1e-3
# ParEGO's augmentation of the Chebyshev scalarisation, which keeps weakly dominated designs out.
AUGMENTATION = 0.05


def verified_entries(rows: Sequence[dict], names: Sequence[str], points: int,
                     gradient_paths: Sequence[str] = ()) -> list[Solve]:  # fmt: skip
    """Per design, its :class:`Solve` from its solver rows (ordered point-major, as design_matrix
    stacks them: every design at point 0, then at point 1, ...): each output's values per point,
    the row ids, and whether every solve succeeded and converged; with ``gradient_paths``, also the
    gradients {name: per point, d name / d path for each path [its units]} from the rows'
    sensitivity columns (NaN where a row has none)."""
    from hifi_solver.dynamics.sensitivity import column_name

    designs = len(rows) // points
    result = []
    for j in range(designs):
        at = [rows[k * designs + j] for k in range(points)]
        ok = all(r["status"] == "ok" and r.get("converged", 0) == 1 for r in at)
        values = {name: [float(r.get(name, math.nan)) for r in at] for name in names}
        gradients = None
        if gradient_paths:
            gradients = {name: [[float(r.get(column_name(name, path), math.nan)) for path in gradient_paths]
                                for r in at] for name in names}  # fmt: skip
        result.append(Solve(ok, tuple(r["id"] for r in at), values, gradients))
    return result


def judge(solve: Solve, objectives: Sequence[Objective], constraints: Sequence[Constraint]) -> Verdict:
    """The :class:`Verdict` of a solve: objectives (mean over points), ``violation`` (the sum of
    the positive relative violations at the worst point, inf when a solve failed) and ``feasible``
    (every solve converged, every constraint met at every point)."""
    summary = {o.name: float(np.mean(solve.values[o.name])) for o in objectives}
    worst = [float(np.max(c.violation(np.asarray(solve.values[c.name])))) for c in constraints]
    violation = 0.0
    for value in worst:
        violation += max(value, 0.0)
    if not solve.ok or not math.isfinite(violation):
        violation = math.inf
    violations = {c.label: value for c, value in zip(constraints, worst, strict=True)}
    return Verdict(summary, bool(solve.ok and violation == 0.0), bool(solve.ok), violation, violations)


def scalarise(values: NDArray, objectives: Sequence[Objective], scale: NDArray, weights: NDArray,
               ideal: NDArray) -> NDArray:  # fmt: skip
    """Lower-is-better score (n,) of objective values (n, m) [their units]: ``sign * value / scale``
    for one objective; for two, the augmented Chebyshev scalarisation with ``weights`` (m,) of those
    signed, scaled values about ``ideal`` (m,), the best of each so far."""
    signed = values * np.array([o.sign for o in objectives]) / scale
    if len(objectives) == 1:
        return signed[:, 0]
    terms = weights * (signed - ideal)
    return terms.max(axis=1) + AUGMENTATION * terms.sum(axis=1)


def front_volume(history: Sequence[LoopDesign], objectives: Sequence[Objective], reference: NDArray) -> float:
    """Hypervolume of the feasible verified designs' two signed objectives, bounded by the
    reference design's (pipelines.optimization.pareto.hypervolume_2d; both minimised after the sign)."""
    from pipelines.optimization.pareto import hypervolume_2d

    signs = np.array([o.sign for o in objectives])
    points = np.array([[d.verdict.objectives[o.name] for o in objectives] for d in history if d.verdict.feasible])
    return hypervolume_2d(points.reshape(-1, 2) * signs, reference * signs) if len(points) else 0.0


def best_design(history: Sequence[LoopDesign], objective: Objective) -> LoopDesign | None:
    """The feasible verified design of the best ``objective`` (None if none is feasible)."""
    feasible = [d for d in history if d.verdict.feasible]
    return min(feasible, key=lambda d: objective.sign * d.verdict.objectives[objective.name]) if feasible else None


def progress_score(history: Sequence[LoopDesign], objectives: Sequence[Objective], reference: NDArray
              ) -> tuple[bool, float]:  # fmt: skip
    """How far the verified designs have come, as (any feasible, a score to lower): while none is
    feasible, the least total violation; then minus the hypervolume (two objectives) or the
    signed best objective (one)."""
    if not any(d.verdict.feasible for d in history):
        return False, min(d.verdict.violation for d in history)
    if len(objectives) == 2:
        return True, -front_volume(history, objectives, reference)
    best = best_design(history, objectives[0])
    return True, objectives[0].sign * best.verdict.objectives[objectives[0].name]


def spread_scale(history: Sequence[LoopDesign], names: Sequence[str]) -> NDArray:
    """The calibration (k,) of the members' spread for ``names``, from every design the loop chose
    with a model and then solved: each one's prediction was made before its solve, by an ensemble
    like the one to calibrate (surrogate.scalar_ensemble.calibrated_scale)."""
    from surrogate.scalar_ensemble import calibrated_scale

    predicted = [d for d in history if d.prediction and d.verdict.ok]
    if not predicted:
        return np.ones(len(names))

    def stacked(value: Callable[[LoopDesign, str], Sequence[float]]) -> NDArray:
        """(designs * points, k): a row per design and operating point."""
        return np.vstack([np.column_stack([value(d, name) for name in names]) for d in predicted])

    mean = stacked(lambda d, name: d.prediction[name]["mean"])
    spread = stacked(lambda d, name: d.prediction[name]["raw_std"])
    truth = stacked(lambda d, name: d.solve.values[name])
    return calibrated_scale(mean, spread, truth)


def improves(before: tuple[bool, float], after: tuple[bool, float]) -> bool:
    """Whether ``after`` (:func:`progress_score`) improves on ``before``: the first feasible design
    does; otherwise a score lower by more than IMPROVEMENT of it."""
    if after[0] != before[0]:
        return after[0]
    return after[1] < before[1] - IMPROVEMENT * abs(before[1])
