"""Design search on the surrogate: the predicted objectives and constraints of ring designs, and
the Optuna study (NSGA-II) that searches them. The problem is :mod:`pipelines.optimization.problem`,
the failure risk :mod:`pipelines.optimization.failure`, the candidates for verification and the
hypervolume :mod:`pipelines.optimization.pareto`, the global sensitivity
:mod:`pipelines.optimization.sensitivity`.

Only the ring variables of the design space are searched (:func:`ring_variables`, the levers of
dataset.design_space.Role); the operating variables are held at one or more operating points
(:func:`parse_operating`), the same for every design, so that a design never "wins" by running
slower or on thinner oil (docs/model.md 3.11, issue 9).

Aggregation over several operating points, and the uncertainty margin:

- an objective is the mean over the points of the predicted mean; its reported std is the mean of
  the predicted stds, which bounds the std of that average from above whatever the correlation of
  the surrogate's errors between the points (Minkowski: std(sum) <= sum of stds);
- a constraint must hold at every point: at each point it is evaluated on the pessimistic value
  mean + k std (a "max" constraint, an upper bound) or mean - k std (a "min" constraint, a lower
  bound), k = ``k_sigma``, and the worst point counts. Its bound is one number for all points, so
  a bound taken from the default design should be the default design's worst value over the same
  points (:func:`default_reference` computes it from the surrogate);
- the failure probability (:class:`FailureClassifier`) is the largest over the points.

Each trial carries its constraints through Optuna 5's ``Trial.set_constraint`` (a value <= 0 is
feasible), which the NSGA-II sampler reads for constrained domination; the older
``constraints_func`` argument is deprecated in Optuna 5 and not used. Violations are relative,
(value - bound) / |bound| for an upper bound, so that constraints in m and in Pa weigh alike when
the sampler ranks infeasible trials.

Heavy libraries (optuna, pandas, scikit-learn, scipy.stats) are imported inside the functions.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipelines.optimization.failure import MAX_FAILURE_PROBABILITY, FailureClassifier
from pipelines.optimization.pareto import non_dominated
from pipelines.optimization.problem import (
    DEFAULT_OBJECTIVES,
    Constraint,
    Objective,
    OperatingPoint,
    check_search_inputs,
    design_matrix,
    ring_variables,
)

if TYPE_CHECKING:
    import optuna
    import pandas as pd

    from dataset.design_space import DesignVariable


__all__ = ["DEFAULT_BATCH_SIZE", "NoFeasibleDesign", "SearchResult", "predict_designs", "search"]

# NSGA-II's population, which is also the batch asked and told at once: one generation per batch
# (Optuna's own default population size).
DEFAULT_BATCH_SIZE = 50


# The study's user attribute holding the search settings, compared when a stored study resumes,
# and the trial's user attribute holding its predicted means and stds.
_SETTINGS_ATTR = "tlocr_search"


_PREDICTION_ATTR = "prediction"


_FAILURE_KEY = "failure_probability"


def _evaluate(
    surrogate: Any,
    ring_values: NDArray,
    operating: Sequence[OperatingPoint],
    objectives: Sequence[Objective],
    constraints: Sequence[Constraint],
    k_sigma: float,
    failure: FailureClassifier | None,
    max_failure_probability: float,
) -> tuple[dict[str, NDArray], dict[str, NDArray]]:
    """Columns name -> (n,) of n ring designs (module docstring), and the constraint violations
    label -> (n,) (<= 0 feasible). One surrogate call for all designs at all points."""
    values = design_matrix(surrogate.space, ring_values, operating)
    p, n = len(operating), len(ring_values)
    prediction = surrogate.predict(values)
    columns: dict[str, NDArray] = {}
    violations: dict[str, NDArray] = {}

    def per_point(kind: str, name: str) -> NDArray:
        array = np.asarray(getattr(prediction, kind)[name], dtype=float).reshape(p, n)
        if not np.all(np.isfinite(array)):
            raise RuntimeError(f"the surrogate predicted a non-finite {kind} of {name}")
        return array

    for objective in objectives:
        columns[f"{objective.name}_mean"] = per_point("mean", objective.name).mean(axis=0)
        columns[f"{objective.name}_std"] = per_point("std", objective.name).mean(axis=0)
    for constraint in constraints:
        mean, std = per_point("mean", constraint.name), per_point("std", constraint.name)
        if constraint.kind == "max":
            pessimistic = mean + k_sigma * std
            worst = np.argmax(pessimistic, axis=0)
        else:
            pessimistic = mean - k_sigma * std
            worst = np.argmin(pessimistic, axis=0)
        at_worst = (worst, np.arange(n))
        columns[f"{constraint.label}_mean"] = mean[at_worst]
        columns[f"{constraint.label}_std"] = std[at_worst]
        violations[constraint.label] = constraint.violation(pessimistic[at_worst])
    if failure is not None:
        probability = failure.probability(values).reshape(p, n).max(axis=0)
        columns[_FAILURE_KEY] = probability
        violations[_FAILURE_KEY] = probability - max_failure_probability
    return columns, violations


def predict_designs(
    surrogate: Any,
    ring_values: ArrayLike,
    *,
    operating: Sequence[OperatingPoint],
    objectives: Sequence[Objective] = DEFAULT_OBJECTIVES,
    constraints: Sequence[Constraint] = (),
    k_sigma: float = 1.0,
    failure: FailureClassifier | None = None,
    max_failure_probability: float = MAX_FAILURE_PROBABILITY,
) -> pd.DataFrame:
    """What the search sees of n ring designs ``ring_values`` (n, r) (:func:`ring_variables`
    order): a DataFrame with the ring variable paths, per objective ``<name>_mean`` and
    ``<name>_std`` (averaged over the points), per constraint ``<label>_mean`` and ``<label>_std``
    at its worst point and ``<label>_violation`` (relative, <= 0 feasible), ``failure_probability``
    and its violation when ``failure`` is given, and ``feasible``."""
    import pandas as pd

    check_search_inputs(surrogate, operating, objectives, constraints, k_sigma, max_failure_probability)
    ring_values = np.atleast_2d(np.asarray(ring_values, dtype=float))
    columns, violations = _evaluate(surrogate, ring_values, operating, objectives, constraints, k_sigma, failure,
                                    max_failure_probability)  # fmt: skip
    frame = pd.DataFrame(ring_values, columns=[v.path for v in ring_variables(surrogate.space)])
    for name, column in columns.items():
        frame[name] = column
    for label, violation in violations.items():
        frame[f"{label}_violation"] = violation
    frame["feasible"] = np.all([v <= 0 for v in violations.values()], axis=0) if violations else True
    return frame


class NoFeasibleDesign(RuntimeError):
    """No trial of a search met every constraint; ``violations`` label -> number of trials that
    violated it, most often first, of ``n_trials``; ``least_violating`` the trials as rows of a
    SearchResult.front, least total violation (the sum of the positive relative violations) first."""

    def __init__(self, n_trials: int, violations: Mapping[str, int], least_violating: pd.DataFrame | None = None
                 ) -> None:  # fmt: skip
        import pandas as pd

        self.n_trials = n_trials
        self.violations = dict(violations)
        self.least_violating = pd.DataFrame() if least_violating is None else least_violating
        worst = ", ".join(f"{label} in {count} of {n_trials} trials" for label, count in self.violations.items())
        super().__init__(f"no feasible design in {n_trials} trials; constraints violated most often: {worst}")


@dataclass(frozen=True)
class SearchResult:
    """A finished search: the Optuna ``study`` (the stored one when a storage was given), the
    feasible predicted Pareto ``front`` (a DataFrame: ``trial`` number, the ring variable paths,
    the :func:`predict_designs` columns; sorted by the first objective; for one objective every
    feasible trial, best first), the complete trials ``n_trials`` and the feasible ones
    ``n_feasible``, and the settings it ran with."""

    study: optuna.Study
    front: pd.DataFrame
    n_trials: int
    n_feasible: int
    operating: tuple[OperatingPoint, ...]
    objectives: tuple[Objective, ...]
    constraints: tuple[Constraint, ...]
    k_sigma: float


def search(
    surrogate: Any,
    *,
    operating: Sequence[OperatingPoint],
    constraints: Sequence[Constraint],
    objectives: Sequence[Objective] = DEFAULT_OBJECTIVES,
    k_sigma: float = 1.0,
    n_trials: int = 2000,
    seed: int = 0,
    failure: FailureClassifier | None = None,
    max_failure_probability: float = MAX_FAILURE_PROBABILITY,
    storage: Any = None,
    study_name: str | None = None,
    batch_size: int | None = None,
) -> SearchResult:
    """Search the ring variables on the surrogate with a seeded NSGA-II (one or two objectives).

    Batched ask/tell: a batch of ``batch_size`` trials (default DEFAULT_BATCH_SIZE, also NSGA-II's
    population, so that one batch is one generation) is asked, their designs are predicted at all
    operating points in one surrogate call, and all are told. ``surrogate`` needs ``.space``,
    ``.scalar_names`` and ``.predict(values (n, d)) -> Prediction`` (``.mean``/``.std`` name ->
    (n,)). ``failure`` adds the constraint failure probability <= ``max_failure_probability``.

    ``storage`` (an Optuna storage or URL, e.g. ``JournalStorage(JournalFileBackend(path))``) and
    ``study_name`` make the search resumable: an existing study of that name is loaded, its
    complete trials count toward ``n_trials``, and the search asks only the rest (none when it has
    enough). The sampler works on an in-memory copy and each finished batch is added to the
    storage, one record per trial: a journal file then costs one fsync a trial instead of one per
    parameter and attribute. A study stored with other objectives, constraints, operating points,
    k_sigma or variables is refused (the failure classifier itself is not compared, only its bound:
    keep one study per classifier). A resumed search reaches the same number of trials, not the
    same trials as one uninterrupted run (the sampler's random state starts afresh).

    Raises NoFeasibleDesign when no complete trial meets every constraint (the trials stay stored).
    """
    import optuna

    objectives, constraints, operating = tuple(objectives), tuple(constraints), tuple(operating)
    check_search_inputs(surrogate, operating, objectives, constraints, k_sigma, max_failure_probability)
    batch_size = DEFAULT_BATCH_SIZE if batch_size is None else batch_size
    _check_run_options(n_trials, batch_size, storage, study_name)

    ring = ring_variables(surrogate.space)
    distributions = {v.path: optuna.distributions.FloatDistribution(v.low, v.high, log=v.log_scale) for v in ring}
    directions = [o.direction.value for o in objectives]
    settings = _settings(ring, operating, objectives, constraints, k_sigma, failure, max_failure_probability)
    sampler = optuna.samplers.NSGAIISampler(seed=seed, population_size=batch_size)
    working = optuna.create_study(directions=directions, sampler=sampler)
    stored = None if storage is None else _resume(working, storage, study_name, directions, settings)

    def evaluate(ring_values: NDArray) -> tuple[dict[str, NDArray], dict[str, NDArray]]:
        """The batch's prediction columns and constraint violations (:func:`_evaluate`)."""
        return _evaluate(surrogate, ring_values, operating, objectives, constraints, k_sigma, failure,
                         max_failure_probability)  # fmt: skip

    _run_batches(working, stored, distributions, ring, objectives, evaluate, n_trials, batch_size)
    study = working if stored is None else stored
    complete = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    front, n_feasible = _feasible_front(complete, ring, objectives)
    if n_feasible == 0:
        raise _no_feasible_design(complete, ring)
    return SearchResult(study, front, len(complete), n_feasible, operating, objectives, constraints, k_sigma)


def _check_run_options(n_trials: Any, batch_size: Any, storage: Any, study_name: str | None) -> None:
    """Refuse (ValueError) a trial count, batch size or storage that :func:`search` cannot run with."""
    if not (isinstance(n_trials, int) and n_trials >= 1):
        raise ValueError(f"n_trials = {n_trials!r} is not allowed: expected an integer >= 1")
    if not (isinstance(batch_size, int) and batch_size >= 2):
        raise ValueError(f"batch_size = {batch_size!r} is not allowed: expected an integer >= 2 (NSGA-II's population)")
    if (storage is None) != (study_name is None):
        raise ValueError("storage and study_name go together: give both to store and resume a search, or neither")


def _settings(
    ring: Sequence[DesignVariable],
    operating: Sequence[OperatingPoint],
    objectives: Sequence[Objective],
    constraints: Sequence[Constraint],
    k_sigma: float,
    failure: FailureClassifier | None,
    max_failure_probability: float,
) -> dict[str, Any]:
    """The search's settings as plain JSON values (_SETTINGS_ATTR), which a resumed study must match."""
    return {
        "objectives": [[o.name, o.direction.value] for o in objectives],
        "constraints": [[c.name, c.bound, c.kind] for c in constraints],
        "failure": None if failure is None else max_failure_probability,
        "operating": [list(map(list, p.values)) for p in operating],
        "k_sigma": k_sigma,
        "variables": [[v.path, v.low, v.high, v.log_scale] for v in ring],
    }


def _resume(
    working: optuna.Study, storage: Any, study_name: str | None, directions: list[str], settings: dict[str, Any]
) -> optuna.Study:
    """The stored study of ``study_name`` (created when new), its settings checked against ``settings``
    and its complete trials copied into the in-memory ``working`` study."""
    import optuna

    stored = optuna.create_study(storage=storage, study_name=study_name, directions=directions,
                                 load_if_exists=True)  # fmt: skip
    previous = stored.user_attrs.get(_SETTINGS_ATTR)
    if previous is None and stored.trials:
        raise ValueError(f"study_name = {study_name!r} names a study that no search made; choose another name")
    if previous is not None and previous != settings:
        raise ValueError(
            f"study_name = {study_name!r} was stored with other settings ({previous}); "
            f"this search has {settings}: choose another study_name"
        )
    if stored.directions != working.directions:
        raise ValueError(f"study_name = {study_name!r} has other directions than {directions}")
    stored.set_user_attr(_SETTINGS_ATTR, settings)
    working.add_trials(stored.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)))
    return stored


