"""The closed optimisation loop (pipelines.loop) on a synthetic store with a synthetic "solver"."""

from __future__ import annotations

import json

import pytest

from dataset.store import load_dataset
from pipelines.cli import main
from pipelines.loop import LoopOptions, optimize, parse_constraint
from pipelines.optimize import Constraint, NoFeasibleDesign
from pipelines.train import TrainOptions, train
from surrogate.synthetic import synthetic_simulate, write_synthetic_store


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("loop")
    write_synthetic_store(root / "store", 160, seed=6, noise=0.005)
    uri = f"sqlite:///{root / 'mlflow.db'}"
    train(root / "store", TrainOptions(hpo_trials=0, baseline=False, seed=0), out=root / "train",
          tracking_uri=uri, log=lambda line: None)  # fmt: skip
    return root, uri


def _constraints() -> tuple[Constraint, ...]:
    """The upper land's MOFT no thinner than the default design's and 5 % more oil left at most.

    Not the four default constraints at the default's exact values: a model of 160 synthetic rows
    misses the default design's oil left by a few per cent (its test R2 on that output is ~0.9),
    which can leave no design predicted to meet all four; the default constraints and the sigma
    margin are tested on the search itself (tests/test_optimize.py), the loop's mechanics here.
    """
    from hifi_solver.case import default_case

    default = synthetic_simulate(default_case()).scalars
    return (Constraint("moft_min_upper", default["moft_min_upper"], "min"),
            Constraint("oil_left_downstroke", 1.05 * default["oil_left_downstroke"], "max"))  # fmt: skip


OPTIONS = LoopOptions(trials=300, verify=3, rounds=2, workers=1)


def test_loop_verifies_retrains_and_beats_the_default(setup, report):
    root, uri = setup
    before = len(load_dataset(root / "store").designs)
    result = optimize(root / "store", OPTIONS, out=root / "opt", tracking_uri=uri, simulate=synthetic_simulate,
                      log=lambda line: None)  # fmt: skip
    record = json.loads((root / "opt" / "loop.json").read_text())
    rounds = record["rounds"]
    assert 1 <= len(rounds) <= 2
    if len(rounds) == 1:
        assert "stopped" in record
    designs = load_dataset(root / "store").designs
    added = designs[designs["source"] != "lhs"]
    assert len(designs) == before + len(added)
    assert (added["source"] == "reference").sum() == 1
    assert (added["source"] == "optimisation").sum() == 3 * len(rounds)
    assert rounds[0]["model"] == "models:/tlocr-surrogate@champion"
    if len(rounds) == 2:
        assert rounds[1]["model"].startswith("models:/tlocr-surrogate/")  # the retrained version
    for r in rounds:
        report(
            f"loop round {r['round']}: median relative FMEP error on the candidates",
            r["median_relative_error"]["fmep_total"],
        )
    # the synthetic FMEP falls by exp(-0.15) ~ 14 % along ring.land_width_upper with no constraint
    # in the way; 3 % (the bar) leaves room for a short search
    report("loop: verified FMEP improvement over the default design", result.improvement_over_default)
    assert result.improvement_over_default >= 0.03
    assert result.best["verified"]["feasible"]
    for name in ("pareto.png", "history.png", "sensitivity.png", "report.md"):
        assert (root / "opt" / name).stat().st_size > 100
    # a rerun with the same settings resumes: nothing is solved again
    again = optimize(root / "store", OPTIONS, out=root / "opt", tracking_uri=uri, simulate=synthetic_simulate,
                     log=lambda line: None)  # fmt: skip
    assert len(load_dataset(root / "store").designs) == len(designs)
    assert again.best["ids"] == result.best["ids"]
    with pytest.raises(ValueError, match="other settings"):
        optimize(root / "store", LoopOptions(trials=301, verify=3, rounds=2, workers=1), out=root / "opt",
                 tracking_uri=uri, simulate=synthetic_simulate, log=lambda line: None)  # fmt: skip


