"""The same seeds give the same datasets, models and best design whatever the thread settings (issue 17).

Two kinds of tests. The fast ones hold each stage whose bits depended on the thread count to
the same result on 1 and on 2 threads, at sizes where the old code differed: the ensemble's
forward pass over a few hundred rows (float32 BLAS products), the surrogate fit (the PCA's SVD
of the curves, the calibration's products) and the ensemble training (torch's reductions over
more than its grain size). They need two cores to run a second thread; with one they are
skipped. The slow one runs the small demo twice in subprocesses, once on one thread everywhere
and one solver process, once on two threads and two processes, and compares what it stored.

Every comparison is exact (bitwise): the promise is the same numbers, not close ones.
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from threadpoolctl import threadpool_limits

from surrogate.predictor import EnsembleWeights
from tests.support import REPOSITORY

ROOT = REPOSITORY

needs_two_cores = pytest.mark.skipif(
    len(os.sched_getaffinity(0)) < 2, reason="needs two cores: a BLAS or torch runs one thread on one core"
)


class _Threads:
    """BLAS/OpenMP pools and torch's intra-op pool at ``count`` threads inside the block."""

    def __init__(self, count: int) -> None:
        self.count = count

    def __enter__(self) -> None:
        self.previous = torch.get_num_threads()
        self.limits = threadpool_limits(limits=self.count)
        torch.set_num_threads(self.count)

    def __exit__(self, *exc_info: object) -> None:
        torch.set_num_threads(self.previous)
        self.limits.restore_original_limits()


def _ensemble(inputs: int, outputs: int, seed: int) -> EnsembleWeights:
    """Random weights shaped like a trained ensemble's (10 members, two hidden layers of 64)."""
    rng = np.random.default_rng(seed)
    sizes = [inputs, 64, 64, 2 * outputs]
    layers = list(itertools.pairwise(sizes))
    weights = tuple((rng.standard_normal((10, a, b)) / np.sqrt(a)).astype(np.float32) for a, b in layers)
    biases = tuple(rng.standard_normal((10, 1, b)).astype(np.float32) for _, b in layers)
    return EnsembleWeights(weights, biases)


