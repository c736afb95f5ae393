"""The closed optimisation loop behind `tlocr optimize`: learn from every solver run, choose where to run next.

A trust-region Bayesian optimisation in the manner of TuRBO and SCBO (Eriksson et al. 2019,
"Scalable global optimization via local Bayesian optimization"; Eriksson and Poloczek 2021,
"Scalable constrained Bayesian optimization"), with a trust-region step on the model's mean whose
size follows the ratio of verified to predicted decrease (TREGO, Diouane et al. 2023). The model of
the region (``LoopOptions.model``) is a Gaussian process per output (surrogate.region_gp, the
default) or a cross-validated MLP ensemble (surrogate.scalar_ensemble); both give a mean, a spread
and members that are draws of the posterior. One run of :func:`optimize`:

1. the default design is solved at the operating points (rows of source "reference"): the
   verified values every comparison and the default constraints use, and the first centre of the
   trust region;
2. while the dataset has fewer usable rows than the model needs (``initial``), designs of a
   scrambled Sobol' sample of the first trust region are solved;
3. per round, until ``budget`` solver runs are spent: the model of the objectives and the
   constrained outputs is refitted on every usable row of the dataset (any operating point: the
   operating variables are inputs), starting from the previous round's fit, its spread calibrated
   on the loop's own record of predictions made before their solves; a failure classifier is
   fitted on the dataset's failed rows; ``batch`` designs are chosen (:func:`choose`): with two or
   more, the first by the model's mean in the step's box with each constraint backed off by
   BACKOFF standard deviations, the second by constrained expected improvement over the whole
   cube (two objectives: of the verified front's hypervolume), the others each by one member
   (Thompson sampling), each as the best of
   ``candidates`` random designs in its box (the least violating when none is predicted
   feasible), polished by SLSQP on the same predictions; they are solved side by side (source
   "optimisation"); the trust region moves to the best verified design, doubles after
   SUCCESS_TOLERANCE rounds that improved it, halves after ``failure_tolerance`` rounds that did
   not, and starts again at its first size below LENGTH_MIN; the step's box doubles when the mean's
   design reached RATIO_GOOD of its predicted decrease and halves below RATIO_POOR;
4. the report: verified against predicted values, the improvement over the default design and
   over the best initial design at the same operating points, the best value against solver runs,
   the trust region's size, PNG plots and Sobol sensitivities of the last model. All in the MLflow
   experiment "tlocr-optimization".

With ``LoopOptions.gradients`` every run also computes the solver's derivatives (its tangent,
docs/model.md 3.9.8; the dataset holds them), the model needs two usable rows instead of d + 2,
and the round's first designs (the initial designs' too) are the next points scipy's SLSQP asks
for on the solver's values and gradients from the default design (pipelines.workflows.sqp), in
place of the model's: with one objective, its SLSQP's next point in place of the mean's design;
with two, the front walk's, one per ray running (rays from the default design's objectives,
their directions bisected), as many as the batch holds; one objective's SLSQP starts again
from the model's design of least value plus violation far from the basins found once it has
converged (pipelines.workflows.sqp.restart). The model chooses the designs the SQP leaves, and
all of them once every problem has converged.

Two objectives are scalarised per chosen design by a random augmented Chebyshev weighting of the
objectives relative to the default design (ParEGO, Knowles 2006), and the region's "improved" is
then a growth of the verified front's hypervolume. Objectives are minimised or maximised
(Objective.direction): every comparison reads ``sign * value``, lower is better. While no verified
design meets the constraints, the best design is the one of least total relative violation.

The loop record (``loop.json`` in the output folder, written atomically after every step) holds
the settings, the reference, the finished rounds and the trust region; the model of the last fit
is kept in ``model/``. Every verified design is also a trial of an Optuna study (``study.log`` in
the output folder, or the user's storage: pipelines.workflows.study), for Optuna's own tools. A
round's chosen designs are recorded before they are solved: a rerun with the same settings solves
the ones missing (the stored ones are not solved again) and goes on.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipelines.workflows.members import EXPECTED_IMPROVEMENT, SQP
from pipelines.workflows.search import DEFAULT_OBJECTIVES, Constraint, Objective

__all__ = [
    "OPTIMIZATION_EXPERIMENT",
    "LoopOptions",
    "LoopReport",
    "TrustRegion",
    "box",
    "choose",
    "expected_hypervolume_improvement",
    "failure_tolerance",
    "judge",
    "optimize",
    "parse_constraint",
    "sobol_points",
]

OPTIMIZATION_EXPERIMENT = "tlocr-optimization"
RECORD = "loop.json"
MODEL = "model"
STUDY = "study.log"

# The trust region, a box of side ``length`` in the unit cube of the ring variables (log units for
# a log-scaled one). TuRBO's rules with its tolerances: double after 3 improving rounds in a row,
# halve after ceil(max(4, d) / batch) rounds without, restart below 2^-7 of the cube. Its first
# side, 0.4, is half TuRBO's 0.8: TuRBO's lengths are weighted by the GP's length scales, whose
# geometric mean is then 0.8, while an unweighted box of side 0.8 about the default design would
# span most of the cube, and the region is to start local.
LENGTH_INIT, LENGTH_MIN, LENGTH_MAX = 0.4, 0.5**7, 1.6
SUCCESS_TOLERANCE = 3
# The box of the model mean's design (TrustRegion.step): its first side, and the ratios of the
# verified to the predicted decrease above which it doubles and below which it halves.
STEP_INIT = 0.1
RATIO_GOOD, RATIO_POOR = 0.75, 0.25
# An improvement smaller than this fraction of the best value is no improvement (TuRBO's 1e-3).
IMPROVEMENT = 1e-3
# ParEGO's augmentation of the Chebyshev scalarisation, which keeps weakly dominated designs out.
AUGMENTATION = 0.05
# Candidates closer than this (unit cube) to a verified design are not chosen again.
MIN_DISTANCE = 1e-6
# The fit's learning rate: full batches of at most a few hundred rows take a larger step than the
# surrogate's minibatches of 64 (surrogate.ensemble_training.TrainConfig's 3e-3).
LEARNING_RATE = 1e-2
# The polish of a chosen design (_polish): SLSQP iterations at most, and its finite-difference step
# in the unit cube.
POLISH_ITERATIONS, POLISH_STEP = 50, 1e-3
# The design chosen by the model's mean meets each constraint by this many of the model's standard
# deviations: the exploiting step stays feasible where the model is sure and stays near the
# verified designs where it is not (the sample paths explore beyond).
BACKOFF = 1.0
# The models of the region (LoopOptions.model): Gaussian processes (surrogate.region_gp) or the
# cross-validated MLP ensemble (surrogate.scalar_ensemble).
MODELS = ("gp", "ensemble")


@dataclass(frozen=True)
class LoopOptions:
    """Settings of a loop: ``budget`` solver runs of new designs (the reference not counted),
    ``batch`` designs a round (None: the number of workers), ``initial`` designs of the first trust
    region solved before the first model (None: as many as the dataset lacks of d + 2 usable rows,
    d the number of design variables), ``candidates`` random designs each chosen design is the best
    of; ``constraints`` None for the defaults (the default design's verified values);
    ``operating`` as `--operating` items; ``model`` of the region (MODELS); ``max_epochs`` of each
    fit of the ensemble; ``gradients``: every run also computes the solver's derivatives (its
    tangent, docs/model.md 3.9.8, in a dataset with sensitivities), and the round's first designs
    are the next points of SQPs on the solver's values and gradients (pipelines.workflows.sqp:
    one objective's, or the walk along the front of two), the others as without."""

    budget: int = 20
    batch: int | None = None
    initial: int | None = None
    candidates: int = 2048
    seed: int = 0
    objectives: tuple[Objective, ...] = DEFAULT_OBJECTIVES
    constraints: tuple[Constraint, ...] | None = None
    operating: tuple[str, ...] = ()
    workers: int | None = None
    max_epochs: int = 2000
    model: str = "gp"
    gradients: bool = False

    def __post_init__(self) -> None:
        for name, least in (("budget", 1), ("candidates", 1), ("max_epochs", 1), ("seed", 0)):
            _check_integer(name, getattr(self, name), least)
        for name in ("batch", "initial", "workers"):
            if getattr(self, name) is not None:
                _check_integer(name, getattr(self, name), 0 if name == "initial" else 1)
        if not isinstance(self.gradients, bool):
            raise ValueError(f"gradients = {self.gradients!r} is not allowed: expected True or False")
        if self.model not in MODELS:
            raise ValueError(f"model = {self.model!r} is not allowed: expected one of {', '.join(MODELS)}")
        if not 1 <= len(self.objectives) <= 2:
            raise ValueError(f"objectives = {[o.name for o in self.objectives]} is not allowed: expected one or two")
        if len({o.name for o in self.objectives}) != len(self.objectives):
            raise ValueError(f"objectives repeat an output: {', '.join(o.name for o in self.objectives)}")

    def settings(self) -> dict[str, Any]:
        """What a resumed loop must share with the first run (the number of workers may change)."""
        data = asdict(self)
        data.pop("workers")
        return json.loads(json.dumps(data, default=lambda value: getattr(value, "value", str(value))))


