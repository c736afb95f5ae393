"""What the compiled kernels cost a fresh environment: the first solve with an empty compile cache,
then the first solve of a second process that finds the cache; prints JSON.

Each measurement is a new process (one BLAS thread) that imports the solver and runs
`simulate_cycle` on the default case twice: the first run pays the imports and the compilation
(or the loading of the cached machine code), the second is the steady cost. numba's cache
goes to a fresh temporary folder (NUMBA_CACHE_DIR), so the first process compiles everything;
the surface tables and the section model come from the project's cache, filled untimed first.
"""

from __future__ import annotations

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
import json, time
started = time.perf_counter()
from hifi_solver import default_case, simulate_cycle
case = default_case()
imported = time.perf_counter()
first = simulate_cycle(case)
solved = time.perf_counter()
second = simulate_cycle(case)
print(json.dumps({"import_seconds": imported - started, "first_solve_seconds": solved - imported,
                  "second_solve_seconds": time.perf_counter() - solved,
                  "converged": first.converged and second.converged}))
"""


def _run(environment: dict[str, str]) -> dict:
    started = time.perf_counter()
    completed = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True, env=environment,
                               check=False)  # fmt: skip
    if completed.returncode != 0:
        raise SystemExit(f"the measurement failed:\n{completed.stderr[-3000:]}")
    return {**json.loads(completed.stdout.strip().splitlines()[-1]), "process_seconds": time.perf_counter() - started}


def main() -> None:
    base = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    base.setdefault("TLOCR_CACHE_DIR", str(REPOSITORY / ".cache" / "tlocr"))
    with tempfile.TemporaryDirectory() as folder:
        environment = {**base, "NUMBA_CACHE_DIR": folder}
        _run(environment)  # fills the surface and section caches (and compiles) untimed
        shutil.rmtree(folder)  # an empty compile cache again
        cold = _run(environment)
        warm = _run(environment)
    print(json.dumps({
        "benchmark": "compile",
        "empty_cache": cold,
        "warm_cache": warm,
        "compile_seconds": cold["first_solve_seconds"] - cold["second_solve_seconds"],
        "cache_load_seconds": warm["first_solve_seconds"] - warm["second_solve_seconds"],
    }))  # fmt: skip


if __name__ == "__main__":
    main()
