"""The loop's trust region as an Optuna sampler: a user's own study proposes its designs by it.

``tlocr optimize`` drives the solver itself (pipelines.optimization.loop). :class:`TrustRegionSampler`
offers the same search to a study a user drives, ``study.optimize(objective)`` or ask and tell:
the first trial is the default design (the reference, whose values set the default constraints),
then rounds of ``LoopOptions.batch`` trials, each round chosen by the loop's own steps
(``_Loop.open_round``: initial designs of the first region, then the model of the region, the
mean's trust-region step, expected improvement and Thompson draws) and judged, when its trials
have all finished, by the loop's own rules (``_Loop.close_round``: the region moves, grows or
shrinks). One definition of the search serves both: on the same solver and settings, a study's
trials are the designs `tlocr optimize` solves in a new dataset folder, value for value
(tests/pipelines/optimization/test_sampler.py). What differs is where the runs come from and where the state is kept:

- the runs are the study's finished trials: their parameters (the ring variables of the space,
  default the default design space's) and the user attribute ``outputs``, the solver outputs the
  search reads, per operating point, as the trials of the loop's own study hold them
  (pipelines.optimization.study). :func:`solver_objective` is such an objective; a trial without
  them, or not COMPLETE, is a failed design;
- the loop's record is the study's user attribute ``tlocr_sampler``, rewritten after every step,
  so that a new process with a new sampler continues the same search; the model of the last fit
  is kept in ``out`` (default a temporary folder, then a resumed search refits from scratch).

Only one operating point (the study's objective holds the conditions), and one process driving a
study at a time (the record is rewritten whole by each step). A trial that asks while
every design of the open round is out with an unfinished trial (parallel workers beyond the
batch) gets a random design from Optuna's RandomSampler, with a warning: the round's choice needs
the results it waits for.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import shutil
import sys
import tempfile
import warnings
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import optuna
from optuna.samplers import BaseSampler

from pipelines.optimization.loop import LoopOptions, _Loop, loop_outputs
from pipelines.optimization.problem import Constraint
from pipelines.optimization.record import Solve

__all__ = ["RECORD_ATTR", "TrustRegionSampler", "solver_objective"]

RECORD_ATTR = "tlocr_sampler"
OUTPUTS_ATTR = "outputs"
_FINISHED = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL, optuna.trial.TrialState.PRUNED)


class TrustRegionSampler(BaseSampler):
    """Propose a study's designs by the optimisation loop's trust region (module docstring).

    ``options``: the loop's settings (LoopOptions; ``budget`` and ``workers`` are not read: the
    study's trials are the budget, its objective the solver; ``batch`` defaults to 2 and
    ``operating`` must be empty); ``space``: whose ring variables the trials vary (default the
    default design space); ``out``: a folder for the model of the last fit (None: a temporary one,
    removed with the sampler).
    """

    def __init__(self, options: LoopOptions | None = None, *, space: Any = None, out: str | Path | None = None) -> None:
        from pipelines.optimization.problem import parse_operating, ring_space

        options = LoopOptions(batch=2) if options is None else options
        if options.operating:
            raise ValueError(f"operating = {options.operating!r} is not allowed: a study has one operating point "
                             "(the one its objective solves at); expected ()")  # fmt: skip
        if options.gradients:
            raise ValueError("gradients = True is not allowed here: a study's trials carry no solver derivatives "
                             "(tlocr optimize --gradients keeps them in its dataset)")  # fmt: skip
        self._options = dataclasses.replace(options, budget=sys.maxsize, batch=options.batch or 2)
        self._space = ring_space(space)
        self._operating = parse_operating([], self._space)
        self._names = loop_outputs(options.objectives, options.constraints)
        if out is None:  # the last fit's model, for the sampler's life only: removed with it, or at exit
            out = tempfile.mkdtemp(prefix="tlocr-sampler-")
            weakref.finalize(self, shutil.rmtree, out, ignore_errors=True)
        self._out = Path(out)
        self._random = optuna.samplers.RandomSampler(seed=options.seed)
        self._loops: dict[str, _StudyLoop] = {}

    def infer_relative_search_space(self, study: optuna.Study, trial: optuna.trial.FrozenTrial
                                    ) -> dict[str, optuna.distributions.BaseDistribution]:  # fmt: skip
        return {v.path: optuna.distributions.FloatDistribution(v.low, v.high, log=v.log_scale)
                for v in self._space.variables}  # fmt: skip

    def sample_relative(self, study: optuna.Study, trial: optuna.trial.FrozenTrial,
                        search_space: dict[str, optuna.distributions.BaseDistribution]) -> dict[str, Any]:  # fmt: skip
        if not search_space:
            return {}
        if len(study.directions) != len(self._options.objectives):
            raise ValueError(f"the study has {len(study.directions)} objective(s); the sampler's options have "
                             f"{len(self._options.objectives)}")  # fmt: skip
        loop = self._loop(study)
        loop.absorb(study)
        design = loop.assign(trial.number)
        if design is None:
            warnings.warn(f"trial {trial.number}: every design of the open round is out with an unfinished trial; "
                          "a random design instead", stacklevel=2)  # fmt: skip
            return {}
        return {v.path: float(np.clip(design[v.path], v.low, v.high))
                for v in self._space.variables if v.path in search_space}  # fmt: skip

    def sample_independent(self, study: optuna.Study, trial: optuna.trial.FrozenTrial, param_name: str,
                           param_distribution: optuna.distributions.BaseDistribution) -> Any:  # fmt: skip
        return self._random.sample_independent(study, trial, param_name, param_distribution)

    def _loop(self, study: optuna.Study) -> _StudyLoop:
        key = study.study_name  # one sampler may serve several studies
        if key not in self._loops:
            settings = self._options.settings() | {"space": [v.path for v in self._space.variables]}
            record = study.user_attrs.get(RECORD_ATTR) or {"settings": settings, "rounds": []}
            if record["settings"] != settings:
                raise ValueError(f"study {study.study_name!r} holds a search with other settings; "
                                 "use the same LoopOptions or another study")  # fmt: skip
            self._loops[key] = _StudyLoop(self, study, record)
        return self._loops[key]


class _NoTracking:
    """Stands for MLflow where a study is the record."""

    def log_params(self, params: dict[str, Any]) -> None:
        pass

    def log_metrics(self, metrics: dict[str, float], step: int | None = None) -> None:
        pass


class _StudyLoop(_Loop):
    """The loop whose runs are a study's trials and whose record is the study's user attribute."""

    def __init__(self, sampler: TrustRegionSampler, study: optuna.Study, record: dict[str, Any]) -> None:
        logger = optuna.logging.get_logger(__name__)
        # A folder a study: one sampler may serve several, each with its own last model.
        out = sampler._out / f"study-{hashlib.sha256(study.study_name.encode()).hexdigest()[:16]}"
        super().__init__(out, sampler._options, sampler._space, sampler._operating, sampler._names,
                         sampler._options.batch, record, log=logger.debug, mlflow=_NoTracking())  # fmt: skip
        self.handle = study
        self.trials: dict[int, optuna.trial.FrozenTrial] = {}
        if "reference" in record:
            self.prepare()

    def absorb(self, study: optuna.Study) -> None:
        """Take in the trials finished since the last call: the reference, then every open round
        whose trials have all finished, and open the next round."""
        self.handle = study
        self.trials = {t.number: t for t in study.get_trials(deepcopy=False)}
        record = self.record
        if "reference" not in record:
            number = record.get("reference_trial")
            if number is None or not self._finished(number):
                return
            self.set_reference(self._verified(number))
            self.prepare()
        opened = record.get("open_round")
        if opened is not None and all(n is not None and self._finished(n) for n in opened["trials"]):
            self.close_round(
                {k: v for k, v in opened.items() if k != "trials"},
                [self._verified(n) for n in opened["trials"]],
                [True] * len(opened["trials"]),
            )
            opened = None
        if opened is None:
            opened = self.open_round()
            opened["trials"] = [None] * len(opened["designs"])
            self._save()

    def assign(self, number: int) -> dict[str, float] | None:
        """The ring values of trial ``number``: the reference, or the open round's next design
        (None while every one is out with an unfinished trial)."""
        record = self.record
        if "reference" not in record:
            if record.get("reference_trial") is None:
                record["reference_trial"] = number
                self._save()
            if record["reference_trial"] != number:
                return None
            return {v.path: v.default for v in self.ring}
        opened = record["open_round"]
        if number not in opened["trials"]:
            if None not in opened["trials"]:
                return None
            opened["trials"][opened["trials"].index(None)] = number
            self._save()
        return opened["designs"][opened["trials"].index(number)]["ring"]

    def _finished(self, number: int) -> bool:
        trial = self.trials.get(number)
        return trial is not None and trial.state in _FINISHED

    def _verified(self, number: int) -> Solve:
        """A finished trial as the loop's solve of its design (its outputs; failed without them)."""
        trial = self.trials[number]
        outputs = trial.user_attrs.get(OUTPUTS_ATTR) or {}
        values = {name: [float(v) for v in np.atleast_1d(outputs.get(name, math.nan))] for name in self.names}
        ok = trial.state == optuna.trial.TrialState.COMPLETE and all(np.isfinite(v).all() for v in values.values())
        return Solve(bool(ok), (f"trial {number}",), values)

    def _designs(self) -> Any:
        """The finished trials as a dataset's designs: the ring values, the outputs, status and converged."""
        import pandas as pd

        rows = []
        for number, trial in sorted(self.trials.items()):
            if not self._finished(number) or not set(self.space.paths) <= set(trial.params):
                continue
            solve = self._verified(number)
            rows.append({**{p: trial.params[p] for p in self.space.paths},
                         **{n: solve.values[n][0] for n in self.names},
                         "status": "ok" if solve.ok else "failed", "converged": int(solve.ok)})  # fmt: skip
        return pd.DataFrame(rows, columns=[*self.space.paths, *self.names, "status", "converged"])

    def _save(self) -> None:
        # A JSON copy: an in-memory storage would keep the very dict the loop goes on changing.
        self.handle.set_user_attr(RECORD_ATTR, json.loads(json.dumps(self.record, default=float)))

    def _sync_study(self) -> None:
        pass  # the study is the record


