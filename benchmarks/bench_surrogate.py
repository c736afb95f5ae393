"""Surrogate query speed: one design in process, batched designs per second, `tlocr query` end to end.

Targets: one design under 5 ms in process and at least 1e5 designs per second in batches (issue
8); `tlocr query` of one design in at most 0.3 s end to end, median of 5 runs, through the
registry's champion and through a local folder (issue 21), with the import profile of a query.
The model is `--model DIR` (a saved surrogate, e.g. results/train/surrogate from `tlocr train`),
else one trained here on a synthetic store of the default space with the default
hyperparameters (the query cost depends on the ensemble's shape, not on what it learned); the
end-to-end figures need the latter (a registry). ``--shape MEMBERS WIDTH DEPTH`` gives the scalar
ensemble that shape (untrained weights) to time the largest one the HPO space allows. Prints one
JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _command_environment(scratch: Path) -> dict[str, str]:
    """The environment of the timed `tlocr query` runs: a scratch cache, and bytecode written as
    an installed command writes it on its first run (the untimed warm-up here). Without
    PYTHONDONTWRITEBYTECODE dropped, a shell that sets it would time the compilation of the
    project's modules on every run: 0.37 s against 0.28 s for the 10 000-design model
    (docs/benchmarks/surrogate before and after), a figure of the shell, not of the command."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    return env | {"TLOCR_CACHE_DIR": str(scratch / "cache")}


def _median_seconds(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return float(np.median(times))


REPEATS = 5  # end-to-end runs of `tlocr query` a median is taken of (issue 21)
# Libraries the query path must not import (issue 21): each costs a large share of the budget.
HEAVY = ("mlflow", "pandas", "scipy", "torch", "sqlalchemy", "sklearn")


def _command_seconds(command: list[str], env: dict[str, str]) -> float:
    started = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True, check=False, env=env)
    seconds = time.perf_counter() - started
    if result.returncode != 0:
        raise SystemExit(f"tlocr query failed: {result.stderr.strip()}")
    return seconds


def _import_profile(command: list[str], env: dict[str, str]) -> dict[str, object]:
    """Python's -X importtime of one query: the slowest top-level imports [ms] and the heavy
    libraries among all imports (none expected)."""
    result = subprocess.run([sys.executable, "-X", "importtime", "-m", "pipelines.cli", *command[1:]],
                            capture_output=True, text=True, check=True, env=env)  # fmt: skip
    top, imported = {}, set()
    for line in result.stderr.splitlines():
        if not line.startswith("import time:") or "|" not in line:
            continue
        _, cumulative, name = line[len("import time:") :].split("|")
        if not cumulative.strip().isdigit():
            continue  # the header
        imported.add(name.strip().split(".")[0])
        if not name.startswith("  "):  # a top-level import of the command itself
            top[name.strip()] = int(cumulative) / 1e3
    slowest = dict(sorted(top.items(), key=lambda item: -item[1])[:6])
    return {"slowest_top_level_ms": slowest, "heavy_imported": sorted(imported & set(HEAVY))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", help="a saved surrogate directory (default: train one on synthetic data)")
    parser.add_argument("--batch", type=int, default=100_000, help="designs per batched call")
    parser.add_argument("--shape", type=int, nargs=3, metavar=("MEMBERS", "WIDTH", "DEPTH"),
                        help="time a scalar ensemble of this shape (untrained weights) instead")  # fmt: skip
    args = parser.parse_args()
    # the per-core figure (a query server runs one model per core): numpy's BLAS on one thread
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)

    from dataset.design_space import default_design_space
    from surrogate.predictor import Surrogate

    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        if args.model:
            model_dir = Path(args.model)
            tracking = None
        else:
            from pipelines.cli import main as tlocr
            from surrogate.testing import write_synthetic_store

            write_synthetic_store(scratch / "store", 300, seed=0)
            tracking = f"sqlite:///{scratch / 'mlflow.db'}"
            with contextlib.redirect_stdout(sys.stderr):  # stdout holds this benchmark's one JSON object
                code = tlocr(["train", "--data", str(scratch / "store"), "--hpo-trials", "0", "--no-baseline",
                              "--device", "cpu", "--max-epochs", "30", "--out", str(scratch / "train"),
                              "--tracking-uri", tracking, "--json"])  # fmt: skip
            if code != 0:
                raise SystemExit(f"training the benchmark model failed with exit {code}")
            model_dir = scratch / "train" / "surrogate"
        surrogate = Surrogate.load(model_dir)
        if args.shape:
            from dataclasses import replace

            from surrogate.model import EnsembleConfig, MLPEnsemble
            from surrogate.predictor import EnsembleWeights

            members, width, depth = args.shape
            shape = EnsembleConfig(surrogate.space.dimension, len(surrogate.scalar_names), members, width, depth)
            surrogate = replace(surrogate, scalar_ensemble=EnsembleWeights.from_module(MLPEnsemble(shape)))
        space = default_design_space()
        rng = np.random.default_rng(0)
        one = space.values(rng.uniform(size=(1, space.dimension)))
        batch = space.values(rng.uniform(size=(args.batch, space.dimension)))
        surrogate.predict(one)  # warm-up: first calls allocate
        load = _median_seconds(lambda: Surrogate.load(model_dir), 15)  # what every `tlocr query` pays
        single = _median_seconds(lambda: surrogate.predict(one), 200)
        single_curves = _median_seconds(lambda: surrogate.predict(one, curves=True), 50)
        batched = _median_seconds(lambda: surrogate.predict(batch), 5)

        end_to_end = None
        if tracking is None:  # a given model folder: the folder query alone (no registry here)
            design = [f"{v.path}={v.default!r}" for v in space.variables]
            folder = [str(Path(sys.executable).with_name("tlocr")), "query", *design, "--json", "--model",
                      str(model_dir)]  # fmt: skip
            env = _command_environment(scratch)
            _command_seconds(folder, env)  # the first run pays the page cache
            end_to_end = {"folder_median_seconds": _median_seconds(lambda: _command_seconds(folder, env), REPEATS),
                          "repeats": REPEATS}  # fmt: skip
        else:
            design = [f"{v.path}={v.default!r}" for v in space.variables]
            tlocr_command = [str(Path(sys.executable).with_name("tlocr")), "query", *design, "--json"]
            champion = [*tlocr_command, "--tracking-uri", tracking]
            folder = [*tlocr_command, "--model", str(model_dir)]
            env = _command_environment(scratch)
            end_to_end = {
                "champion_first_seconds": _command_seconds(champion, env),  # resolves and caches the weights
                "champion_median_seconds": _median_seconds(lambda: _command_seconds(champion, env), REPEATS),
                "folder_median_seconds": _median_seconds(lambda: _command_seconds(folder, env), REPEATS),
                "repeats": REPEATS,
                "import_profile": _import_profile(champion, env),
            }
    weights = surrogate.scalar_ensemble.weights
    print(json.dumps({
        "benchmark": "surrogate_query",
        "ensemble": {"members": weights[0].shape[0], "width": weights[0].shape[2], "depth": len(weights) - 1,
                     "outputs": weights[-1].shape[2] // 2},
        "load_ms": 1e3 * load,
        "single_design_ms": 1e3 * single,
        "single_design_with_curves_ms": 1e3 * single_curves,
        "batch": args.batch,
        "designs_per_second": args.batch / batched,
        "tlocr_query": end_to_end,
        "targets": {"single_design_ms": 5.0, "designs_per_second": 1e5, "tlocr_query_seconds": 0.3},
        "threads": 1,
    }))  # fmt: skip


if __name__ == "__main__":
    main()
