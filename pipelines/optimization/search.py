"""Design search on the surrogate: objectives, constraints, failure risk, the Optuna study, the
candidates for verification, hypervolume and global sensitivity.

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

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hifi_solver import outputs
from hifi_solver.outputs import Direction

if TYPE_CHECKING:
    import optuna
    import pandas as pd

    from dataset.design_space import DesignSpace, DesignVariable

__all__ = [
    "DEFAULT_CONSTRAINED",
    "DEFAULT_CONSTRAINT_KINDS",
    "DEFAULT_OBJECTIVES",
    "MAX_FAILURE_PROBABILITY",
    "Constraint",
    "FailureClassifier",
    "NoFeasibleDesign",
    "Objective",
    "OperatingPoint",
    "SearchResult",
    "default_constraints",
    "default_reference",
    "design_matrix",
    "hypervolume_2d",
    "least_violating_candidates",
    "non_dominated",
    "operating_variables",
    "parse_operating",
    "predict_designs",
    "ring_space",
    "ring_variables",
    "search",
    "select_candidates",
    "sobol_sensitivity",
    "split_conditions",
    "worst",
]

# Issue 9: a design whose solve is predicted to fail more often than this is not a candidate.
MAX_FAILURE_PROBABILITY = 0.1
# Least distance between two single-objective candidates in the unit cube of the ring variables:
# a tenth of a variable's range (log range for log-scaled ones), so that K candidates probe K
# neighbourhoods of the predicted optimum instead of K copies of it.
MIN_SEPARATION = 0.1

# The default constraints of issue 9, each against the default design's value in the direction
# its output is better: the thinnest film of each land no thinner, the peak asperity pressure and
# the oil left on the down-strokes no larger.
DEFAULT_CONSTRAINED = ("moft_min_upper", "moft_min_lower", "contact_pressure_max", "oil_left_downstroke")
DEFAULT_CONSTRAINT_KINDS = tuple(
    (name, "min" if outputs.scalar(name).better is Direction.MAXIMIZE else "max") for name in DEFAULT_CONSTRAINED
)

# NSGA-II's population, which is also the batch asked and told at once: one generation per batch
# (Optuna's own default population size).
DEFAULT_BATCH_SIZE = 50

# Inverse L2 regularisation strength of the failure classifier's logistic regression on inputs
# scaled to [-1, 1]: scikit-learn's default, weak enough that 100+ rows decide the coefficients.
FAILURE_REGULARISATION = 1.0

# The study's user attribute holding the search settings, compared when a stored study resumes,
# and the trial's user attribute holding its predicted means and stds.
_SETTINGS_ATTR = "tlocr_search"
_PREDICTION_ATTR = "prediction"
_FAILURE_KEY = "failure_probability"


# -- variables and operating points -------------------------------------------------------------


def ring_variables(space: DesignSpace) -> tuple[DesignVariable, ...]:
    """The variables optimisation may vary, the levers (dataset.design_space.Role), in the space's order."""
    from dataset.design_space import Role

    return space.with_role(Role.LEVER)


def ring_space(space: DesignSpace | None = None) -> DesignSpace:
    """The ring variables of ``space`` (default: the default design space) as a space of their own."""
    from dataset.design_space import DesignSpace, default_design_space

    return DesignSpace(ring_variables(default_design_space() if space is None else space))


def operating_variables(space: DesignSpace) -> tuple[DesignVariable, ...]:
    """The operating conditions of the space (dataset.design_space.Role), in its order."""
    from dataset.design_space import Role

    return space.with_role(Role.OPERATING)


@dataclass(frozen=True)
class OperatingPoint:
    """Values of all operating variables of a space: ``values`` ((path, value [its unit]), ...) in
    the space's order."""

    values: tuple[tuple[str, float], ...]

    def as_dict(self) -> dict[str, float]:
        return dict(self.values)

    def __str__(self) -> str:
        return " ".join(f"{path}={value:g}" for path, value in self.values)


