"""Tests of benchmarks/bench_optimize_pareto.py: the front's measure, exactly, and a run of BoTorch's
qLogNEHVI arm on the synthetic stand-in solver."""

from __future__ import annotations

import importlib
import json

import pytest

from tests.support import REPOSITORY

BENCHMARKS = REPOSITORY / "benchmarks"


@pytest.fixture
def pareto(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # the runner's spawned processes inherit it
    return importlib.import_module("bench_optimize_pareto")


def _run(fmep, oil, feasible=True):
    return {"fmep_total": fmep, "oil_left_downstroke": oil, "feasible": feasible}


def test_the_front_is_the_feasible_hypervolume_over_the_default_s_box(pareto):
    reference = (4.0, 2.0)  # the default design's (fmep_total, oil_left_downstroke)
    runs = [_run(4.0, 2.0), _run(2.0, 1.0), _run(0.0, 0.0, feasible=False), _run(3.0, 0.5), _run(5.0, 0.1)]
    # (4 - 2) * (2 - 1) + (4 - 3) * (1 - 0.5) = 2.5 of the box 4 * 2; the infeasible and the
    # beyond-the-reference runs add nothing
    assert pareto.front_fraction(runs, 2, reference) == 2.0 / 8.0
    assert pareto.front_fraction(runs, 5, reference) == 2.5 / 8.0
    assert pareto.front_fraction(runs, 1, reference) == 0.0
    assert pareto.runs_to_fraction(runs, reference, 2.5 / 8.0) == 4
    assert pareto.runs_to_fraction(runs, reference, 0.5) is None


def test_botorch_s_qlognehvi_arm_runs_and_reports(pareto, tmp_path, capsys):
    figures = pareto.main(["--simulate", "synthetic", "--seeds", "1", "--budgets", "12", "13", "--workers", "1",
                           "--arms", "qnehvi", "--report", str(tmp_path)])  # fmt: skip
    printed = json.loads(capsys.readouterr().out)
    assert printed["arms"]["qnehvi"]["runs"] == [13]
    front = printed["arms"]["qnehvi"]["front_fraction"]
    assert 0.0 <= front["12"]["median"] <= front["13"]["median"] < 1.0
    assert figures["best_peer"] == "qnehvi"
    assert printed["arms"]["qnehvi"]["runs_to_best_peer"]["per_seed"][0] <= 13
    assert "| qnehvi |" in (tmp_path / "optimize_pareto.md").read_text()
    assert json.loads((tmp_path / "optimize_pareto.json").read_text())["reference_point"] == printed["reference_point"]


def test_the_loop_with_gradients_refuses_the_stand_in_solver(pareto):
    with pytest.raises(ValueError, match="loop_gradients needs the real solver"):
        pareto.main(["--simulate", "synthetic", "--seeds", "1", "--budgets", "3", "--workers", "1",
                     "--arms", "loop_gradients"])  # fmt: skip
