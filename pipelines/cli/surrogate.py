"""`tlocr train` and `tlocr query`: the surrogate from a dataset, and design queries answered by it.

`tlocr train --data DIR` tunes (an Optuna study of --hpo-trials trainings, each a nested MLflow
run), trains and calibrates the ensemble, evaluates it on the test split against a Gaussian
process, writes the model, its card, the evaluation and PNG plots to --out, and registers the
model as "tlocr-surrogate" in the MLflow experiment "tlocr-surrogate"; the alias "champion"
moves to it only when it beats the champion on the test rows.

`tlocr query` answers designs given as PATH=VALUE items (every design variable) or as the rows
of a CSV file, with each output's mean and standard deviation; designs outside the design space
or far from the training data get a warning on stderr (--strict: exit 2).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from pipelines.cli.common import EXIT_OK, EXIT_USAGE, UsageError, dataset_dir, handler, output_dir

DEFAULT_HPO_TRIALS = 10


def _gradient_weight(text: Any) -> float | None:
    """--gradient-weight: "" (the default: automatic) or a number >= 0."""
    if text in ("", None):
        return None
    try:
        weight = float(text)
    except (TypeError, ValueError):
        weight = math.nan
    if not weight >= 0 or math.isinf(weight):
        raise UsageError(f"--gradient-weight = {text!r} is not allowed: expected a number >= 0")
    return weight


def _workers(value: object) -> int | None:
    """--workers: an integer >= 0, 0 for one per core (None)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise UsageError(f"--workers = {value!r} is not allowed: expected an integer >= 0 (0: one per core)")
    return value or None


def _train(args: argparse.Namespace) -> int:
    from pipelines.workflows.train import TrainOptions, train

    options = args.options
    data = dataset_dir(options["data"])
    trials = options["hpo_trials"]
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 0:
        raise UsageError(f"--hpo-trials = {trials!r} is not allowed: expected an integer >= 0")
    epochs = options["max_epochs"]
    if isinstance(epochs, bool) or not isinstance(epochs, int) or epochs < 1:
        raise UsageError(f"--max-epochs = {epochs!r} is not allowed: expected an integer >= 1")
    if options["curve_mode"] not in ("pca", "direct"):
        raise UsageError(f"--curves = {options['curve_mode']!r} is not allowed: expected 'pca' or 'direct'")
    device = options["device"]
    if device not in ("auto", "cpu") and not str(device).startswith("cuda"):
        raise UsageError(f"--device = {device!r} is not allowed: expected auto, cpu or cuda[:k]")
    train_options = TrainOptions(
        hpo_trials=trials,
        max_epochs=epochs,
        seed=options["seed"],
        device=device,
        curve_mode=options["curve_mode"],
        baseline=not args.no_baseline,
        baseline_every_scalar=args.full_evaluation,
        learning_curve=args.full_evaluation,
        corner=args.full_evaluation,
        register=True,
        gradient_weight=_gradient_weight(options["gradient_weight"]),
        workers=_workers(options["workers"]),
    )
    from pipelines.tracking import check_store, tracking_uri

    out = output_dir(options["out"])
    uri = tracking_uri(options["tracking_uri"] or None)
    try:
        check_store(uri, write=True)
        report = train(data, train_options, out=out, tracking_uri=uri,
                       log=lambda line: print(line, file=sys.stderr))  # fmt: skip
    except ValueError as error:
        raise UsageError(str(error)) from None
    if args.json:
        from hifi_solver.files import json_safe

        print(json.dumps(json_safe(report.to_json())))
        return EXIT_OK
    print(evaluation_table(report))
    print(f"model: {report.model_uri} (champion: {report.champion.get('promoted')}, {report.champion.get('reason')})")
    print(f"evaluation, plots and model files: {report.out}; MLflow: {uri}")
    return EXIT_OK