def split_conditions(items: Sequence[str], space: DesignSpace) -> tuple[list[str], dict[str, Any]]:
    """The ``items`` of :func:`parse_operating` less the assignments of case fields that are no
    variable of ``space`` (conditions the dataset holds fixed, e.g. engine.speed_rpm in a ring-only
    space): (the rest, in order and with their ``;`` points, {path: value} of those conditions).

    A condition holds for every point, so it must have one value wherever it is given; its value
    is read and checked as ``--set`` reads it (hifi_solver.case.parse_field_value). Raises
    ValueError naming the path otherwise.
    """
    from hifi_solver.case import SimulationCase, default_case, parse_field_value

    variables, fields = set(space.paths), set(SimulationCase.field_paths())
    rest: list[str] = []
    conditions: dict[str, Any] = {}
    for item in items:
        kept = []
        for token in item.replace(";", " ; ").replace(",", " ").split():
            path, sep, text = token.partition("=")
            if not sep or path in variables or path not in fields:
                kept.append(token)  # parse_operating's to judge
                continue
            value = parse_field_value(path, text)
            if conditions.get(path, value) != value:
                raise ValueError(f"operating {path} = {text!r} is not allowed: {path} is no variable of the dataset's "
                                 f"space, a condition of every point, and is already {conditions[path]!r}")  # fmt: skip
            conditions[path] = value
        rest.append(" ".join(kept))
    if conditions:
        default_case().replace(**conditions)  # ValueError naming a field whose value the case refuses
    return rest, conditions


def parse_operating(items: Sequence[str], space: DesignSpace) -> tuple[OperatingPoint, ...]:
    """Operating points from ``path=value`` assignments.

    ``items`` are tokens as a command line gives them; a token may hold several assignments
    separated by spaces or commas, and ``;`` (inside a token or as a token of its own) ends one
    point and starts the next. So ``["engine.speed_rpm=1200", "oil.viscosity_scale=1.0"]`` is one
    point and ``["engine.speed_rpm=1200; engine.speed_rpm=1800"]`` two; a command that takes the
    option repeatedly joins the repeats with ``;``. An operating variable a point does not name
    takes the space's default; no assignments at all give the one default point. Empty groups
    (a trailing ``;``) are skipped.

    Raises ValueError for an unknown path, a ring variable, a path given twice in one point, a
    value that is not a finite number or lies outside the variable's bounds, a malformed token, and
    a point given twice.
    """
    operating = {v.path: v for v in operating_variables(space)}
    ring = {v.path for v in ring_variables(space)}
    groups = " ".join(items).split(";")
    points: list[OperatingPoint] = []
    for group in groups:
        assignments = group.replace(",", " ").split()
        if not assignments:
            continue
        values = {path: v.default for path, v in operating.items()}
        named: set[str] = set()
        for assignment in assignments:
            path, sep, text = assignment.partition("=")
            if not sep or not path:
                raise ValueError(
                    f"operating {assignment!r} is not allowed: expected path=value such as engine.speed_rpm=1200"
                )
            if path in ring:
                raise ValueError(
                    f"operating {path} = {text!r} is not allowed: {path} is a ring variable, which the search varies; "
                    f"operating variables are {', '.join(operating) or 'none in this space'}"
                )
            if path not in operating:
                raise ValueError(
                    f"operating {path} = {text!r} is not allowed: unknown operating variable; "
                    f"expected one of {', '.join(operating) or 'none in this space'}"
                )
            if path in named:
                raise ValueError(f"operating {path} is given twice in the point {group.strip()!r}")
            variable = operating[path]
            try:
                value = float(text)
            except ValueError:
                value = math.nan
            if not (math.isfinite(value) and variable.low <= value <= variable.high):
                raise ValueError(
                    f"operating {path} = {text!r} is not allowed: expected a number in "
                    f"[{variable.low:g}, {variable.high:g}] {variable.unit}".rstrip()
                )
            values[path] = value
            named.add(path)
        point = OperatingPoint(tuple(values.items()))
        if point in points:
            raise ValueError(f"operating point {point} is given twice")
        points.append(point)
    if not points:
        points.append(OperatingPoint(tuple((path, v.default) for path, v in operating.items())))
    return tuple(points)


