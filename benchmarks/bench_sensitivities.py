"""The cost of a new design's sensitivities: the run's tangent against a plain solve and against
finite differences; prints JSON.

    python benchmarks/bench_sensitivities.py [--designs 4] [--rounds 2] [--out FILE]

Each round runs in a child process (one core, one BLAS thread) on ``--designs`` Latin hypercube
designs of the default space (seed 1), each a new design for every method: each measurement
points ``TLOCR_CACHE_DIR`` at a fresh folder, so every design builds its finite element section
model, as a design of a dataset or an optimisation does (the compiled kernels and the shipped
surface tables are loaded before the clock starts, on the default design). Process time per
design of:

- ``plain``: ``simulate_cycle(case)``;
- ``tangent``: ``simulate_cycle(case, sensitivities=paths)``, the eleven variables of the space;
- ``forward`` and ``central``: ``finite_difference_sensitivities(case, paths, scheme=...)``.

The methods of a design run one after the other, their order turning with the design and the
round, so that a method's time and the plain solve's it is divided by are seconds apart: this VM
has slow spells in which everything runs up to twice slower, which a method measured in a child
of its own, minutes from the plain solve's, reads as a change of cost. A method's cost is the
median over the designs of its time over the plain solve's of the same design and round, the
median over the ``--rounds`` rounds. Target (issue 30): the tangent at most 2.5 times a plain
solve (stretch 1.5); differences cost about 23 (central).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

METHODS = ("plain", "tangent", "forward", "central")
TARGET_RATIO = 2.5


def _child(job: dict) -> dict:
    from dataset.design_space import default_design_space
    from dataset.sampling import latin_hypercube
    from hifi_solver import default_case, simulate_cycle
    from hifi_solver.dynamics.sensitivity import finite_difference_sensitivities

    space = default_design_space()
    paths = list(space.paths)
    base = default_case()
    simulate_cycle(base, sensitivities=paths)  # loads the kernels (the tangent's too) and the tables
    designs = space.values(latin_hypercube(space.dimension, job["designs"], seed=1))
    seconds = {method: [] for method in METHODS}
    figures = {method: [] for method in METHODS}
    for index, values in enumerate(designs):
        case = base.replace(**{path: float(value) for path, value in zip(paths, values, strict=True)})
        turn = (job["round"] + index) % len(METHODS)
        for method in METHODS[turn:] + METHODS[:turn]:
            os.environ["TLOCR_CACHE_DIR"] = tempfile.mkdtemp(dir=job["cache"])  # a new design again
            started = time.process_time()
            if method == "plain":
                result = simulate_cycle(case)
                found = {"converged": result.converged}
            elif method == "tangent":
                result = simulate_cycle(case, sensitivities=paths)
                found = {"converged": result.converged, "failures": len(result.sensitivities.failures)}
            else:
                sensitivities = finite_difference_sensitivities(case, paths, scheme=method)
                found = {"converged": True, "failures": len(sensitivities.failures)}
            seconds[method].append(time.process_time() - started)
            figures[method].append(found)
    return {"seconds": seconds, "figures": figures}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--designs", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(_child(json.loads(sys.stdin.read()))))
        return {}
    from dataset.store import git_commit
    from hifi_solver import SOLVER_VERSION
    from hifi_solver.files import write_atomic

    environment = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    runs: dict[str, list[list[float]]] = {method: [] for method in METHODS}
    started = time.perf_counter()
    for round_index in range(args.rounds):
        with tempfile.TemporaryDirectory() as cache:
            job = json.dumps({"designs": args.designs, "round": round_index, "cache": cache})
            child_environment = {**environment, "TLOCR_CACHE_DIR": cache}
            completed = subprocess.run([sys.executable, __file__, "--child"], input=job, capture_output=True,
                                       text=True, env=child_environment, check=False)  # fmt: skip
        if completed.returncode != 0:
            raise SystemExit(f"bench_sensitivities: the child of round {round_index + 1} failed:\n"
                             f"{completed.stderr[-2000:]}")  # fmt: skip
        child = json.loads(completed.stdout.strip().splitlines()[-1])
        for method in METHODS:
            if not all(found["converged"] and not found.get("failures") for found in child["figures"][method]):
                raise SystemExit(f"bench_sensitivities: a {method} design failed: {child['figures'][method]}")
            runs[method].append(child["seconds"][method])
        print(f"[bench_sensitivities] round {round_index + 1}/{args.rounds}: " + ", ".join(
            f"{method} {statistics.median(child['seconds'][method]):.3f} s" for method in METHODS) + " per design",
            file=sys.stderr, flush=True)  # fmt: skip
    per_design = {method: [statistics.median(times) for times in zip(*rounds, strict=True)]
                  for method, rounds in runs.items()}  # fmt: skip
    # Each design's time over the plain solve's of the same round (seconds apart), its median over the rounds.
    ratios = {method: statistics.median(
        statistics.median(t / p for t, p in zip(times, plain, strict=True))
        for times, plain in zip(zip(*runs[method], strict=True), zip(*runs["plain"], strict=True), strict=True))
        for method in METHODS if method != "plain"}  # fmt: skip
    figures = {
        "benchmark": "bench_sensitivities",
        "solver_version": SOLVER_VERSION,
        "commit": git_commit(),
        "designs": args.designs,
        "rounds": args.rounds,
        "variables": 11,
        "seconds_per_design": {method: statistics.median(times) for method, times in per_design.items()},
        "all_seconds": runs,
        "cost_over_plain": ratios,
        "target_ratio": TARGET_RATIO,
        "target_met": ratios["tangent"] <= TARGET_RATIO,
        "wall_seconds": time.perf_counter() - started,
    }
    text = json.dumps(figures)
    print(text)
    if args.out is not None:
        write_atomic(args.out, json.dumps(figures, indent=2) + "\n")
    return figures


if __name__ == "__main__":
    main()
