"""The loop as an Optuna sampler (pipelines.optimization.sampler) on the synthetic "solver"."""

from __future__ import annotations

import json

import optuna
import pytest

from pipelines.optimization.loop import LoopOptions, optimize
from pipelines.optimization.members import EXPECTED_IMPROVEMENT
from pipelines.optimization.problem import Objective, ring_space, ring_variables
from pipelines.optimization.sampler import RECORD_ATTR, TrustRegionSampler, solver_objective
from pipelines.optimization.study import study_storage
from surrogate.testing import synthetic_simulate

FMEP = (Objective("fmep_total"),)
OPTIONS = LoopOptions(batch=2, objectives=FMEP)


@pytest.fixture(autouse=True)
def quiet_optuna():
    verbosity = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    yield
    optuna.logging.set_verbosity(verbosity)


RING = {v.path: optuna.distributions.FloatDistribution(v.low, v.high, log=v.log_scale)
        for v in ring_variables(ring_space())}  # fmt: skip


def _study(sampler, storage=None, name=None):
    return optuna.create_study(sampler=sampler, storage=storage, study_name=name, load_if_exists=True)


@pytest.mark.integration
def test_a_study_s_trials_are_the_designs_the_loop_solves(tmp_path):
    """The reference, the initial designs of the first region and the first round of the model,
    value for value: the loop's own steps choose them for the study as for `tlocr optimize` (a new
    dataset folder), the model learning from the same rows in another order."""
    options = LoopOptions(budget=12, batch=2, workers=1, objectives=FMEP)  # d + 1 = 10 initial designs, 1 round
    optimize(tmp_path / "data", options, out=tmp_path / "opt", tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}",
             simulate=synthetic_simulate, log=lambda line: None)  # fmt: skip
    record = json.loads((tmp_path / "opt" / "loop.json").read_text())
    study = _study(TrustRegionSampler(OPTIONS))
    study.optimize(solver_objective(OPTIONS, simulate=synthetic_simulate), n_trials=13)
    assert [r["kind"] for r in record["rounds"]] == ["initial", "thompson"]
    loop_designs = [{v.path: v.default for v in ring_variables(ring_space())}]
    loop_designs += [d["ring"] for r in record["rounds"] for d in r["designs"]]
    assert [t.params for t in study.trials] == loop_designs
    assert study.trials[0].user_attrs["outputs"]["fmep_total"] == record["reference"]["fmep_total"]
    kept = study.user_attrs[RECORD_ATTR]
    assert kept["rounds"][0]["region"] == record["rounds"][0]["region"]
    assert kept["open_round"]["kind"] == "thompson"  # closed when the next trial asks


@pytest.mark.integration
def test_a_study_improves_on_the_default_and_a_new_sampler_resumes_it_exactly(tmp_path):
    """The reference, 10 initial designs, then rounds of the mean's step and expected improvement;
    stopped after the first model round and continued by a new sampler on the same storage (and
    model folder), the study's trials are those of one uninterrupted study."""
    objective = solver_objective(OPTIONS, simulate=synthetic_simulate)
    whole = _study(TrustRegionSampler(OPTIONS, out=tmp_path / "whole"))
    whole.optimize(objective, n_trials=15)
    storage = study_storage(tmp_path / "study.log")
    first = _study(TrustRegionSampler(OPTIONS, out=tmp_path / "model"), storage, "resumed")
    first.optimize(objective, n_trials=13)
    resumed = _study(TrustRegionSampler(OPTIONS, out=tmp_path / "model"), study_storage(tmp_path / "study.log"),
                     "resumed")  # fmt: skip
    resumed.optimize(objective, n_trials=2)
    assert [t.params for t in resumed.trials] == [t.params for t in whole.trials]

    record = whole.user_attrs[RECORD_ATTR]
    assert [r["kind"] for r in record["rounds"]] == ["initial", "thompson"]  # the third round is open
    assert [d["member"] for d in record["rounds"][1]["designs"]] == [None, EXPECTED_IMPROVEMENT]
    assert record["open_round"]["trials"] == [13, 14]
    feasible = [t for t in whole.trials if all(v <= 0 for v in t.constraints.values())]
    assert min(t.value for t in feasible) < whole.trials[0].value  # better than the default design
    assert set(whole.trials[0].constraints) == {"moft_min_upper_min", "moft_min_lower_min",
                                                "contact_pressure_max_max", "oil_left_downstroke_max"}  # fmt: skip


def test_a_trial_beyond_the_open_round_gets_a_random_design_with_a_warning():
    study = _study(TrustRegionSampler(OPTIONS))
    reference = study.ask(RING)  # the default design, out with its solve
    with pytest.warns(UserWarning, match="every design of the open round is out"):
        other = study.ask(RING)
    assert other.params != reference.params


def test_the_sampler_refuses_what_it_cannot_search():
    with pytest.raises(ValueError, match=r"operating = \('engine.speed_rpm=1600',\) is not allowed"):
        TrustRegionSampler(LoopOptions(operating=("engine.speed_rpm=1600",)))
    two = optuna.create_study(sampler=TrustRegionSampler(OPTIONS), directions=["minimize", "minimize"])
    with pytest.raises(ValueError, match="the study has 2 objective"):
        two.ask(RING)
    study = _study(TrustRegionSampler(OPTIONS))
    study.ask(RING)
    study.sampler = TrustRegionSampler(LoopOptions(batch=3, objectives=FMEP))
    with pytest.raises(ValueError, match="holds a search with other settings"):
        study.ask(RING)


def test_a_sampler_without_a_folder_removes_its_temporary_one_when_it_goes(tmp_path, monkeypatch):
    import gc
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    sampler = TrustRegionSampler(LoopOptions(batch=2))
    (made,) = tmp_path.iterdir()
    assert made.name.startswith("tlocr-sampler-")
    assert made.is_dir()
    del sampler
    gc.collect()
    assert list(tmp_path.iterdir()) == []
