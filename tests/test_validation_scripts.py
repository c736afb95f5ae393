"""validation/calibration_seeds.py end to end on a small synthetic store (`make validate-surrogate`
judges its figures on the real dataset; here: that it runs, and prints and writes every seed)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from surrogate.evaluation import HEADLINE_OUTPUTS
from surrogate.testing import write_synthetic_store

VALIDATION = Path(__file__).resolve().parents[1] / "validation"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, VALIDATION / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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
