"""Tests of benchmarks/bench_optimize_efficiency.py on the synthetic stand-in solver: an Optuna arm
and the stand-in's curves (fast), and a smoke run of the whole script (slow: the loop builds the
real surface tables before it verifies, about 80 s on a fresh cache): the JSON it prints has the
promised shape, and every best it reports is a feasible design whose solver values, recomputed
here, are the reported ones."""

from __future__ import annotations

import importlib
import json
import math

import pytest

from hifi_solver.case import default_case
from hifi_solver.outputs import curve_names, scalar_names
from pipelines.optimization.problem import default_constraints
from surrogate.testing import synthetic_simulate
from tests.support import REPOSITORY

BENCHMARKS = REPOSITORY / "benchmarks"
BUDGETS = (12, 16)


@pytest.fixture
def bench(monkeypatch):
    # On sys.path (inherited by the runner's spawned processes) so that the stand-in solver, a
    # function of this module, unpickles there.
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    return importlib.import_module("bench_optimize_efficiency")


def _meets(scalars: dict[str, float], constraints) -> bool:
    return all(c.violation(scalars[c.name]) <= 0 for c in constraints)


def test_synthetic_solver_keeps_the_scalars_and_varies_the_curves(bench):
    narrow = default_case().replace(**{"ring.land_width_upper": 1.0e-4, "ring.expander_load": 500.0})
    results = [bench.synthetic_solver(case) for case in (default_case(), narrow)]
    for case, result in zip((default_case(), narrow), results, strict=True):
        assert result.scalars == synthetic_simulate(case).scalars
        assert set(scalar_names(learned=True)) <= set(result.scalars)
        assert result.converged
    for name in curve_names(learned=True):
        assert results[0].curves[name].std() > 0, name
        assert not (results[0].curves[name] == results[1].curves[name]).all(), name


@pytest.mark.parametrize("arm", ["tpe", "gp", "qlognei", "scbo"])
def test_a_model_based_arm_counts_the_default_design_and_judges_every_run(bench, report, arm):
    """Optuna's samplers, BoTorch's qLogNEI and SCBO (13 runs: the default, 10 Sobol' designs, 2 of their own)."""
    if arm in bench.BOTORCH_ARMS:
        runs = 13
        result = bench.run_botorch(0, runs, workers=1, simulate=bench.synthetic_solver, method=arm)
    else:
        runs = 16
        result = bench.run_sampler(arm, 0, runs, workers=1, simulate=bench.synthetic_solver)
    default = bench.synthetic_solver(default_case()).scalars
    constraints = default_constraints(default)
    assert result["constraints"] == constraints
    assert len(result["runs"]) == runs
    first = result["runs"][0]
    assert first["ring"] == {v.path: v.default for v in bench._ring_space().variables}
    assert first["fmep_total"] == default["fmep_total"]
    assert first["feasible"]  # on every bound
    for run in result["runs"]:
        scalars = bench.synthetic_solver(default_case().replace(**run["ring"])).scalars
        assert run["fmep_total"] == scalars["fmep_total"]
        assert run["feasible"] == _meets(scalars, constraints)
    bests = [bench.best_within(result["runs"], budget)["fmep_total"] for budget in range(1, runs + 1)]
    assert bests == sorted(bests, reverse=True)
    assert bests[0] == default["fmep_total"]
    report(
        f"synthetic {arm}: best feasible fmep_total after {runs} runs over the default design's", bests[-1] / bests[0]
    )
    assert bench.best_within([dict(first, feasible=False)], 1) is None
    assert bench.runs_to_target(result["runs"], bests[-1]) <= runs
    assert bench.runs_to_target(result["runs"], 0.0) is None


