"""Dataset generation throughput (docs/model.md 5): designs per hour on local processes; prints JSON.

A fresh store of ``--n`` (default 40) Latin hypercube designs of the default space (docs/model.md 3.11)
at the default resolution, ``--workers`` (default 2) solver processes, no MLflow. The surface
tables are built (or loaded from the cache) once before the designs fan out and timed apart.
Reports designs per hour (target at least 15 000 on 2 cores, with the compiled solver), the
median and 95th percentile of the time per design, and the failure rate with the reasons. Each
design's finite-element section model (about a fifth of a cycle) comes from the cache when an earlier run
built it: a fresh ``TLOCR_CACHE_DIR`` measures those builds too.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from dataset.runner import generate, prepare_tables
from dataset.store import load_dataset
from hifi_solver import default_case


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", help="store directory (default: a fresh temporary one, removed after)")
    args = parser.parse_args()
    started = time.perf_counter()
    prepare_tables(default_case())
    table_seconds = time.perf_counter() - started
    with tempfile.TemporaryDirectory() as folder:
        out = Path(args.out) if args.out else Path(folder) / "dataset"
        run = generate(out, n=args.n, seed=args.seed, workers=args.workers, prepare=None, progress=False)
        designs = load_dataset(out, curves=False).designs
    seconds = np.array(run.design_seconds)
    failures = designs[designs["status"] != "ok"]
    print(json.dumps({
        "benchmark": "dataset",
        "designs": run.simulated,
        "workers": args.workers,
        "seed": args.seed,
        "table_seconds": table_seconds,
        "generation_seconds": run.seconds,
        "designs_per_hour": 3600 * run.simulated / run.seconds,
        "target_designs_per_hour": 15000,
        "median_design_seconds": float(np.nanmedian(seconds)),  # NaN: a design lost with its process
        "p95_design_seconds": float(np.nanpercentile(seconds, 95)),
        "failure_rate": len(failures) / len(designs),
        "counts": run.counts,
        "discrepancy": run.discrepancy,
        "failures": [{"status": s, "reason": r} for s, r in zip(failures["status"], failures["reason"], strict=True)],
    }))  # fmt: skip


if __name__ == "__main__":
    main()
