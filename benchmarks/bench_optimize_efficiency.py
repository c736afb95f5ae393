"""Solver runs to a good design: the surrogate loop against optimisers run on the solver directly; prints JSON.

The problem: minimise fmep_total [Pa] over the nine ring variables of the default design space at
the default operating point (engine.speed_rpm = 1200, oil.viscosity_scale = 1.0), subject to the
default constraints against the default design's solver values
(pipelines.optimization.problem.default_constraints: each land's minimum MOFT at least, the peak contact
pressure and the oil left on the down-strokes at most the default design's). The default design
is feasible and sits on every bound. Every solver run is counted, the default design's included.

The arms (``--arms``), each run for max(budgets) solver runs per seed and read at each budget.
Every arm proposes its designs through the project's one contract
(pipelines.optimization.proposer): the samplers as an OptunaProposer, the local methods as a
CallbackProposer, the BoTorch arms as :class:`_BotorchProposer`, the loop as the loop; one driver
(:func:`_driven`) solves and judges what they propose alike (``slsqp_sensitivities``' runs with
their tangents, in this process).

- ``tpe_independent``: Optuna's TPE as the first comparison ran it (issue 9): univariate, no
  constant liar; ``tpe``: TPE with multivariate sampling and the constant liar; ``gp``: Optuna's
  GPSampler (logEI with the constraints' log probability of feasibility, q-batch for the running
  trials, ``deterministic_objective``: the solver is). All three read the constraints from
  ``Trial.set_constraint`` as relative violations, start from the default design (enqueued: its
  solve sets the bounds) and ask ``--workers`` trials at a time, solved side by side. A failed
  solve is a FAIL trial and still a run.
- ``slsqp`` and ``cobyqa``: scipy's local methods from the default design on the solver
  (:func:`run_local`: SLSQP with forward differences whose d + 1 solves run side by side, COBYQA
  derivative-free one solve at a time); deterministic, so one run stands for every seed.
  ``slsqp_sensitivities``: SLSQP with the solver's design sensitivities for its gradients
  (:func:`run_local_sensitivities`: each point one run with its tangent, counted once, its CPU
  in the arm's).
- ``qlognei``: BoTorch's constrained qLogNoisyExpectedImprovement in its tutorial's closed loop
  (:func:`run_botorch`): the default design, 10 Sobol' designs of the whole cube, then batches of
  ``--workers`` designs on a GP of the objective and the constrained outputs.
- ``scbo``: SCBO, BoTorch's scalable constrained Bayesian optimisation in its tutorial's form
  (:func:`run_botorch` with ``method="scbo"``): the same start, then batches of ``--workers``
  designs by constrained Thompson sampling in a trust region about the best design (the feasible
  best, else the least violating), on one GP per output, the region doubling after
  SCBO_SUCCESSES improving batches and halving after max(4, d) / batch failing ones.
- ``loop``: pipelines.optimization.loop.optimize from an empty store: the default design (the reference), the
  loop's initial designs in the first trust region, then batches of ``--workers`` designs chosen on
  its Gaussian processes (pipelines.optimization.loop's docstring).
- ``loop_gradients``: the loop with ``--gradients`` from an empty store: every run with its
  tangent, each round's first design the next step of SLSQP on the solver's values and gradients
  (pipelines.optimization.sqp), the second by expected improvement (its CPU, about five plain runs a run,
  is the solver workers', not the arm's).
- ``loop_warm``: the same loop started from an existing dataset of the full design space
  (``--warm-data``, which also varies speed and viscosity); its dataset is not counted in its runs
  (the "incremental" runs), and is reported apart with its cost amortised over T optimisation
  tasks: runs per task = incremental + dataset / T; the break-even T is the least T for which
  that is no more than the cold loop's runs to the same target.

The targets: the best feasible fmep_total each solver-direct arm reaches in max(budgets) runs, the
median over its seeds; the strongest arm's (the lowest) is *the* target. Runs to a target: the runs
an arm needs for a feasible design at or below it, per seed (None where a seed never gets there
within its runs), and their median, min and max, a seed that never got there counting as more
than any. The loop arms may run fewer runs than the largest budget (``--loop-budget``); the
budgets beyond have no figure. ``--gp-seeds`` and ``--botorch-seeds`` run the gp arm and the BoTorch
arms on fewer seeds, where their own model fitting, not their solver runs, costs the most (on
solver 0.4.1, 100 runs a seed: GPSampler 73 to 276 s, qLogNEI about 4.4 s of its own CPU a run).

With ``--cache DIR`` each finished arm of a seed is kept in DIR (JSON, written atomically) and
read back by a rerun with the same settings (for a budget no larger than the kept runs: an arm's
first runs do not depend on how many follow), so a killed run loses at most the arm in progress;
``--only-seed S`` runs one seed into the cache.

``--polish RUNS`` sets the reference optimum f*: the best feasible design of every arm and seed
(and, with ``--known JSON``, an earlier run's f* design, solved again), polished by RUNS solver runs
of SLSQP from it (the better of the two), and reports each arm's runs to within
REFERENCE_TOLERANCES of f* (issue 31's measure).

Printed: per arm and budget the median, min and max over the seeds of its best [Pa], the runs to
each target (and to f*), wall times per arm [s], the optimiser's own CPU per solver run [s] (its
process's, the solver's workers apart), and the warm arm's amortised cost; ``--report DIR`` writes
the same as ``optimize_efficiency.json`` and a Markdown table, ``optimize_efficiency.md``, stamped
with the solver version and the commit. Each arm's best design is
kept under ``per_seed`` with its ring values, so that it can be solved again (``--resolve`` does:
simulate_cycle of the default case with the printed values, every constraint checked, the result
under ``resolved``).

Usage: ``python benchmarks/bench_optimize_efficiency.py [--budgets 25 50 100 200] [--seeds 5]
[--gp-seeds N] [--botorch-seeds N] [--workers 2] [--arms ...] [--warm-data DIR] [--loop-budget N] [--cache DIR]
[--resolve] [--polish RUNS] [--report DIR] [--simulate solver|synthetic]`` (`make efficiency` gives
the settings of docs/benchmarks/optimize-efficiency).
``synthetic`` is :func:`synthetic_solver`, a noise-free function of the design that costs nothing:
it exercises the script, its numbers say nothing about the solver.
"""

from __future__ import annotations

import argparse
import contextlib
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

# The tlocr command's kernel pin (pipelines.cpu_kernels), before numpy loads: the arms that solve
# in this process (slsqp_sensitivities) and those whose solves run in spawned workers, which
# inherit the pin, must compute with the same kernels, else the default design's figures differ
# in their seventh digit and so do the constraints' bounds.
import pipelines  # noqa: F401  (pins on import)

