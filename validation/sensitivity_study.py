"""The step study of the design sensitivities (issue 30): where their central differences stand.

For the default design and ``--designs`` Latin hypercube designs of the default space (seed 0),
every derivative of seven figures (fmep_total, fmep_viscous, fmep_boundary, both MOFT minima, both
oil-left figures) with respect to each of the space's eleven variables, by
:func:`hifi_solver.sensitivity.finite_difference_sensitivities` at three relative steps (1e-3,
1e-4, 1e-5: the default in the middle). Reported per figure, over every design and variable:

- ``plateau``: the largest change from the default step to the one ten times smaller, relative to
  the larger of the derivative and the output's spread over the space per variable range (the
  scale of a derivative "near zero", as issue 30 words it);
- ``truncation``: the same from the step ten times larger to the default one;
- the (design, variable, step) differences that failed (a perturbed run whose Newton did not reach
  its tolerance on the base run's grid), left out of the two.

On a plateau both are small and the first is smaller still. Writes JSON and a Markdown table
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


def _study(assignments: dict[str, float]) -> dict[str, Any]:
    """One design's values and derivatives at every step (runs in a worker)."""
    from dataset.design_space import default_design_space
    from hifi_solver import default_case
    from hifi_solver.sensitivity import finite_difference_sensitivities

    case = default_case().replace(**assignments)
    paths = list(default_design_space().paths)
    found = {str(step): finite_difference_sensitivities(case, paths, relative_step=step) for step in STEPS}
    return {"values": found[str(STEPS[1])].values,
            "derivatives": {step: result.derivatives for step, result in found.items()},
            "failures": {step: result.failures for step, result in found.items() if result.failures}}  # fmt: skip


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
    report: dict[str, Any] = {}
    for name in FIGURES:
        worst = {"plateau": (0.0, None), "truncation": (0.0, None)}
        for index, study in enumerate(studies):
            for path in space.paths:
                d = {step: study["derivatives"][step][path][name] for step in (small, default, large)}
                scale = max(abs(d[default]), spread[name] / ranges[path])
                for key, (a, b) in (("plateau", (default, small)), ("truncation", (large, default))):
                    change = abs(d[a] - d[b]) / scale
                    if change > worst[key][0]:
                        worst[key] = (change, f"design {index} ({'default' if index == 0 else 'LHS'}), {path}")
        report[name] = {key: {"change": value, "where": where} for key, (value, where) in worst.items()}
    failures = [{"design": index, "step": step, "path": path, "reason": reason}
                for index, study in enumerate(studies) for step, failed in study["failures"].items()
                for path, reason in failed.items()]  # fmt: skip
    pairs = len(studies) * len(space.paths)
    figures = {"benchmark": "sensitivity_study", "solver_version": SOLVER_VERSION, "commit": git_commit(),
               "designs": len(designs), "steps": list(STEPS), "paths": list(space.paths), "figures": report,
               "failures": failures, "seconds": time.perf_counter() - started}  # fmt: skip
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
        write_atomic(args.out / "sensitivity_study.md", "\n".join(lines) + "\n")
    return figures


if __name__ == "__main__":
    main()
