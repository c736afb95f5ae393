"""The closed optimisation loop (pipelines.optimization.loop) on synthetic stores with the synthetic "solver"."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from dataset.store import StoreWriter, load_dataset, new_metadata, read_metadata
from hifi_solver.case import default_case
from pipelines.cli import main
from pipelines.optimization.acquisition import _log_expected_improvement
from pipelines.optimization.loop import LoopOptions, optimize
from pipelines.optimization.members import EXPECTED_IMPROVEMENT
from pipelines.optimization.options import parse_constraint
from pipelines.optimization.problem import DEFAULT_OBJECTIVES, Constraint, Objective
from pipelines.optimization.record import LoopDesign, Solve, Verdict, history
from pipelines.optimization.trust_region import (
    LENGTH_INIT,
    LENGTH_MAX,
    LENGTH_MIN,
    RATIO_GOOD,
    RATIO_POOR,
    STEP_INIT,
    SUCCESS_TOLERANCE,
    TrustRegion,
    box,
    failure_tolerance,
    step_after,
)
from pipelines.optimization.verdicts import judge
from surrogate.scalar_ensemble import usable_rows
from surrogate.testing import synthetic_simulate, write_synthetic_store

QUIET = {"simulate": synthetic_simulate, "log": lambda line: None}
FMEP = (Objective("fmep_total"),)
# Tests of the loop's logic (resumes, directions, violations) run on the ensemble, whose fits on
# the synthetic store take a third of the Gaussian processes' time; the default model runs in the
# end-to-end tests (the budget and the resume, two objectives, the CLI on the solver).
LOGIC = {"model": "ensemble"}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("loop")
    write_synthetic_store(root / "store", 60, seed=6, noise=0.005)
    return root, f"sqlite:///{root / 'mlflow.db'}"


def _fresh(root, name):
    """A copy of the module's store (each test grows its own)."""
    import shutil

    shutil.copytree(root / "store", root / name, ignore=shutil.ignore_patterns(".lock"))
    return root / name


def _study(out):
    """The Optuna study a loop wrote to its output folder."""
    import optuna

    from pipelines.optimization.study import study_storage

    return optuna.load_study(study_name=out.resolve().name, storage=study_storage(out / "study.log"))


def _constraints() -> tuple[Constraint, ...]:
    """The upper land's MOFT no thinner than the default design's and 5 % more oil left at most."""
    default = synthetic_simulate(default_case()).scalars
    return (Constraint("moft_min_upper", default["moft_min_upper"], "min"),
            Constraint("oil_left_downstroke", 1.05 * default["oil_left_downstroke"], "max"))  # fmt: skip


