"""The step study of the design sensitivities (issue 30): where their central differences and the
run's tangent stand.

For the default design and ``--designs`` Latin hypercube designs of the default space (seed 0),
every derivative of seven figures (fmep_total, fmep_viscous, fmep_boundary, both MOFT minima, both
oil-left figures) with respect to each of the space's eleven variables, by
:func:`hifi_solver.dynamics.sensitivity.finite_difference_sensitivities` at three relative steps (1e-3,
1e-4, 1e-5: the default in the middle). Reported per figure, over every design and variable:

- ``plateau``: the largest change from the default step to the one ten times smaller, relative to
  the larger of the derivative and the output's spread over the space per variable range (the
  scale of a derivative "near zero", as issue 30 words it);
- ``truncation``: the same from the step ten times larger to the default one;
- the (design, variable, step) differences that failed (a perturbed run whose Newton did not reach
  its tolerance on the base run's grid), left out of the two.

On a plateau both are small and the first is smaller still. The tangent
(:func:`hifi_solver.dynamics.sensitivity.tangent_sensitivities`) at three relative steps (1e-7, 1e-8,
1e-9: the default in the middle), at the differences' Newton tolerance (so on the same step grid),
is measured the same way:

- ``against differences``: the tangent at its default step against the central differences at theirs;
- ``plateau`` and ``truncation`` of its own steps, as above (the smaller step's change grows with
  round-off, the larger's with truncation);
- ``default tolerance``: the tangent of a plain run (the default Newton tolerance, its own step
  grid: what ``simulate_cycle(case, sensitivities=...)`` gives) against the differences.

Writes JSON and Markdown tables
(``--out DIR``, stamped with the solver version and commit); the run's processes (``--workers``)
each solve whole designs.

Usage: ``python validation/sensitivity_study.py [--designs 12] [--workers 2] [--out DIR]``
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

FIGURES = ("fmep_total", "fmep_viscous", "fmep_boundary", "moft_min_upper", "moft_min_lower", "oil_left_downstroke",
           "oil_left_upstroke")  # fmt: skip
STEPS = (1e-3, 1e-4, 1e-5)
TANGENT_STEPS = (1e-7, 1e-8, 1e-9)
PLAIN = "default tolerance"  # the tangent of a plain run


def _study(assignments: dict[str, float]) -> dict[str, Any]:
    """One design's values and derivatives at every step, by differences and by the tangent (runs in a worker)."""
    from dataset.design_space import default_design_space
    from hifi_solver import default_case
    from hifi_solver.dynamics.sensitivity import (
        DEFAULT_NEWTON_TOLERANCE,
        finite_difference_sensitivities,
        tangent_sensitivities,
    )

    case = default_case().replace(**assignments)
    paths = list(default_design_space().paths)
    found = {str(step): finite_difference_sensitivities(case, paths, relative_step=step) for step in STEPS}
    tight = case.replace(**{"numerics.newton_tolerance": DEFAULT_NEWTON_TOLERANCE})
    tangent = {}
    for step in TANGENT_STEPS:
        tangent[str(step)] = tangent_sensitivities(tight, paths, relative_step=step)
    tangent[PLAIN] = tangent_sensitivities(case, paths)
    return {"values": found[str(STEPS[1])].values,
            "derivatives": {step: result.derivatives for step, result in found.items()},
            "tangent": {step: result.derivatives for step, result in tangent.items()},
            "periodicity": max(max(result.periodicity.values()) for result in tangent.values()),
            "failures": {step: result.failures for step, result in found.items() if result.failures},
            "tangent_failures": {step: run.failures for step, run in tangent.items() if run.failures}}  # fmt: skip


