"""validation/calibration_seeds.py end to end on a small synthetic store (`make validate-surrogate`
judges its figures on the real dataset; here: that it runs, and prints and writes every seed)."""

from __future__ import annotations

import json

import pytest

from surrogate.evaluation import HEADLINE_OUTPUTS
from surrogate.testing import write_synthetic_store
from tests.support import script


def _script(name: str):
    return script(f"validation/{name}.py")


def test_calibration_seeds_prints_and_writes_every_seed(tmp_path, capsys):
    write_synthetic_store(tmp_path / "store", 200, seed=3)
    script = _script("calibration_seeds")
    hyperparameters = json.dumps({"width": 16, "depth": 2, "max_epochs": 5, "batch_size": 32})
    argv = ["--data", str(tmp_path / "store"), "--hyperparameters", hyperparameters, "--seeds", "2",
            "--members", "5", "--json", str(tmp_path / "figures.json")]  # fmt: skip
    import torch

    threads = torch.get_num_threads()
    try:
        assert script.main(argv) == 0
    finally:
        torch.set_num_threads(threads)  # the script pins one thread for the rest of its process
    lines = capsys.readouterr().out.splitlines()
    assert "test designs inside, " in lines[0]
    assert " of them test)" in lines[0]
    figures = json.loads((tmp_path / "figures.json").read_text())["figures"]
    assert set(figures) == {"members 5 seed 0", "members 5 seed 1"}
    for seed in figures.values():
        assert set(seed) == set(HEADLINE_OUTPUTS)
        for output in seed.values():
            assert set(output) == set(script.TARGETS)
    # per output, one line per figure with both seeds' values, counted against the output's target
    test_corner = [line for line in lines if line.startswith("  the sigma ratio, test split's corner only")]
    assert len(test_corner) == len(HEADLINE_OUTPUTS)
    assert not any("met by" in line for line in test_corner)
    r2 = [line for line in lines if line.startswith("  R2 >= 0.99")]
    assert len(r2) == len(HEADLINE_OUTPUTS)
    assert all(line.endswith(" of 2") for line in r2)
    median_error = [line for line in lines if line.startswith("  median relative error")]
    assert ["met by" in line for line in median_error] == [name == "fmep_total" for name in HEADLINE_OUTPUTS]


def test_rows_to_reach_interpolates_a_power_law_exactly():
    rows_to_reach = _script("gradient_training").rows_to_reach
    curve = [(n, 2.0 * n**-0.5) for n in (100, 400, 1600)]  # error halves as the rows quadruple
    assert rows_to_reach(curve, 2.0 * 800**-0.5) == pytest.approx(800, rel=1e-12)
    assert rows_to_reach(curve, 1.0) == 100  # reached at the first point already
    assert rows_to_reach(curve, 1e-3) is None  # never reached


def test_the_surrogate_page_judges_every_target_and_writes_its_files(tmp_path, capsys, monkeypatch):
    script = _script("surrogate_report")
    figures = {"median_relative_error": 0.0005, "p95_relative_error": 0.004, "coverage_1": 0.70, "coverage_2": 0.93,
               "r2": 0.9999}  # fmt: skip
    evaluation = {
        "dataset": {"path": "data/x", "digest": "0123456789abcdef", "solver_version": "0.4.1"},
        "rows": {"usable": 100, "train": 60, "validation": 10, "calibration": 10, "test_lhs": 20},
        "ensemble": {name: dict(figures) for name in script.SCALAR_TARGETS},
        "curves": {"friction_total": {"nrmse": 0.002}, "oil_left": {"nrmse": 0.004}},
        "learning_curve": {"100": {"train_rows": 60, "fmep_total_median_relative_error": 0.0005,
                                   "nrmse_fmep_total": 0.01}},
        "timings": {"hpo": 300.0, "ensemble": 100.0, "gp_baseline": 900.0},
    }  # fmt: skip
    evaluation["ensemble"]["fmep_total"]["coverage_1"] = 0.60  # 8 points off: missed
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "evaluation.json").write_text(json.dumps(evaluation))
    curve = {"100": {"fmep_total_median_relative_error": 0.01}}
    gradients = {"reference": {"rows": 1000}, "rows_to_reach_the_reference": {"plain": 1000.0,
                 "gradient-enhanced, weight 1": 250.0, "gradient-enhanced, weight 3": None},
                 "curves": {"gradient-enhanced, weight 1": curve, "gradient-enhanced, weight 3": curve}}  # fmt: skip
    (tmp_path / "gradients.json").write_text(json.dumps(gradients))
    argv = ["--train", str(tmp_path / "train"), "--gradients", str(tmp_path / "gradients.json"), "--report",
            str(tmp_path / "page")]  # fmt: skip
    monkeypatch.setattr("sys.argv", ["surrogate_report.py", *argv])
    assert script.main() == 1
    result = json.loads((tmp_path / "page" / "surrogate.json").read_text())
    verdicts = {label: met for label, _, _, met in result["checks"]}
    missed = sorted(label for label, met in verdicts.items() if met is False)
    assert missed == ["curve oil_left NRMSE", "fmep_total 1-sigma coverage"]
    best = [label for label in verdicts if label.startswith("train rows to the plain 1000-row")]
    assert best == ["train rows to the plain 1000-row FMEP error / 1000, best of the gradient-enhanced "
                    "(gradient-enhanced, weight 1)"]  # fmt: skip
    assert verdicts[best[0]] is True  # 250 rows of 1000
    assert verdicts["training seconds (HPO and both ensembles)"] is True  # the GP baseline is not training
    page = (tmp_path / "page" / "surrogate.md").read_text()
    assert "digest 0123456789ab" in page
    assert "| fmep_total 1-sigma coverage | 0.6 | 0.68 +- 0.05 | MISSED |" in page
    # 5 medians, the p95, 2 curves, 10 coverages, the training time, the best gradient-enhanced weight
    assert "18 of 20 targets met" in capsys.readouterr().out