@pytest.mark.integration
def test_loop_beats_the_default_within_its_budget_and_resumes(setup, report):
    root, uri = setup
    store = _fresh(root, "beats")
    options = LoopOptions(budget=8, batch=2, workers=1, objectives=FMEP, constraints=_constraints())
    stored = load_dataset(store).designs
    before, usable = len(stored), len(usable_rows(stored, ("fmep_total", "moft_min_upper", "oil_left_downstroke")))
    result = optimize(store, options, out=root / "opt", tracking_uri=uri, **QUIET)
    record = json.loads((root / "opt" / "loop.json").read_text())
    assert [r["kind"] for r in record["rounds"]] == ["thompson"] * 4  # 60 rows: no initial designs needed
    assert all(len(r["designs"]) == 2 for r in record["rounds"])
    designs = load_dataset(store).designs
    assert len(designs) == before + 1 + 8  # the reference and the budget, every run in the store
    assert sum(d["solved"] for r in record["rounds"] for d in r["designs"]) == 8
    # Every round's model learned from every usable row so far: the store's, the reference's, 2 a round.
    assert [r["model"]["rows"] for r in record["rounds"]] == [usable + 1 + 2 * k for k in range(4)]
    # Each batch: the mean's trust-region step, then constrained expected improvement (one objective).
    assert all([d["member"] for d in r["designs"]] == [None, EXPECTED_IMPROVEMENT] for r in record["rounds"])
    assert all(r["mean_ratio"] is None or isinstance(r["mean_ratio"], float) for r in record["rounds"])
    # The synthetic FMEP falls by exp(-0.15) ~ 14 % along ring.land_width_upper with no constraint
    # in the way; 3 % leaves room for a short search.
    report("loop: verified FMEP improvement over the default design in 8 runs", result.improvement_over_default)
    assert result.improvement_over_default >= 0.03
    assert result.best.verdict.feasible
    for name in ("history.png", "sensitivity.png", "report.md"):
        assert (root / "opt" / name).stat().st_size > 100
    assert "8 (budget 8, 2 a round)" in (root / "opt" / "report.md").read_text()
    # Every verified design is a trial of the study beside the record; Optuna's own best feasible
    # trial is the loop's best design.
    study = _study(root / "opt")
    keys = ["reference"] + [f"{r}/{k}" for r in range(4) for k in (0, 1)]
    assert [t.user_attrs["design"] for t in study.trials] == keys
    assert [t.user_attrs["source"] for t in study.trials[:3]] == ["reference", "mean", "ei"]
    assert study.best_trial.user_attrs["dataset_ids"] == list(result.best.solve.ids)
    assert study.best_trial.value == pytest.approx(result.best.verdict.objectives["fmep_total"], rel=1e-12)
    assert set(study.best_trial.constraints) == {c.label for c in _constraints()}
    assert max(study.best_trial.constraints.values()) <= 0.0
    # A rerun with the same settings resumes: nothing is solved again, no trial added twice.
    again = optimize(store, options, out=root / "opt", tracking_uri=uri, **QUIET)
    assert len(load_dataset(store).designs) == len(designs)
    assert again.best.solve.ids == result.best.solve.ids
    assert len(_study(root / "opt").trials) == 9
    with pytest.raises(ValueError, match="other settings"):
        optimize(store, LoopOptions(budget=9, batch=2, workers=1, objectives=FMEP, constraints=_constraints()),
                 out=root / "opt", tracking_uri=uri, **QUIET)  # fmt: skip


@pytest.mark.integration
def test_a_loop_killed_while_solving_resumes_with_the_designs_it_chose(setup, monkeypatch):
    """A kill while round 1's designs are being solved (the third batch: the reference, round 0,
    round 1): the rerun solves the designs recorded for round 1, not new ones."""
    import dataset.runner

    root, uri = setup
    store = _fresh(root, "killed-store")
    add_designs, batches = dataset.runner.add_designs, []

    def killed_at_the_third_batch(*args, **kwargs):
        batches.append(1)
        if len(batches) == 3:
            raise KeyboardInterrupt
        return add_designs(*args, **kwargs)

    monkeypatch.setattr(dataset.runner, "add_designs", killed_at_the_third_batch)  # imported at each call
    options = LoopOptions(budget=6, batch=2, workers=1, objectives=FMEP, constraints=_constraints(), **LOGIC)
    with pytest.raises(KeyboardInterrupt):
        optimize(store, options, out=root / "killed", tracking_uri=uri, **QUIET)
    record = json.loads((root / "killed" / "loop.json").read_text())
    assert len(record["rounds"]) == 1
    opened = record["open_round"]
    assert opened["round"] == 1
    monkeypatch.setattr(dataset.runner, "add_designs", add_designs)
    optimize(store, options, out=root / "killed", tracking_uri=uri, **QUIET)
    record = json.loads((root / "killed" / "loop.json").read_text())
    assert "open_round" not in record
    assert [d["ring"] for d in record["rounds"][1]["designs"]] == [d["ring"] for d in opened["designs"]]
    assert len(record["rounds"]) == 3
    assert len(_study(root / "killed").trials) == 1 + 6  # the reference and the budget, once each


@pytest.mark.integration
def test_a_maximised_objective_is_maximised_end_to_end(setup):
    """max:moft_min_upper at no more FMEP than the default's: the best is the thickest film, the
    improvement and the report read upwards."""
    root, uri = setup
    default = synthetic_simulate(default_case()).scalars
    options = LoopOptions(budget=6, batch=2, workers=1, objectives=(Objective.parse("max:moft_min_upper"),),
                          constraints=(Constraint("fmep_total", default["fmep_total"], "max"),), **LOGIC)  # fmt: skip
    result = optimize(_fresh(root, "maximise"), options, out=root / "maximised", tracking_uri=uri, **QUIET)
    designs = [d for d in history(result.record) if d.verdict.feasible]
    best = result.best.verdict.objectives["moft_min_upper"]
    assert best == max(d.verdict.objectives["moft_min_upper"] for d in designs)
    assert best > default["moft_min_upper"]
    assert result.improvement_over_default > 0
    text = (root / "maximised" / "report.md").read_text()
    assert "Objectives: maximise moft_min_upper" in text
    assert "above the default design" in text


