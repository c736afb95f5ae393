"""The runner: local processes and Dask, failures as rows, crashes and dead workers recorded.

Two kinds of tests. Most use ``standin_simulate``, a fast deterministic stand-in for
``simulate_cycle`` (scalars and curves computed from the design values, a real CycleResult), so
that the machinery (processes, Dask, crashes, kills, resume, dedup) can be exercised on many
designs in seconds; the stand-in is honest about what it tests: the plumbing, not the solver.
Tests named ``*_real_solver`` run ``simulate_cycle`` itself on the small case of tests/support.py.

The stand-ins live in tests/support.py (a module the spawned worker processes can import).
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from dataset.design_space import DesignSpace, DesignVariable, default_design_space
from dataset.runner import DesignTask, generate, run_design, run_designs
from dataset.store import load_dataset
from hifi_solver import SOLVER_VERSION, default_case
from hifi_solver.results import CycleResult
from tests.support import (
    FAIL_ABOVE,
    SMALL_RUN,
    assert_same_rows,
    crashing_simulate,
    standin_simulate,
)


def _tasks(n: int, seed: int = 3) -> list[DesignTask]:
    from dataset.sampling import sample_blocks
    from dataset.store import design_id

    space = default_design_space()
    base = default_case()
    sample = sample_blocks(space, seed, [n])
    return [
        DesignTask(design_id(v, space, "config", SOLVER_VERSION), 0, i, tuple(map(float, v)), space, base)
        for i, v in enumerate(sample.values)
    ]


def test_run_design_statuses_from_the_result_and_from_exceptions():
    space = DesignSpace((DesignVariable("ring.expander_load", 400.0, 1400.0, 750.0),))
    base = default_case()
    rows = {load: run_design(DesignTask(f"id{load}", 0, 0, (load,), space, base), standin_simulate)
            for load in (500.0, 1350.0, 1390.0)}  # fmt: skip
    assert rows[500.0]["status"] == "ok"
    assert rows[500.0]["reason"] == ""
    assert rows[1350.0]["status"] == "failed"
    assert rows[1350.0]["reason"] == "stand-in: not periodic after 2 cycles"
    assert rows[1390.0]["status"] == "failed"
    assert rows[1390.0]["reason"] == "FloatingPointError: stand-in: diverged"
    # A failed row keeps the full curve layout (NaN) so every row has the same columns.
    assert rows[1390.0]["moft_upper"].shape == (base.numerics.output_points,)
    assert np.all(np.isnan(rows[1390.0]["moft_upper"]))


def test_wall_clock_limit_is_a_timeout_row():
    space = DesignSpace((DesignVariable("ring.expander_load", 400.0, 1400.0, 750.0),))

    def limited(case):
        # The status comes from the result's flag, not from the words of its reason.
        return CycleResult.failed(case.numerics.output_points, "stopped", {}, timed_out=True)

    row = run_design(DesignTask("x", 0, 0, (700.0,), space, default_case()), limited)
    assert row["status"] == "timeout"


def _crash_above(loads, culprits: int, monkeypatch) -> float:
    """Make the ``culprits`` designs of highest load crash; returns the threshold [N/m]."""
    ordered = sorted(loads, reverse=True)
    threshold = float(0.5 * (ordered[culprits - 1] + ordered[culprits]))
    monkeypatch.setenv("STANDIN_CRASH_ABOVE", repr(threshold))
    return threshold


def test_local_processes_record_a_crash_and_finish_the_rest(monkeypatch):
    tasks = _tasks(12)
    loads = {t.id: t.values[default_design_space().paths.index("ring.expander_load")] for t in tasks}
    threshold = _crash_above(loads.values(), 2, monkeypatch)
    culprits = {key for key, load in loads.items() if load > threshold}
    rows = list(run_designs(tasks, workers=2, simulate=crashing_simulate, progress=False))
    assert sorted(r["id"] for r in rows) == sorted(t.id for t in tasks)  # all there, once each
    crashed = {r["id"] for r in rows if r["status"] == "crashed"}
    assert crashed == culprits


def test_generation_rows_do_not_depend_on_workers_or_dask(tmp_path):
    """Same seed, same designs; rows bitwise equal for workers=1, workers=2 and a local Dask cluster."""
    pytest.importorskip("distributed")
    options = {"n": 10, "seed": 11, "simulate": standin_simulate, "prepare": None, "progress": False}
    one = generate(tmp_path / "w1", workers=1, **options)
    two = generate(tmp_path / "w2", workers=2, **options)
    dask = generate(tmp_path / "dask", workers=2, scheduler="local", **options)
    assert one.simulated == two.simulated == dask.simulated == 10
    first = load_dataset(tmp_path / "w1")
    assert_same_rows(first, load_dataset(tmp_path / "w2"))
    assert_same_rows(first, load_dataset(tmp_path / "dask"))
    assert set(first.designs["status"]) <= {"ok", "failed"}


def test_dask_worker_killed_midway_is_recorded_and_the_rest_completes(tmp_path, monkeypatch):
    """A design that kills its Dask worker (each time it runs) ends as worker_lost after one retry."""
    pytest.importorskip("distributed")
    space = DesignSpace((DesignVariable("ring.expander_load", 400.0, 1400.0, 750.0),))
    from dataset.sampling import sample_blocks

    threshold = _crash_above(sample_blocks(space, 5, [16]).values[:, 0], 1, monkeypatch)
    run = generate(tmp_path / "d", n=16, seed=5, space=space, workers=2, scheduler="local",
                   simulate=crashing_simulate, prepare=None, progress=False)  # fmt: skip
    data = load_dataset(tmp_path / "d")
    loads = data.designs["ring.expander_load"]
    assert len(data.designs) == 16 == data.designs["id"].nunique()
    lost = data.designs["status"] == "worker_lost"
    assert lost.tolist() == (loads > threshold).tolist()
    assert run.counts.get("worker_lost") == int(lost.sum())
    assert (data.designs.loc[~lost, "status"] != "crashed").all()


def test_dask_worker_killed_once_midway_reruns_its_design(tmp_path, monkeypatch):
    """A worker dies once under a design (allowed-failures 1): Dask reruns it elsewhere and it completes."""
    pytest.importorskip("distributed")
    space = DesignSpace((DesignVariable("ring.expander_load", 400.0, 1400.0, 750.0),))
    from dataset.sampling import sample_blocks

    loads = sample_blocks(space, 5, [16]).values[:, 0]
    threshold = _crash_above(loads, 2, monkeypatch)
    (tmp_path / "markers").mkdir()
    monkeypatch.setenv("STANDIN_KILL_ONCE", str(tmp_path / "markers"))
    generate(tmp_path / "d", n=16, seed=5, space=space, workers=2, scheduler="local",
             simulate=crashing_simulate, prepare=None, progress=False)  # fmt: skip
    data = load_dataset(tmp_path / "d")
    assert len(data.designs) == 16 == data.designs["id"].nunique()
    assert len(list((tmp_path / "markers").iterdir())) == 2  # two workers did die
    killed = data.designs["ring.expander_load"] > threshold
    expected = ["ok" if load <= FAIL_ABOVE else "failed" for load in data.designs.loc[killed, "ring.expander_load"]]
    assert data.designs.loc[killed, "status"].tolist() == expected  # ran to the end the second time


def test_bad_workers_are_refused():
    with pytest.raises(ValueError, match="workers = 0 is not allowed"):
        list(run_designs([], workers=0))


@pytest.mark.slow  # about 25 s; the stand-in's rows across workers and Dask stay in the default tier (above)
@pytest.mark.integration
def test_real_solver_rows_do_not_depend_on_threads_workers_dask_or_load(tmp_path, monkeypatch):
    """simulate_cycle's rows bitwise equal for workers 1 and 2, a local Dask cluster, and worker
    processes started with two BLAS threads on a machine kept busy by two spinning processes
    (4 x 3 small designs). Nothing the solver computes depends on threads, timing or order."""
    pytest.importorskip("distributed")
    base = default_case().replace(**SMALL_RUN)
    options = {"n": 3, "seed": 2, "base": base, "progress": False}
    generate(tmp_path / "w1", workers=1, **options)
    generate(tmp_path / "w2", workers=2, **options)
    generate(tmp_path / "dask", workers=2, scheduler="local", **options)
    for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        monkeypatch.setenv(variable, "2")
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        generate(tmp_path / "loaded", workers=2, **options)
    finally:
        for spinner in spinners:
            spinner.kill()
            spinner.wait()
    first = load_dataset(tmp_path / "w1")
    assert (first.designs["status"] == "ok").all(), first.designs["reason"].tolist()
    for other in ("w2", "dask", "loaded"):
        assert_same_rows(first, load_dataset(tmp_path / other))


def test_add_designs_appends_optimisation_rows_once(tmp_path):
    from dataset.runner import OPTIMISATION_BLOCK, add_designs

    options = {"simulate": standin_simulate, "prepare": None, "progress": False}
    generate(tmp_path / "store", n=4, seed=1, workers=1, **options)
    sampled = load_dataset(tmp_path / "store").designs
    paths = [c for c in sampled.columns if c.startswith(("ring.", "engine.", "oil."))]
    candidates = sampled[paths].to_numpy()[:2] * np.array([1.01] + [1.0] * (len(paths) - 1))
    rows = add_designs(tmp_path / "store", candidates, workers=1, **options)
    assert [row["source"] for row in rows] == ["optimisation", "optimisation"]
    data = load_dataset(tmp_path / "store").designs
    assert len(data) == 6
    added = data[data["source"] == "optimisation"]
    assert sorted(added["index"]) == [0, 1]
    assert set(added["block"]) == {OPTIMISATION_BLOCK}
    # the stand-in's FMEP is 1e5 * land width * load * viscosity scale: the rows are these designs'
    np.testing.assert_allclose(sorted(added["fmep_total"]), sorted(r["fmep_total"] for r in rows), rtol=0)
    again = add_designs(tmp_path / "store", candidates, workers=1, **options)  # a rerun simulates nothing
    assert [r["id"] for r in again] == [r["id"] for r in rows]
    assert len(load_dataset(tmp_path / "store").designs) == 6
    with pytest.raises(ValueError, match="source"):
        add_designs(tmp_path / "store", candidates, source="guess", **options)


def test_a_solver_pool_serves_many_batches_and_recovers_from_a_crash(tmp_path, monkeypatch):
    """One pool for several add_designs calls (the loop's rounds): the same rows as a pool per call,
    its processes reused, and a crash in one batch replaces the pool for the next."""
    from dataset.runner import SolverPool, add_designs

    options = {"simulate": standin_simulate, "prepare": None, "progress": False}
    for name in ("own", "shared"):
        generate(tmp_path / name, n=4, seed=1, workers=1, **options)
    sampled = load_dataset(tmp_path / "own").designs
    paths = list(default_design_space().paths)
    batches = [sampled[paths].to_numpy()[:2] * (1.0 + 0.01 * k) for k in (1, 2)]
    own = [add_designs(tmp_path / "own", batch, workers=2, **options) for batch in batches]
    # One design of the third batch crashes its process: a load above any other batch's.
    load = paths.index("ring.expander_load")
    doomed = batches[1].copy()
    doomed[0, load] = 1.2 * max(b[:, load].max() for b in batches)
    monkeypatch.setenv("STANDIN_CRASH_ABOVE", str(1.1 * float(max(b[:, load].max() for b in batches))))
    with SolverPool(2) as pool:  # its processes inherit the variable
        shared = [add_designs(tmp_path / "shared", batches[0], pool=pool, **options)]
        executor = pool.executor(pool._cache_dir)
        shared.append(add_designs(tmp_path / "shared", batches[1], pool=pool, **options))
        assert pool.executor(pool._cache_dir) is executor  # the same processes served both batches
        crashed = add_designs(tmp_path / "shared", doomed, pool=pool, simulate=crashing_simulate, prepare=None,
                              progress=False)  # fmt: skip
        assert crashed[0]["status"] == "crashed"
        assert crashed[1]["status"] != "crashed"  # the stand-in's own verdict on the other design
        after = add_designs(tmp_path / "shared", batches[0] * 1.03, pool=pool, **options)
        assert all(r["status"] != "crashed" for r in after)  # the new pool ran them
    for mine, theirs in zip(own, shared, strict=True):
        assert [r["id"] for r in mine] == [r["id"] for r in theirs]
        assert [r["fmep_total"] for r in mine] == [r["fmep_total"] for r in theirs]