# Outputs a run needs for the objective and the default constraints.
OUTPUTS = ("fmep_total", "moft_min_upper", "moft_min_lower", "contact_pressure_max", "oil_left_downstroke")
# The objective of this benchmark; bench_optimize_pareto.py gives the arms two (each minimised).
OBJECTIVE = ("fmep_total",)
SAMPLER_ARMS = ("tpe_independent", "tpe", "gp")
LOCAL_ARMS = ("slsqp", "cobyqa", "slsqp_sensitivities")
BOTORCH_ARMS = ("qlognei", "scbo")
LOOP_ARMS = ("loop", "loop_gradients", "loop_warm")  # loop_warm last: the default arms are all but it
ARMS = SAMPLER_ARMS + LOCAL_ARMS + BOTORCH_ARMS + LOOP_ARMS
# The local arms' difference step and COBYQA's first trust radius, in the unit cube. The step: as
# the loop's polish takes (POLISH_STEP), large beside the solver's FMEP noise (0.01-0.03 Pa, issue
# 31) and small beside the design space, so that noise and curvature both stay small in a difference.
LOCAL_STEP, LOCAL_RADIUS = 1e-3, 0.1
# The qlognei arm: Sobol' designs of the whole cube after the default design (GPSampler's 10
# startup trials), and optimize_acqf's restarts and raw samples (the BoTorch tutorials' 10 and 512).
BOTORCH_INITIAL, BOTORCH_RESTARTS, BOTORCH_RAW_SAMPLES = 10, 10, 512
# The scbo arm, as BoTorch's SCBO tutorial (Eriksson and Poloczek 2021) sets it: Thompson
# candidates, the trust region's first, least and largest edge (unit cube), its successes before
# it doubles, the objective's relative gain that counts as one, and the GP's noise bounds
# (standardised outputs) and length-scale bounds (unit cube).
SCBO_CANDIDATES, SCBO_LENGTH, SCBO_LENGTH_MIN, SCBO_LENGTH_MAX = 2000, 0.8, 0.5**7, 1.6
SCBO_SUCCESSES, SCBO_GAIN, SCBO_NOISE, SCBO_LENGTHSCALE = 10, 1e-3, (1e-8, 1e-3), (0.005, 4.0)
# Runs to within these fractions of the reference optimum f* (issue 31).
REFERENCE_TOLERANCES = (1e-2, 1e-3, 3e-4)


def _log(message: str) -> None:
    print(f"[bench_optimize_efficiency] {message}", file=sys.stderr, flush=True)


def synthetic_solver(case: Any) -> Any:
    """surrogate.testing's synthetic_simulate with curves that vary with the design.

    synthetic_simulate returns flat (zero) curves; its scalars are kept, and the four curves the
    surrogate learns become shapes scaled by the design's scalars [their units]. Picklable (module
    level), so the runner's processes can run it.
    """
    from dataclasses import replace

    import numpy as np

    from surrogate.testing import synthetic_simulate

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
    from pipelines.optimization.problem import ring_space

    return ring_space()


def _design(proposal: Any, summary: dict[str, Any], constraints: Sequence[Any],
            objectives: Sequence[str] = OBJECTIVE, sensitivities: Sequence[str] = ()) -> Any:  # fmt: skip
    """The verified design (pipelines.optimization.record.LoopDesign) of ``proposal`` whose solver
    row is ``summary``, judged by the loop's own rule (pipelines.optimization.verdicts.judge) on
    ``objectives`` (fmep_total [Pa] alone by default) and ``constraints``, so that every arm is
    judged alike. With ``sensitivities`` (the ring paths the row's run differentiated) the solve
    holds their derivatives (dataset.store.sensitivity_columns), and a run whose tangent failed
    somewhere (its row's reason says so) is a failed solve: its gradients are not all there."""
    from hifi_solver.dynamics.sensitivity import column_name
    from pipelines.optimization.problem import Objective
    from pipelines.optimization.record import LoopDesign, Solve
    from pipelines.optimization.verdicts import judge

    ok = summary.get("status", "ok") == "ok" and summary.get("converged", 0) == 1
    gradients = None
    if sensitivities:
        ok = ok and not summary.get("reason")
        gradients = {name: [[float(summary[column_name(name, path)]) if ok else math.nan for path in sensitivities]]
                     for name in OUTPUTS}  # fmt: skip
    solve = Solve(ok, (), {name: [float(summary.get(name, math.nan))] for name in OUTPUTS}, gradients)
    verdict = judge(solve, tuple(Objective(name) for name in objectives), constraints)
    return LoopDesign(proposal.unit, solve, verdict, proposal, solved=True)


def _run_of(design: Any, objectives: Sequence[str] = OBJECTIVE) -> dict[str, Any]:
    """A verified design as the benchmark's run: each objective's value, "feasible" and "ring"."""
    verdict = design.verdict
    return {name: verdict.objectives[name] for name in objectives} | {"feasible": verdict.feasible,
                                                                      "ring": dict(design.proposal.ring)}  # fmt: skip


def _judge(summary: dict[str, Any], ring: dict[str, float], constraints: Sequence[Any],
           objectives: Sequence[str] = OBJECTIVE) -> dict[str, Any]:  # fmt: skip
    """One solver run of the ring design ``ring`` (path -> value [its unit]) with solver row
    ``summary`` as the benchmark's run (:func:`_run_of` of its :func:`_design`)."""
    from pipelines.optimization.record import Proposal

    return _run_of(_design(Proposal((), dict(ring)), summary, constraints, objectives), objectives)


def _constraints_from(reference: dict[str, float]) -> tuple[Any, ...]:
    """The default constraints against the default design's solver values (one operating point)."""
    from pipelines.optimization.problem import default_constraints

    return default_constraints({name: float(reference[name]) for name in OUTPUTS})


def best_within(runs: Sequence[dict[str, Any]], budget: int) -> dict[str, Any] | None:
    """The feasible run of lowest fmep_total among the first ``budget`` runs (None if none is feasible)."""
    feasible = [run for run in runs[:budget] if run["feasible"]]
    return min(feasible, key=lambda run: run["fmep_total"]) if feasible else None


def runs_to_target(runs: Sequence[dict[str, Any]], target: float) -> int | None:
    """The number of runs after which a feasible run has fmep_total <= ``target`` (None: never)."""
    for count, run in enumerate(runs, start=1):
        if run["feasible"] and run["fmep_total"] <= target:
            return count
    return None


# -- optimisers on the solver -------------------------------------------------------------------


def make_sampler(arm: str, seed: int) -> Any:
    """The Optuna sampler of a solver-direct arm (module docstring)."""
    import optuna

    if arm == "tpe_independent":
        return optuna.samplers.TPESampler(seed=seed, multivariate=False, constant_liar=False)
    if arm == "tpe":
        return optuna.samplers.TPESampler(seed=seed, multivariate=True, constant_liar=True)
    if arm == "gp":
        import warnings

        with warnings.catch_warnings():  # deterministic_objective is "experimental" in Optuna 5.1, and wanted
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return optuna.samplers.GPSampler(seed=seed, deterministic_objective=True)
    raise ValueError(f"arm = {arm!r} is not allowed: expected one of {', '.join(SAMPLER_ARMS)}")


def _solve(tasks: Sequence[Any], simulate: Callable | None, pool: Any) -> list[dict]:
    """Rows of dataset.runner.run_design for ``tasks``, in their order (in this process without a pool)."""
    from dataset.runner import run_design

    if pool is None:
        return [run_design(task, simulate) for task in tasks]
    return [future.result() for future in [pool.submit(run_design, task, simulate) for task in tasks]]


def run_sampler(arm: str, seed: int, runs: int, *, workers: int, simulate: Callable | None,
                objectives: Sequence[str] = OBJECTIVE) -> dict[str, Any]:  # fmt: skip
    """The Optuna arm ``arm`` on the solver for ``runs`` solver runs (``simulate`` None:
    hifi_solver.simulate_cycle), minimising ``objectives``: the sampler behind the project's
    proposer contract (pipelines.optimization.proposer.OptunaProposer), the default design its
    first trial, alone in the first batch (its solve sets the constraints' bounds), then batches
    of ``workers``. {"runs": its runs in order (see :func:`_judge`), "constraints", "seconds":
    wall time [s]}."""
    from pipelines.optimization.problem import Objective
    from pipelines.optimization.proposer import OptunaProposer

    ring = _ring_space().variables
    proposer = OptunaProposer(make_sampler(arm, seed), ring, [Objective(name) for name in objectives],
                              enqueue=[{v.path: v.default for v in ring}], member=arm)  # fmt: skip
    return _driven(proposer, f"{arm} seed {seed}", f"{arm}-{seed}", runs, workers=workers, simulate=simulate,
                   objectives=objectives)  # fmt: skip


