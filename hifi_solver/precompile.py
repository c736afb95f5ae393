"""Compile the solver's kernels into numba's cache now: ``python -m hifi_solver.precompile``.

`make install` runs it once, as an installer byte-compiles Python files, so that the first
`tlocr simulate` loads machine code (about 1 s) instead of compiling it (about 30 s on 2
cores, benchmarks/bench_compile.py). It solves the default case for one cycle after the
start-up period (:func:`hifi_solver.dynamics.cycle.prepare`), which compiles exactly what any solve
compiles; the default surface tables come from the package (hifi_solver/tables) and the
section model goes to a temporary cache, removed afterwards: only numba's cache is left
(hifi_solver/__pycache__, numba's user cache where that is read-only, or NUMBA_CACHE_DIR).
With the cache already filled it only loads, in about a second.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time


def main() -> int:
    from hifi_solver import default_case
    from hifi_solver.dynamics.coupled import _step
    from hifi_solver.dynamics.cycle import prepare

    started = time.perf_counter()
    previous = os.environ.get("TLOCR_CACHE_DIR")
    with tempfile.TemporaryDirectory() as folder:
        os.environ["TLOCR_CACHE_DIR"] = folder
        try:
            prepare(default_case())
        finally:
            if previous is None:
                os.environ.pop("TLOCR_CACHE_DIR", None)
            else:
                os.environ["TLOCR_CACHE_DIR"] = previous
    seconds = time.perf_counter() - started
    sys.stderr.write(f"the solver's kernels are compiled in {_step._cache.cache_path} ({seconds:.0f} s)\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
