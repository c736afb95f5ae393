"""`tlocr generate` and `tlocr dataset info|plot`, with MLflow tracking.

test_generate_real_solver_tracks_and_resumes runs simulate_cycle itself (two small designs).
The info/plot tests read stores written by the stand-in of tests/support.py (fast); the bad-input
tests stop before any design runs. test_kill_and_resume_real_solver (slow) is the issue's kill
test with the real solver through the command line.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dataset.runner import generate
from dataset.store import dataset_digest, load_dataset, stored_ids
from pipelines.cli import main
from tests.support import SMALL_SET, assert_same_rows, standin_simulate

FAST = {"simulate": standin_simulate, "prepare": None, "progress": False}


def _snapshot(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def _error_line(capsys) -> str:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err  # one line, no traceback
    return lines[0]


def test_the_command_module_imports_nothing_heavy():
    code = (
        "import sys, pipelines.cli.dataset; print(sorted(m for m in ('numpy', 'mlflow', 'dask') if m in sys.modules))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


@pytest.mark.integration
def test_generate_real_solver_tracks_and_resumes(tmp_path, capsys, monkeypatch, report):
    """Two small designs through `tlocr generate` on 2 processes, one MLflow run, then a resume."""
    import mlflow

    monkeypatch.chdir(tmp_path)  # plots, the sqlite database and mlartifacts stay in here
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    command = ["generate", "--n", "2", "--seed", "1", "--out", "d", "--workers", "2", "--tracking-uri", uri, "--json"]
    assert main([*command, *SMALL_SET]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["simulated"] == 2
    report("real solver, small case: designs per hour on 2 processes (2 designs)", figures["designs_per_hour"])
    report("real solver, small case: median seconds per design", figures["median_design_seconds"], "s")
    data = load_dataset(tmp_path / "d")
    assert data.designs["status"].tolist() == ["ok", "ok"]  # the small case converges at these designs
    client = mlflow.MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name("tlocr-datasets")
    assert experiment.artifact_location == (tmp_path / "mlartifacts" / "tlocr-datasets").as_uri()
    (run,) = client.search_runs([experiment.experiment_id])
    assert run.info.status == "FINISHED"
    assert (run.data.params["n"], run.data.params["seed"]) == ("2", "1")
    assert run.data.metrics["count_ok"] == 2
    assert run.data.metrics["failure_rate"] == 0
    assert run.data.metrics["designs_per_hour"] > 0
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id, "plots")}
    assert artifacts == {"plots/pairwise.png", "plots/outputs.png", "plots/curves.png"}
    (logged,) = run.inputs.dataset_inputs
    assert logged.dataset.digest == dataset_digest(data.designs)
    # The same command again: a resume with nothing left to run, and a second run.
    assert main([*command, *SMALL_SET]) == 0
    again = json.loads(capsys.readouterr().out)
    assert (again["simulated"], again["already_stored"]) == (0, 2)
    assert len(client.search_runs([experiment.experiment_id])) == 2


def test_info_counts_ranges_and_statistics(tmp_path, capsys):
    run = generate(tmp_path / "d", n=12, seed=4, workers=2, **FAST)
    assert main(["dataset", "info", str(tmp_path / "d"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["designs"] == 12
    assert sum(summary["counts"].values()) == 12
    assert summary["counts"]["ok"] == run.counts.get("ok", 0)
    assert summary["failure_rate"] == (12 - run.counts.get("ok", 0)) / 12  # the same ratio of counts, exactly
    load = summary["ranges"]["ring.expander_load"]
    assert 400 <= load["sampled_min"] < load["sampled_max"] <= 1400
    assert summary["outputs"]["fmep_total"]["min"] <= summary["outputs"]["fmep_total"]["median"]
    assert main(["dataset", "info", str(tmp_path / "d")]) == 0
    text = capsys.readouterr().out
    assert "status: ok" in text
    assert "FMEP total" in text


def test_plot_writes_the_three_pngs(tmp_path, capsys):
    generate(tmp_path / "d", n=6, seed=4, workers=1, **FAST)
    assert main(["dataset", "plot", str(tmp_path / "d"), "--out", str(tmp_path / "plots")]) == 0
    written = capsys.readouterr().out.split()
    assert sorted(Path(p).name for p in written) == ["curves.png", "outputs.png", "pairwise.png"]
    for path in written:
        assert Path(path).read_bytes().startswith(b"\x89PNG")


def test_info_of_a_directory_that_is_no_store(tmp_path, capsys):
    assert main(["dataset", "info", str(tmp_path)]) == 2
    assert "is not a dataset store" in _error_line(capsys)


@pytest.mark.parametrize(
    ("space", "message"),
    [
        ('path = "ring.no_such_field"\nlow = 1.0\nhigh = 2.0\ndefault = 1.5\n', "ring.no_such_field"),
        ('path = "ring.expander_load"\nlow = 900.0\nhigh = 500.0\ndefault = 700.0\n', "must be below high"),
        ('path = "ring.land_width_upper"\nlow = -1e-4\nhigh = 2e-4\ndefault = 1e-4\n', "outside the field's range"),
        ('path = "ring.expander_load"\nlow = 500.0\n', "ring.expander_load: missing key(s) high, default"),
        (
            'path = "ring.expander_load"\nlow = "a"\nhigh = 900.0\ndefault = 700.0\n',
            "ring.expander_load.low = 'a' is not allowed: expected a number",
        ),
    ],
)
def test_a_bad_space_file_is_one_line_and_writes_nothing(tmp_path, capsys, space, message):
    file = tmp_path / "space.toml"
    file.write_text("[[variable]]\n" + space)
    code = main(["generate", "--space", str(file), "--n", "4", "--out", str(tmp_path / "d"), "--no-track"])
    assert code == 2
    assert message in _error_line(capsys)
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize(("option", "message"), [(["--seed", "8"], "seed"), (["--n", "5"], "n (the first block)")])
def test_a_directory_made_with_another_seed_or_n_is_refused(tmp_path, capsys, option, message):
    generate(tmp_path / "d", n=4, seed=7, workers=1, **FAST)
    before = _snapshot(tmp_path / "d")
    arguments = {"--n": "4", "--seed": "7", **dict(zip(option[::2], option[1::2], strict=True))}
    command = ["generate", "--out", str(tmp_path / "d"), "--no-track", *[x for kv in arguments.items() for x in kv]]
    assert main(command) == 2
    assert message in _error_line(capsys)
    assert _snapshot(tmp_path / "d") == before


def test_a_directory_made_with_another_space_is_refused(tmp_path, capsys):
    generate(tmp_path / "d", n=4, seed=7, workers=1, **FAST)
    before = _snapshot(tmp_path / "d")
    file = tmp_path / "space.toml"
    file.write_text('[[variable]]\npath = "ring.expander_load"\nlow = 400.0\nhigh = 900.0\ndefault = 700.0\n')
    command = ["generate", "--space", str(file), "--n", "4", "--seed", "7", "--out", str(tmp_path / "d"), "--no-track"]
    assert main(command) == 2
    assert "design space" in _error_line(capsys)
    assert _snapshot(tmp_path / "d") == before


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--out", "x"], "--n N is required"),
        (["--n", "3"], "--out DIR is required"),
        (["--n", "3", "--out", "x", "--workers", "-1"], "--workers = -1"),
        (["--n", "3", "--out", "x", "--set", "engine.bore=-5"], "engine.bore"),
        (["--n", "0", "--out", "x"], "--n = 0 is not allowed: expected an integer >= 1"),
        (
            ["--n", "3", "--out", "x", "--set", "ring.expander_load=900"],
            "--set ring.expander_load: a design variable of the space, which the sample sets",
        ),
    ],
)
def test_bad_options_are_one_line(tmp_path, capsys, monkeypatch, arguments, message):
    monkeypatch.chdir(tmp_path)
    assert main(["generate", "--no-track", *arguments]) == 2
    assert message in _error_line(capsys)
    assert list(tmp_path.iterdir()) == []


def test_an_option_from_the_environment_is_checked_like_one_given(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TLOCR_N", "abc")
    assert main(["generate", "--no-track", "--out", "x"]) == 2
    assert "TLOCR_N = 'abc': expected an integer" in _error_line(capsys)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_kill_and_resume_real_solver(tmp_path, report):
    """The issue's kill test with simulate_cycle through `tlocr generate` (40 small designs, ~10 min on 2 cores).

    SIGKILL to the whole process group once about a third is stored; the rerun simulates only
    the rest; rows equal those of a generation that was never killed.
    """
    command = [sys.executable, "-m", "pipelines.cli", "generate", "--n", "40", "--seed", "3", "--workers", "2",
               "--no-track", "--json", *SMALL_SET]  # fmt: skip
    # The subprocesses inherit TLOCR_CACHE_DIR (conftest's session cache): tables are built once.
    environment = dict(os.environ)
    writer = subprocess.Popen([*command, "--out", str(tmp_path / "killed")], env=environment,
                              start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.monotonic() + 400
    try:
        while True:
            assert writer.poll() is None, "the generation ended before it could be killed"
            assert time.monotonic() < deadline
            if (tmp_path / "killed" / "metadata.json").exists() and len(
                load_dataset(tmp_path / "killed").designs
            ) >= 12:
                break
            time.sleep(0.5)
    finally:
        os.killpg(writer.pid, signal.SIGKILL)
        writer.wait()
    stored = len(stored_ids(tmp_path / "killed"))
    assert 12 <= stored < 40
    rerun = subprocess.run([*command, "--out", str(tmp_path / "killed")], env=environment, capture_output=True,
                           text=True, check=True)  # fmt: skip
    figures = json.loads(rerun.stdout)
    report("kill test (real solver): designs stored when killed, of 40", stored)
    report("kill test (real solver): designs the rerun simulated", figures["simulated"])
    assert figures["simulated"] == 40 - stored
    assert figures["already_stored"] == stored
    subprocess.run([*command, "--out", str(tmp_path / "whole")], env=environment, capture_output=True, check=True)
    killed = load_dataset(tmp_path / "killed")
    assert len(killed.designs) == 40 == killed.designs["id"].nunique()
    assert_same_rows(killed, load_dataset(tmp_path / "whole"))