def _driven(proposer: Any, name: str, prefix: str, runs: int, *, workers: int, simulate: Callable | None,
            objectives: Sequence[str] = OBJECTIVE, sensitivities: bool = False) -> dict[str, Any]:  # fmt: skip
    """``proposer`` driven (pipelines.optimization.proposer.drive) for ``runs`` solver runs: the
    first batch its first design alone (the default design: its solve sets the constraints'
    bounds, :func:`_constraints_from`), then ``workers`` side by side on a pool of as many
    processes (one: in this process); dataset ids ``prefix``-k; ``sensitivities``: each run with
    its tangent for the ring variables, the designs told their gradients (:func:`_design`). Same
    result shape as :func:`run_sampler`."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from dataset.runner import DesignTask
    from hifi_solver.case import default_case
    from pipelines.optimization.proposer import drive

    space, base = _ring_space(), default_case()
    started, cpu = time.perf_counter(), time.process_time()
    history: list[dict[str, Any]] = []
    constraints: tuple[Any, ...] = ()
    pool = None
    if workers > 1:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))

    paths = tuple(space.paths) if sensitivities else ()

    def verify(proposals: Sequence[Any]) -> list[Any]:
        nonlocal constraints
        tasks = [DesignTask(f"{prefix}-{len(history) + i}", 0, len(history) + i,
                            tuple(p.ring[path] for path in space.paths), space, base, "optimisation", paths)
                 for i, p in enumerate(proposals)]  # fmt: skip
        designs = []
        for proposal, row in zip(proposals, _solve(tasks, simulate, pool), strict=True):
            if not constraints:
                if row["status"] != "ok" or row.get("converged") != 1:
                    raise RuntimeError(f"the default design's solve failed ({row['reason']}); no constraints")
                constraints = _constraints_from(row)
            designs.append(_design(proposal, row, constraints, objectives, paths))
            history.append(_run_of(designs[-1], objectives))
        if len(history) % 20 < len(proposals) or len(history) == runs:
            _log(f"{name}: {len(history)}/{runs} runs, best feasible {_fmep(best_within(history, runs))} Pa fmep_total")
        return designs

    try:
        drive(proposer, verify, budget=runs, batch=workers, first=1)
    finally:
        if pool is not None:
            pool.shutdown()
        if hasattr(proposer, "close"):
            proposer.close()
    return {"runs": history, "constraints": constraints, "seconds": time.perf_counter() - started,
            "cpu_seconds": time.process_time() - cpu}  # fmt: skip


# -- local optimisers on the solver --------------------------------------------------------------


class _Spent(Exception):
    """The arm's solver runs are spent."""


def run_local(arm: str, runs: int, *, workers: int, simulate: Callable | None,
              start_ring: dict[str, float] | None = None) -> dict[str, Any]:  # fmt: skip
    """scipy.optimize.minimize (``arm``: "slsqp" or "cobyqa") from the default design (or from
    ``start_ring``, ring values [their units], the default solved first all the same) on the solver,
    in the unit cube of the ring variables (log units where log-scaled), until ``runs`` solver runs:
    minimise fmep_total over the default's (a scale of 1) subject to every constraint's relative
    violation <= 0 (the loop's rule). SLSQP's gradients are forward differences of LOCAL_STEP
    (backward at an upper bound), the d + 1 solves of a point run side by side; COBYQA needs none
    and asks for one solve at a time (its initial trust radius LOCAL_RADIUS, a tenth of the cube as
    its documentation advises). A failed solve scores 10 and violates by 1. Deterministic: the
    start and the methods are, so one run stands for every seed. Same result shape as
    :func:`run_sampler`."""
    import numpy as np
    from scipy.optimize import minimize

    from pipelines.optimization.proposer import CallbackProposer

    variables = _ring_space().variables
    solved: dict[bytes, tuple[float, Any]] = {}  # unit point -> (objective, margins (c,))
    scale: list[float] = []  # the default design's fmep_total, the objective's unit

    def run(verified: Callable[[Any], list[Any]]) -> None:
        """The optimiser, calling ``verified`` (the proposer's) for the points it needs solved."""

        def evaluate(points: Sequence[Any]) -> None:
            """Solve the points (unit cube) not solved yet, side by side, each counted as a run."""
            missing = list({u.tobytes(): u for u in points if u.tobytes() not in solved}.values())
            for u, design in zip(missing, verified(np.array(missing)) if missing else [], strict=False):
                ok = design.verdict.ok
                if not scale:
                    scale.append(design.solve.values["fmep_total"][0])
                margins = np.array([-v if ok else -1.0 for v in design.verdict.violations.values()])
                solved[u.tobytes()] = (design.solve.values["fmep_total"][0] / scale[0] if ok else 10.0, margins)
            if any(u.tobytes() not in solved for u in points):
                raise _Spent  # the budget ended within the points

        def steps(u: Any) -> Any:
            """The difference steps (d,): forward, backward where a forward one leaves the cube."""
            return np.where(u + LOCAL_STEP <= 1.0, LOCAL_STEP, -LOCAL_STEP)

        def at(u: Any, gradient: bool) -> tuple[Any, Any]:
            u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
            points = [u] + ([u + h * e for h, e in zip(steps(u), np.eye(len(u)), strict=True)] if gradient else [])
            evaluate(points)
            return solved[u.tobytes()], [solved[p.tobytes()] for p in points[1:]]

        def objective(u: Any) -> float:
            return at(u, False)[0][0]

        def margins(u: Any) -> Any:
            return at(u, False)[0][1]

        def objective_gradient(u: Any) -> Any:
            (value, _), shifted = at(u, True)
            return (np.array([f for f, _ in shifted]) - value) / steps(np.clip(u, 0.0, 1.0))

        def margin_gradient(u: Any) -> Any:
            (_, value), shifted = at(u, True)
            return (np.array([m for _, m in shifted]) - value).T / steps(np.clip(u, 0.0, 1.0))

        default = np.array([float(v.to_unit(np.array([v.default]))[0]) for v in variables])
        start = default if start_ring is None else np.array([float(v.to_unit(np.array([start_ring[v.path]]))[0])
                                                             for v in variables])  # fmt: skip
        bounds = [(0.0, 1.0)] * len(start)
        try:
            evaluate([default])
            if arm == "slsqp":
                constraint = {"type": "ineq", "fun": margins, "jac": margin_gradient}
                minimize(objective, start, jac=objective_gradient, method="SLSQP", bounds=bounds,
                         constraints=[constraint], options={"maxiter": runs, "ftol": 1e-9})  # fmt: skip
            else:
                minimize(objective, start, method="COBYQA", bounds=bounds,
                         constraints=[{"type": "ineq", "fun": margins}],
                         options={"maxfev": runs, "initial_tr_radius": LOCAL_RADIUS})  # fmt: skip
        except _Spent:
            pass

    return _driven(CallbackProposer(run, variables, member=arm), arm, arm, runs, workers=workers, simulate=simulate)


