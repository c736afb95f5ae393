"""`tlocr simulate`: one design over the engine cycle, with its arrays, summary and plots."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from hifi_solver.files import json_safe
from pipelines.cli.common import (
    EXIT_FAILURE,
    EXIT_OK,
    UsageError,
    add_allow_large,
    add_case_options,
    handler,
    load_case,
    output_dir,
    refuse_large,
    shown_scalars,
)

# What `tlocr simulate` prints after the headline scalars: (summary key, label, scale, unit).
DIAGNOSTICS_SHOWN = (
    ("cycles", "cycles", 1, ""),
    ("steps", "time steps (all cycles)", 1, ""),
    ("wall_time", "wall time", 1, "s"),
)
FRICTION_PARTS = (("friction_total", "total"), ("friction_viscous", "viscous"), ("friction_boundary", "boundary"))


def write_result(result: Any, case: Any, out: Path) -> list[Path]:
    """Write curves (Parquet), summary (JSON), the case (TOML) and the PNG plots into ``out``.

    The curves and plots are on the solver's own steps (``result.step_curves``: the fast dynamics
    after a reversal that the fixed output grid can step over, and the summary's minima); a run
    that failed has none and writes its NaN curves on the fixed grid.
    """
    import numpy as np

    from hifi_solver.files import write_atomic
    from pipelines.plotting import figure, save_png

    out.mkdir(parents=True, exist_ok=True)
    frame = result.to_frame(on_steps=bool(result.step_curves))
    temporary = out / ".cycle.parquet.tmp"
    frame.to_parquet(temporary, index=False)
    temporary.replace(out / "cycle.parquet")
    summary = json_safe({**result.summary(), "reason": result.reason})
    if result.sensitivities is not None:  # d(scalar)/d(field), also in sensitivities.json with their steps
        summary["sensitivities"] = json_safe(result.sensitivities.derivatives)
    write_atomic(out / "summary.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    case.to_toml(out / "case.toml")
    written = [out / "cycle.parquet", out / "summary.json", out / "case.toml"]
    angle = frame.crank_angle_deg.to_numpy()

    fig, ax = figure(figsize=(9, 4))
    ax.plot(angle, frame.moft_upper * 1e6, "-", label="upper land")
    ax.plot(angle, frame.moft_lower * 1e6, "--", label="lower land")
    offsets = (frame.moft_upper - frame.moft_plateau_upper).to_numpy()
    plateau = float(offsets[np.isfinite(offsets)][0]) if np.isfinite(offsets).any() else 0.0
    if plateau:  # a rough liner: its plateau, from which moft_plateau is measured
        ax.axhline(plateau * 1e6, color="0.5", linewidth=0.8, label="liner plateau (core upper limit)")
    ax.set(xlabel="crank angle [deg]", ylabel="minimum oil film above the mean plane [um]",
           title="MOFT of both lands (cf. paper Fig. 7)")  # fmt: skip
    ax.legend()
    written.append(save_png(fig, out / "moft.png"))

    fig, ax = figure(figsize=(9, 4))
    for name, label in FRICTION_PARTS:
        ax.plot(angle, frame[name], label=label)
    ax.set(xlabel="crank angle [deg]", ylabel="friction force on the ring [N]", title="Friction (cf. paper Fig. 11)")
    ax.legend()
    written.append(save_png(fig, out / "friction.png"))

    # Cumulative FMEP on the curves' angles: -integral of F U dt / swept volume.
    swept = np.pi / 4 * case.engine.bore**2 * case.engine.stroke
    seconds = angle / (6.0 * case.engine.speed_rpm)
    fig, ax = figure(figsize=(9, 4))
    for name, label in FRICTION_PARTS:
        power = -frame[name].to_numpy() * frame.sliding_speed.to_numpy()
        cumulative = np.concatenate([[0.0], np.cumsum(0.5 * (power[1:] + power[:-1]) * np.diff(seconds))])
        ax.plot(angle, cumulative / swept / 1e3, label=label)
    ax.set(xlabel="crank angle [deg]", ylabel="cumulative FMEP [kPa]", title="FMEP over the cycle (cf. paper Fig. 10)")
    ax.legend()
    written.append(save_png(fig, out / "fmep.png"))

    fig, axes = figure(3, 1, figsize=(9, 8), sharex=True)
    axes[0].plot(angle, frame.twist * 1e3)
    axes[0].set_ylabel("twist [mrad]")
    axes[1].plot(angle, frame.groove_position * 1e6)
    axes[1].set_ylabel("groove position [um]")
    axes[2].plot(angle, frame.oil_left * 1e6)
    axes[2].set_ylabel("oil left on the liner [um]")
    axes[2].set_xlabel("crank angle [deg]")
    axes[0].set_title("Ring motion and the oil it leaves behind")
    written.append(save_png(fig, out / "motion.png"))
    return written


# The figures whose sensitivities `tlocr simulate --sensitivities` shows, in this order.
SENSITIVITY_FIGURES = ("fmep_total", "fmep_viscous", "fmep_boundary", "moft_min_upper", "moft_min_lower",
                       "oil_left_downstroke", "oil_left_upstroke")  # fmt: skip


def write_sensitivities(sensitivities: Any, case: Any, out: Path) -> list[Path]:
    """``sensitivities.json`` (values, derivatives, steps and the display steps) and
    ``sensitivities.png`` (a tornado chart: each field's change of FMEP and of the down-stroke oil
    left, in % of their values, per its display step) in ``out``."""
    import numpy as np

    from hifi_solver.dynamics.sensitivity import display_step
    from hifi_solver.files import write_atomic
    from pipelines.plotting import figure, save_png

    shown = {path: display_step(case, path) for path in sensitivities.derivatives}
    record = {
        "values": sensitivities.values,
        "derivatives": sensitivities.derivatives,
        "steps": sensitivities.steps,
        "grid_steps": sensitivities.grid_steps,
        "display_steps": {path: {"step": step, "label": label} for path, (step, label) in shown.items()},
        "failures": sensitivities.failures,
        "periodicity": sensitivities.periodicity,
        "method": sensitivities.method,
    }
    write_atomic(out / "sensitivities.json", json.dumps(json_safe(record), indent=2, allow_nan=False) + "\n")
    paths = sorted(shown, key=lambda path: np.nan_to_num(abs(sensitivities.derivatives[path]["fmep_total"]
                                                              * shown[path][0])))  # fmt: skip
    fig, axes = figure(1, 2, figsize=(11, 0.45 * len(paths) + 1.5), sharey=True)
    for ax, name in zip(axes, ("fmep_total", "oil_left_downstroke"), strict=True):
        change = np.array([100 * sensitivities.derivatives[path][name] * shown[path][0] / sensitivities.values[name]
                           for path in paths])  # fmt: skip
        ax.barh(np.arange(len(paths)), change, color=np.where(change < 0, "tab:blue", "tab:red"))
        ax.axvline(0.0, color="0.3", linewidth=0.8)
        ax.set(xlabel=f"change of {name} [%]", title=name)
    axes[0].set_yticks(np.arange(len(paths)), [f"{path} (per {shown[path][1]})" for path in paths])
    fig.suptitle(f"Design sensitivities at this design ({sensitivities.method.split(' (')[0]})")
    return [out / "sensitivities.json", save_png(fig, out / "sensitivities.png")]


def _print_sensitivities(sensitivities: Any, case: Any) -> None:
    from hifi_solver import outputs
    from hifi_solver.dynamics.sensitivity import display_step

    units = {name: outputs.display(name) for name in SENSITIVITY_FIGURES}
    print("sensitivities: the change of each figure per the step of each field")
    header = "".join(f"{units[name][0][:14]:>16s}" for name in SENSITIVITY_FIGURES)
    print(f"{'field (step)':44s}{header}")
    print(f"{'':44s}" + "".join(f"{'[' + units[name][2] + ']':>16s}" for name in SENSITIVITY_FIGURES))
    for path, derivative in sensitivities.derivatives.items():
        step, label = display_step(case, path)
        row = "".join(f"{derivative[name] * step * units[name][1]:16.4g}" for name in SENSITIVITY_FIGURES)
        print(f"{path + ' (' + label + ')':44s}{row}")
    for path, reason in sensitivities.failures.items():
        print(f"  {path}: no derivatives ({reason})")


def _build_surface_tables(case: Any, *, allow_large: bool) -> None:
    """The surface tables before the cycle: a size refused before anything is computed, progress while built."""
    if case.surface.kind == "smooth":
        return
    from hifi_solver.progress import progress_reporter
    from hifi_solver.surface.mixed import build_tables, case_surface, scan_of, table_work
    from hifi_solver.surface.table_cost import table_cost

    def check(cost: Any) -> None:
        refuse_large(cost, allow_large, "reduce surface.pixels, surface.patch_size or surface.separations")

    if case.surface.kind == "synthetic":
        check(table_cost(case))
    try:
        heights, _ = case_surface(case)
    except ValueError as error:  # a missing or unreadable scan is the user's input
        raise UsageError(str(error)) from None
    if (scan := scan_of(case, heights)) is not None:
        check(table_cost(case, scan_shape=scan.shape))
    with progress_reporter(table_work(case, heights), "surface tables") as advance:
        build_tables(case, progress=advance)


def _simulate(args: argparse.Namespace) -> int:
    from hifi_solver import simulate_cycle

    case = load_case(args.options["case"], args.set, preset=args.preset)
    out = output_dir(args.options["out"])  # before the solve, whose result would be lost
    from hifi_solver.structure.section import section_cost

    refuse_large(section_cost(case), args.allow_large, "give a smaller ring")
    paths = _sensitivity_paths(case, args.sensitivities)  # refused before the solve
    if args.track:  # a tracking store that cannot be written is refused before the solve too
        from pipelines.tracking import check_store, tracking_uri

        try:
            check_store(tracking_uri(args.options["tracking_uri"] or None), write=True)
        except ValueError as error:
            raise UsageError(str(error)) from None
    _build_surface_tables(case, allow_large=args.allow_large)
    show_bar = sys.stderr.isatty()
    if show_bar:
        from tqdm import tqdm

        bar = tqdm(total=case.numerics.max_cycles, unit="cycle", file=sys.stderr, desc="simulate")

        def progress(fraction: float) -> None:
            bar.update(round(fraction * case.numerics.max_cycles) - bar.n)

    if paths:
        print(f"sensitivities: {len(paths)} fields, by the run's tangent", file=sys.stderr)
    result = simulate_cycle(case, progress=progress if show_bar else None, sensitivities=paths or None)
    if show_bar:  # periodic before the largest number of cycles: the bar ends full, at the cycles run
        bar.total = bar.n = int(result.summary().get("cycles", bar.n)) or bar.n
        bar.refresh()
        bar.close()
    written = write_result(result, case, out)
    summary = result.summary()
    sensitivities = result.sensitivities if result.converged else None
    if sensitivities is not None:
        written += write_sensitivities(sensitivities, case, out)
    if args.track:
        _track(args, case, result, out, written)
    if args.json:
        record = {**summary, "reason": result.reason}
        if sensitivities is not None:
            record["sensitivities"] = sensitivities.derivatives
        print(json.dumps(json_safe(record), allow_nan=False))
    else:
        for key, label, scale, unit in (*shown_scalars(), *DIAGNOSTICS_SHOWN):
            print(f"{label:28s} {summary.get(key, float('nan')) * scale:10.4g} {unit}")
        print(f"{'converged':28s} {'yes' if result.converged else 'no: ' + result.reason}")
        if sensitivities is not None:
            _print_sensitivities(sensitivities, case)
        print(f"results in {out}")
    return EXIT_OK if result.converged else EXIT_FAILURE


SIMULATIONS_EXPERIMENT = "tlocr-simulations"


def _track(args: argparse.Namespace, case: Any, result: Any, out: Path, written: list[Path]) -> None:
    """Log the run to MLflow (``--track``): the case's changed fields, the summary's finite figures,
    the derivatives (``d(OUTPUT)/d(PATH)``) and every file written, the plots among them."""
    import math

    from hifi_solver import SOLVER_VERSION, default_case
    from hifi_solver.dynamics.sensitivity import column_name
    from pipelines.tracking import start_run

    default = default_case()
    changed = {path: case.get(path) for path in case.field_paths() if case.get(path) != default.get(path)}
    metrics = {key: value for key, value in result.summary().items() if math.isfinite(value)}
    if result.sensitivities is not None:
        metrics |= {column_name(name, path).replace("(", "_").replace(")", "").replace("/", "_per_"): value
                    for path, derivatives in result.sensitivities.derivatives.items()
                    for name, value in derivatives.items() if math.isfinite(value)}  # fmt: skip
    with start_run(SIMULATIONS_EXPERIMENT, uri=args.options["tracking_uri"] or None,
                   run_name=f"simulate {out.name}") as mlflow:  # fmt: skip
        mlflow.log_params({"solver_version": SOLVER_VERSION, "out": str(out.resolve()),
                           "changed_fields": json.dumps(changed, default=str)[:6000]})  # fmt: skip
        mlflow.log_metrics(metrics)
        for path in written:
            mlflow.log_artifact(str(path))


def _sensitivity_paths(case: Any, given: list[str] | None) -> list[str]:
    """The fields of ``--sensitivities`` (given without any: the default design space's
    variables; not given: none), checked; a bad one is the user's input."""
    if given is None:
        return []
    from hifi_solver.dynamics.sensitivity import check_paths

    paths = list(given)
    if not paths:
        from dataset.design_space import default_design_space

        paths = list(default_design_space().paths)
    try:
        check_paths(case, paths)
    except ValueError as error:
        raise UsageError(f"--sensitivities: {error}") from None
    return paths


def register(commands: argparse._SubParsersAction) -> None:
    """Add `tlocr simulate` to the command parsers."""
    simulate = commands.add_parser(
        "simulate", help="simulate one design over the engine cycle until periodic; write arrays, summary and plots"
    )
    add_case_options(simulate, what="the design")
    simulate.add_argument("--out", help="output directory (env TLOCR_OUT; default results/simulate)")
    simulate.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    simulate.add_argument(
        "--sensitivities", nargs="*", metavar="PATH",
        help="also the derivatives of the figures with respect to these case fields (none given: the default design "
             "space's variables), by the run's tangent (about 5 times a plain run for 11 fields); a table, "
             "sensitivities.json and a tornado chart sensitivities.png",
    )  # fmt: skip
    simulate.add_argument(
        "--track",
        action="store_true",
        help="log the run to MLflow (experiment tlocr-simulations): figures, derivatives and plots",
    )
    simulate.add_argument(
        "--tracking-uri", metavar="URI", help="MLflow tracking URI (then MLFLOW_TRACKING_URI, then sqlite:///mlflow.db)"
    )  # fmt: skip
    add_allow_large(simulate, "build the surface tables and the section model")
    handler(simulate, _simulate, case=None, out="results/simulate", tracking_uri="")