def design_matrix(space: DesignSpace, ring_values: ArrayLike, operating: Sequence[OperatingPoint]) -> NDArray:
    """Design values (p * n, d) in the space's variable order [their units] of n ring designs
    ``ring_values`` (n, r) (the :func:`ring_variables` order) at each of the p operating points:
    rows k * n ... (k + 1) * n - 1 are all designs at point k."""
    ring = ring_variables(space)
    ring_values = np.atleast_2d(np.asarray(ring_values, dtype=float))
    if ring_values.shape[1] != len(ring):
        raise ValueError(
            f"ring_values has {ring_values.shape[1]} columns; expected {len(ring)} ({', '.join(v.path for v in ring)})"
        )
    if not operating:
        raise ValueError("operating is empty: expected at least one operating point")
    n = len(ring_values)
    column = {path: k for k, path in enumerate(space.paths)}
    values = np.empty((len(operating) * n, space.dimension))
    ring_columns = [column[v.path] for v in ring]
    for k, point in enumerate(operating):
        block = values[k * n : (k + 1) * n]
        block[:, ring_columns] = ring_values
        for path, value in point.values:
            block[:, column[path]] = value
    return values


# -- objectives and constraints -----------------------------------------------------------------


@dataclass(frozen=True)
class Objective:
    """A scalar output pushed in ``direction`` (a Direction, or its value "minimize"/"maximize");
    None takes the way the output is better (hifi_solver.outputs)."""

    name: str
    direction: Direction | str | None = None  # a Direction after __post_init__

    def __post_init__(self) -> None:
        if self.direction is None:
            direction = outputs.scalar(self.name).better
        else:
            try:
                direction = Direction(self.direction)
            except ValueError:
                raise ValueError(f"objective {self.name} direction = {self.direction!r} is not allowed: "
                                 "expected 'minimize' or 'maximize'") from None  # fmt: skip
        object.__setattr__(self, "direction", direction)

    @classmethod
    def parse(cls, text: str) -> Objective:
        """``NAME`` (the way the output is better), ``min:NAME`` or ``max:NAME``, as the command line writes them."""
        direction, sep, name = text.strip().rpartition(":")
        if not sep:
            return cls(name)
        if direction not in ("min", "max"):
            raise ValueError(f"objective {text!r} is not allowed: expected NAME, min:NAME or max:NAME")
        return cls(name, Direction.MINIMIZE if direction == "min" else Direction.MAXIMIZE)

    @property
    def sign(self) -> float:
        """+1 to minimise, -1 to maximise: ``sign * value`` is lower when better."""
        return self.direction.sign

    def describe(self) -> str:
        return f"{self.direction.verb} {self.name}"


DEFAULT_OBJECTIVES = (Objective("fmep_total"), Objective("oil_left_downstroke"))


@dataclass(frozen=True)
class Constraint:
    """A surrogate scalar output ``name`` held at most (``kind`` "max") or at least ("min") at
    ``bound`` [the output's unit], on the pessimistic value mean +- k std at the worst operating
    point (module docstring)."""

    name: str
    bound: float
    kind: str

    def __post_init__(self) -> None:
        if self.kind not in ("max", "min"):
            raise ValueError(f"constraint {self.name} kind = {self.kind!r} is not allowed: expected 'max' or 'min'")
        # A zero bound would leave the relative violation without a scale.
        if not (math.isfinite(self.bound) and self.bound != 0):
            raise ValueError(
                f"constraint {self.name} bound = {self.bound!r} is not allowed: expected a finite non-zero number "
                "(violations are measured relative to |bound|)"
            )

    @property
    def label(self) -> str:
        """Its key in trial constraints and in result columns, e.g. ``moft_min_upper_min``."""
        return f"{self.name}_{self.kind}"

    def describe(self) -> str:
        return f"{self.name} {'<=' if self.kind == 'max' else '>='} {self.bound:.6g}"

    def violation(self, value: ArrayLike) -> NDArray | float:
        """Relative violation of ``value`` [the output's unit], (value - bound) / |bound| for "max"
        and the reverse for "min": <= 0 met. Relative, so that MOFT [m] and pressure [Pa] weigh alike."""
        excess = np.asarray(value, dtype=float) - self.bound
        return (excess if self.kind == "max" else -excess) / abs(self.bound)