def run_local_sensitivities(runs: int, *, workers: int, simulate: Callable | None,
                            start_ring: dict[str, float] | None = None) -> dict[str, Any]:  # fmt: skip
    """SLSQP from the default design (or ``start_ring``) as :func:`run_local`'s, but with the
    solver's design sensitivities for its gradients: every point is one run of ``simulate_cycle``
    with its tangent (``sensitivities``, docs/model.md 3.9.8), whose values and derivatives are
    those of the same run, where run_local's differences of separate solves carry the step
    control's noise over their step. Behind the proposer contract as run_local (a
    CallbackProposer driven by :func:`_driven`), one point at a time, in this process (``workers``
    unused): each run is counted once, its CPU (about three plain runs, the tangent's cost in
    docs/benchmarks/sensitivities) in the arm's. The constraints are those of the default
    design's run (the first, as for every arm). ``simulate`` must be None (the real solver).
    Same result shape as :func:`run_sampler`."""
    import numpy as np
    from scipy.optimize import minimize

    from pipelines.optimization.problem import Objective
    from pipelines.optimization.proposer import CallbackProposer
    from pipelines.optimization.sqp import slsqp_view

    if simulate is not None:
        raise ValueError("slsqp_sensitivities needs the real solver (its gradients are the solver's tangent)")
    variables = _ring_space().variables
    objective = Objective("fmep_total")

    def run(verified: Callable[[Any], list[Any]]) -> None:
        """The optimiser, calling ``verified`` (the proposer's) for each point it needs solved."""
        solved: dict[bytes, dict[str, Any]] = {}  # unit point -> {"value", "margins", "gradient", "jacobian"}
        reference: list[Any] = []  # the default design's constraints and the objective's scale

        def at(u: Any) -> dict[str, Any]:
            u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
            if u.tobytes() not in solved:
                designs = verified(u[None])
                if not designs:
                    raise _Spent
                design = designs[0]
                if not reference:  # the default design's values set the constraints, as _driven's
                    values = {name: design.solve.values[name][0] for name in OUTPUTS}
                    reference.extend((_constraints_from(values), values["fmep_total"]))
                # SLSQP's view of the run, the loop's own (pipelines.optimization.sqp): one problem for both
                solved[u.tobytes()] = slsqp_view(design, objective, reference[0], variables, reference[1])
            return solved[u.tobytes()]

        default = np.array([float(v.to_unit(np.array([v.default]))[0]) for v in variables])
        start = default if start_ring is None else np.array([float(v.to_unit(np.array([start_ring[v.path]]))[0])
                                                             for v in variables])  # fmt: skip
        with contextlib.suppress(_Spent):
            at(default)  # the reference: its values set the constraints
            minimize(lambda u: at(u)["value"], start, jac=lambda u: at(u)["gradient"], method="SLSQP",
                     bounds=[(0.0, 1.0)] * len(start),
                     constraints=[{"type": "ineq", "fun": lambda u: at(u)["margins"],
                                   "jac": lambda u: at(u)["jacobian"]}],
                     options={"maxiter": runs, "ftol": 1e-9})  # fmt: skip

    proposer = CallbackProposer(run, variables, member="slsqp_sensitivities")
    return _driven(proposer, "slsqp_sensitivities", "slsqp_sensitivities", runs, workers=1, simulate=None,
                   sensitivities=True)  # fmt: skip


# -- BoTorch's constrained qLogNEI on the solver ---------------------------------------------------


def run_botorch(seed: int, runs: int, *, workers: int, simulate: Callable | None,
                objectives: Sequence[str] = OBJECTIVE, method: str = "qlognei") -> dict[str, Any]:  # fmt: skip
    """BoTorch's constrained closed loop (its tutorial's form) on the solver for ``runs`` solver
    runs: the default design, BOTORCH_INITIAL designs of a scrambled Sobol' sample of the whole
    unit cube (seeded by ``seed``), then batches of ``workers`` designs maximising
    qLogNoisyExpectedImprovement of -fmep_total (with two ``objectives``,
    qLogNoisyExpectedHypervolumeImprovement of both negated, about the default design's values)
    with each constraint's relative violation as an outcome constraint (<= 0 met, BoTorch's
    sigmoid of every posterior sample), on a SingleTaskGP of the objectives and the constrained
    outputs (Matern-5/2 ARD, BoTorch's dimension-scaled priors and its Standardize outcome
    transform) refitted each round on every converged run, in the unit cube of the ring variables
    (log units where log-scaled); optimize_acqf with BOTORCH_RESTARTS restarts from
    BOTORCH_RAW_SAMPLES raw samples. With ``method="scbo"`` (one objective) the batches are
    SCBO's instead (:class:`_ScboRegion`: Thompson samples of one GP per output in a trust
    region). A failed solve is a run the model does not see. One torch thread, seeded per round.
    Same result shape as :func:`run_sampler`."""
    variables = _ring_space().variables
    if method not in BOTORCH_ARMS or (method == "scbo" and len(objectives) != 1):
        raise ValueError(f"method {method!r} is not allowed for {len(objectives)} objectives: expected qlognei, "
                         "or scbo for one objective")  # fmt: skip
    arm = method if len(objectives) == 1 else "qnehvi"
    proposer = _BotorchProposer(seed, runs, variables, objectives, method, workers)
    return _driven(proposer, f"{arm} seed {seed}", f"{arm}-{seed}", runs, workers=workers, simulate=simulate,
                   objectives=objectives)  # fmt: skip


class _BotorchProposer:
    """:func:`run_botorch`'s designs behind the proposer contract (pipelines.optimization.proposer):
    the default design, then the Sobol' sample, then each ask's batch by the acquisition (or SCBO's
    region); told designs that converged are the model's rows."""

    def __init__(self, seed: int, runs: int, variables: Sequence[Any], objectives: Sequence[str], method: str,
                 workers: int) -> None:  # fmt: skip
        self.seed, self.runs, self.variables, self.objectives = seed, runs, tuple(variables), tuple(objectives)
        self.region = _ScboRegion(len(variables), workers) if method == "scbo" else None
        self.told = 0  # designs told so far
        self.inputs: list[Any] = []  # unit points of the converged runs
        self.outputs: list[list[float]] = []  # their objectives and constrained outputs
        self.constraints: tuple[Any, ...] = ()
        self.modelled = False  # whether the last ask's designs came from the model (SCBO's region moves after those)

    def _proposals(self, unit: Any) -> list[Any]:
        from pipelines.optimization.proposer import proposal_at

        return [proposal_at(self.variables, u, "botorch") for u in unit]

    def ask(self, count: int) -> list[Any]:
        import numpy as np

        from pipelines.optimization.acquisition import sobol_points

        if self.told == 0:
            return self._proposals(np.array([[float(v.to_unit(np.array([v.default]))[0]) for v in self.variables]]))
        if self.told == 1 and (initial := min(BOTORCH_INITIAL, self.runs - self.told)) > 0:
            return self._proposals(sobol_points(len(self.variables), initial, np.random.default_rng(self.seed)))
        return self._proposals(self._chosen(count).detach().numpy())

    def tell(self, designs: Sequence[Any]) -> None:
        import numpy as np
        import torch

        if not self.constraints:
            self.constraints = _constraints_from({name: values[0] for name, values in designs[0].solve.values.items()})
        known = len(self.outputs)
        for design in designs:
            if design.verdict.ok:
                values = design.solve.values
                self.inputs.append(np.asarray(design.unit, dtype=float))
                self.outputs.append([values[name][0] for name in self.objectives]
                                    + [values[c.name][0] for c in self.constraints])  # fmt: skip
        if self.region is not None and self.modelled:
            new = torch.tensor(np.array(self.outputs[known:], dtype=float).reshape(-1, 1 + len(self.constraints)),
                               dtype=torch.float64)  # fmt: skip
            self.region.update(-new[:, 0], _violations(new, self.constraints))  # the batch's converged runs
        self.modelled = False
        self.told += len(designs)

    def _violation(self, k: int) -> Callable[..., Any]:
        c = self.constraints[k]
        sign = 1.0 if c.kind == "max" else -1.0
        column = len(self.objectives) + k
        return lambda samples, c=c, sign=sign: sign * (samples[..., column] - c.bound) / abs(c.bound)

    def _chosen(self, batch: int) -> Any:
        """The next ``batch`` designs (batch, d) of the model (module docstring of :func:`run_botorch`)."""
        import warnings

        import numpy as np
        import torch
        from botorch.acquisition.logei import qLogNoisyExpectedImprovement
        from botorch.acquisition.multi_objective.logei import qLogNoisyExpectedHypervolumeImprovement
        from botorch.acquisition.multi_objective.objective import WeightedMCMultiOutputObjective
        from botorch.acquisition.objective import GenericMCObjective
        from botorch.exceptions.warnings import BotorchWarning
        from botorch.fit import fit_gpytorch_mll
        from botorch.models import SingleTaskGP
        from botorch.models.transforms.outcome import Standardize
        from botorch.optim import optimize_acqf
        from gpytorch.mlls import ExactMarginalLogLikelihood
        from linear_operator.utils.warnings import NumericalWarning

        from surrogate.threads import fixed_threads

        self.modelled = True
        dimension, objectives = len(self.variables), self.objectives
        bounds = torch.stack([torch.zeros(dimension), torch.ones(dimension)]).double()
        with fixed_threads(), torch.random.fork_rng(), warnings.catch_warnings():
            # The default design sits on every bound, so its sampled violations straddle zero and
            # BoTorch may call every baseline point infeasible: its advice (probability of
            # feasibility alone) is not the tutorial's arm; qLogNEI then weighs feasibility itself.
            warnings.filterwarnings("ignore", "When all training points are infeasible", BotorchWarning)
            # gpytorch's own clamp of round-off negative variances to 1e-10, as BoTorch runs it
            warnings.filterwarnings("ignore", "Negative variance values detected", NumericalWarning)
            torch.manual_seed(self.seed * 1000 + self.told)
            x, y = (torch.tensor(np.array(a), dtype=torch.float64) for a in (self.inputs, self.outputs))
            if self.region is not None:
                return self.region.batch(x, -y[:, 0], _violations(y, self.constraints), batch)
            model = SingleTaskGP(x, y, outcome_transform=Standardize(m=y.shape[1]))
            fit_gpytorch_mll(ExactMarginalLogLikelihood(model.likelihood, model))
            limits = [self._violation(k) for k in range(len(self.constraints))]
            if len(objectives) == 1:
                acquisition = qLogNoisyExpectedImprovement(
                    model, x, objective=GenericMCObjective(lambda samples, X=None: -samples[..., 0]),
                    constraints=limits)  # fmt: skip
            else:
                # Maximised: the negated objectives, about the default design's (the first run's).
                reference = [-v for v in self.outputs[0][: len(objectives)]]
                acquisition = qLogNoisyExpectedHypervolumeImprovement(
                    model, reference, x, constraints=limits, prune_baseline=True,
                    objective=WeightedMCMultiOutputObjective(-torch.ones(len(objectives), dtype=torch.float64),
                                                             outcomes=list(range(len(objectives)))),
                )  # fmt: skip
            chosen, _ = optimize_acqf(acquisition, bounds=bounds, q=batch, num_restarts=BOTORCH_RESTARTS,
                                      raw_samples=BOTORCH_RAW_SAMPLES)  # fmt: skip
        return chosen


