"""CPU time of `simulate_cycle` on one core, against an earlier revision in the same run; prints JSON.

    python benchmarks/bench_cycle.py [--against REV] [--designs 20] [--nodes 41 81 161 321] [--deep] [--rounds 3]

Each measurement runs in a child process pinned to one core with one BLAS thread, and is the
process time of one `simulate_cycle` (the fastest of three for the default case) after an
untimed warm-up (surface tables, section model and compiled kernels in their caches).
Measured: the default case (target at most 0.25 s and at least 16 times faster than REV,
stretch 0.1 s), ``--designs`` Latin hypercube designs of the
default space (seed 0; the median, and each design's figures), and the CPU time per revolution
at ``--nodes`` land nodes (linear growth: 8 times the nodes at most 9 times the cost).

``--against REV`` builds REV in a temporary git worktree and measures it the same way in the same
run (the default case's time then the fastest of its runs there and in ``--rounds`` more children
per revision, the two revisions taking turns: this VM has slow spells in which everything runs up
to twice slower, which one child after the other would compare), with the ratios and the largest
relative differences of the reported figures over the designs. ``--deep`` also runs every design
for a fixed number of periods far past the start-up (tolerance 1e-9, so the count is
numerics.max_cycles): REV for 6 revolutions, this code for 5 (its start-up revolution is not
counted in max_cycles), both reporting their last two. Their difference separates what the
kernels change from what the periodicity rules change.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

from _revision import REPOSITORY, revision_worktree

FIGURES = ("fmep_total", "fmep_viscous", "fmep_boundary", "moft_min_upper", "moft_min_lower", "oil_left_downstroke",
           "oil_left_upstroke")  # fmt: skip
TARGET_SECONDS, STRETCH_SECONDS, TARGET_RATIO = 0.25, 0.1, 16.0


# -- the child: measurements with whichever hifi_solver is on the path ----------------------------------


def _child() -> None:
    """Read runs from stdin, print one JSON line with their measurements."""
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    from threadpoolctl import threadpool_limits

    import hifi_solver
    from hifi_solver import default_case, simulate_cycle
    from hifi_solver.dynamics.cycle import section_properties
    from hifi_solver.surface.mixed import groove_contact, mixed_lubrication

    job = json.loads(sys.stdin.read())
    results = []
    warmed = False
    with threadpool_limits(limits=1):
        for run in job["runs"]:
            case = default_case().replace(**run["assignments"])
            section_properties(case), mixed_lubrication(case), groove_contact(case)  # fill the caches untimed
            if not warmed:  # the first solve of a process loads (or compiles) the kernels
                simulate_cycle(case.replace(**{"numerics.max_cycles": 1}))
                warmed = True
            cpu, wall = math.inf, math.inf
            for _ in range(run.get("repeats", 1)):  # the fastest of the repeats
                gc.collect()  # so that no collection of the warm-up's garbage falls inside the timing
                start_cpu, start_wall = time.process_time(), time.perf_counter()
                result = simulate_cycle(case)
                cpu = min(cpu, time.process_time() - start_cpu)
                wall = min(wall, time.perf_counter() - start_wall)
            summary = result.summary()
            results.append({
                "label": run["label"], "cpu_seconds": cpu, "wall_seconds": wall, "converged": result.converged,
                "reason": result.reason, "revolutions": 2 * summary["cycles"], "steps": summary["steps"],
                "newton_iterations": summary["newton_iterations"],
                **{name: summary[name] for name in FIGURES},
            })  # fmt: skip
    print(json.dumps({"solver": hifi_solver.__file__, "results": results}))


def _measure(runs: list[dict], python_path: Path | None) -> dict:
    cache = os.environ.get("TLOCR_CACHE_DIR", str(REPOSITORY / ".cache" / "tlocr"))
    environment = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                   "TLOCR_CACHE_DIR": cache}  # fmt: skip
    if python_path is not None:
        environment["PYTHONPATH"] = str(python_path)
    completed = subprocess.run([sys.executable, __file__, "--child"], input=json.dumps({"runs": runs}),
                               capture_output=True, text=True, env=environment, check=False)  # fmt: skip
    if completed.returncode != 0:
        raise SystemExit(f"the measurement failed ({python_path or 'this revision'}):\n{completed.stderr[-3000:]}")
    return json.loads(completed.stdout.strip().splitlines()[-1])


# -- the parent ---------------------------------------------------------------------------------------


def _runs(designs: int, nodes: list[int], deep: bool, deep_cycles: int) -> list[dict]:
    from dataset.design_space import default_design_space
    from dataset.sampling import latin_hypercube

    space = default_design_space()
    runs = [{"label": "default", "assignments": {}, "repeats": 3}]
    for index, values in enumerate(space.values(latin_hypercube(space.dimension, designs, seed=0))):
        assignments = {path: float(value) for path, value in zip(space.paths, values, strict=True)}
        runs.append({"label": f"design {index}", "assignments": assignments})
        if deep:
            fixed = {"numerics.periodicity_tolerance": 1e-9, "numerics.max_cycles": deep_cycles}
            runs.append({"label": f"design {index} deep", "assignments": {**assignments, **fixed}})
    for count in nodes:
        runs.append({"label": f"nodes {count}", "assignments": {"numerics.land_nodes": count}})
    return runs


def _summary(measured: dict) -> dict:
    import numpy as np

    by_label = {run["label"]: run for run in measured["results"]}
    designs = [by_label[label] for label in _design_labels(by_label, deep=False)]
    per_revolution = {label.split()[1]: run["cpu_seconds"] / run["revolutions"]
                      for label, run in by_label.items() if label.startswith("nodes")}  # fmt: skip
    return {
        "solver": measured["solver"],
        "default_cpu_seconds": by_label["default"]["cpu_seconds"],
        "default": by_label["default"],
        "designs_median_cpu_seconds": float(np.median([run["cpu_seconds"] for run in designs])) if designs else None,
        "designs_converged": sum(run["converged"] for run in designs),
        "cpu_seconds_per_revolution_by_land_nodes": per_revolution,
        "by_label": by_label,
    }


def _fastest_default(paths: list[Path | None], rounds: int) -> list[float]:
    """The default case's fastest CPU time [s] of each revision (path None: this code) over
    ``rounds`` children each (three solves a child), the revisions taking turns."""
    fastest = [math.inf for _ in paths]
    default = [{"label": "default", "assignments": {}, "repeats": 3}]
    for _ in range(rounds):
        for index, path in enumerate(paths):
            measured = _measure(default, path)
            fastest[index] = min(fastest[index], measured["results"][0]["cpu_seconds"])
    return fastest


def _design_labels(runs: dict, deep: bool) -> list[str]:
    """The labels of the Latin hypercube designs' runs: the default protocol's, or the deep ones."""
    return [label for label in runs if label.startswith("design") and label.endswith(" deep") == deep]


def _largest_differences(this: dict, other: dict, deep: bool = False) -> dict:
    worst = {}
    labels = _design_labels(this["by_label"], deep)
    for name in FIGURES:
        differences = [(abs(this["by_label"][label][name] / other["by_label"][label][name] - 1), label)
                       for label in labels]  # fmt: skip
        if differences:
            value, label = max(differences)
            worst[name] = {"relative": value, "design": label}
    return worst


def _self_differences(summary: dict) -> dict:
    runs = summary["by_label"]
    labels = _design_labels(runs, deep=False)
    return {name: max(abs(runs[label][name] / runs[f"{label} deep"][name] - 1) for label in labels)
            for name in FIGURES}  # fmt: skip


def _per_revolution(report: dict) -> float | None:
    """The speed-up per simulated revolution of the default case (this code never reports the
    start-up revolution, so it may simulate one more than REV)."""
    if "against" not in report:
        return None
    this, other = report["this"]["default"], report["against"]["default"]
    return (other["cpu_seconds"] / other["revolutions"]) / (this["cpu_seconds"] / this["revolutions"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--against", metavar="REV", help="a git revision to measure in the same run")
    parser.add_argument("--designs", type=int, default=20)
    parser.add_argument("--nodes", type=int, nargs="*", default=[41, 81, 161, 321])
    parser.add_argument("--deep", action="store_true", help="also compare a fixed number of periods")
    parser.add_argument("--rounds", type=int, default=3, help="default-case children per revision, taking turns")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        _child()
        return
    started = time.perf_counter()
    this = _summary(_measure(_runs(args.designs, args.nodes, args.deep, 2), None))
    report = {"benchmark": "cycle", "this": this, "target_seconds": TARGET_SECONDS, "stretch_seconds": STRETCH_SECONDS}
    if args.nodes:
        costs = this["cpu_seconds_per_revolution_by_land_nodes"]
        low, high = str(min(args.nodes)), str(max(args.nodes))
        report["cost_growth"] = {"nodes_ratio": int(high) / int(low), "cost_ratio": costs[high] / costs[low]}
    if args.against:
        with revision_worktree(args.against) as (commit, worktree):
            other = _summary(_measure(_runs(args.designs, args.nodes, args.deep, 3), worktree))
            fastest = _fastest_default([None, worktree], args.rounds)
        for summary, seconds in zip((this, other), fastest, strict=True):
            summary["default_cpu_seconds"] = min(summary["default_cpu_seconds"], seconds)
        report["against"] = {"revision": commit, **other}
        report["speedup_default"] = other["default_cpu_seconds"] / this["default_cpu_seconds"]
        if this["designs_median_cpu_seconds"]:
            report["speedup_designs_median"] = other["designs_median_cpu_seconds"] / this["designs_median_cpu_seconds"]
        report["target_ratio"] = TARGET_RATIO
        report["largest_differences"] = _largest_differences(this, other)
        if args.deep:
            report["largest_differences_deep"] = _largest_differences(this, other, deep=True)
    if args.deep:
        # Each revision against itself: its default protocol against the fixed number of periods.
        # What a revision's figures move by when it is run longer is the noise of its periodicity.
        report["self_differences"] = {"this": _self_differences(this)}
        if args.against:
            report["self_differences"]["against"] = _self_differences(report["against"])
    report["speedup_per_revolution"] = _per_revolution(report)
    report["benchmark_seconds"] = time.perf_counter() - started
    print(json.dumps(report))


if __name__ == "__main__":
    main()
