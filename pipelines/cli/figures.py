"""`tlocr figures`: the paper's studies as PNG plots, each with its data as CSV beside it."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipelines.cli.common import EXIT_OK, Parser, handler

# Fig. 6 of the paper: a smooth 0.25 mm land with a 1 um minimum gap, at mid-stroke and close to
# reversal; the error in load is relative to the smallest beta.
FIG6_BETAS = (1e4, 2e4, 5e4, 1e5, 2e5, 5e5, 1e6)  # [Pa]
FIG6_OPENINGS = (0.4e-6, 0.8e-6, 1.2e-6, 2.0e-6)  # [m]
FIG6_CONDITIONS = {"mid-stroke": (10.0, 10.5e-3), "close to reversal": (0.5, 6.7e-3)}  # speed [m/s], eta [Pa s]
FIG6_LAND_WIDTH, FIG6_MIN_GAP, FIG6_NODES = 0.25e-3, 1e-6, 401


def cavitation_figures(out: Path) -> list[Path]:
    """Write the Fig. 4 and Fig. 6 plots and their CSV data into ``out``; return the PNG paths."""
    import numpy as np
    import pandas as pd

    from hifi_solver.files import write_atomic
    from hifi_solver.film.reynolds import solve_stationary
    from hifi_solver.reference import double_parabolic_slider
    from pipelines.plotting import figure, save_png

    out.mkdir(parents=True, exist_ok=True)
    written = []

    # Fig. 4: Häggström against LCP on the double parabolic slider, 10 m/s, 0.01 Pa s, beta 2e5 Pa.
    x, h = double_parabolic_slider(401)
    films = {model: solve_stationary(x, h, speed=10.0, viscosity=0.01, cavitation=model, beta=2e5)
             for model in ("haggstrom", "lcp")}  # fmt: skip
    data = pd.DataFrame({"x": x, "h": h, **{f"pressure_{m}": f.pressure for m, f in films.items()},
                         **{f"fill_{m}": f.fill for m, f in films.items()}})  # fmt: skip
    write_atomic(out / "fig4_double_parabolic_slider.csv", data.to_csv(index=False))
    fig, (ax, ax_fill) = figure(2, 1, figsize=(7, 6), sharex=True, height_ratios=(3, 1.3))
    ax.plot(x * 1e3, films["lcp"].pressure / 1e6, "k-", lw=2.5, label="LCP (complementarity)")
    ax.plot(x * 1e3, films["haggstrom"].pressure / 1e6, "C1--", lw=1.5, label="Häggström, beta = 2e5 Pa")
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.set_ylabel("pressure [MPa]")
    ax.set_title("Fig. 4: double parabolic slider, 10 m/s, 0.01 Pa s")
    ax.legend()
    inset = ax.inset_axes((0.58, 0.35, 0.38, 0.3))
    negative = films["haggstrom"].pressure < 0
    inset.plot(x * 1e3, films["haggstrom"].pressure / 1e3, "C1--", lw=1)
    inset.plot(x * 1e3, films["lcp"].pressure / 1e3, "k-", lw=1)
    inset.set_xlim(x[negative].min() * 1e3, x[negative].max() * 1e3)
    inset.set_ylim(-250, 100)
    inset.set_title("Häggström's negative pressures [kPa]", fontsize=8)
    inset.tick_params(labelsize=7)
    for model, style in (("lcp", "k-"), ("haggstrom", "C1--")):
        ax_fill.plot(x * 1e3, films[model].fill, style, label=model)
    ax_fill.set_ylabel("fill rho/rho0, theta")
    ax_fill.set_xlabel("x [mm]")
    written.append(save_png(fig, out / "fig4_double_parabolic_slider.png"))

    # Fig. 6: load error against beta for land openings, two operating points.
    half = FIG6_LAND_WIDTH / 2
    x = np.linspace(-half, half, FIG6_NODES)
    rows = []
    for condition, (speed, viscosity) in FIG6_CONDITIONS.items():
        for opening in FIG6_OPENINGS:
            h = FIG6_MIN_GAP + opening * (x / half) ** 2
            loads = [solve_stationary(x, h, speed=speed, viscosity=viscosity, beta=beta).load for beta in FIG6_BETAS]
            rows += [{"condition": condition, "speed": speed, "viscosity": viscosity, "land_opening": opening,
                      "beta": beta, "load": load, "relative_error": load / loads[0] - 1.0}
                     for beta, load in zip(FIG6_BETAS, loads, strict=True)]  # fmt: skip
    data = pd.DataFrame(rows)
    write_atomic(out / "fig6_beta_study.csv", data.to_csv(index=False))
    fig, axes = figure(1, 2, figsize=(10, 4), sharey=False)
    for ax, condition in zip(axes, ("close to reversal", "mid-stroke"), strict=True):
        for opening in FIG6_OPENINGS:
            part = data[(data.condition == condition) & (data.land_opening == opening)]
            ax.semilogx(part.beta, 100 * part.relative_error.abs(), "o-", label=f"land opening {opening * 1e6:.1f} um")
        speed, viscosity = FIG6_CONDITIONS[condition]
        ax.set_title(f"{condition}: {speed:g} m/s, {viscosity * 1e3:.1f} mPa s")
        ax.set_xlabel("beta [Pa]")
        ax.set_ylabel("error in load carried [%] (vs beta = 1e4 Pa)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend()
    written.append(save_png(fig, out / "fig6_beta_study.png"))
    return written


U_LIM_VALUES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)  # [m/s], the paper's Fig. 7 and 9 study
REVERSAL_COLUMNS = ("u_lim", "dead_centre", "spike_nm", "spike_deg", "hump_nm", "hump_deg", "dip_nm", "dip_deg",
                    "strike_force", "strike_deg", "ramp_end_deg")  # fmt: skip


def paper_figures(out: Path, *, log=print) -> list[Path]:
    """The paper's cycle studies: Figs. 7 and 9 (u_lim varied, at the preset's oil and at a constant
    0.03 Pa s) on the ``paper-reversal`` preset (hifi_solver.presets: the paper's friction sign and
    half-Sommerfeld, a ring that strikes the other flank after each reversal), plotted and
    measured (hifi_solver.dynamics.reversal) on the solver's own steps; Figs. 10 and 11 on the default case.
    Writes the PNGs, per run the step curves as CSV and per study its reversal measures
    (``<fig>_reversals.csv``); returns the PNG paths."""
    from hifi_solver import default_case, preset_case

    out.mkdir(parents=True, exist_ok=True)
    base = default_case()
    reversal = preset_case("paper-reversal")
    studies = {
        "fig7": ("Fig. 7: MOFT, u_lim varied (preset paper-reversal)", {}),
        "fig9": ("Fig. 9: MOFT at a constant 0.03 Pa s, u_lim varied (preset paper-reversal)",
                 {"oil.constant_viscosity": 0.03}),
    }  # fmt: skip
    written = [_u_lim_study(key, title, reversal, changes, out, log) for key, (title, changes) in studies.items()]
    return written + _friction_figures(base, out, log)


def _run(name: str, case: Any, out: Path, log: Callable[[str], None]) -> Any:
    """Simulate one cycle, log how it ended and write its curves (on the solver's steps) as ``<name>.csv``."""
    from hifi_solver import simulate_cycle
    from hifi_solver.files import write_atomic

    result = simulate_cycle(case)
    status = "converged" if result.converged else f"NOT converged ({result.reason})"
    log(f"{name}: {status}, FMEP {result.summary().get('fmep_total', float('nan')) / 1e3:.3f} kPa")
    write_atomic(out / f"{name}.csv", result.to_frame(on_steps=bool(result.step_curves)).to_csv(index=False))
    return result


def _u_lim_study(key: str, title: str, reversal: Any, changes: dict[str, Any], out: Path,
                 log: Callable[[str], None]) -> Path:  # fmt: skip
    """One u_lim study (Fig. 7 or 9): its runs, their reversal measures as ``<key>_reversals.csv``
    and the MOFT plot ``<key>_moft.png``, whose path it returns."""
    import pandas as pd

    from hifi_solver.files import write_atomic

    cases = {u: reversal.replace(**{**changes, "interface.u_lim": u}) for u in U_LIM_VALUES}
    results = {u: _run(f"{key}_u_lim_{u:.1f}", case, out, log) for u, case in cases.items()}
    rows = _reversal_rows(results, cases, log)
    write_atomic(out / f"{key}_reversals.csv", pd.DataFrame(rows, columns=REVERSAL_COLUMNS).to_csv(index=False))
    return _plot_moft(title, results, out / f"{key}_moft.png")


def _reversal_rows(results: dict[float, Any], cases: dict[float, Any], log: Callable[[str], None]) -> list[tuple]:
    """The reversal measures (REVERSAL_COLUMNS) of each converged run at each dead centre, each logged."""
    from hifi_solver.dynamics.reversal import reversals

    rows = []
    for u, result in results.items():
        if not result.converged:
            continue
        for name, m in reversals(result, cases[u]).items():
            rows.append((u, name, m.spike.amplitude * 1e9, m.spike.angle_deg, m.hump.amplitude * 1e9,
                         m.hump.angle_deg, m.dip.amplitude * 1e9, m.dip.angle_deg, m.strike_force, m.strike_deg,
                         m.ramp_end_deg))  # fmt: skip
            log(
                f"  u_lim {u:.1f} {name}: trailing hump {m.hump.amplitude * 1e9:.2f} nm at {m.hump.angle_deg:.2f} "
                f"deg, leading dip {m.dip.amplitude * 1e9:.2f} nm, spike {m.spike.amplitude * 1e9:.2f} nm"
            )
    return rows


def _plot_moft(title: str, results: dict[float, Any], path: Path) -> Path:
    """Plot the MOFT of each run on its steps, over the cycle and around BDC and TDC, into ``path``."""
    from pipelines.plotting import figure, save_png

    windows = (("full cycle", (0, 720)), ("BDC", (179, 186)), ("TDC", (359, 366)))
    fig, axes = figure(1, 3, figsize=(15, 4.5), width_ratios=(2.2, 1, 1))
    for ax, (window, (low, high)) in zip(axes, windows, strict=True):
        for index, (u, result) in enumerate(results.items()):
            if not result.step_curves:
                continue
            curves = result.step_curves
            angle = curves["crank_angle_deg"]
            inside = (angle >= low) & (angle <= high)
            color = f"C{index}"
            label = f"u_lim = {u:.1f} m/s"
            ax.plot(angle[inside], curves["moft_upper"][inside] * 1e6, "-", color=color, label=label)
            ax.plot(angle[inside], curves["moft_lower"][inside] * 1e6, "--", color=color)
        ax.set(title=window, xlabel="crank angle [deg]", ylabel="MOFT [um] (solid upper, dashed lower)")
    axes[0].legend(fontsize=8)
    fig.suptitle(title + ", on the solver's steps")
    return save_png(fig, path)


def _friction_figures(base: Any, out: Path, log: Callable[[str], None]) -> list[Path]:
    """Figs. 10 and 11: the cumulative FMEP and the friction forces of the default case over the cycle."""
    import numpy as np

    from pipelines.cli.simulate import FRICTION_PARTS
    from pipelines.plotting import figure, save_png

    result = _run("fig10_11_default", base, out, log)
    curves = result.step_curves or result.curves  # none for a run that failed
    angle = curves["crank_angle_deg"]
    seconds = angle / (6.0 * base.engine.speed_rpm)
    swept = np.pi / 4 * base.engine.bore**2 * base.engine.stroke
    fig, ax = figure(figsize=(9, 4))
    for name, label in FRICTION_PARTS:
        power = -curves[name] * curves["sliding_speed"]
        cumulative = np.concatenate([[0.0], np.cumsum(0.5 * (power[1:] + power[:-1]) * np.diff(seconds))])
        ax.plot(angle, cumulative / swept / 1e3, label=label)
    ax.set(xlabel="crank angle [deg]", ylabel="cumulative FMEP [kPa]", title="Fig. 10: FMEP over the cycle")
    ax.legend()
    written = [save_png(fig, out / "fig10_fmep.png")]
    fig, ax = figure(figsize=(9, 4))
    for name, label in FRICTION_PARTS:
        ax.plot(angle, curves[name], label=label)
    ax.set(xlabel="crank angle [deg]", ylabel="friction force [N]", title="Fig. 11: friction force")
    ax.legend()
    written.append(save_png(fig, out / "fig11_friction.png"))
    return written


def _figures_paper(args: argparse.Namespace) -> int:
    import sys

    for path in paper_figures(Path(args.options["out"]), log=lambda line: print(line, file=sys.stderr)):
        print(path)
    return EXIT_OK


def _figures_cavitation(args: argparse.Namespace) -> int:
    for path in cavitation_figures(Path(args.options["out"])):
        print(path)
    return EXIT_OK


def register(commands: argparse._SubParsersAction) -> None:
    """Add `tlocr figures` to the command parsers."""
    figures = commands.add_parser("figures", help="reproduce the paper's studies as PNG plots")
    sub = figures.add_subparsers(
        dest="figures_command", required=True, metavar="{cavitation,paper}", parser_class=Parser
    )
    cavitation = sub.add_parser(
        "cavitation", help="Fig. 4 (Häggström against LCP) and Fig. 6 (load error against beta)"
    )
    cavitation.add_argument("--out", help="output directory (env TLOCR_OUT; default results/figures)")
    handler(cavitation, _figures_cavitation, out="results/figures")
    paper = sub.add_parser(
        "paper",
        help="Figs. 7, 9, 10 and 11: u_lim studies (preset paper-reversal) and the default friction (13 cycle runs)",
    )
    paper.add_argument("--out", help="output directory (env TLOCR_OUT; default results/figures)")
    handler(paper, _figures_paper, out="results/figures")