@pytest.mark.integration
def test_two_objectives_run_end_to_end_and_plot_their_designs(setup):
    root, uri = setup
    options = LoopOptions(budget=4, batch=2, workers=1)  # fmep_total and oil_left_downstroke
    result = optimize(_fresh(root, "two"), options, out=root / "two", tracking_uri=uri, **QUIET)
    assert (root / "two" / "pareto.png").stat().st_size > 100
    assert result.best is not None
    # Optuna's Pareto front of the study is the front of the feasible verified designs.
    names = ("fmep_total", "oil_left_downstroke")
    # The default constraints are the reference's own values: the reference meets them exactly.
    feasible = {"reference": np.array([np.mean(result.record["reference"][n]) for n in names])}
    for r in result.record["rounds"]:
        for k, d in enumerate(r["designs"]):
            if d["verified"]["feasible"]:
                feasible[f"{r['round']}/{k}"] = np.array([d["verified"][n] for n in names])
    front = {key for key, a in feasible.items()
             if not any(np.all(b <= a) and np.any(b < a) for b in feasible.values())}  # fmt: skip
    assert front
    assert {t.user_attrs["design"] for t in _study(root / "two").best_trials} == front


@pytest.mark.integration
def test_the_ensemble_remains_a_model_of_the_region(setup):
    """--model ensemble: the same loop on the cross-validated ensemble; another name is refused."""
    root, uri = setup
    options = LoopOptions(budget=4, batch=2, workers=1, objectives=FMEP, constraints=_constraints(), model="ensemble")
    result = optimize(_fresh(root, "ensemble"), options, out=root / "ensemble", tracking_uri=uri, **QUIET)
    assert all("epochs" in r["model"] for r in result.record["rounds"])
    assert (root / "ensemble" / "model" / "scalar_ensemble.json").is_file()
    assert result.improvement_over_default is not None
    assert result.improvement_over_default > 0
    with pytest.raises(ValueError, match="model = 'forest' is not allowed"):
        LoopOptions(model="forest")


@pytest.mark.integration
def test_impossible_constraints_search_for_the_least_violation(setup):
    """No design meets fmep_total <= 1 Pa: the loop spends its budget towards less violation, and
    the report says that none met the constraints."""
    root, uri = setup
    options = LoopOptions(budget=4, batch=2, workers=1, objectives=FMEP,
                          constraints=(Constraint("fmep_total", 1.0, "max"),), **LOGIC)  # fmt: skip
    result = optimize(_fresh(root, "impossible"), options, out=root / "impossible", tracking_uri=uri, **QUIET)
    assert result.best is None
    assert "No verified design met the constraints." in (root / "impossible" / "report.md").read_text()
    violations = [d["verified"]["violation"] for r in result.record["rounds"] for d in r["designs"]]
    assert all(math.isfinite(v) and v > 0 for v in violations)


def test_an_empty_store_starts_with_designs_of_the_first_trust_region(tmp_path):
    """From nothing: the reference, then d + 2 - 1 Sobol' designs in the box about the default
    design, then the model's choices."""
    from dataset.design_space import DesignSpace, default_design_space
    from pipelines.optimization.problem import ring_variables

    space = DesignSpace(ring_variables(default_design_space()))
    with StoreWriter(tmp_path / "store", new_metadata(space, default_case(), 0, [])):
        pass
    options = LoopOptions(budget=12, batch=2, workers=1, objectives=FMEP, constraints=_constraints())
    result = optimize(tmp_path / "store", options, out=tmp_path / "opt", tracking_uri=f"sqlite:///{tmp_path}/m.db",
                      **QUIET)  # fmt: skip
    rounds = result.record["rounds"]
    assert rounds[0]["kind"] == "initial"
    assert len(rounds[0]["designs"]) == space.dimension + 2 - 1
    low, high = box(np.array([v.to_unit(np.array([v.default]))[0] for v in space.variables]), LENGTH_INIT)
    for design in rounds[0]["designs"]:
        assert np.all((low <= np.array(design["unit"])) & (np.array(design["unit"]) <= high))
    assert [r["kind"] for r in rounds[1:]] == ["thompson"]
    assert sum(d["solved"] for r in rounds for d in r["designs"]) == 12