def _violations(y: Any, constraints: Sequence[Any]) -> Any:
    """Each constraint's relative violation (n, c) of the outputs y (n, 1 + c) [their units]: <= 0 met."""
    import torch

    columns = [(1.0 if c.kind == "max" else -1.0) * (y[:, 1 + k] - c.bound) / abs(c.bound)
               for k, c in enumerate(constraints)]  # fmt: skip
    return torch.stack(columns, dim=-1)


class _ScboRegion:
    """SCBO's trust region (BoTorch's tutorial, Eriksson and Poloczek 2021): an edge ``length``
    (unit cube) about the best design, doubling after SCBO_SUCCESSES batches whose best improved
    (by SCBO_GAIN relative, or became feasible, or, while none is, violated less) and halving
    after max(4, d) / batch failing ones; below SCBO_LENGTH_MIN it starts again at SCBO_LENGTH
    about the same best (the tutorial stops there; this benchmark spends its budget)."""

    def __init__(self, dimension: int, batch: int) -> None:
        self.dimension = dimension
        self.length = SCBO_LENGTH
        self.failure_tolerance = math.ceil(max(4.0 / batch, dimension / batch))
        self.successes = self.failures = 0
        self.best_value = -math.inf  # maximised: -fmep_total
        self.best_violations: Any = None  # (c,), None before any run
        self.restarts = 0

    @staticmethod
    def best_index(values: Any, violations: Any) -> int:
        """The best of values (n,) (maximised) among the rows meeting every constraint (n, c) of
        ``violations``, else the least total violation."""
        feasible = (violations <= 0).all(dim=-1)
        if feasible.any():
            return int(values.masked_fill(~feasible, -math.inf).argmax())
        return int(violations.clamp(min=0).sum(dim=-1).argmin())

    def update(self, values: Any, violations: Any) -> None:
        """The region after a batch of converged runs (values (n,), violations (n, c); n may be 0)."""
        improved = False
        if len(values):
            best = self.best_index(values, violations)
            value, violation = float(values[best]), violations[best]
            if self.best_violations is None:
                improved = True
            elif bool((violation <= 0).all()):
                improved = value > self.best_value + SCBO_GAIN * abs(self.best_value) \
                    or bool((self.best_violations > 0).any())  # fmt: skip
            else:
                improved = float(violation.clamp(min=0).sum()) < float(self.best_violations.clamp(min=0).sum())
            if improved:
                self.best_value, self.best_violations = value, violation
        self.successes, self.failures = (self.successes + 1, 0) if improved else (0, self.failures + 1)
        if self.successes == SCBO_SUCCESSES:
            self.length, self.successes = min(2.0 * self.length, SCBO_LENGTH_MAX), 0
        elif self.failures == self.failure_tolerance:
            self.length, self.failures = self.length / 2.0, 0
        if self.length < SCBO_LENGTH_MIN:
            self.length, self.restarts = SCBO_LENGTH, self.restarts + 1

    def batch(self, x: Any, values: Any, violations: Any, count: int) -> Any:
        """``count`` designs (count, d) by constrained Thompson sampling (one draw of the posterior
        of each output's GP, fitted on x (n, d), values (n,) and violations (n, c)) among
        SCBO_CANDIDATES perturbations of the best design in the region: each coordinate replaced
        by a scrambled Sobol' point's with probability min(1, 20 / d), at least one."""
        import torch
        from botorch.generation.sampling import ConstrainedMaxPosteriorSampling
        from botorch.models import ModelListGP

        dimension = self.dimension
        center = x[self.best_index(values, violations)]
        low = (center - self.length / 2).clamp(0.0, 1.0)
        high = (center + self.length / 2).clamp(0.0, 1.0)
        sobol = torch.quasirandom.SobolEngine(dimension, scramble=True)
        perturbed = low + (high - low) * sobol.draw(SCBO_CANDIDATES).to(torch.float64)
        mask = torch.rand(SCBO_CANDIDATES, dimension) <= min(20.0 / dimension, 1.0)
        untouched = torch.where(mask.sum(dim=1) == 0)[0]
        mask[untouched, torch.randint(0, dimension, size=(len(untouched),))] = True
        candidates = center.expand(SCBO_CANDIDATES, dimension).clone()
        candidates[mask] = perturbed[mask]
        models = [self._fitted(x, column) for column in (values, *violations.T)]
        sampling = ConstrainedMaxPosteriorSampling(model=models[0], constraint_model=ModelListGP(*models[1:]),
                                                   replacement=False)  # fmt: skip
        with torch.no_grad():
            return sampling(candidates, num_samples=count)

    def _fitted(self, x: Any, column: Any) -> Any:
        """The tutorial's GP of one output: Matern-5/2 ARD in a scale kernel, bounded noise and
        length scales, standardised output, fitted by marginal likelihood."""
        from botorch.fit import fit_gpytorch_mll
        from botorch.models import SingleTaskGP
        from botorch.models.transforms.outcome import Standardize
        from gpytorch.constraints import Interval
        from gpytorch.kernels import MaternKernel, ScaleKernel
        from gpytorch.likelihoods import GaussianLikelihood
        from gpytorch.mlls import ExactMarginalLogLikelihood

        kernel = ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=self.dimension,
                                          lengthscale_constraint=Interval(*SCBO_LENGTHSCALE)))  # fmt: skip
        model = SingleTaskGP(x, column[:, None], covar_module=kernel,
                             likelihood=GaussianLikelihood(noise_constraint=Interval(*SCBO_NOISE)),
                             outcome_transform=Standardize(m=1))  # fmt: skip
        fit_gpytorch_mll(ExactMarginalLogLikelihood(model.likelihood, model))
        return model


