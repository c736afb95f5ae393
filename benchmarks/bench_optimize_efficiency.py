"""Efficiency of the surrogate loop against Optuna TPE run directly on the solver (issue 9); prints JSON.

The problem: minimise fmep_total [Pa] over the nine ring variables of the default design space at
the default operating point (engine.speed_rpm = 1200, oil.viscosity_scale = 1.0, the default
case's values), subject to the default constraints of issue 9 against the default design's solver
values (pipelines.optimize.default_constraints: each land's minimum MOFT at least, the peak
contact pressure and the oil left on the down-strokes at most the default design's). Both methods
get the same number of solver runs per budget, every run counted:

- A, Optuna TPE on the solver: ``TPESampler(seed=s)``, constraints through ``Trial.set_constraint``
  (TPE reads them in Optuna 5; the ``constraints_func`` argument is deprecated there). Trial 0 is
  the default design (enqueued): its solve gives the constraints' bounds and counts as run 1. A
  failed solve is a FAIL trial (TPE ignores it) and still a run. One study of max(budgets) runs per
  seed; the best after b runs is read off its first b runs. With ``--workers`` w > 1 the trials are
  asked and solved w at a time (TPE's usual batched parallelism).
- B, the surrogate method, one run of max(budgets) solver runs per seed, read like A's: a Latin
  hypercube of n0 = ``--initial`` ring-only designs (dataset.runner.generate; default 40: with the
  fewest the surrogate trains on, 20, its train split holds about 12 designs of the 9-D space and
  the first model is far off, measured: 9503 Pa predicted for the default design's 5699 Pa, so
  that no design is predicted feasible), a surrogate trained on them (pipelines.train.train, no
  HPO, no GP baseline), then pipelines.loop.optimize: the default design solved as its reference
  (1 run), and rounds of search on the surrogate, verify K = ``--verify`` candidates (for one
  objective the best predicted designs at least pipelines.optimize.MIN_SEPARATION apart),
  retrain, until max(budgets) runs. The best after b runs is read off its first b runs (initial
  designs, reference, then the candidates in the order the loop verified them). A candidate
  already in the store costs no run (the runner skips stored designs), so B may finish under
  budget; it never counts more than ``budget`` runs. Constraints hold on the predicted mean +-
  ``--k-sigma`` std (the loop's default 1; ``--k-sigma 0`` constrains the predicted means only).
  With bounds equal to the default design's values, a surrogate of few designs may predict no
  feasible design; the default design being feasible, the loop then verifies the least violating
  designs (pipelines.loop). Should it stop all the same (NoFeasibleDesign), B ends with runs left
  unused, listed under ``stopped_early``.

With ``--cache DIR`` each finished arm of a seed is kept in DIR (JSON, written atomically) and
read back by a rerun with the same settings, so a killed run loses at most the arm in progress;
``--only-seed S`` runs one seed into the cache, so that seeds can run side by side and a final
run of all the seeds reads them back.

The default design's run is counted by both methods (A's trial 0, B's reference); both solve it
once per seed (B once per budget, the solver being deterministic: the script checks that both get
the same constraints). A method's best at a budget is the lowest fmep_total among its feasible
(converged, every constraint met) solver runs within the budget, the default design included, so
it is never above the default design's value.

Printed: per method and budget the median, min and max over the seeds of that best [Pa], the
ratios B/A of the medians, the runs B used, and wall times [s].

Usage: ``python benchmarks/bench_optimize_efficiency.py [--budgets 50 100 200] [--seeds 3]
[--workers 2] [--initial 40] [--verify 10] [--cache DIR] [--simulate solver|synthetic]``. ``solver`` (default) is
hifi_solver.simulate_cycle, about 3 s a run on an idle core: the default settings make 3 x (200 +
200) = 1200 solver runs and 3 x 18 retrainings, of the order of an hour and a half on 2 cores
(progress on stderr). ``synthetic`` is
:func:`synthetic_solver` (surrogate.synthetic.synthetic_simulate, noise-free functions of the
design, with curves): runs cost nothing, a round costs its retraining (tens of seconds; ``--trials``
and ``--max-epochs`` shorten a smoke run); it exercises the script, its numbers say nothing about
the solver.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

# The fewest usable rows pipelines.train trains on (surrogate.fitting.prepare_data refuses fewer).
MIN_INITIAL_DESIGNS = 20
# Surrogate trials per round of B's search (LoopOptions' default, the `tlocr optimize` default).
SEARCH_TRIALS = 2000
# Outputs a run needs for the objective and the default constraints.
OUTPUTS = ("fmep_total", "moft_min_upper", "moft_min_lower", "contact_pressure_max", "oil_left_downstroke")


def _log(message: str) -> None:
    print(f"[bench_optimize_efficiency] {message}", file=sys.stderr, flush=True)


def synthetic_solver(case: Any) -> Any:
    """surrogate.synthetic.synthetic_simulate with curves that vary with the design.

    synthetic_simulate returns flat (zero) curves, and the surrogate's curve compression refuses a
    store whose curves are all the same ("nothing to compress"), so a store made by it alone cannot
    be trained on. Its scalars are kept; the four curves the surrogate learns become the shapes
    surrogate.synthetic.write_synthetic_store uses, scaled by the design's scalars [their units].
    Picklable (module level), so the runner's processes can run it.
    """
    from dataclasses import replace

    import numpy as np

    from surrogate.synthetic import synthetic_simulate

    result = synthetic_simulate(case)
    phase = np.radians(result.curves["crank_angle_deg"])
    s = result.scalars
    shapes = {
        "friction_total": s["fmep_total"] / 8.0e4 * 10.0 * np.cos(phase),
        "moft_upper": s["moft_min_upper"] * (1.2 + 0.2 * np.cos(phase)),
        "moft_lower": s["moft_min_lower"] * (1.2 + 0.2 * np.cos(2.0 * phase)),
        "oil_left": s["oil_left_downstroke"] * (1.0 + 0.2 * np.sin(phase)),
    }
    return replace(result, curves=result.curves | shapes)


def _ring_space() -> Any:
    from dataset.design_space import DesignSpace, default_design_space
    from pipelines.optimize import ring_variables

    return DesignSpace(ring_variables(default_design_space()))


def _judge(summary: dict[str, Any], ring: dict[str, float], constraints: Sequence[Any]) -> dict[str, Any]:
    """One solver run of the ring design ``ring`` (path -> value [its unit]) with solver row
    ``summary``: {"fmep_total" [Pa], "feasible", "ring"}, feasibility by the loop's own rule
    (pipelines.loop._summarise), so that both methods and B's initial designs are judged alike."""
    from pipelines.loop import _summarise
    from pipelines.optimize import Objective

    ok = summary.get("status", "ok") == "ok" and summary.get("converged", 0) == 1
    verified = {"ok": ok} | {name: [float(summary.get(name, math.nan))] for name in OUTPUTS}
    judged = _summarise(verified, (Objective("fmep_total"),), constraints)
    return {"fmep_total": judged["fmep_total"], "feasible": judged["feasible"], "ring": dict(ring)}