def test_a_new_folder_begins_a_ring_dataset_at_the_conditions_given(tmp_path):
    """`--data NEW --operating engine.speed_rpm=1600`: the ring variables' store on the default case
    at 1600 rpm, every run at that speed; the same condition resumes it, another is refused."""
    import tomllib

    from hifi_solver.case import SimulationCase
    from pipelines.optimization.problem import ring_space

    options = LoopOptions(budget=4, batch=2, workers=1, objectives=FMEP, constraints=_constraints(),
                          operating=("engine.speed_rpm=1600",))  # fmt: skip
    uri = f"sqlite:///{tmp_path}/m.db"
    optimize(tmp_path / "new", options, out=tmp_path / "opt", tracking_uri=uri, **QUIET)
    metadata = read_metadata(tmp_path / "new")
    assert metadata["space"] == ring_space().to_dict()
    assert SimulationCase.from_dict(tomllib.loads(metadata["solver_config"])).engine.speed_rpm == 1600
    assert len(load_dataset(tmp_path / "new", curves=False).designs) == 4 + 1  # and the reference
    optimize(tmp_path / "new", options, out=tmp_path / "opt", tracking_uri=uri, **QUIET)  # resumes: nothing new
    assert len(load_dataset(tmp_path / "new", curves=False).designs) == 5
    other = dataclasses.replace(options, operating=("engine.speed_rpm=1800",))
    with pytest.raises(ValueError, match=r"ran at engine\.speed_rpm = 1600"):
        optimize(tmp_path / "new", other, out=tmp_path / "opt-1800", tracking_uri=uri, **QUIET)


def test_conditions_are_split_from_the_operating_points():
    from dataset.design_space import default_design_space
    from pipelines.optimization.problem import parse_operating, ring_space, split_conditions

    points, conditions = split_conditions(["engine.speed_rpm=1600 ring.land_width_upper=1e-4; oil.viscosity_scale=1.1"],
                                          default_design_space())  # fmt: skip
    assert conditions == {}  # every one is a variable of the full space: parse_operating judges them
    points, conditions = split_conditions(["engine.speed_rpm=1600, oil.viscosity_scale=1.1 ; engine.speed_rpm=1600"],
                                          ring_space())  # fmt: skip
    assert conditions == {"engine.speed_rpm": 1600.0, "oil.viscosity_scale": 1.1}
    assert points == [";"]
    assert parse_operating(points, ring_space()) == parse_operating([], ring_space())  # the default point
    with pytest.raises(ValueError, match="already 1600"):
        split_conditions(["engine.speed_rpm=1600; engine.speed_rpm=1800"], ring_space())
    with pytest.raises(ValueError, match=r"engine\.speed_rpm"):
        split_conditions(["engine.speed_rpm=-5"], ring_space())


def test_trust_region_grows_on_success_shrinks_on_failure_and_restarts():
    tolerance = failure_tolerance(9, 2)
    assert tolerance == 5  # ceil(max(4, 9) / 2)
    region = TrustRegion()
    for _ in range(SUCCESS_TOLERANCE):
        region = region.after(True, tolerance)
    assert region.length == 2 * LENGTH_INIT
    for _ in range(tolerance):
        region = region.after(False, tolerance)
    assert region.length == LENGTH_INIT
    region = TrustRegion(length=2 * LENGTH_MAX).after(True, tolerance)
    assert region.length == 2 * LENGTH_MAX  # a success alone does not grow it
    shrinking = TrustRegion()
    while shrinking.restarts == 0:
        shrinking = shrinking.after(False, tolerance)
    assert shrinking == TrustRegion(LENGTH_INIT, 0, 0, 1)


def test_the_mean_s_step_follows_the_ratio_of_verified_to_predicted_decrease():
    assert step_after(0.1, RATIO_GOOD) == 0.2
    assert step_after(0.1, 0.5 * (RATIO_GOOD + RATIO_POOR)) == 0.1
    assert step_after(0.1, RATIO_POOR - 1e-9) == 0.05
    assert step_after(0.1, -math.inf) == 0.05  # infeasible, failed, or no decrease predicted
    assert step_after(LENGTH_MIN, -math.inf) == LENGTH_MIN
    tolerance = failure_tolerance(9, 2)
    region = TrustRegion()
    assert region.step == STEP_INIT
    assert region.after(False, tolerance, None).step == STEP_INIT  # no mean's design: unchanged
    for _ in range(5):
        region = region.after(False, tolerance, 2.0)
    assert region.step == region.length  # never beyond the region