# -- the surrogate loop -------------------------------------------------------------------------


def run_loop(seed: int, budget: int, *, workers: int, simulate: Callable | None, folder: Path,
             warm_data: Path | None = None, objectives: Sequence[str] = OBJECTIVE,
             gradients: bool = False) -> dict[str, Any]:  # fmt: skip
    """pipelines.optimization.loop.optimize for ``budget`` solver runs, the reference included, working in
    ``folder``: from an empty store of the ring variables, or from a copy of ``warm_data``; with
    ``gradients`` the loop's --gradients (an empty store with sensitivities: its SQP on the
    solver's tangent, pipelines.optimization.sqp).
    {"runs": its runs in order (reference, initial designs, candidates; see :func:`_judge`),
    "constraints", "dataset_runs": the warm dataset's rows (0 cold), "seconds": wall time [s]}."""
    import shutil

    from dataset.store import StoreWriter, load_dataset, new_metadata
    from hifi_solver.case import default_case
    from pipelines.optimization.loop import RECORD, LoopOptions, optimize
    from pipelines.optimization.problem import Objective
    from pipelines.optimization.record import history as loop_history

    started, cpu = time.perf_counter(), time.process_time()
    store, uri = folder / "store", f"sqlite:///{folder / 'mlflow.db'}"
    if warm_data is None:
        with StoreWriter(store, new_metadata(_ring_space(), default_case(), seed, [], sensitivities=gradients)):
            pass  # an empty store: the loop's runs are all there is
        dataset_runs = 0
    else:
        shutil.copytree(warm_data, store, ignore=shutil.ignore_patterns(".lock", ".dask"))
        dataset_runs = len(load_dataset(store, curves=False).designs)
    options = LoopOptions(budget=budget - 1, batch=workers, seed=seed, gradients=gradients,
                          objectives=tuple(Objective(name) for name in objectives), workers=workers)  # fmt: skip
    arm = "loop_gradients" if gradients else "loop" if warm_data is None else "loop_warm"
    optimize(store, options, out=folder / "loop", tracking_uri=uri, simulate=simulate,
             log=lambda line: _log(f"{arm} seed {seed}: {line}"))  # fmt: skip
    record = json.loads((folder / "loop" / RECORD).read_text())
    reference = {name: values[0] for name, values in record["reference"].items() if name in OUTPUTS}
    constraints = _constraints_from(reference)
    if [c.describe() for c in constraints] != record["constraints"]:
        raise RuntimeError(f"the constraints rebuilt from the reference {constraints} differ from the loop's "
                           f"{record['constraints']}")  # fmt: skip
    default = {v.path: v.default for v in _ring_space().variables}
    history = [_judge({"status": "ok", "converged": 1} | reference, default, constraints, objectives)]
    for design in loop_history(record):
        if design.solved:
            history.append({**{name: design.verdict.objectives[name] for name in objectives},
                            "feasible": design.verdict.feasible, "ring": dict(design.proposal.ring)})  # fmt: skip
    return {"runs": history[:budget], "constraints": constraints, "dataset_runs": dataset_runs,
            "seconds": time.perf_counter() - started, "cpu_seconds": time.process_time() - cpu}  # fmt: skip


# -- the comparison -----------------------------------------------------------------------------


def _fmep(run: dict[str, Any] | None) -> str:
    return "none feasible" if run is None else f"{run['fmep_total']:.6g}"


def _spread(values: Sequence[float | None]) -> dict[str, Any]:
    """Median, min and max of per-seed figures (NaN when a seed has none)."""
    if not values or any(v is None or not math.isfinite(v) for v in values):
        return dict.fromkeys(("median", "min", "max"), math.nan)
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def _reach(counts: Sequence[int | None]) -> dict[str, Any]:
    """Runs to a target over the seeds (None: not within the seed's runs): each seed's, how many
    reached it, and the median, min and max counting a seed that did not as more than any (None
    where that is the figure)."""
    ranked = sorted(math.inf if c is None else c for c in counts)
    figure = {"median": statistics.median(ranked), "min": ranked[0], "max": ranked[-1]} if ranked else {}
    return {"per_seed": list(counts), "reached": sum(c is not None for c in counts),
            **{k: None if math.isinf(v) else v for k, v in figure.items()}}  # fmt: skip


def _cached(folder: Path | None, arm: str, settings: dict[str, Any], run: Callable[[], dict[str, Any]]
            ) -> dict[str, Any]:  # fmt: skip
    """The result of ``run()`` for one arm and seed, kept in ``folder`` (None: not kept) as JSON;
    read back instead of run when kept with equal ``settings``. Constraints come back as such."""
    from hifi_solver.files import write_atomic
    from pipelines.optimization.problem import Constraint

    if folder is None:
        return run()
    path = folder / f"{arm}-seed{settings['seed']}.json"
    if path.exists():
        kept = json.loads(path.read_text())
        # Runs kept from a larger budget serve a smaller one: an arm's first runs do not depend on
        # how many follow (each method chooses its next runs from the ones before).
        same = {k: v for k, v in kept["settings"].items() if k != "budget"} == {
            k: v for k, v in settings.items() if k != "budget"}  # fmt: skip
        if same and kept["settings"]["budget"] >= settings["budget"]:
            _log(f"{arm} seed {settings['seed']}: read from {path}")
            result = kept["result"] | {"runs": kept["result"]["runs"][: settings["budget"]]}
            return result | {"constraints": tuple(Constraint(**c) for c in kept["result"]["constraints"])}
    result = run()
    folder.mkdir(parents=True, exist_ok=True)
    stored = result | {"constraints": [dataclasses.asdict(c) for c in result["constraints"]]}
    write_atomic(path, json.dumps({"settings": settings, "result": stored}))
    return result


def resolve(ring: dict[str, float], constraints: Sequence[Any]) -> dict[str, Any]:
    """simulate_cycle of the default case with the ring values ``ring`` as printed: its fmep_total
    [Pa], whether it converged and the value and margin of every constraint."""
    from hifi_solver import simulate_cycle
    from hifi_solver.case import default_case

    result = simulate_cycle(default_case().replace(**ring))
    checks = {c.describe(): {"value": result.scalars[c.name], "met": bool(c.violation(result.scalars[c.name]) <= 0)}
              for c in constraints}  # fmt: skip
    return {"fmep_total": result.scalars["fmep_total"], "converged": bool(result.converged), "constraints": checks,
            "feasible": bool(result.converged) and all(check["met"] for check in checks.values())}  # fmt: skip


