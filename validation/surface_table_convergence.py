"""How the default case moves with the size of its rough-surface tables (issue 17, item 2).

For each count of ``surface.separations`` this builds the liner's contact and flow tables and the
groove's contact table (timed), solves the default cycle, and prints one JSON object: per count
the build times and five figures (fmep_total, fmep_boundary, fmep_viscous [Pa], moft_min_upper,
moft_min_lower [m]), and per doubling of the count (n -> 2n, both run) the relative change of
each figure in percent.

Each count is solved twice: at the case's numerics ("default") and at the tenfold tighter solver
tolerances of `make validate-surrogate`'s noise run ("tight": Newton 1e-7, step 5e-3, periodicity
1e-4). The MOFT minima are the smallest step samples, so at the default step tolerance a change
of tables that redraws the step grid moves them by the time error of that sampling (several
0.01 %), which is not the tables' error; the tight run shows the tables' own part.

Tables are built in a fresh temporary cache unless ``--cache-dir`` is given (then counts already
cached there are loaded, and their times say so: ``built`` false).

Usage: ``python validation/surface_table_convergence.py [--counts 40 80 160] [--json FILE]
[--cache-dir DIR]`` (default counts: 40, 80, 160 and the case default and its double).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

FIGURES = ("fmep_total", "fmep_boundary", "fmep_viscous", "moft_min_upper", "moft_min_lower")
# The noise-floor tolerances of the Makefile's TIGHT (validate-surrogate's noise-20-tight run).
TIGHT = {"numerics.newton_tolerance": 1e-7, "numerics.step_tolerance": 5e-3, "numerics.periodicity_tolerance": 1e-4}


def _tables_on_disk() -> int:
    from hifi_solver.disk_cache import cache_dir

    return len(list(cache_dir().glob("surface-tables-*.npz")))


def run_count(count: int, case: Any = None) -> dict[str, Any]:
    """Build (or load) the tables of ``case`` (default: the default case) at ``count`` separations,
    timed, and solve its cycle at the case's and at the tight tolerances."""
    from hifi_solver import default_case, simulate_cycle
    from hifi_solver.surface.mixed import case_surface, groove_contact, mixed_lubrication

    case = (case if case is not None else default_case()).replace(**{"surface.separations": count})
    case_surface(case)  # the heights are not part of the tables' cost
    row: dict[str, Any] = {}
    for name, build in (("liner", mixed_lubrication), ("groove", groove_contact)):
        before = _tables_on_disk()
        start = time.perf_counter()
        build(case)
        row[f"{name}_tables_s"] = time.perf_counter() - start
        row[f"{name}_built"] = _tables_on_disk() > before
    for label, solved in (("default", case), ("tight", case.replace(**TIGHT))):
        result = simulate_cycle(solved)
        if not result.converged:
            raise RuntimeError(f"{count} separations, {label} tolerances: the cycle did not converge ({result.reason})")
        summary = result.summary()
        row[label] = {name: float(summary[name]) for name in FIGURES}
    return row


def convergence(counts: Sequence[int], case: Any = None) -> dict[str, Any]:
    """The study: ``runs`` per count (:func:`run_count`), ``change_percent`` per doubling "n->2n"
    ({"default": {figure: %}, "tight": {...}}), in the current cache directory."""
    counts = sorted({int(n) for n in counts})
    runs = {}
    for count in counts:
        runs[count] = run_count(count, case)
        print(f"{count} separations: {json.dumps(runs[count])}", file=sys.stderr, flush=True)
    changes = {}
    for count in counts:
        if 2 * count in runs:
            coarse, fine = runs[count], runs[2 * count]
            changes[f"{count}->{2 * count}"] = {
                label: {name: 100 * (fine[label][name] / coarse[label][name] - 1) for name in FIGURES}
                for label in ("default", "tight")
            }
    return {"counts": counts, "runs": {str(n): row for n, row in runs.items()}, "change_percent": changes}


def main(argv: Sequence[str] | None = None) -> int:
    from hifi_solver import SOLVER_VERSION, default_case

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--counts", type=int, nargs="+", help="table sizes (default 40 80 160, the default, twice it)")
    parser.add_argument("--json", type=Path, help="also write the JSON here")
    parser.add_argument("--cache-dir", type=Path, help="table cache to use (default: a fresh temporary one)")
    args = parser.parse_args(argv)
    default = default_case().surface.separations
    counts = args.counts or [40, 80, 160, default, 2 * default]
    with tempfile.TemporaryDirectory(prefix="tlocr-table-convergence-") as fresh:
        os.environ["TLOCR_CACHE_DIR"] = str(args.cache_dir or fresh)
        study = convergence(counts)
    study = {"solver_version": SOLVER_VERSION, "default_separations": default, **study}
    text = json.dumps(study, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