@needs_two_cores
def test_ensemble_predictions_do_not_depend_on_blas_threads():
    """1000 rows: numpy's float32 products of (200 or more, 64) by (64, 64) came out with other
    last bits on 2 threads."""
    ensemble = _ensemble(9, 10, seed=0)
    x = np.random.default_rng(1).uniform(-1, 1, (1000, 9))
    with _Threads(1):
        one = ensemble.predict(x)
    with _Threads(2):
        two = ensemble.predict(x)
    for a, b in zip(one, two, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.fixture(scope="module")
def synthetic_data(tmp_path_factory):
    from surrogate.building import prepare_data
    from surrogate.testing import write_synthetic_store

    # 120 designs, as `make demo` has, and 361-point curves: the PCA's SVD of the 70-odd train
    # rows gave other bits on 2 BLAS threads than on 1 (as that of the demo's 721-point curves does).
    store = tmp_path_factory.mktemp("reproducible") / "synthetic"
    return prepare_data(write_synthetic_store(store, 120, seed=3, noise=0.01, points=361))


@needs_two_cores
def test_surrogate_fit_does_not_depend_on_threads(synthetic_data, tmp_path):
    """The saved surrogate (weights, PCA bases, transforms, sigma scales) byte for byte, and the histories."""
    from surrogate.building import SurrogateConfig, fit_surrogate
    from surrogate.ensemble_training import TrainConfig

    short = TrainConfig(max_epochs=3, device="cpu")  # the bases and the first epochs are what differed
    fits = {}
    for count in (1, 2):
        with _Threads(count):
            fits[count] = fit_surrogate(synthetic_data, SurrogateConfig(scalar=short, curve=short))
        fits[count].surrogate.save(tmp_path / str(count))
    for name in ("ensembles.npz", "surrogate.json"):
        assert (tmp_path / "1" / name).read_bytes() == (tmp_path / "2" / name).read_bytes(), name
    for kind in ("scalar_history", "curve_history"):
        assert getattr(fits[1], kind) == getattr(fits[2], kind), kind


@needs_two_cores
def test_ensemble_training_does_not_depend_on_torch_threads():
    """Many outputs (as with ``--curves direct``): torch's reductions of the validation losses run
    in parallel above 32768 elements and added in another order on 2 threads."""
    from surrogate.ensemble_training import TrainConfig, fit_ensemble

    rng = np.random.default_rng(2)
    x, xv = rng.uniform(-1, 1, (64, 9)), rng.uniform(-1, 1, (100, 9))
    mix = rng.standard_normal((9, 720))
    y, yv = np.tanh(x @ mix), np.tanh(xv @ mix)
    config = TrainConfig(max_epochs=4, device="cpu")
    results = {}
    for count in (1, 2):
        with _Threads(count):
            model, history = fit_ensemble(x, y, xv, yv, config)
        results[count] = (model.cpu_state(), history)
    assert results[1][1] == results[2][1]
    for name, tensor in results[1][0].items():
        assert torch.equal(tensor, results[2][0][name]), name


# -- the demo, twice ------------------------------------------------------------------------------

# 30 designs: the fewest of the default Latin hypercube (seed 0) whose splits all have the two
# rows a fit needs (24 leave one calibration row). 6 solver runs: three rounds of the loop.
DEMO = ["--designs", "30", "--budget", "6"]
# Two threads first: its two solver processes build the section models in the (session's) cache
# in half the time; the one-thread run then loads them.
SETTINGS = {
    "two threads": {"threads": "2", "workers": "2"},
    "one thread": {"threads": "1", "workers": "1"},
}
# What differs between two runs by design: where they ran and when (see each use).
RUN_DEPENDENT = ("run_id", "out", "timings")


def _run_demo(out: Path, threads: str, workers: str) -> float:
    """Seconds the demo took; its cache is the session's (conftest), so the second run loads the
    surface tables and section models the first built."""
    env = dict(os.environ)
    for variable in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[variable] = threads  # torch takes its intra-op thread count from OMP_NUM_THREADS
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pipelines.demo", "--out", str(out), "--workers", workers, *DEMO],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    return time.perf_counter() - started


def _stored_rows(data: Path):
    from dataset.store import TIMING_COLUMNS, load_dataset

    dataset = load_dataset(data)
    # Timing columns say where and how long a design ran, which differs by design.
    return dataset.designs.drop(columns=list(TIMING_COLUMNS)), dataset.curves


def _bitwise_equal(a: np.ndarray, b: np.ndarray) -> bool:
    """Same dtype and values; floats by their bits, so that NaN equals NaN and -0.0 differs from 0.0."""
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    return np.array_equal(a.view(np.int64), b.view(np.int64)) if a.dtype == np.float64 else np.array_equal(a, b)


def _without(record: dict, keys: tuple[str, ...]) -> dict:
    return {k: v for k, v in record.items() if k not in keys}


@pytest.mark.slow
@needs_two_cores
def test_small_demo_is_the_same_on_one_and_two_threads(tmp_path, report):
    """report.md word for word; the stored dataset (every design column, scalar and curve, bitwise);
    each trained surrogate's files byte for byte; the loop record and the training evaluation less
    their run id, output path and timings; the Sobol tables."""
    seconds = {name: _run_demo(tmp_path / name.replace(" ", "-"), **values) for name, values in SETTINGS.items()}
    for name, value in seconds.items():
        report(f"small demo on {name}", value, "s")
    first, second = (tmp_path / name.replace(" ", "-") for name in SETTINGS)

    assert (first / "optimize" / "report.md").read_text() == (second / "optimize" / "report.md").read_text()

    rows, curves = _stored_rows(first / "data")
    other_rows, other_curves = _stored_rows(second / "data")
    assert rows["status"].eq("ok").all(), rows["reason"].tolist()
    assert list(rows.columns) == list(other_rows.columns)
    for column in rows.columns:
        assert _bitwise_equal(rows[column].to_numpy(), other_rows[column].to_numpy()), column
    assert set(curves) == set(other_curves)
    for name, values in curves.items():
        assert _bitwise_equal(values, other_curves[name]), name

    models = sorted(path.relative_to(first) for path in first.glob("**/train/surrogate"))
    assert len(models) == 1  # the demo's model
    for model in models:
        for name in ("ensembles.npz", "surrogate.json"):
            assert (first / model / name).read_bytes() == (second / model / name).read_bytes(), model / name

    record, other = (json.loads((run / "optimize" / "loop.json").read_text()) for run in (first, second))
    # The settings name the dataset's folder, which is each run's own.
    assert _without(record["settings"], ("data",)) == _without(other["settings"], ("data",))
    assert _without(record, ("run_id", "settings")) == _without(other, ("run_id", "settings"))
    for evaluation in sorted(path.relative_to(first) for path in first.glob("**/train/evaluation.json")):
        a, b = (json.loads((run / evaluation).read_text()) for run in (first, second))
        assert _without(a, (*RUN_DEPENDENT, "dataset")) == _without(b, (*RUN_DEPENDENT, "dataset")), evaluation
        assert a["dataset"]["digest"] == b["dataset"]["digest"]
    saved = sorted(path.name for path in (first / "optimize" / "model").iterdir())  # the loop's last model
    assert saved == ["region_gp.json", "region_gp.pt"]
    for name in saved:
        assert (first / "optimize" / "model" / name).read_bytes() == (second / "optimize" / "model" / name).read_bytes()
    for table in ("sobol_fmep_total.csv", "sobol_oil_left_downstroke.csv"):
        assert (first / "optimize" / table).read_bytes() == (second / "optimize" / table).read_bytes(), table
