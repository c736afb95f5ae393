"""Two objectives: the front's hypervolume against solver runs, the loop against optimisers on the solver; prints JSON.

The problem ``tlocr optimize`` solves by default: minimise fmep_total [Pa] and oil_left_downstroke
[m] over the nine ring variables at the default operating point (1200 rpm), subject to the
default constraints against the default design's solver values (as bench_optimize_efficiency.py,
whose arms this script runs with two objectives). Every solver run is counted, the default
design's included. The arms (``--arms``), ``max(budgets)`` solver runs a seed:

- ``loop``: pipelines.optimization.loop.optimize from an empty store with its default objectives
  (ParEGO-weighted batches; the region improves when the verified front's hypervolume grows);
- ``loop_gradients``: the loop with ``--gradients``: every run with its tangent, the round's
  designs the front walk's SLSQP steps (pipelines.optimization.sqp.front_walk) while it has any;
- ``gp``: Optuna's GPSampler with both objectives and the constraints (``Trial.set_constraint``),
  from the default design;
- ``qnehvi``: BoTorch's constrained qLogNoisyExpectedHypervolumeImprovement about the default
  design's objectives (bench_optimize_efficiency.run_botorch).

The figure: the hypervolume of the feasible runs' two objectives, bounded by the default design's
(pipelines.optimization.pareto.hypervolume_2d), over the area the default design bounds (its
fmep_total times its oil_left_downstroke): a fraction, so the units fall away. Per arm and budget
its median, min and max over the seeds, and the runs each arm needs to reach the best peer's
median at the largest budget (issue 31: the loop's at 50 runs is to be at least the best peer's at
100). ``--cache DIR`` keeps each finished arm of a seed (bench_optimize_efficiency's cache);
``--report DIR`` writes ``optimize_pareto.json`` and ``optimize_pareto.md``, stamped with the
solver version and the commit.

Usage: ``python benchmarks/bench_optimize_pareto.py [--budgets 25 50 100] [--seeds 3] [--workers 2]
[--arms loop loop_gradients gp qnehvi] [--cache DIR] [--report DIR] [--simulate solver|synthetic]``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import bench_optimize_efficiency as efficiency

OBJECTIVES = ("fmep_total", "oil_left_downstroke")
ARMS = ("loop", "loop_gradients", "gp", "qnehvi")
LOOP_ARMS = ("loop", "loop_gradients")


def front_fraction(runs: Sequence[dict[str, Any]], budget: int, reference: Sequence[float]) -> float:
    """The hypervolume of the feasible runs among the first ``budget`` (both objectives minimised),
    bounded by ``reference`` (2,) [their units], over reference[0] * reference[1]."""
    import numpy as np

    from pipelines.optimization.pareto import hypervolume_2d

    points = np.array([[run[name] for name in OBJECTIVES] for run in runs[:budget] if run["feasible"]])
    area = hypervolume_2d(points.reshape(-1, 2), np.asarray(reference, dtype=float)) if len(points) else 0.0
    return area / (reference[0] * reference[1])


def runs_to_fraction(runs: Sequence[dict[str, Any]], reference: Sequence[float], target: float) -> int | None:
    """The runs after which the front's fraction is at least ``target`` (None: never within the runs)."""
    for count in range(1, len(runs) + 1):
        if front_fraction(runs, count, reference) >= target:
            return count
    return None