def checked_budgets(args: argparse.Namespace) -> list[int]:
    """The sorted budgets of parsed ``args``, once --seeds, --workers and --budgets are checked."""
    budgets = sorted(set(args.budgets))
    for name, value, low in (("--seeds", args.seeds, 1), ("--workers", args.workers, 1), ("--budgets", budgets[0], 2)):
        if value < low:
            raise ValueError(f"{name} {value} is not allowed: expected >= {low}")
    return budgets


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the comparison; prints the JSON object on stdout and returns it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budgets", type=int, nargs="+", default=[25, 50, 100, 200], help="solver runs per arm")
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0 .. SEEDS-1")
    parser.add_argument("--only-seed", type=int, help="run this one seed into --cache")
    parser.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS[:-1]), metavar="ARM",
                        help=f"arms to run: {', '.join(ARMS)} (default all but loop_warm)")  # fmt: skip
    parser.add_argument("--warm-data", type=Path, help="the dataset loop_warm starts from")
    parser.add_argument("--loop-budget", type=int, help="solver runs of the loop arms (default the largest budget)")
    parser.add_argument("--gp-seeds", type=int, help="seeds of the gp arm, 0 .. GP_SEEDS-1 (default --seeds): its "
                        "own model fitting, not its solver runs, makes it one of the slowest arms")  # fmt: skip
    parser.add_argument("--botorch-seeds", type=int, help="seeds of the qlognei arm, 0 .. BOTORCH_SEEDS-1 (default "
                        "--gp-seeds): as slow as gp")  # fmt: skip
    parser.add_argument("--workers", type=int, default=2, help="solver processes, and designs per batch")
    parser.add_argument("--cache", type=Path, help="folder keeping each finished arm of a seed")
    parser.add_argument("--resolve", action="store_true", help="solve each arm's best designs again")
    parser.add_argument("--simulate", choices=("solver", "synthetic"), default="solver")
    parser.add_argument(
        "--polish",
        type=int,
        default=0,
        metavar="RUNS",
        help="solver runs of SLSQP from the best design of every arm, for the reference optimum f*",
    )
    parser.add_argument("--report", type=Path, metavar="DIR", help="write the figures there as JSON and Markdown "
                        "(e.g. docs/benchmarks/optimize-efficiency)")  # fmt: skip
    parser.add_argument("--known", type=Path, metavar="JSON", help="an earlier optimize_efficiency.json whose f* "
                        "design, solved again, is a candidate for this run's f* (with --polish)")  # fmt: skip
    args = parser.parse_args(argv)
    budgets = checked_budgets(args)
    if args.only_seed is not None and args.cache is None:
        raise ValueError("--only-seed needs --cache: its arms are kept there for a run of all the seeds")
    if ("loop_warm" in args.arms) != (args.warm_data is not None):
        raise ValueError("--warm-data DIR and the arm loop_warm go together: give both or neither")
    simulate = synthetic_solver if args.simulate == "synthetic" else None
    gp_seeds = args.seeds if args.gp_seeds is None else args.gp_seeds
    loop_budget = budgets[-1] if args.loop_budget is None else args.loop_budget
    if not 2 <= loop_budget <= budgets[-1]:
        raise ValueError(f"--loop-budget {loop_budget} is not allowed: expected 2 .. the largest budget")
    botorch_seeds = gp_seeds if args.botorch_seeds is None else args.botorch_seeds
    for name, value in (("--gp-seeds", gp_seeds), ("--botorch-seeds", botorch_seeds)):
        if not 1 <= value <= args.seeds:
            raise ValueError(f"{name} {value} is not allowed: expected 1 .. --seeds ({args.seeds})")

    import optuna

    from dataset.store import git_commit
    from hifi_solver import SOLVER_VERSION

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if simulate is None:
        from dataset.runner import prepare_tables
        from hifi_solver.case import default_case

        prepare_tables(default_case())  # built once here, loaded by every process
    started = time.perf_counter()
    largest = budgets[-1]
    seeds = range(args.seeds) if args.only_seed is None else [args.only_seed]
    results: dict[str, list[dict[str, Any]]] = {arm: [] for arm in args.arms}
    for seed in seeds:
        settings = {"simulate": args.simulate, "solver_version": SOLVER_VERSION, "budget": largest, "seed": seed,
                    "workers": args.workers}  # fmt: skip
        for arm in args.arms:
            if arm == "gp" and args.only_seed is None and seed >= gp_seeds:
                continue
            if arm in BOTORCH_ARMS and args.only_seed is None and seed >= botorch_seeds:
                continue
            if arm in LOCAL_ARMS and seed > 0:
                continue  # deterministic (run_local)
            if arm in SAMPLER_ARMS:

                def work(arm: str = arm, seed: int = seed) -> dict[str, Any]:
                    return run_sampler(arm, seed, largest, workers=args.workers, simulate=simulate)
            elif arm in LOCAL_ARMS:

                def work(arm: str = arm) -> dict[str, Any]:
                    if arm == "slsqp_sensitivities":
                        return run_local_sensitivities(largest, workers=args.workers, simulate=simulate)
                    return run_local(arm, largest, workers=args.workers, simulate=simulate)
            elif arm in BOTORCH_ARMS:

                def work(seed: int = seed, arm: str = arm) -> dict[str, Any]:
                    return run_botorch(seed, largest, workers=args.workers, simulate=simulate, method=arm)
            else:
                warm = args.warm_data if arm == "loop_warm" else None
                runs = loop_budget

                def work(seed: int = seed, warm: Path | None = warm, runs: int = runs,
                         arm: str = arm) -> dict[str, Any]:  # fmt: skip
                    with tempfile.TemporaryDirectory(prefix="bench-efficiency-") as folder:
                        return run_loop(seed, runs, workers=args.workers, simulate=simulate, folder=Path(folder),
                                        warm_data=warm, gradients=arm == "loop_gradients")  # fmt: skip

            extra = {"budget": loop_budget} if arm in LOOP_ARMS else {}
            extra |= {"warm_data": str(args.warm_data.resolve())} if arm == "loop_warm" else {}
            results[arm].append(_cached(args.cache, arm, settings | extra, work))
    constraints = [c.describe() for c in next(iter(results.values()))[0]["constraints"]]
    for arm, per_seed in results.items():
        for seed, result in zip(seeds, per_seed, strict=False):
            if [c.describe() for c in result["constraints"]] != constraints:
                raise RuntimeError(f"{arm} seed {seed}: other constraints than the first arm's {constraints}")

    # A budget beyond the loop arms' --loop-budget has no figure (NaN); an arm that ended by itself
    # before a budget (a local method converged) keeps its best there.
    table = {arm: {str(b): _spread([(best_within(r["runs"], b) or {}).get("fmep_total")
                                    if b <= len(r["runs"]) or arm not in LOOP_ARMS else None for r in per_seed])
                   for b in budgets}
             for arm, per_seed in results.items()}  # fmt: skip
    direct = [arm for arm in results if arm in SAMPLER_ARMS + LOCAL_ARMS + BOTORCH_ARMS]
    strongest = min(direct, key=lambda arm: table[arm][str(largest)]["median"]) if direct else None
    # Each solver-direct arm's result in max(budgets) runs is a target; the strongest's is the one.
    targets = {arm: table[arm][str(largest)]["median"] for arm in direct}
    arms: dict[str, Any] = {}
    for arm, per_seed in results.items():
        bests = [best_within(r["runs"], len(r["runs"])) for r in per_seed]
        arms[arm] = {
            "seeds": list(seeds)[: len(per_seed)],
            "best": table[arm],
            "runs_to_target": {
                target_arm: {"target": value, **_reach([runs_to_target(r["runs"], value) for r in per_seed])}
                for target_arm, value in targets.items()
            },
            "runs": [len(r["runs"]) for r in per_seed],
            "wall_seconds": {
                "per_seed": [r["seconds"] for r in per_seed],
                "total": sum(r["seconds"] for r in per_seed),
            },
            # The arm's own process: the optimiser (and the runs' dispatch), not the solver's workers.
            "optimizer_cpu_seconds_per_run": _spread(
                [r.get("cpu_seconds", math.nan) / len(r["runs"]) for r in per_seed]
            ),
            "per_seed": bests,
        }
        if args.resolve:
            arms[arm]["resolved"] = [None if b is None else resolve(b["ring"], per_seed[0]["constraints"])
                                     for b in bests]  # fmt: skip
    reference = None
    if args.polish:
        reference = _reference_optimum(results, seeds, args, simulate, settings)
        if args.resolve:
            reference["resolved"] = resolve(reference["ring"], next(iter(results.values()))[0]["constraints"])
        for arm, per_seed in results.items():
            arms[arm]["runs_to_reference"] = {
                f"{tolerance:g}": {"target": reference["fmep_total"] * (1 + tolerance),
                                   **_reach([runs_to_target(r["runs"], reference["fmep_total"] * (1 + tolerance))
                                             for r in per_seed])}
                for tolerance in REFERENCE_TOLERANCES
            }  # fmt: skip
    figures: dict[str, Any] = {
        "benchmark": "optimize_efficiency", "commit": git_commit(), "reference_optimum": reference,
        "simulate": args.simulate, "solver_version": SOLVER_VERSION,
        "seeds": list(seeds), "workers": args.workers, "budgets": budgets, "constraints": constraints, "unit": "Pa",
        "default_fmep_total": next(iter(results.values()))[0]["runs"][0]["fmep_total"],
        "strongest_direct_arm": strongest, "target_fmep_total": targets.get(strongest, math.nan), "arms": arms,
    }  # fmt: skip
    if "loop_warm" in results and "loop" in results:
        dataset = results["loop_warm"][0]["dataset_runs"]
        figures["warm_start"] = {"dataset_runs": dataset}
        for target_arm in targets:
            warm = arms["loop_warm"]["runs_to_target"][target_arm]["median"]
            cold = arms["loop"]["runs_to_target"][target_arm]["median"]
            saved = None if warm is None or cold is None else cold - warm
            figures["warm_start"][target_arm] = {
                "incremental_runs_to_target": warm,
                "cold_runs_to_target": cold,
                "amortised_runs_per_task": None if warm is None else {str(t): warm + dataset / t for t in (1, 10, 100)},
                # The least number of tasks T with incremental + dataset / T <= cold.
                "break_even_tasks": math.ceil(dataset / saved) if saved else None,
            }
    figures["wall_seconds_total"] = time.perf_counter() - started
    if args.report is not None:
        from hifi_solver.files import write_atomic

        args.report.mkdir(parents=True, exist_ok=True)
        write_atomic(args.report / "optimize_efficiency.json", json.dumps(figures, indent=1) + "\n")
        write_atomic(args.report / "optimize_efficiency.md", markdown(figures))
    print(json.dumps(figures))
    return figures