def evaluation_table(report: object) -> str:
    """The test-split table of the ensemble (and the GP, when fitted) as text."""
    lines = [f"test split: {report.rows['test_lhs']} Latin hypercube designs (train {report.rows['train']}, "
             f"validation {report.rows['validation']}, calibration {report.rows['calibration']})"]  # fmt: skip
    columns = (("R2", 8), ("NRMSE", 8), ("med.rel", 8), ("max err", 10), ("cov1", 6), ("cov2", 6), ("mis.area", 8),
               ("rho(s,e)", 8), ("NLL", 9), ("GP R2", 8), ("GP med.rel", 10), ("GP NLL", 9))  # fmt: skip
    lines.append(f"{'output':24s} " + " ".join(f"{title:>{width}s}" for title, width in columns))
    for name, m in report.ensemble.items():
        gp = report.baseline.get(name, {})
        lines.append(
            f"{name:24s} {m['r2']:8.4f} {m['nrmse']:8.4f} {m['median_relative_error']:8.4f} {m['max_error']:10.3g} "
            f"{m['coverage_1']:6.3f} {m['coverage_2']:6.3f} {m['miscalibration_area']:8.4f} {m['spearman']:8.3f} "
            f"{m['nll']:9.3f} {gp.get('r2', float('nan')):8.4f} {gp.get('median_relative_error', float('nan')):10.4f} "
            f"{gp.get('nll', float('nan')):9.3f}"
        )
    lines.append("curves (NRMSE over the test designs): " + ", ".join(
        f"{name} {c['nrmse']:.4f}" for name, c in report.curves.items()))  # fmt: skip
    lines.append("curve coding on the train rows (components, retained variance, reconstruction RMSE in N or m): "
                 + ", ".join(f"{name} {c['components']}, {c['retained_variance']:.6f}, {c['reconstruction_rmse']:.3g}"
                             for name, c in report.curve_compression.items()))  # fmt: skip
    for name, d in report.derived.items():
        lines.append(f"derived {name}: median relative error {d['median_relative_error']:.4f} "
                     f"(true curves: {d['median_relative_error_true_curves']:.4f})")  # fmt: skip
    for rows, entry in report.learning_curve.items():
        shown = ", ".join(f"{k[6:]} {v:.4f}" for k, v in entry.items() if k.startswith("nrmse_"))
        lines.append(f"learning curve at {rows} designs ({entry['train_rows']} trained on): NRMSE {shown}")
    if report.corner:
        c = report.corner
        lines.append(f"held-out corner {c['path']} > {c['above']:g}, standardised units: median sigma and median "
                     f"error in the corner ({c['rows_corner']} designs, {c['rows_corner_of_rows']} of them test) / "
                     f"inside ({c['rows_inside']} test designs)")  # fmt: skip
        for name in report.ensemble:
            if name in c:
                f = c[name]
                lines.append(f"  {name:24s} sigma {f['median_sigma_corner']:.4f} "
                             f"({f['median_sigma_corner_of_rows']:.4f} test) / {f['median_sigma_inside']:.4f}, "
                             f"error {f['median_error_corner']:.4f} ({f['median_error_corner_of_rows']:.4f} test) / "
                             f"{f['median_error_inside']:.4f}")  # fmt: skip
    lines.append("seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in report.timings.items()))
    return "\n".join(lines)


def _query(args: argparse.Namespace) -> int:
    from pipelines.tracking import tracking_uri
    from pipelines.workflows.query import answer, check_values, load_model, parse_designs

    options = args.options
    try:
        ids, raw = parse_designs(args.designs, args.csv)
        numbers = check_values(raw)
        surrogate = load_model(options["model"], tracking_uri(options["tracking_uri"] or None))
        result = answer(surrogate, ids, numbers)
    except ValueError as error:
        raise UsageError(str(error)) from None
    for line in result.warnings:
        print(f"tlocr: warning: {line}", file=sys.stderr)
    if args.strict and result.warnings:
        print(f"tlocr: error: {result.outside + result.far} design(s) outside the design space or far from the "
              "training data (--strict)", file=sys.stderr)  # fmt: skip
        return EXIT_USAGE
    if args.json:
        print(json.dumps(result.records))
        return EXIT_OK
    from hifi_solver import outputs
    from pipelines.workflows.query import shown_text

    for record in result.records:
        print(f"design {record['id']}:")
        for name, value in record.items():
            if name == "id":
                continue
            label, scale, unit = outputs.display(name)
            print(f"  {label:28s} {shown_text(name, value['mean']):>10s} +- {value['std'] * scale:.2g} {unit}")
    return EXIT_OK


def register(commands: argparse._SubParsersAction) -> None:
    """Add `tlocr train` and `tlocr query` to the command parsers."""
    doc = sys.modules[__name__].__doc__.split("\n\n")
    tracking = "MLflow tracking URI (then MLFLOW_TRACKING_URI, then sqlite:///mlflow.db)"
    train = commands.add_parser("train", help="train, evaluate and register the surrogate on a dataset",
                                description=doc[1])  # fmt: skip
    train.add_argument("--data", metavar="DIR", help="dataset directory (env TLOCR_DATA; required)")
    train.add_argument("--hpo-trials", type=int, metavar="N",
                       help=f"Optuna trials for the hyperparameters, 0 for the defaults (env TLOCR_HPO_TRIALS; "
                            f"default {DEFAULT_HPO_TRIALS})")  # fmt: skip
    train.add_argument("--out", metavar="DIR", help="folder for the model, evaluation and plots "
                                                    "(env TLOCR_OUT; default results/train)")  # fmt: skip
    train.add_argument(
        "--max-epochs",
        type=int,
        metavar="N",
        help="epochs at most per training, early stopping aside (env TLOCR_MAX_EPOCHS; default 1000)",
    )
    train.add_argument("--seed", type=int, metavar="S", help="training seed (env TLOCR_SEED; default 0)")
    train.add_argument("--device", help="cpu (the same model from a seed on every machine), auto (a GPU when "
                                        "there is one) or cuda[:k] (a GPU's kernels would give another model) "
                                        "(env TLOCR_DEVICE; default cpu)")  # fmt: skip
    train.add_argument("--curves", dest="curve_mode", metavar="MODE",
                       help="curve coding: pca or direct (env TLOCR_CURVE_MODE; default pca)")  # fmt: skip
    train.add_argument("--gradient-weight", metavar="W",
                       help="weight of the solver's derivatives in the scalar ensemble's loss (Sobolev "
                            "training), 0 for values alone (env TLOCR_GRADIENT_WEIGHT; default: the measured "
                            "DEFAULT_GRADIENT_WEIGHT of pipelines.workflows.train where the dataset holds "
                            "sensitivities, else 0)")  # fmt: skip
    train.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="processes that train, two fits at once at most (the scalar and curve ensembles, "
        "two trials); the same model on any number (env TLOCR_WORKERS; default one per core)",
    )
    train.add_argument("--no-baseline", action="store_true", help="skip the Gaussian process baseline")
    train.add_argument("--full-evaluation", action="store_true",
                       help="also the GP baseline on every summary scalar (not only the headline outputs), "
                            "the learning curve (100, 300, 1000, 3000, 10000 designs and the whole dataset) "
                            "and the held-out corner (ring.expander_load > 1300 N/m left out of training)")  # fmt: skip
    train.add_argument("--tracking-uri", metavar="URI", help=tracking)
    train.add_argument("--json", action="store_true", help="print the evaluation as JSON on stdout")
    handler(train, _train, data="", hpo_trials=DEFAULT_HPO_TRIALS, max_epochs=1000, out="results/train", seed=0,
            device="cpu", curve_mode="pca", tracking_uri="", gradient_weight="", workers=0)  # fmt: skip

    query = commands.add_parser("query", help="predict designs with the surrogate, with standard deviations",
                                description=doc[2])  # fmt: skip
    query.add_argument("designs", nargs="*", metavar="PATH=VALUE", help="one design: a value for every variable")
    query.add_argument("--csv", metavar="FILE", help="designs as CSV rows (header: variable paths, optional id)")
    query.add_argument("--model", metavar="URI", help="model URI (env TLOCR_MODEL; default "
                                                      "models:/tlocr-surrogate@champion)")  # fmt: skip
    query.add_argument(
        "--strict", action="store_true", help="exit 2 when a design is outside the space or far from the training data"
    )
    query.add_argument("--tracking-uri", metavar="URI", help=tracking)
    query.add_argument(
        "--json", action="store_true", help='print [{"id": ..., "<output>": {"mean": ..., "std": ...}, ...}] on stdout'
    )
    handler(query, _query, model="models:/tlocr-surrogate@champion", tracking_uri="")