def test_scbo_region_doubles_halves_and_starts_again_by_the_tutorials_rules(bench):
    import torch

    region = bench._ScboRegion(9, 2)
    assert region.failure_tolerance == 5  # ceil(max(4 / 2, 9 / 2))
    feasible, violated = torch.tensor([[-0.1, -0.2]]), torch.tensor([[0.3, -0.2]])
    region.update(torch.tensor([-100.0]), violated)  # the first batch is a success, feasible or not
    region.update(torch.tensor([-90.0]), torch.tensor([[0.1, -0.2]]))  # violates less: a success
    region.update(torch.tensor([-95.0]), feasible)  # the first feasible one: a success
    assert (region.successes, region.best_value) == (3, -95.0)
    region.update(torch.tensor([-95.0 + 0.5e-3 * 95]), feasible)  # below SCBO_GAIN: a failure
    assert (region.successes, region.failures, region.best_value) == (0, 1, -95.0)
    for value in range(10):  # ten improving batches double the edge
        region.update(torch.tensor([-94.0 + value]), feasible)
    assert region.length == 2 * bench.SCBO_LENGTH
    assert region.successes == 0
    for _ in range(9):
        region.update(torch.tensor([]), torch.empty(0, 2))  # nothing converged: a failure
    assert region.length == bench.SCBO_LENGTH_MAX / 2 == bench.SCBO_LENGTH
    assert region.failures == 4
    for _ in range(5 * 8 + 1):
        region.update(torch.tensor([-1000.0]), feasible)  # worse: failures halve it below its least
    assert region.restarts == 1
    assert region.length < bench.SCBO_LENGTH
    best = region.best_index(torch.tensor([3.0, 5.0, 4.0]), torch.tensor([[0.0], [0.1], [-0.1]]))
    assert best == 2  # the best feasible, not the best
    assert region.best_index(torch.tensor([3.0, 5.0]), torch.tensor([[0.2], [0.1]])) == 1  # least violating
    with pytest.raises(ValueError, match="scbo"):
        bench.run_botorch(
            0,
            3,
            workers=1,
            simulate=bench.synthetic_solver,
            method="scbo",
            objectives=("fmep_total", "oil_left_downstroke"),
        )


@pytest.mark.parametrize("arm", ["slsqp", "cobyqa"])
def test_a_local_arm_starts_at_the_default_design_and_keeps_to_its_runs(bench, report, arm):
    runs = 16
    result = bench.run_local(arm, runs, workers=1, simulate=bench.synthetic_solver)
    default = bench.synthetic_solver(default_case()).scalars
    constraints = default_constraints(default)
    assert result["constraints"] == constraints
    assert 2 <= len(result["runs"]) <= runs
    assert result["runs"][0]["ring"] == {v.path: v.default for v in bench._ring_space().variables}
    for run in result["runs"]:
        scalars = bench.synthetic_solver(default_case().replace(**run["ring"])).scalars
        assert run["fmep_total"] == scalars["fmep_total"]
        assert run["feasible"] == _meets(scalars, constraints)
    best = bench.best_within(result["runs"], runs)
    report(f"synthetic {arm}: best feasible fmep_total after {runs} runs over the default design's",
           best["fmep_total"] / default["fmep_total"])  # fmt: skip
    assert best["fmep_total"] < default["fmep_total"]
    polished = bench.run_local(arm, 4, workers=1, simulate=bench.synthetic_solver, start_ring=best["ring"])
    assert [run["ring"] for run in polished["runs"][:2]] == [result["runs"][0]["ring"], best["ring"]]
    assert len(polished["runs"]) <= 4