def _check_integer(name: str, value: Any, least: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < least:
        raise ValueError(f"{name} = {value!r} is not allowed: expected an integer >= {least}")


def parse_constraint(text: str) -> Constraint:
    """``NAME<=VALUE`` or ``NAME>=VALUE`` (the output's SI unit) as a Constraint."""
    for operator, kind in (("<=", "max"), (">=", "min")):
        name, sep, value = text.partition(operator)
        if sep:
            try:
                return Constraint(name.strip(), float(value), kind)
            except ValueError as error:
                raise ValueError(f"--constraint {text!r}: {error}") from None
    raise ValueError(f"--constraint {text!r} is not allowed: expected NAME<=VALUE or NAME>=VALUE")


# -- the trust region ---------------------------------------------------------------------------


@dataclass(frozen=True)
class TrustRegion:
    """Side ``length`` of the box (unit cube), the improving and non-improving rounds in a row,
    the restarts so far, and the side ``step`` of the smaller box about the same centre in which
    the model's mean chooses its design (:func:`step_after`)."""

    length: float = LENGTH_INIT
    successes: int = 0
    failures: int = 0
    restarts: int = 0
    step: float = STEP_INIT

    def after(self, improved: bool, failure_tolerance: int, ratio: float | None = None) -> TrustRegion:
        """The region after a round that ``improved`` the best design or did not, whose design of
        the model's mean reached ``ratio`` of its predicted decrease (None: no such design)."""
        successes, failures = (self.successes + 1, 0) if improved else (0, self.failures + 1)
        length = self.length
        if successes >= SUCCESS_TOLERANCE:
            length, successes = min(2.0 * length, LENGTH_MAX), 0
        elif failures >= failure_tolerance:
            length, failures = length / 2.0, 0
        if length < LENGTH_MIN:
            return TrustRegion(LENGTH_INIT, 0, 0, self.restarts + 1)
        step = self.step if ratio is None else step_after(self.step, ratio)
        return TrustRegion(length, successes, failures, self.restarts, min(step, length))


def step_after(step: float, ratio: float) -> float:
    """The mean's box after its design reached ``ratio`` of the decrease the mean predicted (the
    trust-region ratio test of TREGO, Diouane et al. 2023, and of SQP): twice the side at
    RATIO_GOOD or more, half below RATIO_POOR (an infeasible or failed design's ratio is -inf),
    never below LENGTH_MIN."""
    if ratio >= RATIO_GOOD:
        return 2.0 * step
    return max(step / 2.0, LENGTH_MIN) if ratio < RATIO_POOR else step


def failure_tolerance(dimension: int, batch: int) -> int:
    """TuRBO's rounds without improvement before the region halves: ceil(max(4, d) / batch)."""
    return math.ceil(max(4, dimension) / batch)


def box(centre: NDArray, length: float) -> tuple[NDArray, NDArray]:
    """Lower and upper corners (d,) of the trust region: the box of side ``length`` about ``centre``
    (unit cube), moved (not cut) to lie inside the cube where it fits, so that a centre on a bound
    keeps a full-sized region."""
    half = min(length, 1.0) / 2.0
    low = np.clip(centre - half, 0.0, max(1.0 - 2.0 * half, 0.0))
    return low, np.minimum(low + 2.0 * half, 1.0)


# -- judging verified designs -------------------------------------------------------------------


def _verified(rows: Sequence[dict], names: Sequence[str], points: int,
              gradient_paths: Sequence[str] = ()) -> list[dict[str, Any]]:  # fmt: skip
    """Per design, from its solver rows (ordered point-major, as design_matrix stacks them: every
    design at point 0, then at point 1, ...): each output's values per point (lists), the row ids,
    and ``ok``, whether every solve succeeded and converged; with ``gradient_paths``, also
    ``gradients`` {name: per point, d name / d path for each path [its units]} from the rows'
    sensitivity columns (NaN where a row has none)."""
    from hifi_solver.dynamics.sensitivity import column_name

    designs = len(rows) // points
    result = []
    for j in range(designs):
        at = [rows[k * designs + j] for k in range(points)]
        ok = all(r["status"] == "ok" and r.get("converged", 0) == 1 for r in at)
        entry = {"ok": ok, "ids": [r["id"] for r in at],
                 **{name: [float(r.get(name, math.nan)) for r in at] for name in names}}  # fmt: skip
        if gradient_paths:
            entry["gradients"] = {name: [[float(r.get(column_name(name, path), math.nan)) for path in gradient_paths]
                                         for r in at] for name in names}  # fmt: skip
        result.append(entry)
    return result


def judge(verified: dict[str, Any], objectives: Sequence[Objective], constraints: Sequence[Constraint]
          ) -> dict[str, Any]:  # fmt: skip
    """Objectives (mean over points), ``violation`` (the sum of the positive relative violations at
    the worst point, inf when a solve failed) and ``feasible`` (every solve converged, every
    constraint met at every point) of a verified design."""
    summary = {o.name: float(np.mean(verified[o.name])) for o in objectives}
    violation = 0.0
    for c in constraints:
        violation += max(float(np.max(c.violation(np.asarray(verified[c.name])))), 0.0)
    if not verified["ok"] or not math.isfinite(violation):
        violation = math.inf
    return summary | {"feasible": bool(verified["ok"] and violation == 0.0), "ok": verified["ok"],
                      "violation": violation}  # fmt: skip


def _scalarise(values: NDArray, objectives: Sequence[Objective], scale: NDArray, weights: NDArray,
               ideal: NDArray) -> NDArray:  # fmt: skip
    """Lower-is-better score (n,) of objective values (n, m) [their units]: ``sign * value / scale``
    for one objective; for two, the augmented Chebyshev scalarisation with ``weights`` (m,) of those
    signed, scaled values about ``ideal`` (m,), the best of each so far."""
    signed = values * np.array([o.sign for o in objectives]) / scale
    if len(objectives) == 1:
        return signed[:, 0]
    terms = weights * (signed - ideal)
    return terms.max(axis=1) + AUGMENTATION * terms.sum(axis=1)


def _front_volume(history: Sequence[dict[str, Any]], objectives: Sequence[Objective], reference: NDArray) -> float:
    """Hypervolume of the feasible verified designs' two signed objectives, bounded by the
    reference design's (pipelines.workflows.search.hypervolume_2d; both minimised after the sign)."""
    from pipelines.workflows.search import hypervolume_2d

    signs = np.array([o.sign for o in objectives])
    points = np.array([[d["verified"][o.name] for o in objectives] for d in history if d["verified"]["feasible"]])
    return hypervolume_2d(points.reshape(-1, 2) * signs, reference * signs) if len(points) else 0.0


def _best(history: Sequence[dict[str, Any]], objective: Objective) -> dict[str, Any] | None:
    """The feasible verified design of the best ``objective`` (None if none is feasible)."""
    feasible = [d for d in history if d["verified"]["feasible"]]
    return min(feasible, key=lambda d: objective.sign * d["verified"][objective.name]) if feasible else None


def _progress(history: Sequence[dict[str, Any]], objectives: Sequence[Objective], reference: NDArray
              ) -> tuple[bool, float]:  # fmt: skip
    """How far the verified designs have come, as (any feasible, a score to lower): while none is
    feasible, the least total violation; then minus the hypervolume (two objectives) or the
    signed best objective (one)."""
    if not any(d["verified"]["feasible"] for d in history):
        return False, min(d["verified"]["violation"] for d in history)
    if len(objectives) == 2:
        return True, -_front_volume(history, objectives, reference)
    best = _best(history, objectives[0])
    return True, objectives[0].sign * best["verified"][objectives[0].name]


def _spread_scale(history: Sequence[dict[str, Any]], names: Sequence[str]) -> NDArray:
    """The calibration (k,) of the members' spread for ``names``, from every design the loop chose
    with a model and then solved: each one's prediction was made before its solve, by an ensemble
    like the one to calibrate (surrogate.scalar_ensemble.calibrated_scale)."""
    from surrogate.scalar_ensemble import calibrated_scale

    predicted = [d for d in history if d.get("prediction") and d["verified"]["ok"]]
    if not predicted:
        return np.ones(len(names))

    def stacked(value: Callable[[dict[str, Any], str], list[float]]) -> NDArray:
        """(designs * points, k): a row per design and operating point."""
        return np.vstack([np.column_stack([value(d, name) for name in names]) for d in predicted])

    mean = stacked(lambda d, name: d["prediction"][name]["mean"])
    spread = stacked(lambda d, name: d["prediction"][name]["raw_std"])
    truth = stacked(lambda d, name: d["solver"][name])
    return calibrated_scale(mean, spread, truth)


def _improved(before: tuple[bool, float], after: tuple[bool, float]) -> bool:
    """Whether ``after`` (:func:`_progress`) improves on ``before``: the first feasible design
    does; otherwise a score lower by more than IMPROVEMENT of it."""
    if after[0] != before[0]:
        return after[0]
    return after[1] < before[1] - IMPROVEMENT * abs(before[1])


# -- choosing designs ---------------------------------------------------------------------------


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
) -> list[dict[str, Any]]:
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
    box, the best score (:func:`_scalarise`) among those predicted feasible (every constraint at
    every point, and a predicted failure probability at most
    pipelines.workflows.search.MAX_FAILURE_PROBABILITY), else the least total violation; then polished by
    :func:`_polish` on the same predictions. Designs within MIN_DISTANCE of ``avoid`` (n, r) (unit
    cube) or of one chosen before are left out. Returns per design: ``unit`` (r,), ``ring`` values
    [their units], the ``member`` (None: the mean), the ``weights``, its ``sampled`` objective values (the
    mean's for EXPECTED_IMPROVEMENT), the
    ensemble's ``predicted`` mean, and ``predicted_feasible``.
    """
    from scipy.spatial import cKDTree

    from pipelines.workflows.search import MAX_FAILURE_PROBABILITY, design_matrix, ring_variables

    ring = ring_variables(space)
    points = len(operating)
    column = {name: k for k, name in enumerate(model.scalar_names)}
    order = rng.permutation(model.members)
    chosen: list[dict[str, Any]] = []
    taken = [np.asarray(avoid, dtype=float).reshape(-1, len(ring))]

    def predict(unit: NDArray, member: int | None) -> tuple[NDArray, NDArray]:
        """Objective values (n, m) and constraint violations (n, c) [relative; <= 0 met] of the
        designs ``unit`` (n, r) under ``member`` (None: the model's mean, each constraint backed off
        by BACKOFF of its spread)."""
        values = np.column_stack([v.from_unit(unit[:, k]) for k, v in enumerate(ring)])
        matrix = design_matrix(space, values, operating)
        n = len(unit)
        if member is None:
            prediction = model.predict(matrix)
            sampled = np.column_stack([prediction.mean[name] for name in model.scalar_names])  # (p n, k)
            margin = BACKOFF * np.column_stack([prediction.std[name] for name in model.scalar_names])
        else:
            sampled, margin = model.member_means(matrix, member), np.zeros((points * n, len(column)))

        def per_point(name: str, array: NDArray) -> NDArray:
            return array[:, column[name]].reshape(points, n)

        objective_values = np.column_stack([per_point(o.name, sampled).mean(axis=0) for o in objectives])
        violations = [(c.violation(per_point(c.name, sampled)) + per_point(c.name, margin) / abs(c.bound)).max(axis=0)
                      for c in constraints]  # fmt: skip
        if failure is not None:
            violations.append(failure.probability(matrix).reshape(points, n).max(axis=0) - MAX_FAILURE_PROBABILITY)
        return objective_values, np.column_stack(violations) if violations else np.zeros((n, 0))

    def acquisition(unit: NDArray) -> tuple[NDArray, NDArray]:
        """Minus the log of the first objective's expected improvement on the best feasible verified
        value times the probability that every constraint is met at every point (n,), and the
        failure probability's excess (n, 1 or 0), of the designs ``unit`` (n, r)."""
        from scipy.stats import norm

        values = np.column_stack([v.from_unit(unit[:, k]) for k, v in enumerate(ring)])
        matrix = design_matrix(space, values, operating)
        n = len(unit)
        prediction = model.predict(matrix)
        means, spreads = [], []
        for o in objectives:
            mean = o.sign * prediction.mean[o.name].reshape(points, n).mean(axis=0)
            spread = np.sqrt((prediction.std[o.name].reshape(points, n) ** 2).sum(axis=0)) / points
            means.append(mean)
            spreads.append(np.maximum(spread, 1e-12 * np.abs(mean)))
        if len(objectives) == 1:
            mean, spread = means[0], spreads[0]
            log_score = _log_expected_improvement((ideal[0] * scale[0] - mean) / spread) + np.log(spread)
        else:
            mean, spread = np.column_stack(means) / scale, np.column_stack(spreads) / scale
            improvement = expected_hypervolume_improvement(mean, spread, front, reference)
            log_score = np.log(np.maximum(improvement, np.finfo(float).tiny))
        for c in constraints:
            margin = -c.violation(prediction.mean[c.name]) * abs(c.bound) / np.maximum(prediction.std[c.name], 1e-300)
            log_score += norm.logcdf(margin).reshape(points, n).sum(axis=0)
        violations = np.zeros((n, 0))
        if failure is not None:
            violations = (failure.probability(matrix).reshape(points, n).max(axis=0) - MAX_FAILURE_PROBABILITY)[:, None]
        return -log_score, violations

    for j in range(count):
        member: int | str | None = int(order[j % model.members])
        if exploit_first and j == 0:
            member = None
        elif exploit_first and j == 1 and (len(objectives) == 1 or front is not None):
            member = EXPECTED_IMPROVEMENT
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
            if member == EXPECTED_IMPROVEMENT:
                return acquisition(np.atleast_2d(u))
            objective_values, violations = predict(np.atleast_2d(u), member)
            return _scalarise(objective_values, objectives, scale, weights, ideal), violations

        scores, violations = score(unit)
        total = np.maximum(violations, 0.0).sum(axis=1)
        feasible = total <= 0.0
        pick = int(np.flatnonzero(feasible)[np.argmin(scores[feasible])]) if feasible.any() else int(np.argmin(total))
        best = _polish(score, unit[pick], low, high)
        if len(known) and cKDTree(known).query(best)[0] <= MIN_DISTANCE:
            best = unit[pick]
        objective_values, violations = predict(best[None, :], None if member == EXPECTED_IMPROVEMENT else member)
        values = np.array([v.from_unit(best[k : k + 1])[0] for k, v in enumerate(ring)])
        prediction = model.predict(design_matrix(space, values[None, :], operating))
        chosen.append({
            "unit": best, "ring": values, "member": member, "weights": weights.tolist(),
            "sampled": {o.name: float(objective_values[0, i]) for i, o in enumerate(objectives)},
            "predicted": {o.name: float(np.mean(prediction.mean[o.name])) for o in objectives},
            "predicted_feasible": bool(np.all(violations <= 0.0)),
            "prediction": _recorded_prediction(model, prediction),
        })  # fmt: skip
        taken.append(best[None, :])
    return chosen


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


def _recorded_prediction(model: Any, prediction: Any) -> dict[str, dict[str, list[float]]]:
    """A design's prediction as the record keeps it: per output the mean and the uncalibrated
    spread (the std over ``model.spread_scale``) at each operating point (_spread_scale reads them)."""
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


# -- the loop -----------------------------------------------------------------------------------


@dataclass
class LoopReport:
    """A finished loop: the record, the best verified design and its improvements, the plot paths."""

    out: Path
    record: dict[str, Any]
    best: dict[str, Any] | None
    improvement_over_default: float | None
    improvement_over_initial: float | None
    initial_comparison: str
    plots: list[Path] = field(default_factory=list)
    study: str = ""  # the Optuna study of its verified designs: "NAME in STORAGE"


def _write_record(out: Path, record: dict[str, Any]) -> None:
    from hifi_solver.files import write_atomic

    write_atomic(out / RECORD, json.dumps(record, indent=1, default=float))


def loop_outputs(objectives: Sequence[Objective], constraints: Sequence[Constraint] | None) -> list[str]:
    """The solver outputs the loop keeps per verified design and models: the objectives, the
    default constraints' outputs (the defaults may be chosen) and whatever a given constraint reads."""
    from pipelines.workflows.search import DEFAULT_CONSTRAINED

    return sorted({o.name for o in objectives} | set(DEFAULT_CONSTRAINED) | {c.name for c in constraints or ()})


def _check_outputs(objectives: Sequence[Objective], constraints: Sequence[Constraint] | None) -> None:
    """Every objective and constraint names a summary scalar of the solver (before anything runs)."""
    from hifi_solver import outputs

    known = outputs.scalar_names()
    for kind, names in (
        ("objective", [o.name for o in objectives]),
        ("constraint", [c.name for c in constraints or ()]),
    ):
        unknown = [name for name in names if name not in known]
        if unknown:
            raise ValueError(f"{kind} {', '.join(unknown)} is not allowed: expected one of {', '.join(known)}")


def optimize(
    data_dir: str | Path,
    options: LoopOptions,
    *,
    out: str | Path,
    tracking_uri: str | None = None,
    log: Callable[[str], None] = print,
    simulate: Any = None,
    study_storage: str | Path | None = None,
    study_name: str | None = None,
) -> LoopReport:
    """Run (or resume) the loop on the dataset at ``data_dir`` (it grows); writes to ``out``.

    Every verified design is also a trial of the Optuna study ``study_name`` (default the name
    of ``out``) in ``study_storage`` (pipelines.workflows.study: a database URL or a journal file;
    default ``out``/study.log). The stages: check the options against the dataset, open (or
    resume) the record and the study, run the rounds (:class:`_Loop`), write the report and log
    it to MLflow."""
    from dataset.runner import SolverPool, check_workers
    from hifi_solver.files import output_folder
    from pipelines.tracking import start_run
    from pipelines.tracking import tracking_uri as resolve_uri
    from pipelines.workflows import study as studies
    from pipelines.workflows.search import parse_operating

    _check_outputs(options.objectives, options.constraints)
    data_dir, out = Path(data_dir), Path(out)
    if study_storage is not None:
        studies.check_study_storage(study_storage)  # before anything is written
    uri = resolve_uri(tracking_uri)
    space, points = _open_store(data_dir, list(options.operating), log, gradients=options.gradients)
    operating = parse_operating(points, space)
    workers = check_workers(options.workers)
    batch = options.batch or workers
    settings = options.settings() | {"data": str(data_dir.resolve()), "batch": batch}
    record = _open_record(out, settings, log)
    names = loop_outputs(options.objectives, options.constraints)

    where = out / STUDY if study_storage is None else study_storage
    with output_folder(out):
        study = studies.open_study(studies.study_storage(where), study_name or out.resolve().name, options.objectives,
                                   settings)  # fmt: skip
        with start_run(OPTIMIZATION_EXPERIMENT, uri=uri, run_name=f"optimize {data_dir.name}",
                       run_id=record.get("run_id")) as mlflow, SolverPool(workers) as pool:  # fmt: skip
            record["run_id"] = mlflow.active_run().info.run_id
            mlflow.set_tags({"data": str(data_dir.resolve()), "operating": "; ".join(map(str, operating))})
            loop = _Loop(out, options, space, operating, names, batch, record, log=log, mlflow=mlflow,
                         data_dir=data_dir, pool=pool, simulate=simulate, study=study)  # fmt: skip
            loop.run()
            report = _report(record, options, loop.constraints, operating, space, data_dir, out)
            report.study = f"{study.study_name!r} in {where}"
            _log_outcome(mlflow, report, out)
    return report


def _open_store(data_dir: Path, operating: list[str], log: Callable[[str], None], *,
                gradients: bool = False) -> tuple[Any, list[str]]:  # fmt: skip
    """The dataset's space and the operating points' assignments (``--operating``) without the
    conditions that the space does not vary (search.split_conditions). Where ``data_dir`` holds no
    store yet, it begins one: the default space's ring variables, on the default case with those
    conditions set, and no rows (the loop's runs are all it will hold). A condition that differs
    from an existing store's base case is refused (its rows were all run at the store's value). With
    ``gradients`` a new store holds the sensitivities of its rows, and an existing one must."""
    from dataset.design_space import DesignSpace
    from dataset.store import METADATA, StoreWriter, base_case, new_metadata, read_metadata
    from hifi_solver.case import default_case
    from pipelines.workflows.search import parse_operating, ring_space, split_conditions

    if (data_dir / METADATA).is_file():
        metadata = read_metadata(data_dir)
        space = DesignSpace.from_dict(metadata["space"])
        points, conditions = split_conditions(operating, space)
        base = base_case(metadata, str(data_dir))
        for path, value in conditions.items():
            if base.get(path) != value:
                raise ValueError(f"operating {path} = {value!r} is not allowed: every design of the dataset {data_dir} "
                                 f"ran at {path} = {base.get(path)!r} (its space does not vary it); give a new --data "
                                 "folder to optimise at another value")  # fmt: skip
        if gradients and not metadata.get("sensitivities"):
            raise ValueError(f"gradients: the dataset {data_dir} holds no sensitivities (the solver's derivatives); "
                             "give a new --data folder, or one made by tlocr generate --sensitivities")  # fmt: skip
        return space, points
    space = ring_space()
    points, conditions = split_conditions(operating, space)
    parse_operating(points, space)  # refused before the store is begun
    metadata = new_metadata(space, default_case().replace(**conditions), 0, [], sensitivities=gradients)
    with StoreWriter(data_dir, metadata):
        pass
    held = ", ".join(f"{path} = {value!r}" for path, value in conditions.items()) or "the default case"
    log(f"a new dataset of the {space.dimension} ring variables in {data_dir}, at {held}")
    return space, points


def _open_record(out: Path, settings: dict[str, Any], log: Callable[[str], None]) -> dict[str, Any]:
    """A new record for ``out``, or the one a run with the same ``settings`` left there."""
    if not (out / RECORD).exists():
        return {"settings": settings, "rounds": []}
    record = json.loads((out / RECORD).read_text())
    if record["settings"] != settings:
        changed = sorted(k for k in set(settings) | set(record["settings"])
                         if settings.get(k) != record["settings"].get(k))  # fmt: skip
        raise ValueError(f"{out / RECORD} was made with other settings ({', '.join(changed)}); "
                         "use another --out or the same options")  # fmt: skip
    log(f"resuming {out}: {len(record['rounds'])} round(s) finished")
    return record


def _log_outcome(mlflow: Any, report: LoopReport, out: Path) -> None:
    """The report, its plots, the record and the loop's model as artifacts of the run."""
    for path in report.plots:
        mlflow.log_artifact(str(path), "plots")
    mlflow.log_artifact(str(out / RECORD))
    mlflow.log_artifact(str(out / "report.md"))
    if (out / STUDY).exists():
        mlflow.log_artifact(str(out / STUDY))
    if (out / MODEL).exists():
        mlflow.log_artifacts(str(out / MODEL), MODEL)
    if report.improvement_over_default is not None:
        mlflow.log_metric("improvement_over_default", report.improvement_over_default)


class _Loop:
    """The state of one run of :func:`optimize` between its steps (the record is the persistent part)."""

    def __init__(self, out: Path, options: LoopOptions, space: Any, operating: Sequence[Any], names: Sequence[str],
                 batch: int, record: dict[str, Any], *, log: Callable[[str], None], mlflow: Any,
                 data_dir: Path | None = None, pool: Any = None, simulate: Any = None,
                 study: Any = None) -> None:  # fmt: skip
        """``out``: the folder of the model of the last fit; ``record``: the loop's record (changed in
        place); ``mlflow``: where rounds log their metrics. The driver (:meth:`run`) solves into the
        dataset at ``data_dir`` on ``pool`` (``simulate``: the solver, None the real one) and keeps
        the Optuna ``study`` of its verified designs; a study sampler drives the steps itself
        (pipelines.workflows.sampler)."""
        from pipelines.workflows.search import ring_variables

        self.data_dir, self.out, self.options, self.space, self.operating = data_dir, out, options, space, operating
        self.names, self.batch, self.record, self.pool, self.simulate = names, batch, record, pool, simulate
        self.log, self.mlflow, self.study = log, mlflow, study
        self.ring = ring_variables(space)
        self.objectives = options.objectives
        self.constraints: tuple[Constraint, ...] = ()
        self.prepared = False
        self.pace_origin: tuple[float, int] | None = None  # (time, runs) at this session's first round

    # -- steps --

    def run(self) -> None:
        """Solve the reference where the record lacks it, finish an open round, then the rounds up to the budget."""
        if "reference" not in self.record:
            self.log("solving the default design at the operating points (the reference)")
            default = np.array([[v.default for v in self.ring]])
            self.set_reference(self._verify(default, "reference")[0])
            self.mlflow.log_params({f"option.{k}": v for k, v in self.record["settings"].items()})
        self.prepare()
        if "open_round" in self.record:
            self._finish_round(self.record["open_round"])
        while self._runs() < self.options.budget:
            self._finish_round(self.open_round())

    def set_reference(self, reference: dict[str, Any]) -> None:
        """Record the default design's verified values (:func:`_verified`) and the first region."""
        if not reference["ok"]:
            raise RuntimeError("the default design's solve failed at the operating points; no reference")
        self.record["reference"] = reference
        self.record["region"] = asdict(TrustRegion())
        self._save()

    def prepare(self) -> None:
        """The constraints (given, or the default ones from the reference) and the reference's
        objectives, for the steps after the reference."""
        from pipelines.workflows.search import default_constraints, worst

        reference = self.record["reference"]
        worst_values = {name: worst(name, reference[name]) for name in self.names}  # over the operating points
        self.constraints = (self.options.constraints if self.options.constraints is not None
                            else default_constraints(worst_values))  # fmt: skip
        self.record["constraints"] = [c.describe() for c in self.constraints]
        self._sync_study()  # a kill after a record's write left its designs out of the study
        self.reference_objectives = np.array([np.mean(reference[o.name]) for o in self.objectives])

    def _runs(self) -> int:
        return sum(1 for r in self.record["rounds"] for d in r["designs"] if d["solved"])

    def _history(self) -> list[dict[str, Any]]:
        """The reference and every verified design, as round designs."""
        verified = self.record["reference"]
        reference = {"verified": judge(verified, self.objectives, self.constraints),
                     "unit": [float(v.to_unit(np.array([v.default]))[0]) for v in self.ring],
                     "solver": {n: verified[n] for n in self.names},
                     "gradients": verified.get("gradients")}  # fmt: skip
        return [reference] + [d for r in self.record["rounds"] for d in r["designs"]]

    def open_round(self) -> dict[str, Any]:
        """Choose the next round's designs and record them as the open round (not yet solved)."""
        from pipelines.workflows.search import FailureClassifier, design_matrix
        from surrogate.scalar_ensemble import usable_rows
        from surrogate.threads import fixed_threads

        options, number = self.options, len(self.record["rounds"])
        history = self._history()
        region = TrustRegion(**self.record["region"])
        count = min(self.batch, options.budget - self._runs())
        rng = np.random.default_rng([options.seed, number])
        designs = self._designs()
        sqp = options.gradients
        # With the solver's gradients the SQP takes the steps: the model needs two rows, not d + 2.
        needed = options.initial if options.initial is not None else 2 if sqp else self.space.dimension + 2
        usable = len(usable_rows(designs, self.names)) if len(designs) else 0
        missing = needed - usable if number == 0 else 0
        best_unit = np.asarray(self._centre(history, None), dtype=float)
        walk = self._walk(history, count) if sqp else []
        if missing > 0:
            # the walk's first points may outnumber the rows missing (two objectives: two rays at once)
            count = min(max(missing, len(walk)), options.budget - self._runs())
            low, high = box(best_unit, region.length)
            unit = low + (high - low) * sobol_points(len(self.ring), count, rng)
            values = np.column_stack([v.from_unit(unit[:, k]) for k, v in enumerate(self.ring)])
            chosen = [{"unit": u, "ring": x, "member": None, "sampled": {}, "predicted": {}, "predicted_feasible": None}
                      for u, x in zip(unit, values, strict=True)]  # fmt: skip
            chosen[: len(walk)] = [self._sqp_design(u, problem, None) for u, problem in walk]
            stepped = f" ({len(walk)} of them the SQP's steps)" if walk else ""
            self.log(f"round {number}: {count} designs of the first trust region before the first model{stepped}")
            kind, fit = "initial", {}
        else:
            best_values = np.array([[v.from_unit(best_unit[k : k + 1])[0] for k, v in enumerate(self.ring)]])
            # Fitted with one thread, as everything a choice computes: SLSQP's linear algebra runs
            # on scipy's own BLAS, whose results on two threads differ in their last bits (issue
            # 17), and a small GP's fit is faster on one thread than on two.
            with fixed_threads():
                model = self._fit(designs, history, design_matrix(self.space, best_values, self.operating[:1])[0],
                                  number)  # fmt: skip
                model.save(self.out / MODEL)
                chosen = []
                if len(walk) < count:  # the model chooses what the SQP's steps leave
                    failure = FailureClassifier.fit(designs, self.space)
                    chosen = self._choose(model, failure, history, region, count, rng)
                chosen[: len(walk)] = [self._sqp_design(u, problem, model) for u, problem in walk]
            kind, fit = "thompson", model.info
            # which SLSQP asks (a restart shows as "..., start k": pipelines.workflows.sqp.restart)
            asking = f" ({len(walk)} of them the SQP's steps: {', '.join(p.label for _, p in walk)})" if walk else ""
            self.log(f"round {number}: {_describe_fit(self.options.model, fit)}; region {region.length:.3g}; "
                     f"verifying {len(chosen)} designs{asking}")  # fmt: skip
        opened = {"round": number, "kind": kind, "model": fit, "region": asdict(region),
                  "designs": [{**c, "unit": [float(u) for u in c["unit"]],
                               "ring": dict(zip([v.path for v in self.ring], map(float, c["ring"]), strict=True))}
                              for c in chosen]}  # fmt: skip
        self.record["open_round"] = opened  # a kill while solving leaves these to the rerun
        self._save()
        return opened

    def _walk(self, history: Sequence[dict[str, Any]], count: int) -> list[tuple[NDArray, Any]]:
        """Up to ``count`` next points of the SQP on the solver (pipelines.workflows.sqp.front_walk,
        from the default design), each with the problem that asks for it."""
        from pipelines.workflows.sqp import front_walk
        from surrogate.threads import fixed_threads

        start = np.asarray(history[0]["unit"], dtype=float)  # the reference's
        with fixed_threads():  # one thread, as every choice: the same bits in every round and on resume
            return front_walk(history, start, self.objectives, self.constraints, self.ring,
                              self.reference_objectives, count)  # fmt: skip

    def _sqp_design(self, unit: NDArray, problem: Any, model: Any) -> dict[str, Any]:
        """The round design of the SQP's point ``unit`` (r,) of ``problem`` (its label recorded),
        with ``model``'s prediction there where there is a model."""
        from pipelines.workflows.search import design_matrix

        values = np.array([v.from_unit(unit[k : k + 1])[0] for k, v in enumerate(self.ring)])
        design = {"unit": unit, "ring": values, "member": SQP, "sampled": {}, "predicted": {},
                  "predicted_feasible": None, "problem": problem.label}  # fmt: skip
        if model is not None:  # the model's prediction before the solve, as for every design it could judge
            prediction = model.predict(design_matrix(self.space, values[None, :], self.operating))
            design["predicted"] = {o.name: float(np.mean(prediction.mean[o.name])) for o in self.objectives}
            design["sampled"] = dict(design["predicted"])
            design["prediction"] = _recorded_prediction(model, prediction)
        return design

    def _fit(self, designs: Any, history: Sequence[dict[str, Any]], centre: NDArray, number: int) -> Any:
        """The round's model of the dataset's usable rows (LoopOptions.model), started from the
        previous round's where the output folder holds one; ``centre`` (d,) [the space's units]
        the region's centre, about which a Gaussian process keeps its rows."""
        seed = self.options.seed * 1000 + number
        if self.options.model == "gp":
            from surrogate.region_gp import fit_region_gp

            previous = _load_model(self.out / MODEL, "gp")
            return fit_region_gp(designs, self.space, self.names, seed=seed, centre=centre, previous=previous,
                                 spread_scale=_spread_scale(history, self.names))  # fmt: skip
        from surrogate.ensemble_training import TrainConfig
        from surrogate.scalar_ensemble import fit_scalar_ensemble

        previous = _load_model(self.out / MODEL, "ensemble")
        config = TrainConfig(max_epochs=self.options.max_epochs, patience=100 if previous is None else 50,
                             learning_rate=LEARNING_RATE, seed=seed)  # fmt: skip
        return fit_scalar_ensemble(designs, self.space, self.names, config=config, previous=previous,
                                   spread_scale=_spread_scale(history, self.names))  # fmt: skip

    def _choose(self, model: Any, failure: Any, history: Sequence[dict[str, Any]], region: TrustRegion, count: int,
                rng: np.random.Generator) -> list[dict[str, Any]]:  # fmt: skip
        """The round's designs (:func:`choose`) about the best verified design(s) so far."""
        scale, ideal = self._scalarisation(history)
        front = reference = None
        if len(self.objectives) == 2:  # the verified front and its bound, signed and scaled as the scores
            signs = np.array([o.sign for o in self.objectives])
            front = np.array([[d["verified"][o.name] for o in self.objectives] for d in history
                              if d["verified"]["feasible"]]).reshape(-1, 2) * signs / scale  # fmt: skip
            reference = signs * self.reference_objectives / scale
        return choose(model, space=self.space, operating=self.operating, objectives=self.objectives,
                      constraints=self.constraints, failure=failure,
                      centres=lambda weights: np.asarray(self._centre(history, (weights, scale, ideal))),
                      length=region.length, step=region.step, count=count, exploit_first=self.batch >= 2,
                      candidates=self.options.candidates, avoid=np.array([d["unit"] for d in history]),
                      scale=scale, ideal=ideal, rng=rng, front=front, reference=reference)  # fmt: skip

    def _scalarisation(self, history: Sequence[dict[str, Any]]) -> tuple[NDArray, NDArray]:
        """The scale (m,) [the objectives' units] and the ideal point (m,) [scaled] of
        :func:`_scalarise` for a round after ``history``: the default design's objectives, and the
        best of each over the feasible verified designs (the default's while none is feasible)."""
        scale = np.abs(self.reference_objectives)
        feasible = [d for d in history if d["verified"]["feasible"]]
        signs = np.array([o.sign for o in self.objectives])
        verified = np.array([[d["verified"][o.name] for o in self.objectives] for d in feasible])
        ideal = (verified * signs).min(axis=0) / scale if feasible else signs * self.reference_objectives / scale
        return scale, ideal

    def _mean_ratio(self, history: Sequence[dict[str, Any]], designs: Sequence[dict[str, Any]]) -> float | None:
        """The ratio of the verified to the predicted decrease of the round's design of the model's
        mean, in its scalarised score below the best feasible verified design's under the same
        weights (-inf when it is infeasible or its solve failed; -inf too when the mean predicted
        no decrease: the box is too large for the model to see one, or the centre is optimal in
        it). None without such a design, or while no verified design is feasible."""
        mean = [d for d in designs if d["member"] is None and d.get("weights") is not None]
        feasible = [d for d in history if d["verified"]["feasible"]]
        if not mean or not feasible:
            return None
        design = mean[0]
        scale, ideal = self._scalarisation(history)
        weights = np.asarray(design["weights"])

        def score(values: Sequence[dict[str, float]]) -> NDArray:
            matrix = np.array([[v[o.name] for o in self.objectives] for v in values])
            return _scalarise(matrix, self.objectives, scale, weights, ideal)

        best = float(score([d["verified"] for d in feasible]).min())
        predicted = best - float(score([design["sampled"]])[0])
        if not design["verified"]["feasible"] or predicted <= 0:
            return -math.inf
        return (best - float(score([design["verified"]])[0])) / predicted

    def _finish_round(self, opened: dict[str, Any]) -> None:
        """Solve an opened round's designs (those stored already are not solved again) and close it."""
        from dataset.store import stored_ids

        known = stored_ids(self.data_dir)
        ring_values = np.array([[d["ring"][v.path] for v in self.ring] for d in opened["designs"]])
        verified = self._verify(ring_values, "optimisation")
        self.close_round(opened, verified, [not set(v["ids"]) <= known for v in verified])

    def close_round(self, opened: dict[str, Any], verified: Sequence[dict[str, Any]], solved: Sequence[bool]) -> None:
        """Judge an opened round's ``verified`` designs (:func:`_verified`; ``solved``: whether each
        was a new solver run), move the region, record the round."""
        history = self._history()
        before = _progress(history, self.objectives, self.reference_objectives)
        designs = []
        for design, v, new in zip(opened["designs"], verified, solved, strict=True):
            designs.append(design | {"ids": v["ids"], "solved": bool(new),
                                     "verified": judge(v, self.objectives, self.constraints),
                                     "solver": {n: v[n] for n in self.names},
                                     "gradients": v.get("gradients")})  # fmt: skip
        self.record.pop("open_round", None)
        after = _progress(history + designs, self.objectives, self.reference_objectives)
        improved = _improved(before, after)
        region = TrustRegion(**opened["region"])
        ratio = None
        if opened["kind"] == "thompson":
            ratio = self._mean_ratio(history, designs)
            region = region.after(improved, failure_tolerance(len(self.ring), self.batch), ratio)
        entry = opened | {"designs": designs, "improved": improved, "mean_ratio": ratio}
        self.record["rounds"].append(entry)
        self.record["region"] = asdict(region)
        self._save()
        self._sync_study()
        self._log_round(entry, history + designs, region)

    # -- where the loop keeps its state and reads its runs (a study sampler keeps them elsewhere) --

    def _designs(self) -> Any:
        """The dataset's designs (a loaded dataset's, no curves): the rows the model learns from."""
        from dataset.store import load_dataset

        return load_dataset(self.data_dir, curves=False).designs

    def _save(self) -> None:
        _write_record(self.out, self.record)

    def _sync_study(self) -> None:
        from pipelines.workflows.study import sync_study

        sync_study(self.study, self.record, self.ring, self.objectives, self.constraints)

    def _log_round(self, entry: dict[str, Any], history: Sequence[dict[str, Any]], region: TrustRegion) -> None:
        runs = self._runs()
        first = self.objectives[0]
        best = _best(history, first)
        metrics = {"region_length": region.length, "runs": runs}
        if best is not None:
            metrics[f"best_{first.name}"] = best["verified"][first.name]
        if len(self.objectives) == 2:
            metrics["hypervolume"] = _front_volume(history, self.objectives, self.reference_objectives)
        self.mlflow.log_metrics(metrics, step=runs)
        shown = "none feasible" if best is None else f"{best['verified'][first.name]:.6g}"
        if len(self.objectives) == 2:  # the region's verdict is the front's, not the first objective's
            grew = "grew" if entry["improved"] else "did not grow"
            verdict = f"front hypervolume {metrics['hypervolume']:.4g}, {grew}"
        else:
            verdict = "improved" if entry["improved"] else "no improvement"
        self.log(f"round {entry['round']}: {runs}/{self.options.budget} runs, best feasible {first.name} {shown}, "
                 f"{verdict}; region {region.length:.3g}{self._pace(runs)}")  # fmt: skip

    def _pace(self, runs: int) -> str:
        """The rate of this session's solver runs and the time left to the budget at that rate."""
        if self.pace_origin is None:  # the first round of this session sets the origin
            self.pace_origin = (time.perf_counter(), runs)
            return ""
        elapsed, done = time.perf_counter() - self.pace_origin[0], runs - self.pace_origin[1]
        if done <= 0 or elapsed <= 0:
            return ""
        left = max(self.options.budget - runs, 0) * elapsed / done
        return f"; {3600 * done / elapsed:.0f} runs/hour, about {left:.0f} s left"

    def _centre(self, history: Sequence[dict[str, Any]], scalarisation: tuple | None) -> list[float]:
        """The region's centre (unit cube): the feasible verified design of the best score (for
        ``scalarisation`` (weights, scale, ideal) of two objectives, else the first objective),
        or the least violating one while none is feasible."""
        feasible = [d for d in history if d["verified"]["feasible"]]
        if not feasible:
            return min(history, key=lambda d: d["verified"]["violation"])["unit"]
        values = np.array([[d["verified"][o.name] for o in self.objectives] for d in feasible])
        if scalarisation is None or len(self.objectives) == 1:
            score = values[:, 0] * self.objectives[0].sign
        else:
            weights, scale, ideal = scalarisation
            score = _scalarise(values, self.objectives, scale, weights, ideal)
        return feasible[int(np.argmin(score))]["unit"]

    def _verify(self, ring_values: NDArray, source: str) -> list[dict[str, Any]]:
        from dataset.runner import add_designs
        from pipelines.workflows.search import design_matrix

        values = design_matrix(self.space, ring_values, self.operating)
        # The surface tables are built (or loaded) before the first batch; every later batch finds
        # them in the cache, and preparing again would cost a second or more a round.
        options = {} if not self.prepared else {"prepare": None}
        rows = add_designs(self.data_dir, values, source=source, simulate=self.simulate, pool=self.pool, **options)
        self.prepared = True
        paths = [v.path for v in self.ring] if self.options.gradients else []
        return _verified(rows, self.names, len(self.operating), paths)


def _load_model(directory: Path, kind: str) -> Any:
    """The loop's model of ``kind`` (MODELS) saved in ``directory``, or None where there is none."""
    if kind == "gp":
        from surrogate.region_gp import RegionGP as Model
    else:
        from surrogate.scalar_ensemble import ScalarEnsemble as Model
    return Model.load(directory) if Model.saved_in(directory) else None


def _describe_fit(model: str, fit: dict[str, Any]) -> str:
    """A round's model in a few words, from its ``info``."""
    if model == "gp":
        noisy = [f"{name} {noise:.2g}" for name, noise in fit["noise"].items() if noise > 1e-4]
        return f"Gaussian processes of {fit['rows']} rows (noise above 1e-4: {', '.join(noisy) or 'none'})"
    return f"model of {fit['rows']} rows ({fit['epochs']} epochs, held-out RMSE {fit['held_out_rmse']:.3g})"


# -- the report ---------------------------------------------------------------------------------


def _held(data_dir: Path, space: Any) -> str:
    """The operating conditions of the default space (engine speed, oil viscosity) that the dataset's
    base case holds fixed, with their values."""
    from dataset.design_space import default_design_space
    from dataset.store import base_case, read_metadata
    from pipelines.workflows.search import operating_variables

    base = base_case(read_metadata(data_dir), str(data_dir))
    fixed = [v.path for v in operating_variables(default_design_space()) if v.path not in space.paths]
    return ", ".join(f"{path} = {base.get(path):g}" for path in fixed) or "no operating condition fixed"


def _improvement(objective: Objective, default: float, best: float) -> float:
    """Relative improvement of ``best`` over ``default`` in the objective's direction (> 0 better)."""
    return objective.sign * (default - best) / abs(default)


def _report(record: dict[str, Any], options: LoopOptions, constraints: Sequence[Constraint], operating: Sequence[Any],
            space: Any, data_dir: Path, out: Path) -> LoopReport:  # fmt: skip
    """The best verified design, its improvements, report.md and the PNG plots."""
    from dataset.store import load_dataset
    from hifi_solver.files import write_atomic

    first = options.objectives[0]
    reference = record["reference"]
    default_value = float(np.mean(reference[first.name]))
    designs = [d for r in record["rounds"] for d in r["designs"]]
    best = _best(designs, first)
    over_default = _improvement(first, default_value, best["verified"][first.name]) if best else None
    runs = sum(d["solved"] for d in designs)

    # The best initial (Latin hypercube) design at the same operating points that meets the same
    # constraints: only rows sampled exactly at the point qualify, so a space that samples the
    # operating variables rarely has one.
    data = load_dataset(data_dir, curves=False).designs
    lhs = data[(data["source"] == "lhs") & (data["status"] == "ok") & (data["converged"] == 1)]
    comparison, over_initial = "no Latin hypercube design at these operating points", None
    if len(operating) == 1:
        at = np.ones(len(lhs), bool)
        for path, value in operating[0].as_dict().items():
            at &= np.isclose(lhs[path].to_numpy(dtype=float), value, rtol=1e-12, atol=0)
        rows = lhs[at]
        for c in constraints:
            rows = rows[c.violation(rows[c.name].to_numpy(dtype=float)) <= 0]
        if len(rows) and best:
            signed = first.sign * rows[first.name].to_numpy(dtype=float)
            initial = float(rows[first.name].to_numpy(dtype=float)[np.argmin(signed)])
            over_initial = _improvement(first, initial, best["verified"][first.name])
            comparison = (f"best of {int(at.sum())} initial designs at the point meeting the constraints: "
                          f"{initial:.6g}")  # fmt: skip
        elif at.any():
            comparison = f"{int(at.sum())} initial designs at the point, none meeting the constraints"

    objectives = options.objectives
    points = "; ".join(str(point) for point in operating if point.values) or "none varied by the dataset's space"
    lines = ["# Optimisation report", "", f"Operating points: {points} (the dataset's base case holds "
             f"{_held(data_dir, space)})",
             f"Objectives: {', '.join(o.describe() for o in objectives)}",
             f"Constraints (solver values at every point): {', '.join(record['constraints'])}", "",
             f"Default design: {first.name} = {default_value:.6g}", "",
             f"Solver runs: {runs} (budget {options.budget}, {record['settings']['batch']} a round), "
             "the default design's not counted", ""]  # fmt: skip
    lines += ["| round | design | kind | " + " | ".join(f"{o.name} predicted | {o.name} solver" for o in objectives)
              + " | feasible |", "|" + " --- |" * (4 + 2 * len(objectives))]  # fmt: skip
    for r in record["rounds"]:
        for k, d in enumerate(r["designs"]):
            cells = " | ".join(f"{d['predicted'][o.name]:.5g} | {d['verified'][o.name]:.5g}"
                               if o.name in d["predicted"] else f"- | {d['verified'][o.name]:.5g}"
                               for o in objectives)  # fmt: skip
            lines.append(
                f"| {r['round']} | {k} | {r['kind']} | {cells} | {'yes' if d['verified']['feasible'] else 'no'} |"
            )
    lines.append("")
    if best:
        word = "below" if first.sign > 0 else "above"
        lines.append(f"Best verified design: {first.name} = {best['verified'][first.name]:.6g}, "
                     f"{100 * abs(over_default):.2f} % {word if over_default >= 0 else 'worse than'} "
                     "the default design")  # fmt: skip
        lines += [f"- {path} = {value:.6g}" for path, value in best["ring"].items()]
    else:
        lines.append("No verified design met the constraints.")
    lines.append(f"Initial dataset: {comparison}"
                 + (f" ({100 * over_initial:.2f} % better)" if over_initial is not None else ""))  # fmt: skip
    write_atomic(out / "report.md", "\n".join(lines) + "\n")
    plots = _plots(record, options, out, operating)
    return LoopReport(out, record, best, over_default, over_initial, comparison, plots)


def _plots(record: dict[str, Any], options: LoopOptions, out: Path, operating: Sequence[Any]) -> list[Path]:
    """The verified designs and front (two objectives), the best value and the region against solver
    runs, the Sobol sensitivities of the last model."""
    from hifi_solver.files import write_atomic
    from pipelines._figures import figure, save_png
    from pipelines.workflows.search import sobol_sensitivity

    plots = []
    objectives = options.objectives
    reference = record["reference"]
    designs = [d for r in record["rounds"] for d in r["designs"]]
    if len(objectives) == 2:
        fig, ax = figure(figsize=(7, 5))
        a, b = (o.name for o in objectives)
        for feasible, style, label in ((False, "x", "verified, infeasible"), (True, "o", "verified, feasible")):
            kept = [d for d in designs if d["verified"]["ok"] and d["verified"]["feasible"] == feasible]
            points = np.array([[d["verified"][a], d["verified"][b]] for d in kept]).reshape(-1, 2)
            ax.plot(points[:, 0], points[:, 1], style, mfc="none", ms=6, label=label)
        ax.plot(np.mean(reference[a]), np.mean(reference[b]), "k*", ms=12, label="default design (verified)")
        ax.set(xlabel=f"{a} ({objectives[0].direction.value})", ylabel=f"{b} ({objectives[1].direction.value})",
               title="verified designs")  # fmt: skip
        ax.legend(fontsize=7)
        plots.append(save_png(fig, out / "pareto.png"))

    first = objectives[0]
    fig, ax = figure(figsize=(7, 4))
    runs, best, trace, lengths = 0, None, [], []
    for r in record["rounds"]:
        for d in r["designs"]:
            runs += d["solved"]
            if d["verified"]["feasible"] and (
                best is None or first.sign * d["verified"][first.name] < first.sign * best
            ):
                best = d["verified"][first.name]
            trace.append((runs, math.nan if best is None else best))
        lengths.append((runs, r["region"]["length"]))
    default = float(np.mean(reference[first.name]))
    if trace:
        x, y = np.array(trace).T
        ax.step(x, np.where(np.isnan(y), default, y), where="post", label=f"best feasible verified {first.name}")
    ax.axhline(default, color="k", ls="--", lw=0.8, label="default design")
    ax.set(xlabel="solver runs", ylabel=f"{first.name} ({first.direction.value})", title="optimisation history")
    twin = ax.twinx()
    if lengths:
        twin.step(*np.array(lengths).T, where="post", color="0.6", lw=0.8, label="trust region side")
    twin.set(ylabel="trust region side (unit cube)")
    ax.legend(fontsize=7, loc="upper right")
    plots.append(save_png(fig, out / "history.png"))

    if (out / MODEL).exists():
        model = _load_model(out / MODEL, options.model)
        fig, axes = figure(1, len(objectives), figsize=(6 * len(objectives), 4.5), squeeze=False)
        for ax, objective in zip(axes[0], objectives, strict=True):
            indices = sobol_sensitivity(model, operating=operating, output=objective.name, n=1024, seed=0)
            position = np.arange(len(indices))
            for offset, kind in ((-0.2, "first_order"), (0.2, "total_order")):
                low = indices[kind] - indices[f"{kind}_low"]
                high = indices[f"{kind}_high"] - indices[kind]
                ax.bar(position + offset, indices[kind], 0.4, yerr=np.vstack([low, high]), capsize=2,
                       label=kind.replace("_", " "))  # fmt: skip
            ax.set_xticks(
                position, [v.split(".")[-1] for v in indices["variable"]], rotation=45, ha="right", fontsize=7
            )
            ax.set(title=f"Sobol indices of {objective.name} (95 % bootstrap)", ylabel="index")
            ax.legend(fontsize=7)
            write_atomic(out / f"sobol_{objective.name}.csv", indices.to_csv(index=False))
        plots.append(save_png(fig, out / "sensitivity.png"))
    return plots