def _constraints_from(reference: dict[str, float]) -> tuple[Any, ...]:
    """Issue 9's default constraints against the default design's solver values (one operating point)."""
    from pipelines.optimize import default_constraints

    return default_constraints({name: float(reference[name]) for name in OUTPUTS})


def best_within(runs: Sequence[dict[str, Any]], budget: int) -> dict[str, Any] | None:
    """The feasible run of lowest fmep_total among the first ``budget`` runs (None if none is feasible)."""
    feasible = [run for run in runs[:budget] if run["feasible"]]
    return min(feasible, key=lambda run: run["fmep_total"]) if feasible else None


# -- A: TPE on the solver -----------------------------------------------------------------------


def _solve(tasks: Sequence[Any], simulate: Callable | None, pool: Any) -> list[dict]:
    """Rows of dataset.runner.run_design for ``tasks``, in their order (in this process without a pool)."""
    from dataset.runner import run_design

    if pool is None:
        return [run_design(task, simulate) for task in tasks]
    return [future.result() for future in [pool.submit(run_design, task, simulate) for task in tasks]]


def run_tpe(seed: int, runs: int, *, workers: int, simulate: Callable | None) -> dict[str, Any]:
    """Optuna TPE on the solver for ``runs`` solver runs (``simulate`` None: hifi_solver.simulate_cycle):
    {"runs": its runs in order (see :func:`_judge`), "constraints", "seconds": wall time [s]}."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    import optuna

    from dataset.runner import DesignTask
    from hifi_solver.case import default_case

    space, base = _ring_space(), default_case()
    distributions = {
        v.path: optuna.distributions.FloatDistribution(v.low, v.high, log=v.log_scale) for v in space.variables
    }
    study = optuna.create_study(direction="minimize", sampler=optuna.samplers.TPESampler(seed=seed))
    study.enqueue_trial({v.path: v.default for v in space.variables})
    started = time.perf_counter()
    history: list[dict[str, Any]] = []
    constraints: tuple[Any, ...] = ()
    pool = None
    if workers > 1:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        while len(history) < runs:
            # The first batch is the default design alone: its solve sets the constraints' bounds.
            batch = 1 if not history else min(workers, runs - len(history))
            trials = [study.ask(distributions) for _ in range(batch)]
            tasks = [
                DesignTask(
                    f"tpe-{seed}-{t.number}",
                    0,
                    t.number,
                    tuple(t.params[p] for p in space.paths),
                    space,
                    base,
                    "optimisation",
                )
                for t in trials
            ]
            for trial, row in zip(trials, _solve(tasks, simulate, pool), strict=True):
                if not constraints:
                    if row["status"] != "ok" or row.get("converged") != 1:
                        raise RuntimeError(f"the default design's solve failed ({row['reason']}); no constraints")
                    constraints = _constraints_from(row)
                run = _judge(row, trial.params, constraints)
                history.append(run)
                if row["status"] == "ok" and row.get("converged") == 1:
                    for c in constraints:
                        value = row[c.name]
                        # Relative violations (<= 0 feasible), as the surrogate search sets them
                        # (pipelines.optimize._evaluate), so that MOFT [m] and pressure [Pa] weigh alike.
                        excess = (value - c.bound) if c.kind == "max" else (c.bound - value)
                        trial.set_constraint(c.label, excess / abs(c.bound))
                    study.tell(trial, run["fmep_total"])
                else:
                    study.tell(trial, state=optuna.trial.TrialState.FAIL)
            if len(history) % 10 < batch or len(history) == runs:
                _log(f"A seed {seed}: {len(history)}/{runs} runs, best feasible {_fmep(best_within(history, runs))} Pa")
    finally:
        if pool is not None:
            pool.shutdown()
    return {"runs": history, "constraints": constraints, "seconds": time.perf_counter() - started}


# -- B: the surrogate loop ----------------------------------------------------------------------


def run_surrogate_loop(
    seed: int,
    budget: int,
    *,
    initial: int,
    verify: int,
    workers: int,
    simulate: Callable | None,
    trials: int,
    max_epochs: int,
    k_sigma: float,
    folder: Path,
) -> dict[str, Any]:
    """The surrogate method with ``budget`` solver runs, working in ``folder``: {"runs": its runs in
    order (initial designs, reference, verified candidates; see :func:`_judge`), "constraints",
    "stopped": why the loop ended before its last round (None if it did not), "seconds": wall time [s]}."""
    from dataset.runner import generate, prepare_tables
    from dataset.store import load_dataset
    from hifi_solver.case import default_case
    from pipelines.loop import RECORD, LoopOptions, optimize
    from pipelines.optimize import NoFeasibleDesign, Objective
    from pipelines.train import TrainOptions, train

    n0 = initial
    rounds = math.ceil((budget - n0 - 1) / verify)
    if rounds < 1:
        raise ValueError(
            f"budget = {budget} is not allowed for the surrogate method: expected >= {n0 + 2} "
            f"({n0} initial designs, the reference and at least one round)"
        )
    started = time.perf_counter()
    store, uri = folder / "store", f"sqlite:///{folder / 'mlflow.db'}"

    def quiet(line: str) -> None:
        """Drops the first training's chatter (its figures are in the MLflow run)."""

    _log(f"B seed {seed} budget {budget}: {n0} initial designs, then up to {rounds} rounds")
    generate(
        store,
        n=n0,
        seed=seed,
        space=_ring_space(),
        base=default_case(),
        workers=workers,
        simulate=simulate,
        prepare=prepare_tables if simulate is None else None,
        progress=False,
    )
    trained = train(
        store,
        TrainOptions(hpo_trials=0, baseline=False, seed=seed, max_epochs=max_epochs),
        out=folder / "train",
        tracking_uri=uri,
        log=quiet,
    )
    options = LoopOptions(
        trials=trials,
        verify=verify,
        rounds=rounds,
        k_sigma=k_sigma,
        seed=seed,
        objectives=(Objective("fmep_total"),),
        workers=workers,
        max_epochs=max_epochs,
    )
    stopped = None
    try:
        optimize(
            store,
            options,
            out=folder / "loop",
            model_uri=trained.model_uri,
            tracking_uri=uri,
            simulate=simulate,
            log=lambda line: _log(f"B seed {seed} budget {budget}: {line}"),
        )
    except NoFeasibleDesign as error:
        stopped = str(error)
    record = json.loads((folder / "loop" / RECORD).read_text())
    reference = {name: values[0] for name, values in record["reference"].items() if name in OUTPUTS}
    constraints = _constraints_from(reference)
    # The loop writes its constraints with its first finished round (a round 0 with no feasible
    # design leaves them out).
    if "constraints" in record and [c.describe() for c in constraints] != record["constraints"]:
        raise RuntimeError(
            f"the constraints rebuilt from the reference {constraints} differ from the loop's {record['constraints']}"
        )

    initial = load_dataset(store).designs
    initial = initial[initial["source"] == "lhs"]
    ring = [v.path for v in _ring_space().variables]
    history = [_judge(row, {p: row[p] for p in ring}, constraints) for row in initial.to_dict("records")]
    default = {v.path: v.default for v in _ring_space().variables}
    history.append(_judge({"status": "ok", "converged": 1} | reference, default, constraints))
    seen = set(initial["id"]) | set(record["reference"]["ids"])
    for entry in record["rounds"]:
        for design in entry["designs"]:
            if design["ids"][0] in seen:
                continue  # already stored: the runner did not solve it again
            seen.add(design["ids"][0])
            verified = design["verified"]
            history.append(
                {"fmep_total": verified["fmep_total"], "feasible": verified["feasible"], "ring": design["ring"]}
            )
    return {
        "runs": history[:budget],
        "constraints": constraints,
        "stopped": stopped,
        "seconds": time.perf_counter() - started,
    }