def default_constraints(reference: Mapping[str, float]) -> tuple[Constraint, ...]:
    """Issue 9's constraints against the default design's values ``reference`` (output name ->
    value, predicted or verified, the worst over the operating points): each land's minimum MOFT
    at least, contact_pressure_max and oil_left_downstroke at most the reference."""
    missing = [name for name, _ in DEFAULT_CONSTRAINT_KINDS if name not in reference]
    if missing:
        raise ValueError(f"reference lacks {', '.join(missing)}: the default constraints need a value for each")
    return tuple(Constraint(name, float(reference[name]), kind) for name, kind in DEFAULT_CONSTRAINT_KINDS)


def worst(name: str, values: ArrayLike) -> float:
    """The worst of an output's values (over operating points, say) [its unit]: the smallest of an
    output better high, the largest of one better low (hifi_solver.outputs)."""
    values = np.asarray(values, dtype=float)
    return float(values.min() if outputs.scalar(name).better is Direction.MAXIMIZE else values.max())


def default_reference(surrogate: Any, *, operating: Sequence[OperatingPoint]) -> dict[str, float]:
    """The default design's predicted means for :func:`default_constraints`: per output of
    DEFAULT_CONSTRAINED its :func:`worst` over the points."""
    space = surrogate.space
    default = np.array([[v.default for v in ring_variables(space)]])
    prediction = surrogate.predict(design_matrix(space, default, operating))
    _check_outputs(surrogate, list(DEFAULT_CONSTRAINED))
    return {name: worst(name, prediction.mean[name]) for name in DEFAULT_CONSTRAINED}


# -- failure risk -------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class FailureClassifier:
    """Probability that the high-fidelity solve of a design fails, from a dataset's rows.

    A row failed when its status is not "ok" or it did not converge. With both outcomes present
    the model is an L2-regularised logistic regression on the design values scaled to [-1, 1] by
    the space's bounds (maximum likelihood on log loss, so its probabilities are calibrated to the
    data's failure rate rather than to a balanced one). With no failure (or no success) at all
    there is nothing to separate: the probability is then the constant Laplace estimate
    (failures + 1) / (rows + 2), the posterior mean under a uniform prior, which stays honest
    about a rare-failure rate that 0 / rows would call impossible.
    """

    space: DesignSpace
    rows: int
    failures: int
    model: Any = None  # sklearn LogisticRegression, None for the constant estimate

    @classmethod
    def fit(cls, designs: pd.DataFrame, space: DesignSpace, *, regularisation: float = FAILURE_REGULARISATION
            ) -> FailureClassifier:  # fmt: skip
        """Fit on ``designs`` (a loaded dataset's designs: status, converged and the variable paths)."""
        from sklearn.linear_model import LogisticRegression

        from surrogate.features import InputScaler
        from surrogate.threads import fixed_threads

        missing = [name for name in ("status", "converged", *space.paths) if name not in designs]
        if missing:
            raise ValueError(f"designs lacks the column(s) {', '.join(missing)}; expected a loaded dataset's designs")
        if len(designs) == 0:
            raise ValueError("designs has 0 rows: a failure classifier needs at least one")
        if not (math.isfinite(regularisation) and regularisation > 0):
            raise ValueError(f"regularisation = {regularisation!r} is not allowed: expected a finite number > 0")
        failed = ((designs["status"] != "ok") | (designs["converged"] != 1)).to_numpy()
        values = designs[list(space.paths)].to_numpy(dtype=float)
        if not np.all(np.isfinite(values)):
            row = int(np.flatnonzero(~np.all(np.isfinite(values), axis=1))[0])
            raise ValueError(f"designs row {row} has non-finite design values; the store is damaged")
        rows, failures = len(designs), int(failed.sum())
        if failures in (0, rows):
            return cls(space, rows, failures)
        model = LogisticRegression(C=regularisation, max_iter=2000)
        with fixed_threads():  # its solver's products, like the surrogate's (surrogate.threads)
            model.fit(InputScaler(space).transform(values), failed.astype(int))
        return cls(space, rows, failures, model)

    @property
    def constant(self) -> float | None:
        """The Laplace estimate when there is no model, else None."""
        return (self.failures + 1) / (self.rows + 2) if self.model is None else None

    def probability(self, values: ArrayLike) -> NDArray:
        """Failure probability (n,) of designs ``values`` (n, d) in the space's order [their units]."""
        from surrogate.features import InputScaler
        from surrogate.threads import fixed_threads

        scaled = InputScaler(self.space).transform(values)
        if self.model is None:
            return np.full(len(scaled), self.constant)
        with fixed_threads():
            return self.model.predict_proba(scaled)[:, 1]