def test_a_loop_killed_after_retraining_resumes_with_that_model(setup, monkeypatch):
    """A kill while round 1's candidates are being solved (the third batch: the reference, round
    0, round 1): the rerun searches round 1 with the model retrained before the kill."""
    import dataset.runner
    import pipelines.loop

    root, uri = setup
    add_designs, retrain = dataset.runner.add_designs, pipelines.loop._retrain
    batches, trainings = [], []

    def killed_at_the_third_batch(*args, **kwargs):
        batches.append(1)
        if len(batches) == 3:
            raise KeyboardInterrupt
        return add_designs(*args, **kwargs)

    def counted(*args, **kwargs):
        trainings.append(retrain(*args, **kwargs))
        return trainings[-1]

    monkeypatch.setattr(dataset.runner, "add_designs", killed_at_the_third_batch)  # imported at each call
    monkeypatch.setattr(pipelines.loop, "_retrain", counted)
    options = LoopOptions(trials=100, verify=2, rounds=2, workers=1, constraints=_constraints())
    run = {"out": root / "killed", "tracking_uri": uri, "simulate": synthetic_simulate, "log": lambda line: None}
    with pytest.raises(KeyboardInterrupt):
        optimize(root / "store", options, **run)
    record = json.loads((root / "killed" / "loop.json").read_text())
    assert len(record["rounds"]) == 1
    assert record["open_round"] == {"round": 1, "model": trainings[0]}

    optimize(root / "store", options, **run)
    assert len(trainings) == 1  # not trained again
    record = json.loads((root / "killed" / "loop.json").read_text())
    assert [entry["model"] for entry in record["rounds"]] == ["models:/tlocr-surrogate@champion", trainings[0]]
    assert "open_round" not in record


def test_constraints_no_design_meets_say_so(setup):
    root, uri = setup
    impossible = LoopOptions(trials=100, verify=2, rounds=1, workers=1,
                             constraints=(Constraint("fmep_total", 1.0, "max"),))  # fmt: skip
    with pytest.raises(NoFeasibleDesign, match="no feasible design in 100 trials"):
        optimize(root / "store", impossible, out=root / "impossible", tracking_uri=uri, simulate=synthetic_simulate,
                 log=lambda line: None)  # fmt: skip


def test_a_model_that_predicts_nothing_feasible_is_corrected_not_obeyed(setup):
    """The default design meets _constraints() (it sets their bounds), so when no trial is
    predicted to meet them, 1000 std below the mean, the loop verifies the least violating
    designs rather than stopping."""
    root, uri = setup
    pessimistic = LoopOptions(trials=100, verify=2, rounds=1, workers=1, k_sigma=1000.0, constraints=_constraints())
    lines = []
    optimize(root / "store", pessimistic, out=root / "pessimistic", tracking_uri=uri, simulate=synthetic_simulate,
             log=lines.append)  # fmt: skip
    (entry,) = json.loads((root / "pessimistic" / "loop.json").read_text())["rounds"]
    assert entry["selection"] == "least violating"
    assert entry["feasible_trials"] == 0
    assert len(entry["designs"]) == 2
    assert any("verifying the 2 least violating designs" in line for line in lines)


def test_cli_no_feasible_design_is_exit_1_with_one_line(setup, capsys, monkeypatch):
    """The CLI's side of "no feasible design" (the loop raising it is tested above)."""
    import pipelines.loop

    root, uri = setup

    def no_design(*args, **kwargs):
        raise NoFeasibleDesign(100, {"fmep_total_max": 100})

    monkeypatch.setattr(pipelines.loop, "optimize", no_design)
    assert main(["optimize", "--data", str(root / "store"), "--tracking-uri", uri]) == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    expected = "no feasible design in 100 trials; constraints violated most often: fmep_total_max in 100 of 100 trials"
    assert line == f"tlocr: {expected}"


def test_constraint_parsing():
    assert parse_constraint("moft_min_upper>=6e-7") == Constraint("moft_min_upper", 6e-7, "min")
    assert parse_constraint("fmep_total <= 5000") == Constraint("fmep_total", 5000.0, "max")
    with pytest.raises(ValueError, match="NAME<=VALUE"):
        parse_constraint("fmep_total=5")


def test_cli_bad_input_is_exit_2(setup, capsys):
    root, uri = setup
    assert main(["optimize", "--data", str(root / "nowhere"), "--tracking-uri", uri]) == 2
    assert "not a dataset directory" in capsys.readouterr().err
    assert main(["optimize", "--data", str(root / "store"), "--verify", "1", "--tracking-uri", uri]) == 2
    assert "verify = 1 is not allowed" in capsys.readouterr().err
    assert main(["optimize", "--data", str(root / "store"), "--operating", "engine.speed_rpm=99999",
                 "--tracking-uri", uri]) == 2  # fmt: skip
    assert "engine.speed_rpm" in capsys.readouterr().err
