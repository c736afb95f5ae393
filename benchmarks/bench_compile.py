"""What the compiled kernels cost a fresh environment: the first solve with an empty compile cache,
then the first solve of a second process that finds the cache; prints JSON.

    python benchmarks/bench_compile.py [--first-run]

Each measurement is a new process (one BLAS thread) that imports the solver and runs
`simulate_cycle` on the default case twice: the first run pays the imports and the compilation
(or the loading of the cached machine code), the second is the steady cost. numba's cache
goes to a fresh temporary folder (NUMBA_CACHE_DIR), so the first process compiles everything;
the surface tables and the section model come from the project's cache, filled untimed first.

Reported besides the times: every compiled function of hifi_solver with the signatures a default
solve compiled for it (``signatures``: each one is a separate compilation, and those of a
function that other compiled code calls are compiled again inside each caller), and their total.
``--first-run`` also times `tlocr simulate` of the default case in a new process with every
cache empty (numba's and the project's, in temporary folders): what a newcomer waits for.

The machine this was written on has 2 cores shared with other work: the times are noisy (a few
seconds on a minute); the signature counts are exact.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent

_CHILD = """
import json, sys, time
started = time.perf_counter()
from hifi_solver import default_case, simulate_cycle
case = default_case()
imported = time.perf_counter()
first = simulate_cycle(case)
solved = time.perf_counter()
second = simulate_cycle(case)
steady = time.perf_counter() - solved
from numba.core.registry import CPUDispatcher
signatures = {}
for name, module in sorted(sys.modules.items()):
    if not name.startswith("hifi_solver"):
        continue
    for attribute, value in sorted(vars(module).items()):
        if isinstance(value, CPUDispatcher) and value.__module__ == name:
            signatures[f"{name}.{attribute}"] = [str(signature) for signature in value.signatures]
print(json.dumps({"import_seconds": imported - started, "first_solve_seconds": solved - imported,
                  "second_solve_seconds": steady, "converged": first.converged and second.converged,
                  "signatures": signatures}))
"""


def _run(environment: dict[str, str]) -> dict:
    started = time.perf_counter()
    completed = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True, env=environment,
                               check=False, cwd=REPOSITORY)  # fmt: skip
    if completed.returncode != 0:
        raise SystemExit(f"the measurement failed:\n{completed.stderr[-3000:]}")
    return {**json.loads(completed.stdout.strip().splitlines()[-1]), "process_seconds": time.perf_counter() - started}


def _first_run(base: dict[str, str]) -> dict:
    """`tlocr simulate` of the default case with numba's cache and the project's cache both empty."""
    with tempfile.TemporaryDirectory() as folder:
        environment = {**base, "NUMBA_CACHE_DIR": str(Path(folder) / "numba"),
                       "TLOCR_CACHE_DIR": str(Path(folder) / "tlocr")}  # fmt: skip
        command = [str(Path(sys.executable).with_name("tlocr")), "simulate", "--out", str(Path(folder) / "out")]
        started = time.perf_counter()
        completed = subprocess.run(command, capture_output=True, text=True, env=environment, check=False,
                                   cwd=folder)  # fmt: skip
        seconds = time.perf_counter() - started
    if completed.returncode != 0:
        raise SystemExit(f"tlocr simulate failed:\n{completed.stderr[-3000:]}")
    return {"seconds": seconds, "stderr": completed.stderr.strip().splitlines()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--first-run", action="store_true", help="also time a first `tlocr simulate`, caches empty")
    options = parser.parse_args()
    base = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    base.setdefault("TLOCR_CACHE_DIR", str(REPOSITORY / ".cache" / "tlocr"))
    with tempfile.TemporaryDirectory() as folder:
        environment = {**base, "NUMBA_CACHE_DIR": folder}
        _run(environment)  # fills the surface and section caches (and compiles) untimed
        shutil.rmtree(folder)  # an empty compile cache again
        cold = _run(environment)
        warm = _run(environment)
    signatures = cold.pop("signatures")
    warm.pop("signatures")
    report = {
        "benchmark": "compile",
        "empty_cache": cold,
        "warm_cache": warm,
        "compile_seconds": cold["first_solve_seconds"] - cold["second_solve_seconds"],
        "cache_load_seconds": warm["first_solve_seconds"] - warm["second_solve_seconds"],
        "compiled_functions": sum(1 for listed in signatures.values() if listed),
        "signatures_total": sum(len(listed) for listed in signatures.values()),
        "signatures": {name: listed for name, listed in signatures.items() if listed},
    }
    if options.first_run:
        report["first_run"] = _first_run(base)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