def test_the_log_expected_improvement_is_exact_near_and_finite_far_below_the_incumbent():
    from scipy.stats import norm

    z = np.array([-5.0, -1.5, -1.0, -0.5, 0.0, 2.0])
    assert np.allclose(_log_expected_improvement(z), np.log(norm.pdf(z) + z * norm.cdf(z)), rtol=1e-12, atol=0)
    # Far below, phi(z) + z Phi(z) ~ phi(z) / z^2 (the Mills ratio's expansion); it underflows to
    # 0 in double precision beyond z = -38, where the log stays finite.
    far = np.array([-40.0, -1e3])
    assert np.allclose(_log_expected_improvement(far), norm.logpdf(far) - 2 * np.log(-far), rtol=1e-3)
    assert np.all(np.diff(_log_expected_improvement(np.linspace(-50, 5, 200))) > 0)


def test_the_box_keeps_its_size_inside_the_cube():
    low, high = box(np.array([0.0, 0.5, 1.0]), 0.4)
    assert np.allclose(low, [0.0, 0.3, 0.6])
    assert np.allclose(high, [0.4, 0.7, 1.0])
    low, high = box(np.array([0.5]), 1.6)
    assert low.tolist() == [0.0]
    assert high.tolist() == [1.0]


def test_objective_parsing():
    assert Objective.parse("fmep_total") == Objective("fmep_total")
    assert Objective.parse("min:fmep_total") == Objective("fmep_total")
    assert Objective.parse("max:moft_min_upper") == Objective("moft_min_upper", "maximize")
    assert Objective("moft_min_upper", "maximize").sign == -1.0
    with pytest.raises(ValueError, match="min:NAME or max:NAME"):
        Objective.parse("up:moft_min_upper")


def test_constraint_parsing():
    assert parse_constraint("moft_min_upper>=6e-7") == Constraint("moft_min_upper", 6e-7, "min")
    assert parse_constraint("fmep_total <= 5000") == Constraint("fmep_total", 5000.0, "max")
    with pytest.raises(ValueError, match="NAME<=VALUE"):
        parse_constraint("fmep_total=5")


@pytest.mark.integration
def test_cli_bad_input_is_exit_2_before_anything_runs(setup, capsys):
    root, uri = setup
    store = _fresh(root, "cli")
    rows = len(load_dataset(store).designs)
    out = root / "cli-out"
    base = ["optimize", "--data", str(store), "--tracking-uri", uri, "--out", str(out)]
    (root / "not-a-store").mkdir(exist_ok=True)
    (root / "not-a-store" / "notes.txt").write_text("a folder of something else")
    assert main(["optimize", "--data", str(root / "not-a-store"), "--tracking-uri", uri]) == 2
    assert "not a dataset directory" in capsys.readouterr().err
    assert main(["optimize", "--data", str(root / "nowhere"), "--tracking-uri", uri, "--budget", "0"]) == 2
    assert not (root / "nowhere").exists()  # a new dataset is begun only once every option is checked
    assert main([*base, "--budget", "0"]) == 2
    assert "budget = 0 is not allowed" in capsys.readouterr().err
    assert main([*base, "--objectives", "max:friction"]) == 2
    assert "objective friction is not allowed" in capsys.readouterr().err
    assert main([*base, "--constraint", "fmep<=3"]) == 2
    assert "constraint fmep is not allowed" in capsys.readouterr().err
    assert main([*base, "--operating", "engine.speed_rpm=99999"]) == 2
    assert "engine.speed_rpm" in capsys.readouterr().err
    assert main([*base, "--gradients", "--objectives", "fmep_total"]) == 2  # a store without the derivatives
    assert "gradients: the dataset" in capsys.readouterr().err
    assert not out.exists()  # refused before any record, study or solve
    assert len(load_dataset(store).designs) == rows