# -- prediction of designs ----------------------------------------------------------------------


def _check_outputs(surrogate: Any, names: Sequence[str]) -> None:
    unknown = sorted({n for n in names if n not in surrogate.scalar_names})
    if unknown:
        predicted = ", ".join(surrogate.scalar_names)
        raise ValueError(f"output(s) {', '.join(unknown)} are not allowed: the surrogate predicts {predicted}")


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

    _check_search_inputs(surrogate, operating, objectives, constraints, k_sigma, max_failure_probability)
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


def _check_search_inputs(
    surrogate: Any,
    operating: Sequence[OperatingPoint],
    objectives: Sequence[Objective],
    constraints: Sequence[Constraint],
    k_sigma: float,
    max_failure_probability: float,
) -> None:
    if not objectives:
        raise ValueError("objectives is empty: expected one or two objectives")
    if len(objectives) > 2:
        raise ValueError(f"{len(objectives)} objectives are not allowed: expected one or two")
    names = [o.name for o in objectives]
    if len(set(names)) != len(names):
        raise ValueError(f"objectives repeat an output: {', '.join(names)}")
    labels = [c.label for c in constraints]
    if len(set(labels)) != len(labels):
        raise ValueError(f"constraints repeat a bound: {', '.join(labels)}")
    _check_outputs(surrogate, [*names, *(c.name for c in constraints)])
    if not (math.isfinite(k_sigma) and k_sigma >= 0):
        raise ValueError(f"k_sigma = {k_sigma!r} is not allowed: expected a finite number >= 0")
    if not 0 < max_failure_probability < 1:
        raise ValueError(f"max_failure_probability = {max_failure_probability!r} is not allowed: expected in (0, 1)")
    if not operating:
        raise ValueError("operating is empty: expected at least one operating point")
    expected = {v.path for v in operating_variables(surrogate.space)}
    for point in operating:
        if set(point.as_dict()) != expected:
            raise ValueError(f"operating point {point} does not set exactly the space's operating variables "
                             f"{', '.join(sorted(expected))}; build points with parse_operating")  # fmt: skip


