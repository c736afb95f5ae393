"""Robustness of the cycle solver over the default design space (docs/model.md 3.11); prints JSON.

Runs ``--n`` designs drawn by a seeded Latin hypercube in ``--workers`` processes, no per-design
tuning, and reports the share that converged to a periodic cycle (target at least 99 % of 200)
with every failure's reason.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed

from scipy.stats import qmc

from dataset.design_space import default_design_space
from hifi_solver import simulate_cycle


def _run(values: list[float]) -> dict:
    space = default_design_space()
    case = space.case(values)
    result = simulate_cycle(case)
    summary = result.summary()
    return {
        "values": dict(zip(space.paths, values, strict=True)),
        "converged": result.converged,
        "reason": result.reason,
        "wall_time": summary["wall_time"],
        "fmep_total": summary.get("fmep_total"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    space = default_design_space()
    sampler = qmc.LatinHypercube(d=space.dimension, rng=args.seed, optimization="random-cd")
    points = space.values(sampler.random(args.n))
    start = time.perf_counter()
    runs = []
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = [pool.submit(_run, list(map(float, row))) for row in points]
        for done, future in enumerate(as_completed(futures), 1):
            runs.append(future.result())
            status = "ok" if runs[-1]["converged"] else "FAILED: " + runs[-1]["reason"]
            print(f"[{done}/{args.n}] {runs[-1]['wall_time']:.1f} s {status}", file=sys.stderr, flush=True)
    failures = [run for run in runs if not run["converged"]]
    print(json.dumps({
        "benchmark": "robustness",
        "designs": args.n,
        "seed": args.seed,
        "converged": args.n - len(failures),
        "rate": (args.n - len(failures)) / args.n,
        "target_rate": 0.99,
        "seconds": time.perf_counter() - start,
        "median_design_seconds": sorted(run["wall_time"] for run in runs)[len(runs) // 2],
        "failures": failures,
    }))  # fmt: skip


if __name__ == "__main__":
    main()
