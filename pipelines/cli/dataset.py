"""`tlocr generate` and `tlocr dataset info|plot`: cycle datasets over a design space (docs/model.md 5).

`tlocr generate` draws a seeded Latin hypercube of the space, runs the solver on every design
(local processes, or Dask with --scheduler) and stores the rows in DIR; the same command on an
existing DIR resumes it, --extend N adds a block of N designs, and any other mismatch with
DIR's metadata is refused before anything is written. Each generation is one MLflow run in the
experiment "tlocr-datasets" (unless --no-track).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from pipelines.cli.common import (
    EXIT_OK,
    Parser,
    UsageError,
    add_allow_large,
    handler,
    load_case,
    output_dir,
    shown_scalars,
)


def shown_outputs() -> tuple[tuple[str, str, float, str], ...]:
    """Summary scalars shown by `dataset info` and plotted by `dataset plot`: (column, label, scale, unit shown)."""
    return (*shown_scalars(), ("wall_time", "wall time per design", 1.0, "s"))


def plotted_curves() -> tuple[tuple[str, str, float, str], ...]:
    """Curves drawn by `dataset plot` for a sample of designs, the surrogate's: (curve, label, scale, unit shown)."""
    from hifi_solver import outputs

    return tuple((c.name, c.label, c.display_scale, c.display_unit) for c in outputs.curves(learned=True))


def plot_curves() -> tuple[str, ...]:
    """The curves :func:`write_plots` reads of a store (load_dataset's ``curves``)."""
    return ("crank_angle_deg", *(name for name, *_ in plotted_curves()))


CURVE_SAMPLE = 20  # designs drawn in the curve plot: enough to show the spread, few enough to read


# -- summaries and plots (also logged to MLflow by generate) -------------------------------------------


def dataset_summary(data: Any) -> dict[str, Any]:
    """Counts by status, failure reasons, sampled ranges and output statistics of a loaded dataset."""
    import numpy as np

    from dataset.store import STATUSES

    designs, metadata = data.designs, data.metadata
    counts = {status: int((designs["status"] == status).sum()) for status in STATUSES}
    ok = designs[designs["status"] == "ok"]
    reasons = designs.loc[designs["status"] != "ok", "reason"].value_counts()
    ranges = {}
    for variable in metadata["space"]["variable"]:
        column = designs[variable["path"]] if len(designs) else np.array([np.nan])
        ranges[variable["path"]] = {
            "unit": variable["unit"],
            "low": variable["low"],
            "high": variable["high"],
            "sampled_min": float(np.min(column)),
            "sampled_max": float(np.max(column)),
        }
    outputs = {}
    for name, _label, _scale, _unit in shown_outputs():
        values = ok[name].to_numpy(dtype=float) if name in ok else np.array([])
        values = values[np.isfinite(values)]
        stats = ("mean", "std", "min", "median", "max")
        outputs[name] = (
            dict(zip(stats, (float(f(values)) for f in (np.mean, np.std, np.min, np.median, np.max)), strict=True))
            if values.size
            else dict.fromkeys(stats, float("nan"))
        )
    total = len(designs)
    return {
        "path": None,
        "designs": total,
        "planned": int(metadata["n"]),
        "blocks": metadata["blocks"],
        "seed": metadata["seed"],
        "solver_version": metadata["solver_version"],
        "package_version": metadata["package_version"],
        "git_commit": metadata["git_commit"],
        "created": metadata["created"],
        "counts": counts,
        "failure_rate": (total - counts["ok"]) / total if total else float("nan"),
        "reasons": {str(reason): int(count) for reason, count in reasons.items()},
        "ranges": ranges,
        "outputs": outputs,
    }


