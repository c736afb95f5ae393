"""The paper's reversal study (its Figs. 7 to 9): the MOFT spike and bump after each dead centre.

Measured on the solver's own steps with :mod:`hifi_solver.dynamics.reversal` (spike, hump, dip, flank
strike), for the paper's u_lim set (0 to 0.5 m/s):

0. the default case (this project's friction sign, Häggström): what the default model does;
1. ``paper-fig7`` (the paper's friction sign and half-Sommerfeld, the default ring): the spike of
   u_lim = 0, none for u_lim > 0;
2. ``paper-reversal`` (the ring strikes the other flank): the hump and the dip at every u_lim,
   at the preset's oil (Fig. 7) and at a constant 0.03 Pa s (Fig. 9), and again with the step
   tolerance cut ``--tolerance-cut`` times (the figures' time discretisation error);
3. the same measures on the fixed output grid (what datasets and the surrogate learn), the
   preset with this project's friction sign (against the ring's sliding) and with a quasi-static twist.

The checks (:func:`_checks`, issue 33's) each print PASS or FAIL with their figures (NOTE for a
measured fact that is no check); the script exits 1 if any fails. Writes ``reversal_bump.json``
(every measure), ``reversal_bump.md`` (the tables and the checks) and ``reversal_bump.png`` (MOFT
around both dead centres, steps against the fixed grid) into ``--out``.

Usage: ``python validation/reversal_bump.py [--out docs/benchmarks/reversal-bump] [--tolerance-cut 8]``
(42 cycle runs, about 40 s on one core).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

U_LIM_VALUES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)  # [m/s], the paper's Fig. 7 and 9 set
FIG9_VISCOSITY = 0.03  # [Pa s], the paper's Fig. 9
SPIKE_AT_LEAST = 15e-9  # [m], u_lim = 0 with the paper's sign
SPIKE_BELOW = 2e-9  # [m], u_lim >= 0.1
SAME_ANGLE_DEG = 0.1  # hump and dip
FIG9_AT_MOST = 0.6  # of the preset oil's amplitude
TOLERANCE_AGREEMENT = 0.05  # relative, hump amplitude at the tolerance cut


def _measure(case) -> tuple[dict, dict]:
    """The reversal measures of one run on its steps and on the fixed output grid."""
    from hifi_solver import simulate_cycle
    from hifi_solver.dynamics.reversal import reversals

    result = simulate_cycle(case)
    if not result.converged:
        raise RuntimeError(f"a run failed ({result.reason}): {case.interface.u_lim} m/s")
    head = {"steps": result.diagnostics["steps"], "fmep_total": result.scalars["fmep_total"], "_result": result}
    on_steps, on_grid = (
        {**head, **{name: asdict(m) for name, m in reversals(result, case, on_grid=grid).items()}}
        for grid in (False, True)
    )
    return on_steps, on_grid


def _study(base, changes: dict) -> tuple[dict[float, dict], dict[float, dict]]:
    """The u_lim set on ``base`` with ``changes``: (measures on the steps, on the fixed grid) by u_lim."""
    runs = {u: _measure(base.replace(**{**changes, "interface.u_lim": u})) for u in U_LIM_VALUES}
    return {u: run[0] for u, run in runs.items()}, {u: run[1] for u, run in runs.items()}


def _amplitudes(study: dict, feature: str, centre: str) -> list[float]:
    return [study[u][centre][feature]["amplitude"] for u in U_LIM_VALUES]


def _checks(studies: dict, tolerance_cut: int) -> list[tuple[bool | None, str]]:
    """(passed, text) for each check of issue 33; passed None for a measured fact that is no check."""
    checks: list[tuple[bool | None, str]] = []
    spikes = studies["paper-fig7"]
    for centre in ("BDC", "TDC"):
        first = spikes[0.0][centre]["spike"]
        after = first["angle_deg"] - spikes[0.0][centre]["angle_deg"]
        text = f"{first['amplitude'] * 1e9:.2f} nm at {after:+.3f} deg (>= 15 nm within 0.3 deg)"
        checks.append((first["amplitude"] >= SPIKE_AT_LEAST, f"paper-fig7, u_lim 0, {centre}: trailing spike {text}"))
        others = max(spikes[u][centre]["spike"]["amplitude"] for u in U_LIM_VALUES[1:])
        text = f"largest spike {others * 1e9:.2f} nm (< 2 nm)"
        checks.append((others < SPIKE_BELOW, f"paper-fig7, u_lim >= 0.1, {centre}: {text}"))
    bump = studies["paper-reversal"]
    fig9 = studies["paper-reversal, fig9"]
    fine = studies["paper-reversal, tolerance cut"]
    for centre in ("BDC", "TDC"):
        runs = [bump[u][centre] for u in U_LIM_VALUES]
        humps = _amplitudes(bump, "hump", centre)
        text = f"hump {' > '.join(f'{a * 1e9:.2f}' for a in humps)} nm, strictly decreasing with u_lim"
        checks.append((all(a > b for a, b in itertools.pairwise(humps)), f"paper-reversal, {centre}: {text}"))
        apart = max(abs(run["hump"]["angle_deg"] - run["dip"]["angle_deg"]) for run in runs)
        text = f"hump and dip at most {apart:.3f} deg apart (<= 0.1 deg)"
        checks.append((apart <= SAME_ANGLE_DEG, f"paper-reversal, {centre}: {text}"))
        travel = [run["groove_travel"] for run in runs]
        text = f"the ring crosses {min(travel):.2f} to {max(travel):.2f} of the groove before the flank strike (> 0.5)"
        checks.append((min(travel) > 0.5, f"paper-reversal, {centre}: {text}"))
        # Not a check: where the ramp is long (large u_lim, BDC's slower piston) the strike comes
        # before it ends, and the hump is there all the same, smaller (docs/model.md 6.6).
        after = ", ".join(
            f"{u:g}: {'yes' if run['strike_deg'] > run['ramp_end_deg'] else 'no'}"
            for u, run in zip(U_LIM_VALUES, runs, strict=True)
        )
        checks.append((None, f"paper-reversal, {centre}: the strike after the end of the friction ramp, u_lim {after}"))
        ratio = max(f / b for f, b in zip(_amplitudes(fig9, "hump", centre), humps, strict=True))
        text = f"at most {ratio:.2f} of the preset oil's hump (<= 0.6)"
        checks.append((ratio <= FIG9_AT_MOST, f"fig9 ({FIG9_VISCOSITY} Pa s), {centre}: {text}"))
        change = max(abs(f / b - 1) for f, b in zip(_amplitudes(fine, "hump", centre), humps, strict=True))
        text = f"hump amplitudes within {change:.3f} (<= 0.05)"
        checks.append((change <= TOLERANCE_AGREEMENT, f"step tolerance / {tolerance_cut}, {centre}: {text}"))
    return checks


TABLE_HEADER = (
    "| u_lim [m/s] | steps (all cycles) | centre | spike [nm] | hump [nm] at [deg] | dip [nm] at [deg] "
    "| strike [N/m] at [deg] | groove travel | ramp ends [deg] |"
)


def _table(study: dict) -> list[str]:
    lines = [TABLE_HEADER, "|---|---|---|---|---|---|---|---|---|"]
    for u in U_LIM_VALUES:
        for centre in ("BDC", "TDC"):
            m = study[u][centre]
            cells = (
                f"{u:g}",
                f"{study[u]['steps']:.0f}",
                centre,
                f"{m['spike']['amplitude'] * 1e9:.2f}",
                f"{m['hump']['amplitude'] * 1e9:.2f} at {m['hump']['angle_deg']:.3f}",
                f"{m['dip']['amplitude'] * 1e9:.2f} at {m['dip']['angle_deg']:.3f}",
                f"{m['strike_force']:.0f} at {m['strike_deg']:.3f}",
                f"{m['groove_travel']:.2f}",
                f"{m['ramp_end_deg']:.3f}",
            )
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def _plot(studies: dict, out: Path) -> Path:
    from hifi_solver.dynamics.reversal import DEAD_CENTRES_DEG
    from pipelines.plotting import figure, save_png

    fig, axes = figure(2, 2, figsize=(12, 8))
    for row, key in enumerate(("paper-fig7", "paper-reversal")):
        for column, (centre, angle) in enumerate(DEAD_CENTRES_DEG.items()):
            ax = axes[row, column]
            for index, u in enumerate(U_LIM_VALUES):
                result = studies[key][u]["_result"]
                for curves, style, width in ((result.step_curves, "-", 1.2), (result.curves, ":", 0.9)):
                    near = np.abs(curves["crank_angle_deg"] - angle - 1.5) <= 3.0
                    x = curves["crank_angle_deg"][near] - angle
                    label = f"u_lim {u:g}" if style == "-" else None
                    ax.plot(x, curves["moft_upper"][near] * 1e6, style, color=f"C{index}", lw=width, label=label)
                    ax.plot(x, curves["moft_lower"][near] * 1e6, style, color=f"C{index}", lw=width, alpha=0.5)
            ax.set(title=f"{key}: {centre}", xlabel=f"crank angle from {centre} [deg]",
                   ylabel="MOFT [um] (upper dark, lower light; dotted: fixed grid)")  # fmt: skip
    axes[0, 0].legend(fontsize=8)
    return save_png(fig, out / "reversal_bump.png")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="docs/benchmarks/reversal-bump", help="folder for the JSON, Markdown and PNG")
    parser.add_argument("--tolerance-cut", type=int, default=8, help="factor on the step tolerance for the check")
    args = parser.parse_args(argv)

    from dataset.store import git_commit
    from hifi_solver import SOLVER_VERSION, default_case
    from hifi_solver.files import write_atomic
    from hifi_solver.presets import preset_case

    fig7, reversal = preset_case("paper-fig7"), preset_case("paper-reversal")
    tolerance = reversal.numerics.step_tolerance / args.tolerance_cut
    reversal_steps, reversal_grid = _study(reversal, {})
    studies = {
        "default": _study(default_case(), {})[0],
        "paper-fig7": _study(fig7, {})[0],
        "paper-reversal": reversal_steps,
        "paper-reversal, fig9": _study(reversal, {"oil.constant_viscosity": FIG9_VISCOSITY})[0],
        "paper-reversal, tolerance cut": _study(reversal, {"numerics.step_tolerance": tolerance})[0],
        "paper-reversal, fixed output grid": reversal_grid,
        "paper-reversal, friction against the sliding": _study(reversal, {"interface.friction_sign": "sliding"})[0],
        "paper-reversal, quasi-static twist": _study(reversal, {"ring.twist_inertia": 0.0})[0],
    }
    checks = _checks(studies, args.tolerance_cut)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _plot(studies, out)
    commit = git_commit()
    record = {"solver_version": SOLVER_VERSION, "commit": commit, "u_lim": list(U_LIM_VALUES),
              "checks": [{"passed": passed, "check": text} for passed, text in checks],
              "studies": {key: {str(u): {k: v for k, v in run.items() if k != "_result"} for u, run in study.items()}
                          for key, study in studies.items()}}  # fmt: skip
    write_atomic(out / "reversal_bump.json", json.dumps(record, indent=2, allow_nan=True) + "\n")
    lines = [f"# The paper's reversal study (written by validation/reversal_bump.py, solver {SOLVER_VERSION}, "
             f"commit {(commit or '?')[:12]})", "",
             "## Checks", ""] + [f"- {_verdict(passed)}: {text}" for passed, text in checks]  # fmt: skip
    for key, study in studies.items():
        lines += ["", f"## {key}", "", *_table(study)]
    write_atomic(out / "reversal_bump.md", "\n".join(lines) + "\n")
    for passed, text in checks:
        print(f"{_verdict(passed)}: {text}")
    return 0 if all(passed is not False for passed, _ in checks) else 1


def _verdict(passed: bool | None) -> str:
    return "NOTE" if passed is None else "PASS" if passed else "FAIL"


if __name__ == "__main__":
    sys.exit(main())