@pytest.mark.integration
def test_cli_runs_the_loop_with_a_maximised_objective_on_the_solver(setup, capsys):
    """`tlocr optimize` end to end on the real solver (the store's base case): two designs, the
    second objective maximised, the outcome as JSON, the study in the user's database."""
    import optuna

    root, uri = setup
    store = _fresh(root, "cli-run")
    studies = f"sqlite:///{root / 'studies.db'}"
    argv = ["optimize", "--data", str(store), "--tracking-uri", uri, "--out", str(root / "cli-run-out"),
            "--budget", "2", "--batch", "2", "--workers", "1", "--objectives", "fmep_total,max:moft_min_upper",
            "--study-storage", studies, "--study-name", "rings", "--json"]  # fmt: skip
    assert main(argv) == 0
    printed = json.loads(capsys.readouterr().out)
    (entry,) = printed["rounds"]
    assert len(entry["designs"]) == 2
    assert all(d["solved"] for d in entry["designs"])
    assert printed["study"] == f"'rings' in {studies}"
    study = optuna.load_study(study_name="rings", storage=studies)
    assert [d.name for d in study.directions] == ["MINIMIZE", "MAXIMIZE"]
    assert [t.user_attrs["dataset_ids"] for t in study.trials[1:]] == [d["ids"] for d in entry["designs"]]
    assert (
        "Objectives: minimise fmep_total, maximise moft_min_upper" in (root / "cli-run-out" / "report.md").read_text()
    )


def test_the_first_feasible_design_is_an_improvement_whatever_its_objective():
    from pipelines.optimization.verdicts import improves, progress_score

    def verified(feasible, violation, fmep_total):
        verdict = Verdict({"fmep_total": fmep_total}, feasible, True, violation)
        return LoopDesign((0.5,), Solve(True, (), {"fmep_total": [fmep_total]}), verdict)

    infeasible = verified(False, 0.2, 5000.0)
    feasible = verified(True, 0.0, 5000.0)
    reference = np.array([4000.0])
    before = progress_score([infeasible], FMEP, reference)
    assert improves(before, progress_score([infeasible, feasible], FMEP, reference))
    less = verified(False, 0.1, 9000.0)
    assert improves(before, progress_score([infeasible, less], FMEP, reference))
    better = verified(True, 0.0, 4000.0)
    assert not improves(progress_score([feasible], FMEP, reference), progress_score([feasible, less], FMEP, reference))
    assert improves(progress_score([feasible], FMEP, reference), progress_score([feasible, better], FMEP, reference))


@pytest.mark.parametrize("objectives", [pytest.param(FMEP, marks=pytest.mark.slow, id="one"),
                                        pytest.param(DEFAULT_OBJECTIVES, id="two")])  # fmt: skip