def write_plots(data: Any, out: Path) -> list[Path]:
    """PNGs of a dataset in ``out``: pairwise projections of the sample, output histograms, curves."""
    import numpy as np

    from pipelines.plotting import figure, save_png

    out.mkdir(parents=True, exist_ok=True)
    designs, variables = data.designs, data.metadata["space"]["variable"]
    ok = (designs["status"] == "ok").to_numpy()
    written = []

    # Pairwise projections in unit coordinates, so every panel has the same [0, 1] frame.
    d = len(variables)
    unit = np.column_stack(
        [
            (np.log(designs[v["path"]] / v["low"]) / np.log(v["high"] / v["low"]))
            if v["log_scale"]
            else (designs[v["path"]] - v["low"]) / (v["high"] - v["low"])
            for v in variables
        ]
    ) if len(designs) else np.empty((0, d))  # fmt: skip
    size = min(1.6 * d, 18.0)
    fig, axes = figure(d, d, figsize=(size, size), squeeze=False, layout=None)
    for i in range(d):
        for j in range(d):
            ax = axes[i, j]
            if i == j:
                ax.hist(unit[:, i], bins=10, range=(0, 1), color="0.6")
            else:
                ax.plot(unit[ok, j], unit[ok, i], ".", ms=3, color="C0")
                ax.plot(unit[~ok, j], unit[~ok, i], "x", ms=4, color="C3")
            ax.set(xlim=(0, 1), xticks=[], yticks=[])
            if i == d - 1:
                ax.set_xlabel(variables[j]["path"].split(".")[-1], fontsize=6, rotation=30)
            if j == 0:
                ax.set_ylabel(variables[i]["path"].split(".")[-1], fontsize=6, rotation=60)
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.07, top=0.95, wspace=0.08, hspace=0.08)
    fig.suptitle(f"sample in unit coordinates ({int(ok.sum())} ok dots, {int((~ok).sum())} failed crosses)")
    written.append(save_png(fig, out / "pairwise.png", dpi=100))

    columns = 3
    shown = shown_outputs()
    rows = -(-len(shown) // columns)
    fig, axes = figure(rows, columns, figsize=(11, 3 * rows), squeeze=False)
    for ax, (name, label, scale, unit_shown) in zip(axes.flat, shown, strict=False):
        values = designs.loc[ok, name].to_numpy(dtype=float) * scale if name in designs else np.array([])
        values = values[np.isfinite(values)]
        if values.size:
            ax.hist(values, bins=min(30, max(5, values.size // 3)), color="C0")
        else:
            ax.text(0.5, 0.5, "no converged design", ha="center", transform=ax.transAxes)
        ax.set(xlabel=f"{label} [{unit_shown}]", ylabel="designs")
    for ax in list(axes.flat)[len(shown) :]:
        ax.set_visible(False)
    fig.suptitle(f"outputs of the {int(ok.sum())} converged designs")
    written.append(save_png(fig, out / "outputs.png"))

    # A seeded sample of converged designs, so the same dataset always shows the same curves.
    chosen = np.flatnonzero(ok)
    if chosen.size > CURVE_SAMPLE:
        chosen = np.sort(np.random.default_rng(0).choice(chosen, CURVE_SAMPLE, replace=False))
    plotted = plotted_curves()
    fig, axes = figure(len(plotted), 1, figsize=(9, 2.4 * len(plotted)), sharex=True, squeeze=False)
    angle = data.curves["crank_angle_deg"]
    for ax, (name, label, scale, unit_shown) in zip(axes[:, 0], plotted, strict=True):
        for row in chosen:
            ax.plot(angle[row], data.curves[name][row] * scale, lw=0.8, alpha=0.7)
        ax.set_ylabel(f"{label} [{unit_shown}]")
    axes[-1, 0].set_xlabel("crank angle [deg]")
    axes[0, 0].set_title(f"{chosen.size} converged designs")
    written.append(save_png(fig, out / "curves.png"))
    return written


# -- the commands -----------------------------------------------------------------------------------


def _space(path: str) -> Any:
    from dataset.design_space import DesignSpace, default_design_space

    try:
        return DesignSpace.from_toml(path) if path else default_design_space()
    except ValueError as error:
        raise UsageError(f"--space {path}: {error}") from None


def _positive(name: str, value: Any, *, zero: bool = False) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < (0 if zero else 1):
        raise UsageError(f"--{name} = {value!r} is not allowed: expected an integer >= {0 if zero else 1}")
    return value


def _generate(args: argparse.Namespace) -> int:
    """`tlocr generate`: check the options, plan, run (tracked unless --no-track) and report a generation."""
    options = args.options
    if not options["out"]:
        raise UsageError("--out DIR is required: the dataset directory (new, or one to resume)")
    if args.sources["n"] == "default":
        raise UsageError("--n N is required: the number of designs of the first block (>= 1)")
    n = _positive("n", options["n"])
    seed = _positive("seed", options["seed"], zero=True)
    extend = _positive("extend", args.extend, zero=True)
    workers = _positive("workers", options["workers"], zero=True) or None  # 0: one per core
    scheduler = options["scheduler"] or None
    space = _space(options["space"])
    _refuse_sampled_changes(args, space)
    base = load_case(options["case"] or None, args.set, preset=args.preset)
    out = output_dir(options["out"])
    plan = _plan(args, out, n=n, seed=seed, space=space, base=base, extend=extend, workers=workers,
                 scheduler=scheduler)  # fmt: skip
    if args.no_track:
        generation = _run(plan)
        data = _load(out)
    else:
        generation, data = _run_tracked(args, plan, space, out, n=n, seed=seed, extend=extend, scheduler=scheduler)
    report = _generation_report(generation, data, out)
    if args.json:
        print(json.dumps(report))
    else:
        _print_generation(report, generation, data, out)
    return EXIT_OK


def _refuse_sampled_changes(args: argparse.Namespace, space: Any) -> None:
    """Refuse (UsageError) a --set or --preset change of a design variable of the space."""
    # A value given for a design variable would be silently replaced by the sampled ones.
    sampled = sorted({item.partition("=")[0].strip() for item in args.set} & set(space.paths))
    if sampled:
        raise UsageError(f"--set {', '.join(sampled)}: a design variable of the space, which the sample sets; "
                         "to hold it fixed, leave it out of the space (--space FILE)")  # fmt: skip
    if args.preset is not None:
        from hifi_solver.presets import PRESETS

        if sampled := sorted(set(PRESETS[args.preset].changes) & set(space.paths)):
            raise UsageError(f"--preset {args.preset} sets {', '.join(sampled)}, a design variable of the space, "
                             "which the sample sets; leave it out of the space (--space FILE)")  # fmt: skip


def _plan(args: argparse.Namespace, out: Path, *, n: int, seed: int, space: Any, base: Any, extend: int,
          workers: int | None, scheduler: str | None) -> Any:  # fmt: skip
    """The generation's plan, and the tracking store checked writable, before anything is written;
    a mismatch with the directory's metadata or an unusable store is a UsageError."""
    from dataset.runner import plan_generation

    try:
        plan = plan_generation(out, n=n, seed=seed, space=space, base=base, extend=extend, workers=workers,
                               scheduler=scheduler, allow_large=args.allow_large,
                               sensitivities=args.sensitivities)  # fmt: skip
        if not args.no_track:
            from pipelines.tracking import check_store, tracking_uri

            check_store(tracking_uri(args.options["tracking_uri"] or None), write=True)
    except ValueError as error:
        raise UsageError(str(error)) from None
    return plan


def _run(plan: Any) -> Any:
    """Run the planned generation; a store another generation holds is a UsageError."""
    from dataset.runner import run_generation
    from dataset.store import StoreLocked

    try:
        return run_generation(plan)
    except StoreLocked as error:
        raise UsageError(str(error)) from None


def _load(out: Path) -> Any:
    """The generated dataset, with the curves its plots need."""
    from dataset.store import load_dataset

    return load_dataset(out, curves=plot_curves())


def _run_tracked(args: argparse.Namespace, plan: Any, space: Any, out: Path, *, n: int, seed: int, extend: int,
                 scheduler: str | None) -> tuple[Any, Any]:  # fmt: skip
    """Run the generation as one MLflow run of DATASETS_EXPERIMENT; return it and the loaded dataset."""
    from pipelines.tracking import DATASETS_EXPERIMENT, start_run

    options = args.options
    with start_run(DATASETS_EXPERIMENT, uri=options["tracking_uri"] or None, run_name=f"generate {out.name}") as mlflow:
        mlflow.log_params(
            {
                "space": options["space"] or "the default space (docs/model.md 3.11)",
                "space_dimension": space.dimension,
                "n": n,
                "seed": seed,
                "extend": extend,
                "blocks": json.dumps(plan.metadata["blocks"]),
                "workers": plan.workers,
                "scheduler": scheduler or "local processes",
                "out": str(out.resolve()),
                "solver_version": plan.metadata["solver_version"],
                "solver_config_digest": plan.metadata["solver_config_digest"],
                "git_commit": str(plan.metadata["git_commit"]),
            }
        )
        mlflow.log_dict(dict(options), "options.json")  # the resolved configuration (docs/model.md 5)
        generation = _run(plan)
        data = _load(out)
        _log_generation(mlflow, generation, data, out)
        mlflow.log_text(space.to_toml(), "space.toml")
    return generation, data


def _generation_report(generation: Any, data: Any, out: Path) -> dict[str, Any]:
    """The figures of a finished generation that `tlocr generate --json` prints."""
    import numpy as np

    from dataset.store import dataset_digest

    seconds = np.array(generation.design_seconds, dtype=float)
    return {
        "path": str(out),
        "designs": generation.designs,
        "already_stored": generation.skipped,
        "simulated": generation.simulated,
        "counts_this_run": generation.counts,
        "counts": dataset_summary(data)["counts"],
        "seconds": generation.seconds,
        "designs_per_hour": 3600 * generation.simulated / generation.seconds if generation.simulated else 0.0,
        # NaN for designs lost with their process, whose time is unknown.
        "median_design_seconds": float(np.nanmedian(seconds)) if np.isfinite(seconds).any() else float("nan"),
        "discrepancy": generation.discrepancy,
        "digest": dataset_digest(data.designs),
    }


def _print_generation(report: dict[str, Any], generation: Any, data: Any, out: Path) -> None:
    """Print a finished generation's figures as three lines of text."""
    counts = ", ".join(f"{k} {v}" for k, v in report["counts"].items() if v)
    print(f"{out}: {len(data.designs)} designs ({counts}), digest {report['digest']}")
    print(
        f"this run: {generation.simulated} simulated in {generation.seconds:.1f} s "
        f"({report['designs_per_hour']:.0f} designs/hour), {generation.skipped} already stored"
    )
    print(f"centred L2 discrepancy of the sample: {generation.discrepancy:.4g}")


def _log_generation(mlflow: Any, generation: Any, data: Any, out: Path) -> None:
    import numpy as np

    from pipelines.tracking import log_dataset

    summary = dataset_summary(data)
    seconds = np.array(generation.design_seconds, dtype=float)
    metrics = {
        "designs": summary["designs"],
        "already_stored": generation.skipped,
        "simulated": generation.simulated,
        "failure_rate": summary["failure_rate"],
        "seconds": generation.seconds,
        "designs_per_hour": 3600 * generation.simulated / generation.seconds if generation.simulated else 0.0,
        "discrepancy": generation.discrepancy,
        **{f"count_{status}": count for status, count in summary["counts"].items()},
    }
    if np.isfinite(seconds).any():  # NaN for designs lost with their process
        metrics["median_design_seconds"] = float(np.nanmedian(seconds))
        metrics["p95_design_seconds"] = float(np.nanpercentile(seconds, 95))
    mlflow.log_metrics(metrics)
    for path in write_plots(data, out / "plots"):
        mlflow.log_artifact(str(path), "plots")
    mlflow.log_artifact(str(out / "metadata.json"))
    log_dataset(mlflow, data, out, context="generation")


def _info(args: argparse.Namespace) -> int:
    from dataset.store import load_dataset

    try:
        data = load_dataset(args.dir, curves=False)
    except ValueError as error:
        raise UsageError(str(error)) from None
    summary = {**dataset_summary(data), "path": args.dir}
    if args.json:
        print(json.dumps(summary))
        return EXIT_OK
    print(f"{args.dir}: {summary['designs']} of {summary['planned']} designs stored, blocks {summary['blocks']}, "
          f"seed {summary['seed']}")  # fmt: skip
    print(f"solver {summary['solver_version']}, package {summary['package_version']}, "
          f"commit {summary['git_commit'] or 'unknown'}, created {summary['created']}")  # fmt: skip
    print("status: " + ", ".join(f"{k} {v}" for k, v in summary["counts"].items()))
    print(f"failure rate: {summary['failure_rate']:.3g}")
    for reason, count in list(summary["reasons"].items())[:10]:
        print(f"  {count:5d} x {reason}")
    print("design variables (space bounds | sampled range):")
    for path, r in summary["ranges"].items():
        print(f"  {path:28s} [{r['low']:.4g}, {r['high']:.4g}] | [{r['sampled_min']:.4g}, {r['sampled_max']:.4g}] "
              f"{r['unit']}")  # fmt: skip
    print("outputs of the converged designs (mean, std, min, median, max):")
    for name, label, scale, unit in shown_outputs():
        s = summary["outputs"][name]
        shown = "  ".join(f"{s[k] * scale:10.4g}" for k in ("mean", "std", "min", "median", "max"))
        print(f"  {label:26s} {shown}  {unit}")
    return EXIT_OK


def _plot(args: argparse.Namespace) -> int:
    from dataset.store import load_dataset

    try:
        data = load_dataset(args.dir, curves=plot_curves())
    except ValueError as error:
        raise UsageError(str(error)) from None
    out = output_dir(args.options["out"]) if args.options["out"] else Path(args.dir) / "plots"
    for path in write_plots(data, out):
        print(path)
    return EXIT_OK


def register(commands: argparse._SubParsersAction) -> None:
    """Add `tlocr generate` and `tlocr dataset` to the command parsers."""
    generate = commands.add_parser(
        "generate",
        help="simulate a Latin hypercube of designs into a resumable dataset directory",
        description=sys.modules[__name__].__doc__.split("\n\n")[1],
    )
    generate.add_argument(
        "--space", metavar="FILE", help="design space TOML file (env TLOCR_SPACE; default: docs/model.md 3.11)"
    )
    generate.add_argument("--n", type=int, help="designs in the first block (env TLOCR_N; required)")
    generate.add_argument("--seed", type=int, metavar="S", help="sampling seed (env TLOCR_SEED; default 0)")
    generate.add_argument(
        "--out", metavar="DIR", help="dataset directory: new, or an existing one to resume (env TLOCR_OUT)"
    )
    generate.add_argument("--extend", type=int, default=0, metavar="N", help="add a new block of N designs")
    generate.add_argument("--workers", type=int, metavar="N",
                          help="solver processes, or LocalCluster workers with --scheduler local "
                               "(env TLOCR_WORKERS; default one per core)")  # fmt: skip
    generate.add_argument("--scheduler", metavar="ADDRESS",
                          help="run on Dask: a scheduler address tcp://host:port (started with "
                               "distributed.scheduler.allowed-failures: 1), or 'local' for a loopback "
                               "LocalCluster (env TLOCR_SCHEDULER)")  # fmt: skip
    generate.add_argument(
        "--case", metavar="FILE", help="base case TOML the designs are set on (env TLOCR_CASE; default case)"
    )
    generate.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                          help="change one base case field by its dotted path (repeatable)")  # fmt: skip
    from hifi_solver.presets import PRESETS

    generate.add_argument("--preset", choices=tuple(PRESETS),
                          help="a named study's changes to the base case, before the --set ones")  # fmt: skip
    generate.add_argument(
        "--tracking-uri", metavar="URI", help="MLflow tracking URI (then MLFLOW_TRACKING_URI, then sqlite:///mlflow.db)"
    )
    generate.add_argument(
        "--sensitivities", action="store_true",
        help="every row also holds the learned scalars' derivatives with respect to the space's variables, columns "
             "'d(OUTPUT)/d(PATH)' (each design's run with its tangent: about five plain runs for the default space; a "
             "store is resumed with the same choice)",
    )  # fmt: skip
    generate.add_argument("--no-track", action="store_true", help="do not log the generation to MLflow")
    add_allow_large(generate, "start the generation")
    generate.add_argument("--json", action="store_true", help="print the generation's figures as JSON on stdout")
    handler(generate, _generate, space="", n=0, seed=0, out="", workers=0, scheduler="", case="", tracking_uri="")

    dataset = commands.add_parser("dataset", help="inspect a dataset directory: counts, ranges, statistics, plots")
    sub = dataset.add_subparsers(dest="dataset_command", required=True, metavar="{info,plot}", parser_class=Parser)
    info = sub.add_parser("info", help="counts by status, failure reasons, sampled ranges, output statistics")
    info.add_argument("dir", help="dataset directory")
    info.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    handler(info, _info)
    plot = sub.add_parser("plot", help="PNGs: pairwise projections of the sample, output histograms, curves")
    plot.add_argument("dir", help="dataset directory")
    plot.add_argument("--out", metavar="DIR", help="folder for the PNGs (env TLOCR_OUT; default DIR/plots)")
    handler(plot, _plot, out="")
