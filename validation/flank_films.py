"""Flooded against partly filled (cavitating) groove flank films: twist and MOFT at the dead centres.

The paper (section 2.5) keeps the flank squeeze films full of oil and says the assumption may not
hold at TDC; its Fig. 7 shows a bump in the MOFT after each reversal, which it ascribes to the
moment change when the ring sets against the other flank. This runs a case (the default one
unless ``--set`` changes it) with ``groove.flank_film = "flooded"`` and ``"cavitating"`` and
prints, per dead centre and flank film, on the solver's own steps:
- the smallest gap to the upper and lower flank within +-30 deg and the peak flank contact force
  (does the ring touch a flank?);
- the twist range, and its overshoot: how far the twist goes past the value it settles at 40 deg
  after the reversal, in the direction it turned;
- each land's MOFT minimum and its bump: the largest MOFT within 40 deg after the reversal above
  the larger of the values at the window's two ends (a hump in between; 0 if none).
It writes ``flank_films.json`` and ``flank_films.png`` (twist and MOFT around TDC and BDC) into
``--out``.

Usage: ``python validation/flank_films.py [--out results/flank-films] [--set PATH=VALUE ...]``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

FILMS = ("flooded", "cavitating")
DEAD_CENTRES_DEG = {"TDC": 360.0, "BDC": 540.0}  # the second revolution of the reported cycle
WINDOW_DEG = 30.0
SETTLE_DEG = 40.0


def dead_centre_figures(steps, centre_deg: float) -> dict[str, float]:
    """The figures of the module docstring for one dead centre of a StepRecord of arrays."""
    angle = steps.crank_angle_deg - steps.crank_angle_deg[0]
    near = np.abs(angle - centre_deg) <= WINDOW_DEG
    after = (angle >= centre_deg) & (angle <= centre_deg + SETTLE_DEG)
    before_value = np.interp(centre_deg - WINDOW_DEG, angle, steps.phi)
    settled = np.interp(centre_deg + SETTLE_DEG, angle, steps.phi)
    turn = np.sign(settled - before_value)
    figures = {
        "upper_flank_gap_min": float(steps.flank_upper_gap_min[near].min()),
        "lower_flank_gap_min": float(steps.flank_lower_gap_min[near].min()),
        "flank_force_max": float(max(steps.flank_upper_force[near].max(), steps.flank_lower_force[near].max())),
        "twist_min": float(steps.phi[near].min()),
        "twist_max": float(steps.phi[near].max()),
        "twist_overshoot": float(max(0.0, np.max((steps.phi[after] - settled) * turn))),
    }
    for land in ("upper", "lower"):
        moft = getattr(steps, f"moft_{land}")
        ends = max(np.interp(centre_deg, angle, moft), np.interp(centre_deg + SETTLE_DEG, angle, moft))
        figures[f"moft_min_{land}"] = float(moft[near].min())
        figures[f"moft_bump_{land}"] = float(max(0.0, moft[after].max() - ends))
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="results/flank-films", help="folder for the JSON and the PNG")
    parser.add_argument("--set", nargs="*", default=[], metavar="PATH=VALUE", help="case changes")
    args = parser.parse_args(argv)

    from hifi_solver import simulate_cycle
    from hifi_solver.files import write_atomic
    from pipelines.cli.common import load_case
    from pipelines.plotting import figure, save_png

    base = load_case(None, args.set)
    runs, table = {}, {}
    for film in FILMS:
        result = simulate_cycle(base.replace(**{"groove.flank_film": film}))
        if not result.converged:
            print(f"{film}: the run failed: {result.reason}", file=sys.stderr)
            return 1
        steps = result.extra["steps"]
        runs[film] = steps
        summary = result.summary()
        table[film] = {
            "fmep_total": summary["fmep_total"],
            "moft_min_upper": summary["moft_min_upper"],
            "moft_min_lower": summary["moft_min_lower"],
            **{name: dead_centre_figures(steps, centre) for name, centre in DEAD_CENTRES_DEG.items()},
        }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "flank_films.json", json.dumps(table, indent=2) + "\n")

    fig, axes = figure(3, 2, figsize=(11, 8), sharex="col")
    for column, (name, centre) in enumerate(DEAD_CENTRES_DEG.items()):
        for film, style in zip(FILMS, ("-", "--"), strict=True):
            steps = runs[film]
            angle = steps.crank_angle_deg - steps.crank_angle_deg[0]
            near = np.abs(angle - centre) <= 2 * WINDOW_DEG
            axes[0, column].plot(angle[near] - centre, steps.phi[near] * 1e3, style, label=film)
            for row, land in ((1, "upper"), (2, "lower")):
                moft = getattr(steps, f"moft_{land}")[near]
                axes[row, column].plot(angle[near] - centre, moft * 1e6, style, label=film)
        axes[0, column].set(title=f"{name}", ylabel="twist [mrad]")
        axes[1, column].set(ylabel="MOFT upper land [um]")
        axes[2, column].set(ylabel="MOFT lower land [um]", xlabel=f"crank angle from {name} [deg]")
        axes[0, column].legend()
    save_png(fig, out / "flank_films.png")

    print(json.dumps(table, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