def _reference_optimum(results: dict[str, list[dict[str, Any]]], seeds: Sequence[int], args: argparse.Namespace,
                       simulate: Callable | None, settings: dict[str, Any]) -> dict[str, Any]:  # fmt: skip
    """f*: the best feasible run of every arm and seed, polished by ``args.polish`` runs of SLSQP on
    the solver (:func:`run_local` from it), the better of the two; with where it came from."""
    known = [(best_within(r["runs"], len(r["runs"])), arm, seed) for arm, per_seed in results.items()
             for seed, r in zip(seeds, per_seed, strict=False)]  # fmt: skip
    known = [k for k in known if k[0] is not None]
    if args.known is not None:
        # An earlier run's f* stays a candidate (an arm's best depends on which arms and seeds ran).
        earlier = json.loads(args.known.read_text())["reference_optimum"]["ring"]
        constraints = next(iter(results.values()))[0]["constraints"]
        again = resolve(earlier, constraints) if simulate is None else _judge_synthetic(earlier, constraints, simulate)
        if again["feasible"]:
            known.append(({"fmep_total": again["fmep_total"], "feasible": True, "ring": earlier}, "known", None))
        else:
            _log(f"the f* design of {args.known} does not meet the constraints when solved again; not a candidate")
    if not known:
        raise RuntimeError("no arm found a feasible design: no reference optimum")
    best, arm, seed = min(known, key=lambda k: k[0]["fmep_total"])

    def work() -> dict[str, Any]:
        return run_local("slsqp", args.polish, workers=args.workers, simulate=simulate, start_ring=best["ring"])

    start = {"polish_from": best["ring"], "budget": args.polish, "seed": 0}
    polished = _cached(args.cache, "polish", settings | start, work)
    end = best_within(polished["runs"], len(polished["runs"]))
    final = end if end is not None and end["fmep_total"] < best["fmep_total"] else best
    origin = {"arm": arm, "seed": seed} | ({"file": str(args.known)} if args.known is not None else {})
    return {"fmep_total": final["fmep_total"], "ring": final["ring"], "best_known": best["fmep_total"],
            "best_known_from": origin, "polish_runs": len(polished["runs"]),
            "polish_gain": best["fmep_total"] - final["fmep_total"]}  # fmt: skip


def _judge_synthetic(ring: dict[str, float], constraints: Sequence[Any], simulate: Callable) -> dict[str, Any]:
    """:func:`resolve`'s verdict with the stand-in solver: fmep_total and whether every constraint is met."""
    from hifi_solver.case import default_case

    result = simulate(default_case().replace(**ring))
    run = _judge({"status": "ok", "converged": int(result.converged)} | result.scalars, ring, constraints)
    return {"fmep_total": run["fmep_total"], "feasible": run["feasible"]}


def markdown(figures: dict[str, Any]) -> str:
    """The figures as a Markdown page: per arm the best at each budget and the runs to f*."""
    budgets = figures["budgets"]
    reference = figures.get("reference_optimum")

    def spread(figure: dict[str, Any], digits: int = 0) -> str:
        if not math.isfinite(figure.get("median", math.nan)):
            return "-"
        return f"{figure['median']:.{digits}f} ({figure['min']:.{digits}f} - {figure['max']:.{digits}f})"

    def reach(figure: dict[str, Any]) -> str:
        seeds = len(figure["per_seed"])
        median = "never" if figure["median"] is None else f"{figure['median']:g}"
        return f"{median} ({figure['reached']}/{seeds})"

    lines = [f"# Solver runs to a good ring (written by benchmarks/bench_optimize_efficiency.py, solver "
             f"{figures['solver_version']}, commit {(figures.get('commit') or 'unknown')[:12]})", "",
             "Minimise fmep_total at 1200 rpm over the 9 ring variables, subject to "
             f"{'; '.join(figures['constraints'])} "
             f"(the default design's values; its fmep_total {figures['default_fmep_total']:.1f} Pa). "
             f"{figures['workers']} solver runs side by side; seeds {figures['seeds']}.", ""]  # fmt: skip
    if reference:
        origin = reference["best_known_from"]
        where = "the earlier f*, solved again" if origin["arm"] == "known" else f"{origin['arm']} seed {origin['seed']}"
        lines += [f"Reference optimum f* = {reference['fmep_total']:.2f} Pa: the best design of every arm "
                  f"{'and the f* design of ' + origin['file'] + ' ' if 'file' in origin else ''}"
                  f"({reference['best_known']:.2f} Pa, {where}) polished by {reference['polish_runs']} solver runs of "
                  f"SLSQP (gain {reference['polish_gain']:.2f} Pa)"
                  + (f"; solved again from its printed values: {reference['resolved']['fmep_total']:.2f} Pa, every "
                     f"constraint {'met' if reference['resolved']['feasible'] else 'NOT met'}"
                     if "resolved" in reference else "") + ".", ""]  # fmt: skip
    tolerances = [f"{t:g}" for t in REFERENCE_TOLERANCES] if reference else []
    header = ["arm", *[f"best in {b} runs [Pa]" for b in budgets],
              *[f"runs to f* + {float(t):.2%}" for t in tolerances], "optimiser CPU per run [s]"]  # fmt: skip
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for arm, figure in figures["arms"].items():
        row = [arm, *[spread(figure["best"][str(b)], 1) for b in budgets]]
        row += [reach(figure["runs_to_reference"][t]) for t in tolerances]
        row.append(spread(figure["optimizer_cpu_seconds_per_run"], 2))
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Median (min - max) over the seeds; runs to a target: median (seeds that reached it / seeds), "
              "a seed that never did counting as more than any. slsqp and cobyqa start from the default design and "
              "are deterministic: one run; a local arm that converged before a budget keeps its best there. The "
              "optimiser's CPU is its own process's, the solver's workers apart (slsqp_sensitivities solves in "
              "its own process, its tangent included: its CPU is the solver's).", "",
              "Solver runs of each arm, by seed: "
              + "; ".join(f"{arm} {', '.join(map(str, figure['runs']))}" for arm, figure in figures["arms"].items())
              + "."]  # fmt: skip
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