def _run_batches(
    working: optuna.Study,
    stored: optuna.Study | None,
    distributions: dict[str, optuna.distributions.BaseDistribution],
    ring: Sequence[DesignVariable],
    objectives: Sequence[Objective],
    evaluate: Callable[[NDArray], tuple[dict[str, NDArray], dict[str, NDArray]]],
    n_trials: int,
    batch_size: int,
) -> None:
    """Ask, evaluate and tell batches on ``working`` until it has ``n_trials`` complete trials,
    adding each finished batch to ``stored`` (when given)."""
    import optuna

    done = len(working.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)))
    # Top up a generation a previous run left short, so that later batches are whole generations.
    batch = batch_size - done % batch_size
    while done < n_trials:
        trials = [working.ask(distributions) for _ in range(min(batch, n_trials - done))]
        ring_values = np.array([[trial.params[v.path] for v in ring] for trial in trials])
        columns, violations = evaluate(ring_values)
        for k, trial in enumerate(trials):
            for label, violation in violations.items():
                trial.set_constraint(label, float(violation[k]))
            trial.set_user_attr(_PREDICTION_ATTR, {name: float(column[k]) for name, column in columns.items()})
            working.tell(trial, [float(columns[f"{o.name}_mean"][k]) for o in objectives])
        if stored is not None:
            stored.add_trials(working.get_trials(deepcopy=False)[-len(trials) :])
        done += len(trials)
        batch = batch_size


