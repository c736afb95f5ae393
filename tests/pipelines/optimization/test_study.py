"""The loop's record as an Optuna study (pipelines.optimization.study), on hand-made records."""

from __future__ import annotations

import math

import optuna
import pytest

from dataset.design_space import default_design_space
from pipelines.optimization.problem import Constraint, Objective, ring_variables
from pipelines.optimization.record import LoopDesign, Proposal, Solve, Verdict
from pipelines.optimization.study import SETTINGS_ATTR, open_study, study_storage, sync_study

RING = ring_variables(default_design_space())
OBJECTIVES = (Objective("fmep_total"),)
CONSTRAINTS = (Constraint("moft_min_upper", 1e-6, "min"),)
SETTINGS = {"budget": 2, "seed": 0}


def _record(rounds: int) -> dict:
    """A record of the reference and ``rounds`` rounds of two designs at two operating points:
    the first design of each round meets the constraint, the second fails to solve."""
    default = {v.path: v.default for v in RING}
    reference = {"ok": True, "ids": ["a", "b"], "fmep_total": [3.0, 5.0], "moft_min_upper": [2e-6, 1e-6]}
    record = {"settings": SETTINGS, "rounds": [], "reference": reference}
    for r in range(rounds):
        top = RING[0]
        ring = default | {top.path: top.high * (1 + 1e-15)}  # a unit-cube map's last-bit overshoot
        unit = (0.5,) * len(RING)  # the study reads the ring values, not the unit point
        prediction = {"fmep_total": {"mean": [2.1, 3.9], "raw_std": [0.1, 0.1]}}
        values = {"fmep_total": [2.0, 4.0], "moft_min_upper": [3e-6, 0.5e-6]}
        met = LoopDesign(unit, Solve(True, (f"{r}a", f"{r}b"), values), Verdict({}, True, True, 0.0),
                         Proposal(unit, ring, None, prediction=prediction), solved=True)  # fmt: skip
        failed = LoopDesign(unit, Solve(False, (f"{r}c", f"{r}d"), {"fmep_total": [math.nan, 4.0],
                                                                   "moft_min_upper": [math.nan, 1e-6]}),
                            Verdict({}, False, False, math.inf), Proposal(unit, default, 3), solved=True)  # fmt: skip
        record["rounds"].append({"round": r, "kind": "thompson", "designs": [met.to_json(), failed.to_json()]})
    return record


def test_every_verified_design_is_a_trial_once_in_the_record_s_order(tmp_path):
    study = open_study(study_storage(tmp_path / "study.log"), "loop", OBJECTIVES, SETTINGS)
    assert sync_study(study, _record(1), RING, OBJECTIVES, CONSTRAINTS) == 3
    assert sync_study(study, _record(2), RING, OBJECTIVES, CONSTRAINTS) == 2  # the new round only
    trials = study.trials
    assert [t.user_attrs["design"] for t in trials] == ["reference", "0/0", "0/1", "1/0", "1/1"]
    assert [t.user_attrs["source"] for t in trials] == ["reference", "mean", "thompson", "mean", "thompson"]
    assert [t.state for t in trials[:3]] == [optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.COMPLETE,
                                             optuna.trial.TrialState.FAIL]  # fmt: skip
    reference, met = trials[0], trials[1]
    assert reference.value == 4.0
    assert reference.params == {v.path: v.default for v in RING}
    # the worst point's relative violation: (1e-6 - 0.5e-6) / 1e-6 at the second point
    assert met.value == 3.0
    assert met.constraints == {"moft_min_upper_min": pytest.approx(0.5, rel=1e-12)}
    assert met.params[RING[0].path] == RING[0].high
    assert met.user_attrs["predicted"] == {"fmep_total": [2.1, 3.9]}
    assert met.user_attrs["outputs"]["moft_min_upper"] == [3e-6, 0.5e-6]
    assert study.best_trial.user_attrs["design"] == "reference"  # the only feasible one
    again = optuna.load_study(study_name="loop", storage=study_storage(tmp_path / "study.log"))
    assert again.user_attrs[SETTINGS_ATTR] == SETTINGS
    assert len(again.trials) == 5


def test_a_study_of_another_loop_or_of_something_else_is_refused(tmp_path):
    storage = study_storage(f"sqlite:///{tmp_path / 'studies.db'}")
    open_study(storage, "loop", OBJECTIVES, SETTINGS)
    with pytest.raises(ValueError, match=r"'loop' was made by a loop with other settings \(budget\)"):
        open_study(storage, "loop", OBJECTIVES, SETTINGS | {"budget": 3})
    other = optuna.create_study(storage=storage, study_name="mine")
    other.optimize(lambda trial: trial.suggest_float("x", 0, 1), n_trials=1)
    with pytest.raises(ValueError, match="'mine' names a study that no optimisation loop made"):
        open_study(storage, "mine", OBJECTIVES, SETTINGS)
    with pytest.raises(ValueError, match="other directions"):
        open_study(storage, "loop", (Objective.parse("max:fmep_total"),), SETTINGS)


def test_a_storage_optuna_cannot_open_is_refused_by_its_url_or_path(tmp_path):
    with pytest.raises(ValueError, match="study storage 'nosuchdb://x' is not allowed"):
        study_storage("nosuchdb://x")
    for path in (tmp_path, tmp_path / "nowhere" / "study.log"):
        with pytest.raises(ValueError, match="expected a database URL, or a journal file in an existing folder"):
            study_storage(path)
    notes = tmp_path / "notes.txt"
    notes.write_text("not a journal\n")
    with pytest.raises(ValueError, match="the file holds no Optuna journal"):
        study_storage(notes)
    assert notes.read_text() == "not a journal\n"  # refused, not rewritten
