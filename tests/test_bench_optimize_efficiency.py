"""Smoke test of benchmarks/bench_optimize_efficiency.py on the synthetic stand-in solver: the JSON
it prints has the promised shape, and every best it reports is a feasible design whose solver
values, recomputed here, are the reported ones."""

from __future__ import annotations

import importlib
import json
import math
from pathlib import Path

import pytest

from hifi_solver.case import default_case
from pipelines.optimize import default_constraints

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"
BUDGETS = (22, 23)  # the smallest the surrogate method takes: 20 initial designs, the reference, 1 and 2 rounds


@pytest.fixture
def bench(monkeypatch):
    # On sys.path (inherited by the runner's spawned processes) so that the stand-in solver, a
    # function of this module, unpickles there.
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    return importlib.import_module("bench_optimize_efficiency")


def test_synthetic_run_reports_feasible_verified_bests(bench, capsys, report):
    figures = bench.main(["--simulate", "synthetic", "--budgets", *map(str, BUDGETS), "--seeds", "1",
                          "--workers", "1", "--trials", "200", "--max-epochs", "100"])  # fmt: skip
    printed = json.loads(capsys.readouterr().out)  # stdout is the one JSON object and nothing else
    assert printed == json.loads(json.dumps(figures))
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
            for c in constraints:
                assert scalars[c.name] <= c.bound if c.kind == "max" else scalars[c.name] >= c.bound, c.describe()
            report(f"synthetic efficiency: best feasible fmep_total, {method}, {budget} runs", best["fmep_total"], "Pa")
        if method == "surrogate":
            assert all(used <= int(b) for b, e in printed[method].items() for used in e["runs_used"])
    for budget in map(str, BUDGETS):
        expected = printed["surrogate"][budget]["median"] / printed["tpe"][budget]["median"]
        assert math.isclose(printed["ratio_surrogate_over_tpe"][budget], expected, rel_tol=0, abs_tol=0)
        report(f"synthetic efficiency: surrogate/TPE median ratio at {budget} runs",
               printed["ratio_surrogate_over_tpe"][budget])  # fmt: skip
    # TPE's bests come from one study read at each budget, so more runs never make them worse.
    tpe = [printed["tpe"][str(b)]["median"] for b in BUDGETS]
    assert tpe == sorted(tpe, reverse=True)


def test_budget_too_small_for_the_surrogate_method_is_refused(bench):
    with pytest.raises(ValueError, match="--budgets 21 is not allowed: expected >= 22"):
        bench.main(["--simulate", "synthetic", "--budgets", "21", "--seeds", "1"])
