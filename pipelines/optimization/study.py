"""The loop's solver checks as an Optuna study: one trial per verified design, in the user's storage.

`tlocr optimize` keeps its own record (loop.json: the trust region, the predictions, the open
round) and, beside it, every design the solver checked as a trial of an Optuna study, so that
any Optuna tool reads the optimisation: ``optuna.load_study`` (``study.best_trials`` honours the
constraints), ``optuna-dashboard`` on the storage, a user's own analysis or a warm start of
another sampler. Trial by trial, in the order the loop verified them:

- ``params``: the ring variables (the space's bounds, log-scaled where the space is), the values
  the solver ran (clipped into the bounds by at most rounding: a log-scaled variable's unit-cube
  map can overshoot its bound in the last bit);
- ``values``: the objectives, the mean over the operating points, in the study's directions
  (Objective.direction); a design whose solve failed or did not converge at any point is a FAIL
  trial;
- ``constraints`` (Optuna's, <= 0 met): each constraint's relative violation at its worst operating
  point (Constraint.violation), keyed by Constraint.label;
- user attributes: ``design`` (the record's key, "reference" or "ROUND/INDEX"), ``round``,
  ``source`` (reference, initial, mean, ei, thompson or sqp: what chose it), ``outputs`` (every solver
  output the loop keeps, per operating point), ``dataset_ids`` (its rows in the dataset) and
  ``predicted`` (the model's mean per operating point before the solve, where a model chose it).

The study's user attribute ``tlocr_loop`` holds the loop's settings: a study is continued only by
the loop that made it (a rerun adds the trials it lacks), and another loop is refused by name.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from pipelines.optimization import members
from pipelines.optimization.problem import Constraint, Objective
from pipelines.optimization.record import Solve, reference_solve, round_designs

__all__ = ["SETTINGS_ATTR", "check_study_storage", "open_study", "study_storage", "sync_study"]

SETTINGS_ATTR = "tlocr_loop"
DESIGN_ATTR = "design"
REFERENCE = "reference"


def check_study_storage(spec: str | Path) -> None:
    """Raise ValueError, naming ``spec``, for a database URL whose form or driver is unknown, or a
    file path that is a folder or lies in none, before anything is written."""
    text = str(spec)
    if "://" not in text:
        path = Path(text)
        if path.is_dir() or not path.parent.is_dir():
            raise ValueError(f"study storage {text!r} is not allowed: expected a database URL, or a journal file "
                             "in an existing folder")  # fmt: skip
        if path.is_file() and path.stat().st_size and not _is_journal(path):
            # Optuna would append its log to any file and only then fail to read it.
            raise ValueError(f"study storage {text!r} is not allowed: the file holds no Optuna journal")
        return
    import sqlalchemy

    try:
        sqlalchemy.create_engine(text)  # parses the URL and loads its dialect; connects to nothing
    except Exception as error:  # sqlalchemy's errors (ArgumentError, NoSuchModuleError, ImportError) name no field
        raise ValueError(f"study storage {text!r} is not allowed: expected a database URL Optuna can open, "
                         f"or a file path ({error})") from None  # fmt: skip


def study_storage(spec: str | Path) -> Any:
    """An Optuna storage from ``spec``: a database URL (``sqlite:///opt.db``, ``postgresql://...``),
    or a file path, for Optuna's journal file (no database, readable by ``optuna-dashboard FILE``;
    its folder must exist). Raises ValueError as :func:`check_study_storage` does."""
    import optuna
    from optuna.storages.journal import JournalFileBackend

    check_study_storage(spec)
    text = str(spec)
    if "://" in text:
        return optuna.storages.RDBStorage(text)
    return optuna.storages.JournalStorage(JournalFileBackend(text))


def _is_journal(path: Path) -> bool:
    """Whether the file's first line is an Optuna journal record (a JSON object with an op_code)."""
    with path.open("rb") as file:
        first = file.readline(1 << 16)  # a journal's first record is short; a file with no line ends is not one
    try:
        record = json.loads(first)
    except ValueError:  # not JSON, or not UTF-8
        return False
    return isinstance(record, dict) and "op_code" in record