def _run(arm: str, seed: int, runs: int, workers: int, simulate: Any) -> dict[str, Any]:
    if arm == "gp":
        return efficiency.run_sampler("gp", seed, runs, workers=workers, simulate=simulate, objectives=OBJECTIVES)
    if arm == "qnehvi":
        return efficiency.run_botorch(seed, runs, workers=workers, simulate=simulate, objectives=OBJECTIVES)
    if arm == "loop_gradients" and simulate is not None:
        raise ValueError("loop_gradients needs the real solver (its gradients are the solver's tangent)")
    with tempfile.TemporaryDirectory(prefix="bench-pareto-") as folder:
        return efficiency.run_loop(seed, runs, workers=workers, simulate=simulate, folder=Path(folder),
                                   objectives=OBJECTIVES, gradients=arm == "loop_gradients")  # fmt: skip


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the comparison; prints the JSON object on stdout and returns it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budgets", type=int, nargs="+", default=[25, 50, 100], help="solver runs per arm")
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0 .. SEEDS-1")
    parser.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS), metavar="ARM",
                        help=f"arms to run: {', '.join(ARMS)}")  # fmt: skip
    parser.add_argument("--workers", type=int, default=2, help="solver processes, and designs per batch")
    parser.add_argument("--cache", type=Path, help="folder keeping each finished arm of a seed")
    parser.add_argument("--simulate", choices=("solver", "synthetic"), default="solver")
    parser.add_argument("--report", type=Path, metavar="DIR", help="write the figures there as JSON and Markdown "
                        "(e.g. docs/benchmarks/optimize-pareto)")  # fmt: skip
    args = parser.parse_args(argv)
    budgets = efficiency.checked_budgets(args)
    simulate = efficiency.synthetic_solver if args.simulate == "synthetic" else None

    import optuna

    from dataset.store import git_commit
    from hifi_solver import SOLVER_VERSION

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if simulate is None:
        from dataset.runner import prepare_tables
        from hifi_solver.case import default_case

        prepare_tables(default_case())  # built once here, loaded by every process
    started, largest = time.perf_counter(), budgets[-1]
    results: dict[str, list[dict[str, Any]]] = {arm: [] for arm in args.arms}
    for seed in range(args.seeds):
        settings = {"simulate": args.simulate, "solver_version": SOLVER_VERSION, "budget": largest, "seed": seed,
                    "workers": args.workers, "objectives": list(OBJECTIVES)}  # fmt: skip
        for arm in args.arms:

            def work(arm: str = arm, seed: int = seed) -> dict[str, Any]:
                return _run(arm, seed, largest, args.workers, simulate)

            results[arm].append(efficiency._cached(args.cache, arm, settings, work))
    first = next(iter(results.values()))[0]
    reference = [first["runs"][0][name] for name in OBJECTIVES]  # every arm's first run is the default design
    for arm, per_seed in results.items():
        for seed, result in enumerate(per_seed):
            if [result["runs"][0][name] for name in OBJECTIVES] != reference:
                raise RuntimeError(f"{arm} seed {seed}: its first run is not the default design's {reference}")
    table = {arm: {str(b): efficiency._spread([front_fraction(r["runs"], b, reference) for r in per_seed])
                   for b in budgets} for arm, per_seed in results.items()}  # fmt: skip
    peers = [arm for arm in results if arm not in LOOP_ARMS]
    best_peer = max(peers, key=lambda arm: table[arm][str(largest)]["median"]) if peers else None
    target = table[best_peer][str(largest)]["median"] if best_peer else None
    arms = {}
    for arm, per_seed in results.items():
        arms[arm] = {
            "front_fraction": table[arm],
            "runs": [len(r["runs"]) for r in per_seed],
            "wall_seconds": {"per_seed": (seconds := [r["seconds"] for r in per_seed]), "total": sum(seconds)},
            "optimizer_cpu_seconds_per_run": efficiency._spread(
                [r.get("cpu_seconds", math.nan) / len(r["runs"]) for r in per_seed]
            ),
        }
        if target is not None:
            reached = [runs_to_fraction(r["runs"], reference, target) for r in per_seed]
            arms[arm]["runs_to_best_peer"] = {"target": target, **efficiency._reach(reached)}
    figures = {
        "benchmark": "optimize_pareto",
        "commit": git_commit(),
        "simulate": args.simulate,
        "solver_version": SOLVER_VERSION,
        "objectives": list(OBJECTIVES),
        "seeds": list(range(args.seeds)),
        "workers": args.workers,
        "budgets": budgets,
        "constraints": [c.describe() for c in first["constraints"]],
        "reference_point": dict(zip(OBJECTIVES, reference, strict=True)),
        "best_peer": best_peer,
        "arms": arms,
        "wall_seconds_total": time.perf_counter() - started,
    }
    print(json.dumps(figures, indent=1))
    if args.report is not None:
        from hifi_solver.files import write_atomic

        args.report.mkdir(parents=True, exist_ok=True)
        write_atomic(args.report / "optimize_pareto.json", json.dumps(figures, indent=1))
        write_atomic(args.report / "optimize_pareto.md", markdown(figures))
    return figures


def markdown(figures: dict[str, Any]) -> str:
    """The figures as a Markdown page: per arm the front's fraction at each budget and the runs to the best peer's."""
    budgets, reference = figures["budgets"], figures["reference_point"]

    def spread(figure: dict[str, Any]) -> str:
        if not math.isfinite(figure.get("median", math.nan)):
            return "-"
        return f"{figure['median']:.4f} ({figure['min']:.4f} - {figure['max']:.4f})"

    best = figures["best_peer"]
    lines = [f"# Two objectives: the front against solver runs (written by benchmarks/bench_optimize_pareto.py, "
             f"solver {figures['solver_version']}, commit {(figures.get('commit') or 'unknown')[:12]})", "",
             f"Minimise {' and '.join(figures['objectives'])} at 1200 rpm over the 9 ring variables, subject to "
             f"{'; '.join(figures['constraints'])} (the default design's values: fmep_total "
             f"{reference['fmep_total']:.1f} Pa, oil_left_downstroke {reference['oil_left_downstroke']:.4g} m). "
             f"{figures['workers']} solver runs side by side; seeds {figures['seeds']}.", "",
             "The figure: the hypervolume of the feasible designs' two objectives below the default design's, over "
             "the area the default design bounds (its fmep_total times its oil_left_downstroke).", ""]  # fmt: skip
    header = ["arm", *[f"front in {b} runs" for b in budgets]]
    if best:
        header.append(f"runs to {best}'s front in {budgets[-1]} runs")
    header += ["optimiser CPU per run [s]", "wall time a seed [s]"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for arm, figure in figures["arms"].items():
        row = [arm, *[spread(figure["front_fraction"][str(b)]) for b in budgets]]
        if best:
            reach = figure["runs_to_best_peer"]
            median = "never" if reach["median"] is None else f"{reach['median']:g}"
            row.append(f"{median} ({reach['reached']}/{len(reach['per_seed'])})")
        cpu = figure["optimizer_cpu_seconds_per_run"]
        shown = f"{cpu['median']:.2f} ({cpu['min']:.2f} - {cpu['max']:.2f})" if math.isfinite(cpu["median"]) else "-"
        row.append(shown)
        wall = efficiency._spread(figure["wall_seconds"]["per_seed"])
        row.append(f"{wall['median']:.0f} ({wall['min']:.0f} - {wall['max']:.0f})")
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Median (min - max) over the seeds; runs to a front: median (seeds that reached it / seeds), a seed "
              "that never did counting as more than any. The optimiser's CPU is its own process's, the solver's "
              "workers apart; the wall time is the seed's whole run, the solver's included (a run with its tangent, "
              "as loop_gradients', costs about five plain runs)."]  # fmt: skip
    if "loop_gradients" in figures["arms"]:
        lines[-1] += (" loop_gradients' designs are the front walk's SLSQP steps whenever it has any, and these do "
                      "not depend on the seed.")  # fmt: skip
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