def test_the_loop_with_gradients_takes_slsqps_steps_on_the_solvers_tangent(tmp_path, objectives):
    """`--gradients` on the real solver from a new folder: a store with sensitivities, and the
    round's first designs the next points SLSQP asks for (one objective: its one problem, then
    expected improvement; two: the front walk's ends side by side), which a replay of the walk on
    the record's designs before them gives again (the state a resumed loop rebuilds)."""
    import optuna

    from pipelines.optimization.members import SQP
    from pipelines.optimization.problem import default_constraints, worst
    from pipelines.optimization.sqp import front_walk
    from pipelines.optimization.study import study_storage
    from surrogate.threads import fixed_threads

    options = LoopOptions(budget=4, batch=2, workers=1, objectives=objectives, gradients=True)
    uri = f"sqlite:///{tmp_path}/m.db"
    lines = []
    optimize(tmp_path / "new", options, out=tmp_path / "opt", tracking_uri=uri, log=lines.append)
    assert read_metadata(tmp_path / "new")["sensitivities"]["paths"] == [v.path for v in _ring()]
    # the round's log names the problems that ask (a restart's label would say "start k")
    asking = "fmep_total" if len(objectives) == 1 else "ray 1/2, ray 1/4"
    steps = len(asking.split(", "))
    assert any(f"verifying 2 designs ({steps} of them the SQP's steps: {asking})" in line for line in lines), lines
    record = json.loads((tmp_path / "opt" / "loop.json").read_text())
    designs = [d for entry in record["rounds"] for d in entry["designs"]]
    if len(objectives) == 1:  # 2 rows (the reference and the SQP's first step), then the SQP's step and EI's
        assert [d["member"] for d in designs] == [SQP, SQP, EXPECTED_IMPROVEMENT, SQP]
        assert [d.get("problem") for d in designs] == ["fmep_total", "fmep_total", None, "fmep_total"]
    else:  # the walk's first two rays side by side from the first round
        assert [d["member"] for d in designs] == [SQP] * 4
        assert [d["problem"] for d in designs] == ["ray 1/2", "ray 1/4"] * 2
    assert all(len(d["gradients"]["fmep_total"][0]) == len(_ring()) for d in designs)
    solve = Solve.from_json(record["reference"])
    reference = solve.values
    start = tuple(float(v.to_unit(np.array([v.default]))[0]) for v in _ring())
    constraints = default_constraints({name: worst(name, values) for name, values in reference.items()})
    replayed = [LoopDesign(start, solve, judge(solve, objectives, constraints))]
    objective_values = [reference[o.name][0] for o in objectives]
    for entry in record["rounds"]:
        with fixed_threads():  # as the loop asks
            asked = front_walk(replayed, np.array(start), objectives, constraints, _ring(), objective_values, 2)
        stepped = [d for d in entry["designs"] if d["member"] == SQP]
        assert [u.tolist() for u, _ in asked] == [d["unit"] for d in stepped]
        replayed += [LoopDesign.from_json(d) for d in entry["designs"]]
    # SLSQP's steps go down: the one objective's second step, or the first ray's first in both objectives
    stepped = designs[1] if len(objectives) == 1 else designs[0]
    assert all(stepped["verified"][o.name] < reference[o.name][0] for o in objectives)
    study = optuna.load_study(study_name="opt", storage=study_storage(tmp_path / "opt" / "study.log"))
    one, two = ["reference", "initial", SQP, "ei", SQP], ["reference", "initial", "initial", SQP, SQP]
    assert [t.user_attrs["source"] for t in study.trials] == (one if len(objectives) == 1 else two)


def test_a_loop_with_gradients_needs_a_store_that_holds_them(setup):
    from pipelines.optimization.sampler import TrustRegionSampler

    root, uri = setup
    options = LoopOptions(budget=2, batch=2, workers=1, objectives=FMEP, gradients=True)
    with pytest.raises(ValueError, match=r"gradients: the dataset .* holds no sensitivities"):
        optimize(_fresh(root, "no-gradients"), options, out=root / "no-gradients-out", tracking_uri=uri, **QUIET)
    with pytest.raises(ValueError, match="gradients = 'yes' is not allowed"):
        LoopOptions(gradients="yes")
    with pytest.raises(ValueError, match="gradients = True is not allowed here"):
        TrustRegionSampler(options)


def _ring():
    from pipelines.optimization.problem import ring_space, ring_variables

    return ring_variables(ring_space())


def test_the_expected_hypervolume_improvement_is_the_mean_of_the_sampled_improvements():
    """The closed form against Monte Carlo over the point's normal objectives: the hypervolume of
    the front with each sample less the front's alone (pipelines.optimization.pareto.hypervolume_2d),
    within four standard errors of the sample mean; a dominated front point changes nothing."""
    from pipelines.optimization.acquisition import expected_hypervolume_improvement
    from pipelines.optimization.pareto import hypervolume_2d

    rng = np.random.default_rng(3)
    reference = np.array([1.0, 1.0])
    front = np.array([[0.2, 0.9], [0.5, 0.6], [0.8, 0.3], [0.6, 0.7], [1.2, 0.1]])  # a dominated, a beyond
    mean = np.array([[0.5, 0.5], [0.1, 1.1], [0.9, 0.9], [2.0, 2.0]])
    spread = np.array([[0.1, 0.2], [0.3, 0.05], [0.02, 0.02], [0.1, 0.1]])
    exact = expected_hypervolume_improvement(mean, spread, front, reference)
    base = hypervolume_2d(front, reference)
    for k in range(len(mean)):
        samples = mean[k] + spread[k] * rng.standard_normal((4000, 2))
        gains = np.array([hypervolume_2d(np.vstack([front, y]), reference) - base for y in samples])
        assert abs(exact[k] - gains.mean()) <= 4 * gains.std() / np.sqrt(len(gains)) + 1e-12
    assert exact[3] < 1e-12  # far beyond the reference
    np.testing.assert_array_equal(expected_hypervolume_improvement(mean, spread, front[[0, 1, 2]], reference), exact)