def solver_objective(options: LoopOptions | None = None, *, case: Any = None, space: Any = None,
                     simulate: Callable[[Any], Any] | None = None) -> Callable[[optuna.Trial], Any]:  # fmt: skip
    """An objective for a study of :class:`TrustRegionSampler` (or any sampler): each trial
    suggests the ring variables of ``space`` (default the default design space), solves ``case``
    (default the default case) with them by ``simulate`` (default hifi_solver.simulate_cycle), keeps
    the outputs the loop reads as the user attribute ``outputs``, sets each constraint's relative
    violation as an Optuna constraint, and returns the objectives; NaN for a failed or unconverged
    solve (Optuna's FAIL trial). ``options``: its objectives and constraints (None: the default
    constraints from the default design's values, solved once at the first trial)."""
    from hifi_solver.case import default_case
    from pipelines.optimization.problem import default_constraints, ring_space

    options = LoopOptions(batch=2) if options is None else options
    ring = ring_space(space).variables
    base = default_case() if case is None else case
    names = loop_outputs(options.objectives, options.constraints)
    if simulate is None:
        from hifi_solver import simulate_cycle as simulate
    known: list[tuple[Constraint, ...]] = [] if options.constraints is None else [tuple(options.constraints)]

    def outputs(values: dict[str, float]) -> dict[str, float]:
        result = simulate(base.replace(**values))
        return {name: float(result.scalars.get(name, math.nan)) if result.converged else math.nan for name in names}

    def objective(trial: optuna.Trial) -> Any:
        values = {v.path: trial.suggest_float(v.path, v.low, v.high, log=v.log_scale) for v in ring}
        solved = outputs(values)
        trial.set_user_attr(OUTPUTS_ATTR, {name: [value] for name, value in solved.items()})
        if not known:
            defaults = {v.path: v.default for v in ring}
            reference = solved if values == defaults else outputs(defaults)  # the sampler's first trial is it
            if not all(math.isfinite(value) for value in reference.values()):
                raise RuntimeError("the default design's solve failed; no default constraints")
            known.append(default_constraints(reference))
        objectives = [solved[o.name] for o in options.objectives]
        if all(math.isfinite(value) for value in solved.values()):
            for c in known[0]:
                trial.set_constraint(c.label, float(c.violation(solved[c.name])))
        return objectives[0] if len(objectives) == 1 else objectives

    return objective
