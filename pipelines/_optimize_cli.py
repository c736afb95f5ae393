"""`tlocr optimize`: ring designs with less friction and no more oil left, proven by the solver.

Each round searches the surrogate with a seeded NSGA-II over the ring variables at fixed
operating points (--operating, default the design space's defaults), verifies K diverse designs
of the predicted Pareto front with the high-fidelity solver into the dataset (source
"optimisation"), and retrains the surrogate on the grown dataset for the next round. Default
objectives: fmep_total and oil_left_downstroke, minimised; default constraints: the default
design's solver values (each land's MOFT minimum at least, peak asperity pressure and oil left
at most), on mean + k standard deviations, and a predicted failure probability at most 0.1.
Everything goes to --out (loop.json, report.md, PNGs, the Optuna journal) and to the MLflow
experiment "tlocr-optimization"; the same command resumes an interrupted run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pipelines._common import EXIT_OK, UsageError, dataset_dir, handler


def _optimize(args: argparse.Namespace) -> int:
    from pipelines.loop import LoopOptions, optimize, parse_constraint
    from pipelines.optimize import Objective

    options = args.options
    data = dataset_dir(options["data"])
    try:
        objectives = tuple(Objective(name.strip()) for name in options["objectives"].split(",") if name.strip())
        constraints = tuple(parse_constraint(text) for text in args.constraint) if args.constraint else None
        loop = LoopOptions(
            trials=options["trials"], verify=options["verify"], rounds=options["rounds"],
            k_sigma=float(options["k_sigma"]), seed=options["seed"], objectives=objectives, constraints=constraints,
            operating=tuple(args.operating), workers=options["workers"] or None, hpo_trials=options["hpo_trials"],
        )  # fmt: skip
    except ValueError as error:
        raise UsageError(str(error)) from None
    from pipelines.optimize import NoFeasibleDesign
    from pipelines.tracking import tracking_uri

    uri = tracking_uri(options["tracking_uri"] or None)
    try:
        report = optimize(data, loop, out=Path(options["out"]), model_uri=options["model"] or None, tracking_uri=uri,
                          log=lambda line: print(line, file=sys.stderr))  # fmt: skip
    except NoFeasibleDesign as error:
        print(f"tlocr: {error}", file=sys.stderr)
        return 1
    except ValueError as error:
        raise UsageError(str(error)) from None
    if args.json:
        print(json.dumps({"best": report.best, "improvement_over_default": report.improvement_over_default,
                          "improvement_over_initial": report.improvement_over_initial,
                          "initial": report.initial_comparison, "out": str(report.out),
                          "rounds": report.record["rounds"]}, default=float))  # fmt: skip
        return EXIT_OK
    print((report.out / "report.md").read_text())
    print(f"plots: {', '.join(str(p) for p in report.plots)}; MLflow: {uri} (experiment tlocr-optimization)")
    return EXIT_OK


def register(commands: argparse._SubParsersAction) -> None:
    """Add `tlocr optimize` to the command parsers."""
    doc = sys.modules[__name__].__doc__.split("\n\n")[1]
    parser = commands.add_parser("optimize", help="optimise ring designs on the surrogate, verified by the solver",
                                 description=doc)  # fmt: skip
    parser.add_argument("--data", metavar="DIR", help="dataset directory (env TLOCR_DATA; required); grows")
    parser.add_argument("--model", metavar="URI", help="round 0's model (env TLOCR_MODEL; default "
                                                       "models:/tlocr-surrogate@champion)")  # fmt: skip
    parser.add_argument(
        "--operating",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        help="operating point(s): engine.speed_rpm=1200 oil.viscosity_scale=1.0; ';' separates "
        "points, objectives averaged over them (repeatable; default the space's defaults)",
    )
    parser.add_argument("--trials", type=int, metavar="N", help="trials per round's study (default 2000)")
    parser.add_argument("--verify", type=int, metavar="K", help="candidates verified per round (default 6)")
    parser.add_argument("--rounds", type=int, metavar="R", help="rounds at most (default 2)")
    parser.add_argument(
        "--objectives", metavar="A,B", help="one or two outputs to minimise (default fmep_total,oil_left_downstroke)"
    )
    parser.add_argument(
        "--constraint",
        action="append",
        default=[],
        metavar="NAME<=VALUE",
        help="replace the default constraints (repeatable; SI units, e.g. moft_min_upper>=6e-7)",
    )
    parser.add_argument("--k-sigma", type=float, metavar="K", help="constraints on mean + K std (default 1)")
    parser.add_argument("--hpo-trials", type=int, metavar="N", help="HPO trials of each retraining (default 0)")
    parser.add_argument("--workers", type=int, metavar="N", help="solver processes (default one per core)")
    parser.add_argument("--seed", type=int, metavar="S", help="search seed (default 0)")
    parser.add_argument("--out", metavar="DIR", help="folder of the loop record, report and plots "
                                                     "(env TLOCR_OUT; default results/optimize)")  # fmt: skip
    parser.add_argument("--tracking-uri", metavar="URI", help="MLflow tracking URI")
    parser.add_argument("--json", action="store_true", help="print the outcome as JSON on stdout")
    handler(parser, _optimize, data="", model="", trials=2000, verify=6, rounds=2,
            objectives="fmep_total,oil_left_downstroke", k_sigma=1.0, hpo_trials=0, workers=0, seed=0,
            out="results/optimize", tracking_uri="")  # fmt: skip