# -- the search ---------------------------------------------------------------------------------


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
    _check_search_inputs(surrogate, operating, objectives, constraints, k_sigma, max_failure_probability)
    batch_size = DEFAULT_BATCH_SIZE if batch_size is None else batch_size
    if not (isinstance(n_trials, int) and n_trials >= 1):
        raise ValueError(f"n_trials = {n_trials!r} is not allowed: expected an integer >= 1")
    if not (isinstance(batch_size, int) and batch_size >= 2):
        raise ValueError(f"batch_size = {batch_size!r} is not allowed: expected an integer >= 2 (NSGA-II's population)")
    if (storage is None) != (study_name is None):
        raise ValueError("storage and study_name go together: give both to store and resume a search, or neither")

    ring = ring_variables(surrogate.space)
    distributions = {v.path: optuna.distributions.FloatDistribution(v.low, v.high, log=v.log_scale) for v in ring}
    directions = [o.direction.value for o in objectives]
    settings = {
        "objectives": [[o.name, o.direction.value] for o in objectives],
        "constraints": [[c.name, c.bound, c.kind] for c in constraints],
        "failure": None if failure is None else max_failure_probability,
        "operating": [list(map(list, p.values)) for p in operating],
        "k_sigma": k_sigma,
        "variables": [[v.path, v.low, v.high, v.log_scale] for v in ring],
    }
    sampler = optuna.samplers.NSGAIISampler(seed=seed, population_size=batch_size)
    working = optuna.create_study(directions=directions, sampler=sampler)
    stored = None
    if storage is not None:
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

    done = len(working.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)))
    # Top up a generation a previous run left short, so that later batches are whole generations.
    batch = batch_size - done % batch_size
    while done < n_trials:
        trials = [working.ask(distributions) for _ in range(min(batch, n_trials - done))]
        ring_values = np.array([[trial.params[v.path] for v in ring] for trial in trials])
        columns, violations = _evaluate(surrogate, ring_values, operating, objectives, constraints, k_sigma,
                                        failure, max_failure_probability)  # fmt: skip
        for k, trial in enumerate(trials):
            for label, violation in violations.items():
                trial.set_constraint(label, float(violation[k]))
            trial.set_user_attr(_PREDICTION_ATTR, {name: float(column[k]) for name, column in columns.items()})
            working.tell(trial, [float(columns[f"{o.name}_mean"][k]) for o in objectives])
        if stored is not None:
            stored.add_trials(working.get_trials(deepcopy=False)[-len(trials) :])
        done += len(trials)
        batch = batch_size

    study = working if stored is None else stored
    complete = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    front, n_feasible = _feasible_front(complete, ring, objectives)
    if n_feasible == 0:
        counts = dict.fromkeys(complete[0].constraints, 0) if complete else {}
        for trial in complete:
            for label, value in trial.constraints.items():
                counts[label] += value > 0
        ordered = dict(sorted(counts.items(), key=lambda item: -item[1]))
        excess = [sum(max(value, 0.0) for value in t.constraints.values()) for t in complete]
        least = _trial_rows([complete[k] for k in np.argsort(excess, kind="stable")], ring)
        raise NoFeasibleDesign(len(complete), ordered, least)
    return SearchResult(study, front, len(complete), n_feasible, operating, objectives, constraints, k_sigma)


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


def non_dominated(values: NDArray) -> NDArray:
    """Mask (n,) of the rows of ``values`` (n, m), all minimised, that no other row dominates
    (no worse in every objective and better in one); equal rows are all kept."""
    keep = np.ones(len(values), bool)
    for k in range(len(values)):
        no_worse = np.all(values <= values[k], axis=1)
        better = np.any(values < values[k], axis=1)
        keep[k] = not np.any(no_worse & better)
    return keep


# -- candidates and quality -----------------------------------------------------------------------


def select_candidates(front: pd.DataFrame, k: int, objectives: Sequence[Objective] = DEFAULT_OBJECTIVES, *,
                      variables: Sequence[DesignVariable] = ()) -> pd.DataFrame:  # fmt: skip
    """K diverse rows of a predicted front (``<name>_mean`` columns per objective).

    Rows with equal objective values are reduced to the first (they add no diversity). The best
    row of each objective is always kept; the rest is chosen by crowding-distance truncation in
    objective space normalised to [0, 1] per objective over the front: the row with the smallest
    crowding distance (NSGA-II's: per objective, the gap between its two neighbours, summed; the
    extremes infinite) is dropped and the distances recomputed until k rows remain. Ties drop the
    later row. A front with k rows or fewer is returned whole. Sorted as the front.

    With one objective there is no trade-off to spread along, and the best rows of a converged
    search are near copies of one design; diversity is then sought in the design: best first,
    a row is taken when it lies at least MIN_SEPARATION from every row taken, in ``variables``
    (the front's columns of these design variables) scaled to [0, 1] by their bounds (log for
    log-scaled ones); the best rows left fill up to k if too few are that far apart. Without
    ``variables``, the k best rows.
    """
    if not (isinstance(k, int) and k >= len(objectives)):
        raise ValueError(
            f"k = {k!r} is not allowed: expected an integer >= {len(objectives)} (the best design of each objective)"
        )
    names = [f"{o.name}_mean" for o in objectives]
    missing = [name for name in names if name not in front]
    if missing:
        raise ValueError(f"front lacks the column(s) {', '.join(missing)}; expected a SearchResult.front")
    unique = front.drop_duplicates(subset=names).reset_index(drop=True)
    if len(unique) <= k:
        return unique
    if len(objectives) == 1:  # the front is sorted best first
        return unique.iloc[_separated_best(unique, k, variables)].reset_index(drop=True)
    values = unique[names].to_numpy(dtype=float)
    span = values.max(axis=0) - values.min(axis=0)
    normalised = (values - values.min(axis=0)) / np.where(span > 0, span, 1.0)
    sign = np.array([o.sign for o in objectives])
    extremes = {int(np.argmin(values[:, j] * sign[j])) for j in range(len(objectives))}
    remaining = list(range(len(unique)))
    while len(remaining) > k:
        distance = _crowding_distance(normalised[remaining])
        for position, row in enumerate(remaining):
            if row in extremes:
                distance[position] = math.inf
        # The smallest distance; among equal ones the latest row (argmin on the reversed order).
        drop = len(remaining) - 1 - int(np.argmin(distance[::-1]))
        del remaining[drop]
    return unique.iloc[remaining].reset_index(drop=True)