@pytest.mark.slow
def test_synthetic_run_reports_feasible_verified_bests(bench, capsys, report, tmp_path):
    arguments = ["--simulate", "synthetic", "--budgets", *map(str, BUDGETS), "--seeds", "1", "--workers", "1",
                 "--arms", "tpe", "loop", "--cache", str(tmp_path / "cache"), "--polish", "12",
                 "--report", str(tmp_path / "report")]  # fmt: skip
    figures = bench.main(arguments)
    printed = json.loads(capsys.readouterr().out)  # stdout is the one JSON object and nothing else
    assert printed == json.loads(json.dumps(figures))
    # A rerun reads both arms back from the cache (nothing solved again) and reports the same.
    kept = {path.name: path.stat().st_mtime_ns for path in (tmp_path / "cache").iterdir()}
    assert set(kept) == {"tpe-seed0.json", "loop-seed0.json", "polish-seed0.json"}
    again = bench.main(arguments)
    capsys.readouterr()
    assert {path.name: path.stat().st_mtime_ns for path in (tmp_path / "cache").iterdir()} == kept
    assert again["arms"] == figures["arms"]
    assert printed["strongest_direct_arm"] == "tpe"
    assert printed["target_fmep_total"] == printed["arms"]["tpe"]["best"][str(BUDGETS[-1])]["median"]

    default = bench.synthetic_solver(default_case()).scalars
    assert printed["default_fmep_total"] == default["fmep_total"]
    constraints = default_constraints(default)
    assert printed["constraints"] == [c.describe() for c in constraints]
    for arm in ("tpe", "loop"):
        entry = printed["arms"][arm]
        for budget in map(str, BUDGETS):
            assert entry["best"][budget]["median"] <= default["fmep_total"]
        (best,) = entry["per_seed"]
        assert best["feasible"]
        assert best["fmep_total"] == entry["best"][str(BUDGETS[-1])]["median"]
        # The stand-in solver is a deterministic function of the design: solving the reported
        # design again gives the reported value exactly, and it meets every constraint.
        scalars = bench.synthetic_solver(default_case().replace(**best["ring"])).scalars
        assert scalars["fmep_total"] == best["fmep_total"]
        assert _meets(scalars, constraints)
        (reached,) = entry["runs_to_target"]["tpe"]["per_seed"]  # to the strongest direct arm's result
        assert reached is None or 1 <= reached <= BUDGETS[-1]
        report(f"synthetic efficiency: best feasible fmep_total, {arm}, {BUDGETS[-1]} runs", best["fmep_total"], "Pa")
        bests = [entry["best"][str(b)]["median"] for b in BUDGETS]
        assert bests == sorted(bests, reverse=True), arm
    assert printed["arms"]["tpe"]["runs_to_target"]["tpe"]["per_seed"][0] <= BUDGETS[-1]
    # f*: no worse than any arm's best, reached by the arm it came from within its runs.
    reference = printed["reference_optimum"]
    assert reference["fmep_total"] <= min(printed["arms"][arm]["per_seed"][0]["fmep_total"] for arm in ("tpe", "loop"))
    assert reference["polish_gain"] >= 0
    scalars = bench.synthetic_solver(default_case().replace(**reference["ring"])).scalars
    assert scalars["fmep_total"] == reference["fmep_total"]
    assert _meets(scalars, constraints)
    source = printed["arms"][reference["best_known_from"]["arm"]]["runs_to_reference"]["0.01"]
    assert source["reached"] == 1 or reference["polish_gain"] > 0.01 * reference["fmep_total"]
    page = (tmp_path / "report" / "optimize_efficiency.md").read_text()
    assert f"f* = {reference['fmep_total']:.2f} Pa" in page
    assert all(f"| {arm} |" in page for arm in ("tpe", "loop"))
    # The rerun's (from the cache) is the report left there.
    assert json.loads((tmp_path / "report" / "optimize_efficiency.json").read_text()) == json.loads(json.dumps(again))


def test_bad_arguments_are_refused(bench):
    with pytest.raises(ValueError, match="--only-seed needs --cache"):
        bench.main(["--simulate", "synthetic", "--budgets", "50", "--only-seed", "1"])
    with pytest.raises(ValueError, match="--warm-data DIR and the arm loop_warm go together"):
        bench.main(["--simulate", "synthetic", "--arms", "loop_warm"])
    with pytest.raises(ValueError, match="--gp-seeds 4 is not allowed"):
        bench.main(["--simulate", "synthetic", "--seeds", "3", "--gp-seeds", "4"])
    assert math.isnan(bench._spread([])["median"])


def test_slsqp_with_sensitivities_counts_every_run_and_needs_the_real_solver(bench):
    # Every point is one run with its tangent: the default design (its values set the
    # constraints, and are a plain run's to the bit), then SLSQP's points, none solved twice.
    from hifi_solver import default_case, simulate_cycle

    result = bench.run_local_sensitivities(3, workers=1, simulate=None)
    runs = result["runs"]
    assert len(runs) == 3
    assert runs[0]["feasible"]
    assert runs[0]["fmep_total"] == simulate_cycle(default_case()).scalars["fmep_total"]
    assert len({json.dumps(run["ring"], sort_keys=True) for run in runs}) == 3
    assert runs[1]["ring"] != runs[0]["ring"]
    with pytest.raises(ValueError, match="real solver"):
        bench.run_local_sensitivities(3, workers=1, simulate=synthetic_simulate)
