"""`tlocr optimize`: ring designs with less friction and no more oil left, proven by the solver.

A trust-region Bayesian optimisation over the ring variables at fixed operating points
(--operating, default the design space's defaults): after every batch of solver runs a model
(--model: Gaussian processes, or a cross-validated ensemble) is refitted on every run in the
dataset, and each design of the next batch is the best, under one posterior draw (Thompson
sampling) or the mean with the constraints backed off by a standard deviation, of --candidates
random designs in a region about the best verified design, polished on the model, until --budget
solver runs. Default objectives: fmep_total and
oil_left_downstroke, minimised (max:NAME maximises); default constraints: the default design's
solver values (each land's MOFT minimum at least, peak asperity pressure and oil left at most),
and a predicted failure probability at most 0.1. Everything goes to --out (loop.json, report.md,
PNGs, the last model), to an Optuna study (every verified design a trial, for optuna-dashboard
and Optuna's own tools; --study-storage) and to the MLflow experiment "tlocr-optimization"; the
same command resumes an interrupted run. With --gradients every run also computes the solver's
derivatives, and the round's first designs are the next steps of scipy's SLSQP on the solver's
values and gradients (two objectives: SLSQPs walking the front, from both its ends to levels
between them; the others chosen as before).
"""

from __future__ import annotations

import argparse
import json
import sys

from pipelines.cli.common import EXIT_OK, UsageError, dataset_dir, handler, output_dir


def _optimize(args: argparse.Namespace) -> int:
    from pipelines.optimization.loop import LoopOptions, optimize
    from pipelines.optimization.options import parse_constraint
    from pipelines.optimization.problem import Objective

    options = args.options
    data = dataset_dir(options["data"], may_begin=True)
    try:
        objectives = tuple(Objective.parse(text) for text in options["objectives"].split(",") if text.strip())
        constraints = tuple(parse_constraint(text) for text in args.constraint) if args.constraint else None
        loop = LoopOptions(
            budget=options["budget"], batch=options["batch"] or None, candidates=options["candidates"],
            seed=options["seed"], objectives=objectives, constraints=constraints, operating=tuple(args.operating),
            workers=options["workers"] or None, model=options["model"], gradients=args.gradients,
        )  # fmt: skip
    except ValueError as error:
        raise UsageError(str(error)) from None
    from pipelines.tracking import check_store, tracking_uri

    out = output_dir(options["out"])
    uri = tracking_uri(options["tracking_uri"] or None)
    try:
        check_store(uri, write=True)
        report = optimize(data, loop, out=out, tracking_uri=uri, log=lambda line: print(line, file=sys.stderr),
                          study_storage=options["study_storage"] or None,
                          study_name=options["study_name"] or None)  # fmt: skip
    except ValueError as error:
        raise UsageError(str(error)) from None
    if args.json:
        best = None if report.best is None else report.best.to_json()
        print(json.dumps({"best": best, "improvement_over_default": report.improvement_over_default,
                          "improvement_over_initial": report.improvement_over_initial,
                          "initial": report.initial_comparison, "out": str(report.out), "study": report.study,
                          "rounds": report.record["rounds"]}, default=float))  # fmt: skip
        return EXIT_OK
    print((report.out / "report.md").read_text())
    print(f"plots: {', '.join(str(p) for p in report.plots)}; MLflow: {uri} (experiment tlocr-optimization); "
          f"Optuna study {report.study}")  # fmt: skip
    return EXIT_OK


def register(commands: argparse._SubParsersAction) -> None:
    """Add `tlocr optimize` to the command parsers."""
    doc = sys.modules[__name__].__doc__.split("\n\n")[1]
    parser = commands.add_parser("optimize", help="optimise ring designs by the solver, guided by a model of its runs",
                                 description=doc)  # fmt: skip
    parser.add_argument("--data", metavar="DIR", help="dataset directory (env TLOCR_DATA; required); grows; a new "
                        "or empty folder begins a dataset of the ring variables")  # fmt: skip
    parser.add_argument(
        "--operating",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        help="operating point(s): engine.speed_rpm=1200 oil.viscosity_scale=1.0; ';' separates "
        "points, objectives averaged over them (repeatable; default the space's defaults); a case field the "
        "dataset's space does not vary holds for every point (a new dataset takes it, an existing one must hold it)",
    )
    parser.add_argument("--budget", type=int, metavar="N", help="solver runs of new designs (default 20)")
    parser.add_argument("--batch", type=int, metavar="K", help="designs solved side by side a round "
                                                               "(default the number of workers)")  # fmt: skip
    parser.add_argument("--candidates", type=int, metavar="N", help="random designs each chosen design is the "
                                                                    "best of (default 2048)")  # fmt: skip
    parser.add_argument("--model", choices=("gp", "ensemble"), help="the model of the region: Gaussian processes "
                        "(default) or the cross-validated ensemble")  # fmt: skip
    parser.add_argument("--objectives", metavar="A,B",
                        help="one or two outputs: min:NAME to minimise, max:NAME to maximise, NAME the way the "
                             "output is better (lower FMEP and oil left, thicker films; "
                             "default fmep_total,oil_left_downstroke)")  # fmt: skip
    parser.add_argument(
        "--constraint",
        action="append",
        default=[],
        metavar="NAME<=VALUE",
        help="replace the default constraints (repeatable; SI units, e.g. moft_min_upper>=6e-7)",
    )
    parser.add_argument(
        "--gradients",
        action="store_true",
        help="every run also computes the solver's derivatives (its tangent: about five plain runs "
        "of CPU for the nine ring variables), and the round's first designs are the next steps of SQPs "
        "on them (two objectives: along the front); a new --data folder, or one with sensitivities",
    )
    parser.add_argument("--workers", type=int, metavar="N", help="solver processes (default one per core)")
    parser.add_argument("--seed", type=int, metavar="S", help="search seed (default 0)")
    parser.add_argument("--out", metavar="DIR", help="folder of the loop record, report and plots "
                                                     "(env TLOCR_OUT; default results/optimize)")  # fmt: skip
    parser.add_argument("--tracking-uri", metavar="URI", help="MLflow tracking URI")
    parser.add_argument("--study-storage", metavar="URL|FILE", help="Optuna storage of the study that holds "
                        "every verified design as a trial: a database URL or a journal file "
                        "(default OUT/study.log)")  # fmt: skip
    parser.add_argument("--study-name", metavar="NAME", help="the study's name (default the name of --out)")
    parser.add_argument("--json", action="store_true", help="print the outcome as JSON on stdout")
    handler(parser, _optimize, data="", budget=20, batch=0, candidates=2048, model="gp",
            objectives="fmep_total,oil_left_downstroke",
            workers=0, seed=0, out="results/optimize", tracking_uri="", study_storage="", study_name="")  # fmt: skip