def least_violating_candidates(rows: pd.DataFrame, k: int, variables: Sequence[DesignVariable]) -> pd.DataFrame:
    """K rows of NoFeasibleDesign.least_violating (least violation first), at least MIN_SEPARATION
    apart in ``variables`` as select_candidates takes them for one objective. When no trial is
    predicted feasible but a verified design is, the model is wrong near the constraints' edges:
    solving these designs is what teaches it there."""
    if not (isinstance(k, int) and k >= 1):
        raise ValueError(f"k = {k!r} is not allowed: expected an integer >= 1")
    return rows.iloc[_separated_best(rows, min(k, len(rows)), variables)].reset_index(drop=True)


def _separated_best(front: pd.DataFrame, k: int, variables: Sequence[DesignVariable]) -> list[int]:
    """Positions of k rows of a front sorted best first (see select_candidates), in front order."""
    if not variables:
        return list(range(k))
    unit = np.column_stack([v.to_unit(front[v.path].to_numpy(dtype=float)) for v in variables])
    taken: list[int] = []
    for row in range(len(front)):
        if len(taken) == k:
            break
        if not taken or np.min(np.linalg.norm(unit[taken] - unit[row], axis=1)) >= MIN_SEPARATION:
            taken.append(row)
    taken += [row for row in range(len(front)) if row not in taken][: k - len(taken)]
    return sorted(taken)


def _crowding_distance(points: NDArray) -> NDArray:
    """NSGA-II crowding distance (n,) of points (n, m) already normalised: per objective the gap
    between a point's two neighbours in sorted order, summed; the first and last are infinite."""
    n, m = points.shape
    distance = np.zeros(n)
    for j in range(m):
        order = np.argsort(points[:, j], kind="stable")
        sorted_values = points[order, j]
        gaps = np.full(n, math.inf)
        gaps[1:-1] = sorted_values[2:] - sorted_values[:-2]
        distance[order] += gaps
    return distance


def hypervolume_2d(points: ArrayLike, reference: ArrayLike) -> float:
    """Exact area [product of the objectives' units] dominated by ``points`` (n, 2), both
    objectives minimised, and bounded by ``reference`` (2,): a sweep over the points sorted by the
    first objective, adding the rectangle each point adds below the best second objective so far.
    Points not strictly better than the reference in both objectives add nothing."""
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    reference = np.asarray(reference, dtype=float)
    if reference.shape != (2,) or not np.all(np.isfinite(reference)):
        raise ValueError(f"reference = {reference.tolist()!r} is not allowed: expected two finite numbers")
    if not np.all(np.isfinite(points)):
        raise ValueError("points has non-finite values: expected finite objective values")
    inside = points[np.all(points < reference, axis=1)]
    area, ceiling = 0.0, reference[1]
    for first, second in inside[np.lexsort((inside[:, 1], inside[:, 0]))]:
        if second < ceiling:
            area += (reference[0] - first) * (ceiling - second)
            ceiling = second
    return float(area)


# -- global sensitivity -------------------------------------------------------------------------


