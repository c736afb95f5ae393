"""How the loop chooses a round's designs on its model of the region: the mean's step with the
constraints backed off, constrained expected improvement (of the front's hypervolume, with two
objectives) and Thompson draws, each the best of random candidates polished by SLSQP
(pipelines.optimization.loop)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipelines.optimization.members import EXPECTED_IMPROVEMENT
from pipelines.optimization.problem import Constraint, Objective
from pipelines.optimization.record import Proposal
from pipelines.optimization.trust_region import box
from pipelines.optimization.verdicts import scalarise

__all__ = [
    "BACKOFF",
    "MIN_DISTANCE",
    "POLISH_ITERATIONS",
    "POLISH_STEP",
    "choose",
    "expected_hypervolume_improvement",
    "recorded_prediction",
    "sobol_points",
]

# Candidates closer than this (unit cube) to a verified design are not chosen again.
MIN_DISTANCE = 1e-6
# The polish of a chosen design (_polish): SLSQP iterations at most, and its finite-difference step
# in the unit cube.
POLISH_ITERATIONS, POLISH_STEP = 50, 1e-3
# The design chosen by the model's mean meets each constraint by this many of the model's standard
# deviations: the exploiting step stays feasible where the model is sure and stays near the
# verified designs where it is not (the sample paths explore beyond).
BACKOFF = 1.0


def sobol_points(dimension: int, n: int, rng: np.random.Generator) -> NDArray:
    """The first n points (n, dimension) of a scrambled Sobol' sample of the next power of 2 (its
    balance needs one; its first points are as well spread as any n of them)."""
    from scipy.stats import qmc

    return qmc.Sobol(dimension, scramble=True, seed=rng).random_base2(max(math.ceil(math.log2(n)), 0))[:n]


def choose(
    model: Any,
    *,
    space: Any,
    operating: Sequence[Any],
    objectives: Sequence[Objective],
    constraints: Sequence[Constraint],
    failure: Any,
    centres: Callable[[NDArray], NDArray],
    length: float,
    step: float,
    count: int,
    exploit_first: bool,
    candidates: int,
    avoid: NDArray,
    scale: NDArray,
    ideal: NDArray,
    rng: np.random.Generator,
    front: NDArray | None = None,
    reference: NDArray | None = None,
) -> list[Proposal]:
    """``count`` ring designs by Thompson sampling in the trust region.

    Design j is chosen by a draw of the posterior, the model's member j (members in a random order,
    ``rng``; a batch larger than the model's members goes round again), in the box of side
    ``length``. When ``exploit_first`` (the loop's rule for batches of two or more, also when the
    budget's last batch is smaller, so that a loop's first runs do not depend on its budget), the
    first is chosen by the model's mean in the box of side ``step``, each constraint backed off by
    BACKOFF standard deviations (exploitation: a trust-region step on the model), and with one
    objective the second by the constrained expected improvement of the model (member
    EXPECTED_IMPROVEMENT; :func:`_log_expected_improvement` plus the log probability that each
    constraint is met, as Optuna's GPSampler and Gardner et al. 2014) in the whole cube; with two,
    the second by the constrained expected hypervolume improvement (:func:`expected_hypervolume_improvement`
    on the verified ``front`` (k, 2) below ``reference`` (2,), both signed and over ``scale``).
    Each with its own objective ``weights`` (two objectives: uniform on the simplex) about the box
    centred at ``centres(weights)`` (unit cube): of ``candidates`` scrambled Sobol' designs in the
    box, the best score (:func:`scalarise`) among those predicted feasible (every constraint at
    every point, and a predicted failure probability at most
    pipelines.optimization.failure.MAX_FAILURE_PROBABILITY), else the least total violation; then polished by
    :func:`_polish` on the same predictions. Designs within MIN_DISTANCE of ``avoid`` (n, r) (unit
    cube) or of one chosen before are left out. Returns per design its :class:`Proposal`: ``unit``
    (r,), ``ring`` values [their units], the ``member`` (None: the mean), the ``weights``, its
    ``sampled`` objective values (the mean's for EXPECTED_IMPROVEMENT), the model's ``predicted``
    mean, ``predicted_feasible`` and the recorded ``prediction``.
    """
    from scipy.spatial import cKDTree

    from pipelines.optimization.problem import ring_variables

    scores = _RegionScores(model, space, tuple(ring_variables(space)), tuple(operating), tuple(objectives),
                           tuple(constraints), failure, scale, ideal, front, reference)  # fmt: skip
    ring = scores.ring
    order = rng.permutation(model.members)
    chosen: list[Proposal] = []
    taken = [np.asarray(avoid, dtype=float).reshape(-1, len(ring))]
    for j in range(count):
        member = _member(j, order, exploit_first, two_objectives=len(objectives) == 2, front=front)
        weights = rng.dirichlet(np.ones(len(objectives)))
        # The expected improvement searches the whole cube: the global half of the batch, beside
        # the mean's local step, so that a better basin outside the region can still be found.
        low, high = box(centres(weights), {None: step, EXPECTED_IMPROVEMENT: 1.0}.get(member, length))
        unit = low + (high - low) * sobol_points(len(ring), candidates, rng)
        known = np.concatenate(taken)
        if len(known):
            unit = unit[cKDTree(known).query(unit)[0] > MIN_DISTANCE]

        def score(u: NDArray, member: int | str | None = member, weights: NDArray = weights
                  ) -> tuple[NDArray, NDArray]:  # fmt: skip
            return scores.score(np.atleast_2d(u), member, weights)

        values, violations = score(unit)
        total = np.maximum(violations, 0.0).sum(axis=1)
        feasible = total <= 0.0
        pick = int(np.flatnonzero(feasible)[np.argmin(values[feasible])]) if feasible.any() else int(np.argmin(total))
        best = _polish(score, unit[pick], low, high)
        if len(known) and cKDTree(known).query(best)[0] <= MIN_DISTANCE:
            best = unit[pick]
        chosen.append(scores.proposal(best, member, weights))
        taken.append(best[None, :])
    return chosen


def _member(j: int, order: NDArray, exploit_first: bool, *, two_objectives: bool, front: NDArray | None
            ) -> int | str | None:  # fmt: skip
    """What chooses a round's design ``j`` (:func:`choose`): the mean (None) first and expected
    improvement second where the batch exploits first, else the member ``order[j]`` (cyclically)."""
    if exploit_first and j == 0:
        return None
    if exploit_first and j == 1 and (not two_objectives or front is not None):
        return EXPECTED_IMPROVEMENT
    return int(order[j % len(order)])


@dataclass(frozen=True)
class _RegionScores:
    """The region model's scores of designs of the unit cube for :func:`choose`: the problem (its
    ring variables, operating points, objectives, constraints and failure classifier) and the
    scalarisation's ``scale`` (m,) and ``ideal`` (m,); with two objectives the verified ``front``
    (k, 2) and its ``reference`` (2,), signed and over ``scale``."""

    model: Any
    space: Any
    ring: tuple[Any, ...]
    operating: tuple[Any, ...]
    objectives: tuple[Objective, ...]
    constraints: tuple[Constraint, ...]
    failure: Any
    scale: NDArray
    ideal: NDArray
    front: NDArray | None
    reference: NDArray | None

    def matrix(self, unit: NDArray) -> NDArray:
        """The model's inputs (p n, k) of the designs ``unit`` (n, r) at every operating point."""
        from pipelines.optimization.problem import design_matrix

        values = np.column_stack([v.from_unit(unit[:, k]) for k, v in enumerate(self.ring)])
        return design_matrix(self.space, values, self.operating)

    def score(self, unit: NDArray, member: int | str | None, weights: NDArray) -> tuple[NDArray, NDArray]:
        """Lower-is-better scores (n,) and constraint violations (n, c) of the designs ``unit``
        (n, r) as ``member`` sees them: the expected improvement's, or the scalarised objectives
        of the mean's or a member's prediction under ``weights`` (m,)."""
        if member == EXPECTED_IMPROVEMENT:
            return self.acquisition(unit)
        objective_values, violations = self.predict(unit, member)
        return scalarise(objective_values, self.objectives, self.scale, weights, self.ideal), violations

    def predict(self, unit: NDArray, member: int | None) -> tuple[NDArray, NDArray]:
        """Objective values (n, m) and constraint violations (n, c) [relative; <= 0 met] of the
        designs ``unit`` (n, r) under ``member`` (None: the model's mean, each constraint backed off
        by BACKOFF of its spread)."""
        from pipelines.optimization.failure import MAX_FAILURE_PROBABILITY

        model, points, n = self.model, len(self.operating), len(unit)
        column = {name: k for k, name in enumerate(model.scalar_names)}
        matrix = self.matrix(unit)
        if member is None:
            prediction = model.predict(matrix)
            sampled = np.column_stack([prediction.mean[name] for name in model.scalar_names])  # (p n, k)
            margin = BACKOFF * np.column_stack([prediction.std[name] for name in model.scalar_names])
        else:
            sampled, margin = model.member_means(matrix, member), np.zeros((points * n, len(column)))

        def per_point(name: str, array: NDArray) -> NDArray:
            return array[:, column[name]].reshape(points, n)

        objective_values = np.column_stack([per_point(o.name, sampled).mean(axis=0) for o in self.objectives])
        violations = [(c.violation(per_point(c.name, sampled)) + per_point(c.name, margin) / abs(c.bound)).max(axis=0)
                      for c in self.constraints]  # fmt: skip
        if self.failure is not None:
            violations.append(self.failure.probability(matrix).reshape(points, n).max(axis=0) - MAX_FAILURE_PROBABILITY)
        return objective_values, np.column_stack(violations) if violations else np.zeros((n, 0))

    def acquisition(self, unit: NDArray) -> tuple[NDArray, NDArray]:
        """Minus the log of the first objective's expected improvement on the best feasible verified
        value (two objectives: of the front's hypervolume) times the probability that every
        constraint is met at every point (n,), and the failure probability's excess (n, 1 or 0), of
        the designs ``unit`` (n, r)."""
        from scipy.stats import norm

        from pipelines.optimization.failure import MAX_FAILURE_PROBABILITY

        points, n = len(self.operating), len(unit)
        matrix = self.matrix(unit)
        prediction = self.model.predict(matrix)
        means, spreads = [], []
        for o in self.objectives:
            mean = o.sign * prediction.mean[o.name].reshape(points, n).mean(axis=0)
            spread = np.sqrt((prediction.std[o.name].reshape(points, n) ** 2).sum(axis=0)) / points
            means.append(mean)
            spreads.append(np.maximum(spread, 1e-12 * np.abs(mean)))
        if len(self.objectives) == 1:
            mean, spread = means[0], spreads[0]
            log_score = _log_expected_improvement((self.ideal[0] * self.scale[0] - mean) / spread) + np.log(spread)
        else:
            mean, spread = np.column_stack(means) / self.scale, np.column_stack(spreads) / self.scale
            improvement = expected_hypervolume_improvement(mean, spread, self.front, self.reference)
            log_score = np.log(np.maximum(improvement, np.finfo(float).tiny))
        for c in self.constraints:
            margin = -c.violation(prediction.mean[c.name]) * abs(c.bound) / np.maximum(prediction.std[c.name], 1e-300)
            log_score += norm.logcdf(margin).reshape(points, n).sum(axis=0)
        violations = np.zeros((n, 0))
        if self.failure is not None:
            excess = self.failure.probability(matrix).reshape(points, n).max(axis=0) - MAX_FAILURE_PROBABILITY
            violations = excess[:, None]
        return -log_score, violations

    def proposal(self, unit: NDArray, member: int | str | None, weights: NDArray) -> Proposal:
        """The chosen design ``unit`` (r,) as a :class:`Proposal`: ``member``'s sampled objectives
        (the mean's for the expected improvement), the model's prediction and whether the draw met
        every constraint."""
        objective_values, violations = self.predict(unit[None, :], None if member == EXPECTED_IMPROVEMENT else member)
        values = np.array([v.from_unit(unit[k : k + 1])[0] for k, v in enumerate(self.ring)])
        prediction = self.model.predict(self.matrix(unit[None, :]))
        return Proposal(
            unit=tuple(map(float, unit)), ring=dict(zip([v.path for v in self.ring], map(float, values), strict=True)),
            member=member, weights=tuple(weights.tolist()),
            sampled={o.name: float(objective_values[0, i]) for i, o in enumerate(self.objectives)},
            predicted={o.name: float(np.mean(prediction.mean[o.name])) for o in self.objectives},
            predicted_feasible=bool(np.all(violations <= 0.0)),
            prediction=recorded_prediction(self.model, prediction),
        )  # fmt: skip


def expected_hypervolume_improvement(mean: NDArray, spread: NDArray, front: NDArray, reference: NDArray) -> NDArray:
    """The expected growth (n,) of the hypervolume of ``front`` (k, 2) bounded by ``reference``
    (2,), both objectives minimised, by a point of independent normal objectives of ``mean`` and
    ``spread`` (n, 2) each (Emmerich et al. 2006; exact in two dimensions). The region the front
    leaves free below the reference is, between consecutive first objectives a_i <= x < a_(i+1)
    of the front sorted by it (a_0 = -inf, a_(k+1) = reference[0]), the strip below b_i (the i-th
    point's second objective; b_0 = reference[1]); the point's share of strip i is
    (a_(i+1) - max(y1, a_i))^+ (b_i - y2)^+, whose expectation factorises into
    (G(a_(i+1)) - G(a_i)) H(b_i), G(c) = E[(c - y1)^+] and H(b) = E[(b - y2)^+]."""
    from scipy.stats import norm

    front = np.asarray(front, dtype=float).reshape(-1, 2)
    front = front[np.all(front < reference, axis=1)]
    order = np.argsort(front[:, 0], kind="stable")
    a, b = [-np.inf], [reference[1]]
    for first, second in front[order]:
        if second < b[-1]:  # the dominated points leave the staircase
            a.append(first)
            b.append(second)
    a.append(reference[0])
    a, b = np.array(a), np.array(b)

    def below(level: NDArray, mean: NDArray, spread: NDArray) -> NDArray:
        """E[(level - y)^+] (n, cells) of y ~ N(mean, spread^2) (n, 1); 0 at a level of -inf."""
        unbounded = np.isinf(level)
        gap = np.where(unbounded, 0.0, level) - mean
        return np.where(unbounded, 0.0, gap * norm.cdf(gap / spread) + spread * norm.pdf(gap / spread))

    widths = below(a[None, 1:], mean[:, :1], spread[:, :1]) - below(a[None, :-1], mean[:, :1], spread[:, :1])
    heights = below(b[None, :], mean[:, 1:], spread[:, 1:])
    return np.maximum(widths * heights, 0.0).sum(axis=1)


def recorded_prediction(model: Any, prediction: Any) -> dict[str, dict[str, list[float]]]:
    """A design's prediction as the record keeps it: per output the mean and the uncalibrated
    spread (the std over ``model.spread_scale``) at each operating point (spread_scale reads them)."""
    return {name: {"mean": prediction.mean[name].tolist(),
                   "raw_std": (prediction.std[name] / model.spread_scale[k]).tolist()}
            for k, name in enumerate(model.scalar_names)}  # fmt: skip


def _log_expected_improvement(z: NDArray) -> NDArray:
    """log(phi(z) + z Phi(z)) (n,), the log of the expected improvement of a unit normal beyond -z,
    without underflow far below the incumbent (Ament et al. 2023, "Unexpected improvements to
    expected improvement"): for z < -1 as log phi(z) + log1p(z Phi(z) / phi(z)), the ratio by the
    scaled complementary error function."""
    from scipy.special import erfcx
    from scipy.stats import norm

    z = np.asarray(z, dtype=float)
    near = z > -1.0
    result = np.empty_like(z)
    result[near] = np.log(norm.pdf(z[near]) + z[near] * norm.cdf(z[near]))
    far = z[~near]
    result[~near] = norm.logpdf(far) + np.log1p(far * erfcx(-far / math.sqrt(2.0)) * math.sqrt(math.pi / 2.0))
    return result


def _polish(score: Callable[[NDArray], tuple[NDArray, NDArray]], start: NDArray, low: NDArray, high: NDArray
            ) -> NDArray:  # fmt: skip
    """The design (r,) (unit cube) SLSQP reaches from ``start`` within the box [low, high]:
    minimising the score with every violation <= 0 (``score(u)`` gives both for u (n, r)); kept
    only if it is predicted feasible and scores better than ``start`` (or, from an infeasible start,
    violates less), else ``start``.

    The best of a few thousand random designs in a 9-D box lies a long way from the box's best under
    a smooth model: the polish takes it there. Finite differences of POLISH_STEP, or of 1 % of the
    box's side where that is less: the network computes in float32 (relative round-off 1e-7), so a
    step of 1e-8 would difference round-off.
    """
    from scipy.optimize import minimize

    cache: dict[bytes, tuple[NDArray, NDArray]] = {}
    h = min(POLISH_STEP, 1e-2 * float(np.min(high - low)))  # a small box's differences stay inside it

    def at(u: NDArray) -> tuple[NDArray, NDArray]:
        """Score and violations at u and at its r forward steps, in one prediction, kept for the
        objective, the constraints and their gradients of the same point."""
        key = u.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = score(np.vstack([u, u + h * np.eye(len(u))]))
        return cache[key]

    def objective(u: NDArray) -> float:
        return float(at(u)[0][0])

    def gradient(u: NDArray) -> NDArray:
        values = at(u)[0]
        return (values[1:] - values[0]) / h

    def margins(u: NDArray) -> NDArray:
        return -at(u)[1][0]

    def margin_gradient(u: NDArray) -> NDArray:
        violations = at(u)[1]
        return -(violations[1:] - violations[0]).T / h

    start_score, start_violations = score(start)
    start_excess = float(np.maximum(start_violations, 0.0).sum())
    with np.errstate(all="ignore"):
        result = minimize(objective, start, jac=gradient, method="SLSQP", bounds=list(zip(low, high, strict=True)),
                          constraints=[{"type": "ineq", "fun": margins, "jac": margin_gradient}]
                          if start_violations.shape[1] else [], options={"maxiter": POLISH_ITERATIONS})  # fmt: skip
    end = np.clip(result.x, low, high)
    end_score, end_violations = score(end)
    end_excess = float(np.maximum(end_violations, 0.0).sum())
    if start_excess > 0:
        return end if end_excess < start_excess else start
    return end if end_excess <= 0 and end_score[0] < start_score[0] else start