# -- the comparison -----------------------------------------------------------------------------


def _fmep(run: dict[str, Any] | None) -> str:
    return "none feasible" if run is None else f"{run['fmep_total']:.6g}"


def _spread(bests: Sequence[dict[str, Any] | None]) -> dict[str, Any]:
    """Median, min and max [Pa] over the seeds of the best feasible fmep_total, and each seed's best
    run (None where a seed found no feasible design: then the figures are NaN)."""
    values = [math.nan if run is None else run["fmep_total"] for run in bests]
    finite = all(math.isfinite(v) for v in values)
    figures = (
        {"median": statistics.median(values), "min": min(values), "max": max(values)}
        if finite
        else (dict.fromkeys(("median", "min", "max"), math.nan))
    )
    return figures | {"per_seed": list(bests)}


def _cached(folder: Path | None, arm: str, settings: dict[str, Any], run: Callable[[], dict[str, Any]]
            ) -> dict[str, Any]:  # fmt: skip
    """The result of ``run()`` for one arm and seed, kept in ``folder`` (None: not kept) as JSON;
    read back instead of run when kept with equal ``settings``. Constraints come back as such."""
    from hifi_solver._files import write_atomic
    from pipelines.optimize import Constraint

    if folder is None:
        return run()
    path = folder / f"{arm}-seed{settings['seed']}.json"
    if path.exists():
        kept = json.loads(path.read_text())
        if kept["settings"] == settings:
            _log(f"{arm} seed {settings['seed']}: read from {path}")
            return kept["result"] | {"constraints": tuple(Constraint(**c) for c in kept["result"]["constraints"])}
    result = run()
    folder.mkdir(parents=True, exist_ok=True)
    stored = result | {"constraints": [dataclasses.asdict(c) for c in result["constraints"]]}
    write_atomic(path, json.dumps({"settings": settings, "result": stored}))
    return result


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the comparison; prints the JSON object on stdout and returns it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budgets", type=int, nargs="+", default=[50, 100, 200], help="solver runs per method")
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0 .. SEEDS-1")
    parser.add_argument("--only-seed", type=int, help="run this one seed into --cache (for runs side by side)")
    parser.add_argument("--workers", type=int, default=2, help="solver processes")
    parser.add_argument("--initial", type=int, default=40, help="B's initial Latin hypercube designs")
    parser.add_argument("--verify", type=int, default=10, help="candidates B verifies per round")
    parser.add_argument("--cache", type=Path, help="folder keeping each finished arm of a seed")
    parser.add_argument("--simulate", choices=("solver", "synthetic"), default="solver")
    parser.add_argument("--trials", type=int, default=SEARCH_TRIALS, help="surrogate trials per round of B")
    parser.add_argument(
        "--k-sigma", type=float, default=1.0, help="B's constraints hold on mean +- K_SIGMA std (the loop's default 1)"
    )
    parser.add_argument("--max-epochs", type=int, default=1000, help="training epochs at most (B's surrogate)")
    args = parser.parse_args(argv)
    budgets = sorted(set(args.budgets))
    least = args.initial + 2  # B's initial designs, the reference and one round
    for name, value, low in (
        ("--seeds", args.seeds, 1),
        ("--workers", args.workers, 1),
        ("--verify", args.verify, 1),
        ("--initial", args.initial, MIN_INITIAL_DESIGNS),
        ("--trials", args.trials, 1),
        ("--max-epochs", args.max_epochs, 1),
        ("--budgets", budgets[0], least),
    ):
        if value < low:
            raise ValueError(f"{name} {value} is not allowed: expected >= {low}")
    if not (math.isfinite(args.k_sigma) and args.k_sigma >= 0):
        raise ValueError(f"--k-sigma {args.k_sigma} is not allowed: expected a finite number >= 0")
    simulate = synthetic_solver if args.simulate == "synthetic" else None

    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if simulate is None:
        from dataset.runner import prepare_tables
        from hifi_solver.case import default_case

        prepare_tables(default_case())  # built once here, loaded by every process
    started = time.perf_counter()
    best: dict[str, dict[int, list]] = {"tpe": {b: [] for b in budgets}, "surrogate": {b: [] for b in budgets}}
    used: dict[int, list[int]] = {b: [] for b in budgets}
    seconds = {"tpe": 0.0, "surrogate": 0.0}
    stopped, default_fmep = [], math.nan
    if args.only_seed is not None and args.cache is None:
        raise ValueError("--only-seed needs --cache: its arms are kept there for a run of all the seeds")
    for seed in range(args.seeds) if args.only_seed is None else [args.only_seed]:
        settings = {"simulate": args.simulate, "budget": budgets[-1], "seed": seed}

        def tpe_arm(seed: int = seed) -> dict[str, Any]:
            return run_tpe(seed, budgets[-1], workers=args.workers, simulate=simulate)

        tpe = _cached(args.cache, "tpe", settings, tpe_arm)
        default_fmep = tpe["runs"][0]["fmep_total"]  # trial 0, the default design (the same every seed)
        seconds["tpe"] += tpe["seconds"]
        loop_settings = settings | {"initial": args.initial, "verify": args.verify, "trials": args.trials,
                                    "max_epochs": args.max_epochs, "k_sigma": args.k_sigma}  # fmt: skip

        def surrogate_arm(seed: int = seed) -> dict[str, Any]:
            with tempfile.TemporaryDirectory(prefix="bench-efficiency-") as folder:
                return run_surrogate_loop(seed, budgets[-1], initial=args.initial, verify=args.verify,
                                          workers=args.workers, simulate=simulate, trials=args.trials,
                                          max_epochs=args.max_epochs, k_sigma=args.k_sigma,
                                          folder=Path(folder))  # fmt: skip

        loop = _cached(args.cache, "surrogate", loop_settings, surrogate_arm)
        if loop["constraints"] != tpe["constraints"]:
            raise RuntimeError(
                f"seed {seed}: the methods' constraints differ: {loop['constraints']} (surrogate) "
                f"against {tpe['constraints']} (TPE)"
            )
        seconds["surrogate"] += loop["seconds"]
        if loop["stopped"]:
            stopped.append(f"seed {seed} after {len(loop['runs'])} runs: {loop['stopped']}")
        for budget in budgets:
            best["tpe"][budget].append(best_within(tpe["runs"], budget))
            best["surrogate"][budget].append(best_within(loop["runs"], budget))
            used[budget].append(min(len(loop["runs"]), budget))
            _log(
                f"seed {seed} budget {budget}: best feasible fmep_total TPE {_fmep(best['tpe'][budget][-1])} Pa, "
                f"surrogate {_fmep(best['surrogate'][budget][-1])} Pa ({used[budget][-1]} runs)"
            )

    tpe_figures = {str(b): _spread(best["tpe"][b]) for b in budgets}
    surrogate_figures = {str(b): _spread(best["surrogate"][b]) | {"runs_used": used[b]} for b in budgets}
    figures: dict[str, Any] = {
        "benchmark": "optimize_efficiency",
        "simulate": args.simulate,
        "seeds": args.seeds,
        "workers": args.workers,
        "budgets": budgets,
        "initial_designs": args.initial,
        "verified_per_round": args.verify,
        "search_trials_per_round": args.trials,
        "k_sigma": args.k_sigma,
        "constraints": [c.describe() for c in tpe["constraints"]],
        "unit": "Pa",
        "default_fmep_total": default_fmep,
        "tpe": tpe_figures,
        "surrogate": surrogate_figures,
        # Below 1: the surrogate method's median best is the lower (better) one.
        "ratio_surrogate_over_tpe": {
            b: surrogate_figures[b]["median"] / tpe_figures[b]["median"] for b in map(str, budgets)
        },
        "stopped_early": stopped,
        "wall_seconds": {
            "tpe": seconds["tpe"],
            "surrogate": seconds["surrogate"],
            "total": time.perf_counter() - started,
        },
    }
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