def sobol_sensitivity(
    surrogate: Any,
    *,
    operating: Sequence[OperatingPoint],
    output: str,
    n: int = 1024,
    seed: int = 0,
    bootstrap: int = 200,
    confidence: float = 0.95,
) -> pd.DataFrame:
    """First- and total-order Sobol indices of the predicted mean of ``output`` (averaged over the
    operating points, as an objective) with respect to each ring variable, the ring variables
    independent and uniform on the space's unit cube (uniform within their bounds; log-uniform for
    a log-scale variable), the operating variables fixed.

    ``scipy.stats.sobol_indices`` (Saltelli 2010 estimators) on a scrambled Sobol' sample of
    n (a power of 2) rows per matrix, n (r + 2) designs in all, predicted in one surrogate call.
    The intervals are percentile bootstrap intervals at ``confidence`` from ``bootstrap``
    resamples of the n rows (seeded): SciPy's own ``SobolResult.bootstrap`` draws from NumPy's
    global random state, and its BCa jackknife would need n - 1 rows, which ``sobol_indices``
    refuses. Returns a DataFrame, one row per ring variable: ``variable``, ``first_order``,
    ``first_order_low``, ``first_order_high``, ``total_order``, ``total_order_low``,
    ``total_order_high``.
    """
    import pandas as pd
    from scipy.stats import bootstrap as bootstrap_interval
    from scipy.stats import qmc, sobol_indices

    _check_outputs(surrogate, [output])
    if not (isinstance(n, int) and n >= 2 and n & (n - 1) == 0):
        raise ValueError(f"n = {n!r} is not allowed: expected a power of 2 >= 2")
    if not (isinstance(bootstrap, int) and bootstrap >= 2):
        raise ValueError(f"bootstrap = {bootstrap!r} is not allowed: expected an integer >= 2")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence = {confidence!r} is not allowed: expected in (0, 1)")
    # The direction plays no part in the indices: any output the surrogate predicts may be analysed.
    _check_search_inputs(surrogate, operating, [Objective(output, Direction.MINIMIZE)], (), 0.0,
                         MAX_FAILURE_PROBABILITY)  # fmt: skip
    ring = ring_variables(surrogate.space)
    r = len(ring)
    unit = qmc.Sobol(d=2 * r, scramble=True, rng=np.random.default_rng(seed)).random(n)
    a_unit, b_unit = unit[:, :r], unit[:, r:]
    # AB^(i): A with column i taken from B, the i-th block of n rows.
    ab_unit = np.tile(a_unit, (r, 1))
    for i in range(r):
        ab_unit[i * n : (i + 1) * n, i] = b_unit[:, i]
    stacked = np.vstack([a_unit, b_unit, ab_unit])
    ring_values = np.column_stack([v.from_unit(stacked[:, i]) for i, v in enumerate(ring)])
    prediction = surrogate.predict(design_matrix(surrogate.space, ring_values, operating))
    values = np.asarray(prediction.mean[output], dtype=float).reshape(len(operating), -1).mean(axis=0)
    if not np.all(np.isfinite(values)):
        raise RuntimeError(f"the surrogate predicted a non-finite mean of {output}")
    f_a, f_b, f_ab = values[:n], values[n : 2 * n], values[2 * n :].reshape(r, 1, n)

    def indices(rows: NDArray) -> NDArray:
        result = sobol_indices(func={"f_A": f_a[None, rows], "f_B": f_b[None, rows], "f_AB": f_ab[..., rows]}, n=n)
        return np.concatenate([np.atleast_1d(result.first_order), np.atleast_1d(result.total_order)])

    estimate = indices(np.arange(n))
    interval = bootstrap_interval(
        (np.arange(n),),
        indices,
        n_resamples=bootstrap,
        vectorized=False,
        confidence_level=confidence,
        method="percentile",
        rng=np.random.default_rng(seed),
    ).confidence_interval
    return pd.DataFrame(
        {
            "variable": [v.path for v in ring],
            "first_order": estimate[:r],
            "first_order_low": interval.low[:r],
            "first_order_high": interval.high[:r],
            "total_order": estimate[r:],
            "total_order_low": interval.low[r:],
            "total_order_high": interval.high[r:],
        }
    )