def _no_feasible_design(
    complete: Sequence[optuna.trial.FrozenTrial], ring: Sequence[DesignVariable]
) -> NoFeasibleDesign:
    """The NoFeasibleDesign of a search whose ``complete`` trials all violate a constraint."""
    counts = dict.fromkeys(complete[0].constraints, 0) if complete else {}
    for trial in complete:
        for label, value in trial.constraints.items():
            counts[label] += value > 0
    ordered = dict(sorted(counts.items(), key=lambda item: -item[1]))
    excess = [sum(max(value, 0.0) for value in t.constraints.values()) for t in complete]
    least = _trial_rows([complete[k] for k in np.argsort(excess, kind="stable")], ring)
    return NoFeasibleDesign(len(complete), ordered, least)


def _feasible_front(
    trials: Sequence[optuna.trial.FrozenTrial], ring: Sequence[DesignVariable], objectives: Sequence[Objective]
) -> tuple[pd.DataFrame, int]:
    """The non-dominated feasible trials as a DataFrame (SearchResult.front), and how many were feasible."""
    import pandas as pd

    feasible = [t for t in trials if all(value <= 0 for value in t.constraints.values())]
    if not feasible:
        return pd.DataFrame(), 0
    sign = np.array([o.sign for o in objectives])
    values = np.array([t.values for t in feasible]) * sign
    # One objective has a one-point front; its "front" is then every feasible trial, best first,
    # so that K candidates (the K best, select_candidates) can be verified, not one.
    keep = non_dominated(values) if len(objectives) > 1 else np.ones(len(feasible), bool)
    front = _trial_rows([feasible[k] for k in np.flatnonzero(keep)], ring)
    front = front.sort_values([f"{objectives[0].name}_mean", "trial"], ascending=[bool(sign[0] > 0), True])
    return front.reset_index(drop=True), len(feasible)


def _trial_rows(trials: Sequence[optuna.trial.FrozenTrial], ring: Sequence[DesignVariable]) -> pd.DataFrame:
    """One row per trial, in order: its number, ring variables, predictions and constraint violations."""
    import pandas as pd

    rows = []
    for trial in trials:
        row = {"trial": trial.number} | {v.path: trial.params[v.path] for v in ring}
        row |= trial.user_attrs[_PREDICTION_ATTR]
        row |= {f"{label}_violation": value for label, value in trial.constraints.items()}
        rows.append(row)
    return pd.DataFrame(rows)