def open_study(storage: Any, name: str, objectives: Sequence[Objective], settings: dict[str, Any]) -> Any:
    """The study ``name`` in ``storage`` for a loop of ``settings`` (its record's), created where
    absent. Raises ValueError, naming the study, where it holds trials of something else or of a
    loop with other settings."""
    import optuna

    directions = [o.direction.value for o in objectives]
    verbosity = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(optuna.logging.WARNING)  # the loop says where its study is, once
    try:
        study = optuna.create_study(storage=storage, study_name=name, directions=directions, load_if_exists=True)
    finally:
        optuna.logging.set_verbosity(verbosity)
    previous = study.user_attrs.get(SETTINGS_ATTR)
    if previous is None and study.get_trials(deepcopy=False):
        raise ValueError(f"study name {name!r} names a study that no optimisation loop made; choose another name")
    if previous is not None and previous != settings:
        changed = sorted(k for k in set(settings) | set(previous) if settings.get(k) != previous.get(k))
        raise ValueError(f"study name {name!r} was made by a loop with other settings ({', '.join(changed)}); "
                         "choose another study name")  # fmt: skip
    if [d.name.lower() for d in study.directions] != directions:
        raise ValueError(f"study name {name!r} has other directions than {directions}; choose another study name")
    if previous is None:
        study.set_user_attr(SETTINGS_ATTR, settings)
    return study


def sync_study(study: Any, record: dict[str, Any], ring: Sequence[Any], objectives: Sequence[Objective],
               constraints: Sequence[Constraint]) -> int:  # fmt: skip
    """Add to ``study`` every verified design of the loop ``record`` that it lacks (by its key), in
    the record's order; returns how many were added. ``ring``: the space's ring variables."""
    known = {t.user_attrs.get(DESIGN_ATTR) for t in study.get_trials(deepcopy=False)}
    new = [_trial(design, ring, objectives, constraints) for design in _verified_designs(record, ring)
           if design.key not in known]  # fmt: skip
    study.add_trials(new)
    return len(new)


class _Checked(NamedTuple):
    """A design of the record as its trial reads it."""

    key: str  # "reference" or "ROUND/INDEX"
    round: int | None
    source: str  # what chose it (members.source), "initial" or "reference"
    ring: Mapping[str, float]
    solve: Solve
    prediction: Mapping[str, Any] | None


def _verified_designs(record: dict[str, Any], ring: Sequence[Any]) -> Iterator[_Checked]:
    """The reference and every finished round's designs, in the record's order."""
    if "reference" in record:
        reference = reference_solve(record)
        yield _Checked(REFERENCE, None, REFERENCE, {v.path: v.default for v in ring}, reference, None)
    for entry, designs in zip(record.get("rounds", []), round_designs(record), strict=True):
        for index, design in enumerate(designs):
            source = "initial" if entry["kind"] == "initial" else members.source(design.member)
            yield _Checked(f"{entry['round']}/{index}", entry["round"], source, design.proposal.ring, design.solve,
                           design.prediction)  # fmt: skip


def _trial(design: _Checked, ring: Sequence[Any], objectives: Sequence[Objective],
           constraints: Sequence[Constraint]) -> Any:  # fmt: skip
    import optuna

    distributions = {v.path: optuna.distributions.FloatDistribution(v.low, v.high, log=v.log_scale) for v in ring}
    params = {v.path: float(np.clip(design.ring[v.path], v.low, v.high)) for v in ring}
    solver = design.solve.values
    attrs = {DESIGN_ATTR: design.key, "round": design.round, "source": design.source, "outputs": dict(solver),
             "dataset_ids": list(design.solve.ids)}  # fmt: skip
    if design.prediction:
        attrs["predicted"] = {name: p["mean"] for name, p in design.prediction.items()}
    values = [float(np.mean(solver[o.name])) for o in objectives]
    if not design.solve.ok or not all(math.isfinite(v) for v in values):
        return optuna.trial.create_trial(state=optuna.trial.TrialState.FAIL, params=params,
                                         distributions=distributions, user_attrs=attrs)  # fmt: skip
    violations = {c.label: float(np.max(c.violation(np.asarray(solver[c.name], dtype=float)))) for c in constraints}
    return optuna.trial.create_trial(values=values, params=params, distributions=distributions, user_attrs=attrs,
                                     constraints=violations)  # fmt: skip
