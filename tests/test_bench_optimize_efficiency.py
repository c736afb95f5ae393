"""Tests of benchmarks/bench_optimize_efficiency.py on the synthetic stand-in solver: the TPE arm and
the stand-in's curves (fast), and a smoke run of the whole script (slow: pipelines.loop.optimize
builds the real surface tables before it verifies, about 50 s on a fresh cache, and trains the
surrogate twice): the JSON it prints has the promised shape, and every best it reports is a
feasible design whose solver values, recomputed here, are the reported ones."""

from __future__ import annotations

import importlib
import json
import math
from pathlib import Path

import pytest

from hifi_solver.case import default_case
from pipelines.optimize import default_constraints
from surrogate.core import CURVE_OUTPUTS, SCALAR_OUTPUTS
from surrogate.synthetic import synthetic_simulate

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"
# The smallest the surrogate method takes: 20 initial designs, the reference, 1 and 2 rounds of one candidate.
BUDGETS = (22, 23)


@pytest.fixture
def bench(monkeypatch):
    # On sys.path (inherited by the runner's spawned processes) so that the stand-in solver, a
    # function of this module, unpickles there.
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    return importlib.import_module("bench_optimize_efficiency")


def _meets(scalars: dict[str, float], constraints) -> bool:
    return all(scalars[c.name] <= c.bound if c.kind == "max" else scalars[c.name] >= c.bound for c in constraints)


def test_synthetic_solver_keeps_the_scalars_and_varies_the_curves(bench):
    narrow = default_case().replace(**{"ring.land_width_upper": 1.0e-4, "ring.expander_load": 500.0})
    results = [bench.synthetic_solver(case) for case in (default_case(), narrow)]
    for case, result in zip((default_case(), narrow), results, strict=True):
        assert result.scalars == synthetic_simulate(case).scalars
        assert set(SCALAR_OUTPUTS) <= set(result.scalars)
        assert result.converged
    for name in CURVE_OUTPUTS:
        # The surrogate's curve compression refuses a store whose curves are all the same.
        assert results[0].curves[name].std() > 0, name
        assert not (results[0].curves[name] == results[1].curves[name]).all(), name


def test_tpe_arm_counts_the_default_design_and_judges_every_run(bench, report):
    runs = 30
    tpe = bench.run_tpe(0, runs, workers=1, simulate=bench.synthetic_solver)
    default = bench.synthetic_solver(default_case()).scalars
    constraints = default_constraints(default)
    assert tpe["constraints"] == constraints
    assert len(tpe["runs"]) == runs
    first = tpe["runs"][0]
    assert first["ring"] == {v.path: v.default for v in bench._ring_space().variables}
    assert first["fmep_total"] == default["fmep_total"]
    assert first["feasible"]  # on every bound
    for run in tpe["runs"]:
        scalars = bench.synthetic_solver(default_case().replace(**run["ring"])).scalars
        assert run["fmep_total"] == scalars["fmep_total"]
        assert run["feasible"] == _meets(scalars, constraints)
    bests = [bench.best_within(tpe["runs"], budget)["fmep_total"] for budget in range(1, runs + 1)]
    assert bests == sorted(bests, reverse=True)
    assert bests[0] == default["fmep_total"]
    report("synthetic TPE: best feasible fmep_total after 30 runs over the default design's", bests[-1] / bests[0])
    assert bench.best_within([dict(first, feasible=False)], 1) is None


@pytest.mark.slow
def test_synthetic_run_reports_feasible_verified_bests(bench, capsys, report, tmp_path):
    arguments = ["--simulate", "synthetic", "--budgets", *map(str, BUDGETS), "--seeds", "1", "--workers", "1",
                 "--initial", "20", "--verify", "1", "--trials", "200", "--max-epochs", "100",
                 "--cache", str(tmp_path / "cache")]  # fmt: skip
    figures = bench.main(arguments)
    printed = json.loads(capsys.readouterr().out)  # stdout is the one JSON object and nothing else
    assert printed == json.loads(json.dumps(figures))
    # A rerun reads both arms back from the cache (nothing solved or trained again) and reports the same.
    kept = {path.name: path.stat().st_mtime_ns for path in (tmp_path / "cache").iterdir()}
    assert set(kept) == {"tpe-seed0.json", "surrogate-seed0.json"}
    again = bench.main(arguments)
    capsys.readouterr()
    assert {path.name: path.stat().st_mtime_ns for path in (tmp_path / "cache").iterdir()} == kept
    for key in ("tpe", "surrogate", "ratio_surrogate_over_tpe", "constraints"):
        assert again[key] == figures[key], key
    assert printed["budgets"] == list(BUDGETS)
    assert set(printed["ratio_surrogate_over_tpe"]) == {str(b) for b in BUDGETS}

    default = bench.synthetic_solver(default_case()).scalars
    assert printed["default_fmep_total"] == default["fmep_total"]
    constraints = default_constraints(default)
    assert printed["constraints"] == [c.describe() for c in constraints]
    for method in ("tpe", "surrogate"):
        for budget in map(str, BUDGETS):
            entry = printed[method][budget]
            runs = entry["per_seed"]
            assert len(runs) == 1
            # The default design is feasible (it sits on every bound) and both methods solve it, so
            # each has a best, no worse than the default's.
            best = runs[0]
            assert best is not None
            assert best["feasible"]
            assert entry["median"] == entry["min"] == entry["max"] == best["fmep_total"]
            assert best["fmep_total"] <= default["fmep_total"]
            # The stand-in solver is a deterministic function of the design: solving the reported
            # design again gives the reported value exactly, and it meets every constraint.
            scalars = bench.synthetic_solver(default_case().replace(**best["ring"])).scalars
            assert scalars["fmep_total"] == best["fmep_total"]
            assert _meets(scalars, constraints)
            report(f"synthetic efficiency: best feasible fmep_total, {method}, {budget} runs", best["fmep_total"], "Pa")
        if method == "surrogate":
            assert all(used <= int(b) for b, e in printed[method].items() for used in e["runs_used"])
    for budget in map(str, BUDGETS):
        expected = printed["surrogate"][budget]["median"] / printed["tpe"][budget]["median"]
        assert math.isclose(printed["ratio_surrogate_over_tpe"][budget], expected, rel_tol=0, abs_tol=0)
        report(f"synthetic efficiency: surrogate/TPE median ratio at {budget} runs",
               printed["ratio_surrogate_over_tpe"][budget])  # fmt: skip
    # Each method's bests come from one run per seed read at each budget, so more runs never make them worse.
    for method in ("tpe", "surrogate"):
        bests = [printed[method][str(b)]["median"] for b in BUDGETS]
        assert bests == sorted(bests, reverse=True), method


def test_budget_too_small_for_the_surrogate_method_is_refused(bench):
    with pytest.raises(ValueError, match="--budgets 21 is not allowed: expected >= 22"):
        bench.main(["--simulate", "synthetic", "--budgets", "21", "--seeds", "1", "--initial", "20"])
    with pytest.raises(ValueError, match="--only-seed needs --cache"):
        bench.main(["--simulate", "synthetic", "--budgets", "50", "--only-seed", "1"])
    with pytest.raises(ValueError, match="--initial 19 is not allowed: expected >= 20"):
        bench.main(["--simulate", "synthetic", "--budgets", "50", "--seeds", "1", "--initial", "19"])