def _worst(studies: list[dict[str, Any]], paths: list[str], name: str, scale_of, pairs) -> dict[str, Any]:
    """{key: {"change", "where"}}: the largest |a - b| / scale over designs and variables of each
    (key, a, b) of ``pairs``, where a and b are functions (study, path) -> derivative."""
    worst = {key: (0.0, None) for key, _, _ in pairs}
    for index, study in enumerate(studies):
        for path in paths:
            scale = scale_of(study, path)
            for key, a, b in pairs:
                change = abs(a(study, path) - b(study, path)) / scale
                if change > worst[key][0]:  # NaN (a failed difference) is left out: listed below
                    worst[key] = (change, f"design {index} ({'default' if index == 0 else 'LHS'}), {path}")
    return {key: {"change": value, "where": where} for key, (value, where) in worst.items()}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from dataset.design_space import default_design_space
    from dataset.sampling import latin_hypercube
    from dataset.store import git_commit
    from hifi_solver import SOLVER_VERSION
    from hifi_solver.files import write_atomic

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--designs", type=int, default=12)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, help="folder for sensitivity_study.json and .md")
    args = parser.parse_args(argv)
    space = default_design_space()
    designs = [{}] + [{path: float(value) for path, value in zip(space.paths, values, strict=True)}
                      for values in space.values(latin_hypercube(space.dimension, args.designs, seed=0))]  # fmt: skip
    started = time.perf_counter()
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=args.workers, mp_context=context) as pool:
        studies = []
        for index, study in enumerate(pool.map(_study, designs)):
            studies.append(study)
            print(f"[sensitivity_study] design {index + 1}/{len(designs)} done, {time.perf_counter() - started:.0f} s",
                  file=sys.stderr, flush=True)  # fmt: skip
    ranges = {v.path: v.high - v.low for v in space.variables}
    spread = {name: max(s["values"][name] for s in studies) - min(s["values"][name] for s in studies)
              for name in FIGURES}  # fmt: skip
    small, default, large = (str(step) for step in reversed(STEPS))
    t_small, t_default, t_large = (str(step) for step in reversed(TANGENT_STEPS))
    report: dict[str, Any] = {}
    tangent_report: dict[str, Any] = {}
    for name in FIGURES:

        def difference(step, name=name):
            return lambda study, path: study["derivatives"][step][path][name]

        def tangent(step, name=name):
            return lambda study, path: study["tangent"][step][path][name]

        def scale_of(study, path, name=name):  # the larger of the derivative and spread / range
            return max(abs(study["derivatives"][default][path][name]), spread[name] / ranges[path])

        report[name] = _worst(studies, list(space.paths), name, scale_of,
                              [("plateau", difference(default), difference(small)),
                               ("truncation", difference(large), difference(default))])  # fmt: skip
        tangent_report[name] = _worst(studies, list(space.paths), name, scale_of,
                                      [("against differences", tangent(t_default), difference(default)),
                                       ("plateau", tangent(t_default), tangent(t_small)),
                                       ("truncation", tangent(t_large), tangent(t_default)),
                                       ("default tolerance", tangent(PLAIN), difference(default))])  # fmt: skip
    failures = [{"design": index, "step": step, "path": path, "reason": reason}
                for index, study in enumerate(studies) for step, failed in study["failures"].items()
                for path, reason in failed.items()]  # fmt: skip
    tangent_failures = [{"design": index, "step": step, "path": path, "reason": reason}
                        for index, study in enumerate(studies) for step, failed in study["tangent_failures"].items()
                        for path, reason in failed.items()]  # fmt: skip
    pairs = len(studies) * len(space.paths)
    figures = {"benchmark": "sensitivity_study", "solver_version": SOLVER_VERSION, "commit": git_commit(),
               "designs": len(designs), "steps": list(STEPS), "paths": list(space.paths), "figures": report,
               "failures": failures, "tangent_steps": list(TANGENT_STEPS), "tangent": tangent_report,
               "tangent_failures": tangent_failures,
               "tangent_periodicity": max(study["periodicity"] for study in studies),
               "seconds": time.perf_counter() - started}  # fmt: skip
    print(json.dumps(figures))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        write_atomic(args.out / "sensitivity_study.json", json.dumps(figures, indent=2) + "\n")
        lines = [f"# The sensitivities' step study (written by validation/sensitivity_study.py, solver "
                 f"{SOLVER_VERSION}, commit {str(figures['commit'])[:12]})", "",
                 f"The default design and {args.designs} Latin hypercube designs of the default space (seed 0), "
                 f"the eleven variables, central differences on one step grid at relative steps "
                 f"{', '.join(f'{s:g}' for s in STEPS)}. Change: relative to the larger of the derivative and "
                 "the output's spread over these designs per the variable's range.", "",
                 "| figure | 1e-4 to 1e-5 (plateau) | where | 1e-3 to 1e-4 (truncation) | where |",
                 "|---|---|---|---|---|"]  # fmt: skip
        for name, entry in report.items():
            lines.append(f"| {name} | {entry['plateau']['change']:.2g} | {entry['plateau']['where']} | "
                         f"{entry['truncation']['change']:.2g} | {entry['truncation']['where']} |")  # fmt: skip
        lines += ["", f"Failed: {len(failures)} of {pairs * len(STEPS)} (design, variable, step) differences, whose "
                  "perturbed run's Newton did not reach its tolerance (1e-10) at a step of the base run's grid; "
                  "they are left out above:" if failures else f"Failed: none of {pairs * len(STEPS)}."]  # fmt: skip
        lines += [f"- design {f['design']}, {f['path']}, step {f['step']}: {f['reason']}" for f in failures]
        lines += ["", "## The run's tangent", "",
                  f"The same designs and variables, the tangent (hifi_solver.dynamics.tangent) at relative steps "
                  f"{', '.join(f'{s:g}' for s in TANGENT_STEPS)} at the differences' Newton tolerance (the same step "
                  "grid), and the tangent of a plain run (default Newton tolerance, its own grid). Change as "
                  "above.", "",
                  "| figure | tangent 1e-8 against differences 1e-4 | where | 1e-8 to 1e-9 (round-off side) | where | "
                  "1e-7 to 1e-8 (truncation side) | where | plain run's tangent against differences | where |",
                  "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for name, entry in tangent_report.items():
            cells = [f"{entry[key]['change']:.2g} | {entry[key]['where']}"
                     for key in ("against differences", "plateau", "truncation", "default tolerance")]  # fmt: skip
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines += ["", f"The tangent's periodicity (the largest change of a periodic scalar's derivative between the "
                  f"last two periods, times |x| over the scalar): {figures['tangent_periodicity']:.2g}.", "",
                  f"Tangent failures: {len(tangent_failures)} of {pairs * (len(TANGENT_STEPS) + 1)}"
                  + (":" if tangent_failures else ".")]  # fmt: skip
        lines += [f"- design {f['design']}, {f['path']}, {f['step']}: {f['reason']}" for f in tangent_failures]
        write_atomic(args.out / "sensitivity_study.md", "\n".join(lines) + "\n")
    return figures


if __name__ == "__main__":
    main()
