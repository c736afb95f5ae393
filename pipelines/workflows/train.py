"""The training pipeline behind `tlocr train`: dataset -> tuned, calibrated, evaluated, registered surrogate.

Stages: usable rows and splits; an Optuna study of the scalar ensemble's hyperparameters (each
trial a nested MLflow run); the final fit; evaluation on the test split's Latin hypercube rows
against a Gaussian process baseline; optional learning curve and held-out corner; PNG plots;
the pyfunc model registered as "tlocr-surrogate", whose "champion" alias moves only to a model
that beats the champion (:func:`champion_decision`). Everything goes to the MLflow experiment
"tlocr-surrogate" and to the output directory.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "CHAMPION_ALIAS",
    "CHAMPION_TOLERANCE",
    "MODEL_NAME",
    "SURROGATE_EXPERIMENT",
    "TrainOptions",
    "TrainReport",
    "champion_decision",
    "train",
]

SURROGATE_EXPERIMENT = "tlocr-surrogate"
MODEL_NAME = "tlocr-surrogate"
CHAMPION_ALIAS = "champion"
# A challenger may be worse than the champion on one headline output by at most 5 % (issue 8).
CHAMPION_TOLERANCE = 0.05
# The learning curve's dataset sizes (usable rows; each trains on its share of the train split),
# those below the dataset's own size, and then the whole dataset.
LEARNING_ROWS = (100, 300, 1000, 3000, 10000)
# The Sobolev weight where a dataset holds the solver's derivatives: of 1, 3, 10, 30, 100 and 300,
# the best at the most train rows measured (361 of the default space: FMEP median error 0.0043,
# 30 gave 0.0048; at 200 rows 30 was best; validation/gradient_training.py,
# docs/benchmarks/surrogate/gradient_training.md, on another dataset's test split).
DEFAULT_GRADIENT_WEIGHT = 100.0
# The curve ensemble's patience [epochs], above the scalar one's default 50: its validation RMSE
# (curve_standardiser's units, the curves' own) falls slowly and unevenly, and on the 10 000-design
# dataset 50 epochs stopped it at epoch 94 of 1000 (as that training printed) with curve NRMSE
# 0.0098-0.0132 (docs/benchmarks/surrogate as of commit 2b9604f; 0.0050-0.0065 with 200 and the
# curves' own scale).
CURVE_PATIENCE = 200


@dataclass(frozen=True)
class TrainOptions:
    """What `tlocr train` does: ``hpo_trials`` Optuna trials (0: the default hyperparameters),
    the ``curve_mode``, the ``device``, whether to fit the GP ``baseline`` (on the headline outputs,
    or with ``baseline_every_scalar`` on every summary scalar: minutes per output), a
    ``learning_curve`` and a ``corner`` model (trained without the rows where ``corner_path`` >
    ``corner_above``)."""

    hpo_trials: int = 10
    max_epochs: int = 1000
    seed: int = 0
    device: str = "cpu"  # not "auto": a GPU would train another model from the same seed (surrogate.ensemble_training)
    curve_mode: str = "pca"
    baseline: bool = True
    baseline_every_scalar: bool = False
    learning_curve: bool = False
    corner: bool = False
    corner_path: str = "ring.expander_load"
    corner_above: float = 1300.0
    register: bool = True
    # The scalar ensemble's Sobolev weight (surrogate.ensemble_training.TrainConfig.gradient_weight);
    # None: DEFAULT_GRADIENT_WEIGHT where the dataset holds the solver's derivatives, else 0.
    gradient_weight: float | None = None
    # Processes that train (surrogate.parallel_training; None: one per core): two fits at once at
    # most, the same model on any number.
    workers: int | None = None


@dataclass
class TrainReport:
    """What a training printed and logged: the evaluation tables (output -> figure -> value), timings [s]."""

    out: Path
    dataset: dict[str, Any]
    rows: dict[str, Any]
    hyperparameters: dict[str, Any]
    ensemble: dict[str, dict[str, float]]
    curves: dict[str, dict[str, float]]
    derived: dict[str, dict[str, float]]
    curve_compression: dict[str, dict[str, float]] = field(default_factory=dict)
    baseline: dict[str, dict[str, float]] = field(default_factory=dict)
    learning_curve: dict[str, dict[str, float]] = field(default_factory=dict)
    corner: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    model_uri: str | None = None
    model_version: str | None = None
    champion: dict[str, Any] = field(default_factory=dict)
    run_id: str | None = None

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        data["out"] = str(self.out)
        return data


def champion_decision(
    challenger: Mapping[str, float], champion: Mapping[str, float] | None, tolerance: float = CHAMPION_TOLERANCE
) -> tuple[bool, str]:
    """Whether the challenger (headline output -> NRMSE on rows neither trained on) takes the alias.

    It must have the lower mean NRMSE and no output worse than the champion's by more than
    ``tolerance`` (relative); with no champion it wins.
    """
    if champion is None:
        return True, "no champion yet"
    names = sorted(set(challenger) & set(champion))
    if not names:
        return False, "no headline output in common with the champion"
    new = float(np.mean([challenger[n] for n in names]))
    old = float(np.mean([champion[n] for n in names]))
    worse = [n for n in names if challenger[n] > (1 + tolerance) * champion[n]]
    if worse:
        return False, f"worse than the champion by more than {tolerance:.0%} on {', '.join(worse)}"
    if not new < old:
        return False, f"mean NRMSE {new:.4g} is not below the champion's {old:.4g}"
    return True, f"mean NRMSE {new:.4g} below the champion's {old:.4g}"


def train(
    data_dir: str | Path,
    options: TrainOptions,
    *,
    out: str | Path,
    tracking_uri: str | None = None,
    log: Callable[[str], None] = print,
) -> TrainReport:
    """Train, evaluate and (with ``options.register``) register a surrogate on the dataset at ``data_dir``.

    The stages: read the usable rows and the test split, tune the scalar ensemble's
    hyperparameters (with ``options.hpo_trials``), fit both ensembles, evaluate on the test rows
    (and the optional baseline, learning curve and held-out corner), save the model, its card and
    plots, register it; everything logged to one MLflow run."""
    import torch

    from hifi_solver.files import json_safe, output_folder, write_atomic
    from pipelines.tracking import start_run
    from surrogate.building import SurrogateConfig, check_gradient_weight
    from surrogate.ensemble_training import TrainConfig
    from surrogate.evaluation import evaluate_surrogate
    from surrogate.parallel_training import training_pool

    data_dir, out = Path(data_dir), Path(out)
    data, test, rows = _training_rows(data_dir, log)
    base = TrainConfig(seed=options.seed, device=options.device, max_epochs=options.max_epochs)
    weight = options.gradient_weight
    if weight is None:
        weight = DEFAULT_GRADIENT_WEIGHT if data.derivatives is not None else 0.0
    scalar_base = replace(base, gradient_weight=float(weight))  # a bad weight is refused here
    check_gradient_weight(data, scalar_base.gradient_weight)  # before any run or folder
    timings: dict[str, float] = {}
    torch.manual_seed(options.seed)

    with output_folder(out), start_run(SURROGATE_EXPERIMENT, uri=tracking_uri,
                                       run_name=f"train {data_dir.name}") as mlflow:  # fmt: skip
        run_id = mlflow.active_run().info.run_id
        mlflow.log_params(
            {f"option.{k}": v for k, v in asdict(options).items()}
            | {"data": str(data_dir.resolve()), "dataset_digest": data.info["dataset_digest"]}
        )
        mlflow.set_tags({"dataset_digest": data.info["dataset_digest"], "solver_version": data.info["solver_version"]})
        mlflow.log_metrics({f"rows_{k}": v for k, v in rows.items() if isinstance(v, int)})
        _log_dataset(mlflow, data_dir)

        with training_pool(options.workers) as pool:
            scalar_config, hyperparameters = _tuned_config(mlflow, data, options, scalar_base, timings, log, pool)
            mlflow.log_params({f"scalar.{k}": v for k, v in asdict(scalar_config).items()})
            curve_config = replace(base, patience=CURVE_PATIENCE)
            config = SurrogateConfig(scalar=scalar_config, curve=curve_config, curve_mode=options.curve_mode)
            fit = _fit(mlflow, data, config, timings, log, pool)
        surrogate = fit.surrogate
        evaluation = evaluate_surrogate(surrogate, data, test)
        dataset = {"path": str(data_dir), "digest": data.info["dataset_digest"],
                   "solver_version": data.info["solver_version"]}  # fmt: skip
        report = TrainReport(out, dataset, rows, hyperparameters, evaluation.scalars, evaluation.curves,
                             evaluation.derived, _curve_compression(surrogate.info))  # fmt: skip
        _further_evaluations(report, data, config, test, options, timings)
        report.timings = timings

        model_dir = _save(mlflow, fit, evaluation, report, data, test, out)
        if options.register:
            _register(mlflow, surrogate, model_dir, data, test, report, log)
        report.run_id = run_id
        write_atomic(out / "evaluation.json", json.dumps(json_safe(report.to_json()), indent=1))
        mlflow.log_artifact(str(out / "evaluation.json"))
    return report


def _training_rows(data_dir: Path, log: Callable[[str], None]) -> tuple[Any, np.ndarray, dict[str, Any]]:
    """The usable rows of the dataset, the test rows (test split, Latin hypercube rows only) and
    the row counts the report and the run record."""
    from dataset.store import load_dataset
    from surrogate.building import prepare_data, require_split_rows, stored_curves_needed

    data = prepare_data(load_dataset(data_dir, curves=stored_curves_needed()))
    # Before any tuning: a split too small to stop or calibrate on would fail only after it.
    require_split_rows({name: data.splits[name] for name in ("train", "validation", "calibration")})
    test = data.splits["test"] & data.lhs
    if test.sum() < 2:
        raise ValueError(f"the test split has {int(test.sum())} Latin hypercube rows; at least 2 are needed")
    left = ", ".join(f"{k} {v}" for k, v in data.filter_report.reasons.items() if v) or "none"
    log(f"{data_dir}: {data.filter_report.kept} usable rows, {data.filter_report.left_out} left out ({left})")
    rows = {name: int(mask.sum()) for name, mask in data.splits.items()} | {
        "usable": data.filter_report.kept,
        "left_out": data.filter_report.left_out,
        "left_out_reasons": dict(data.filter_report.reasons),
        "test_lhs": int(test.sum()),
    }
    return data, test, rows


def _tuned_config(mlflow: Any, data: Any, options: TrainOptions, base: Any, timings: dict[str, float],
                  log: Callable[[str], None], pool: Any) -> tuple[Any, dict[str, Any]]:  # fmt: skip
    """The scalar ensemble's settings (``base``, or the best of ``options.hpo_trials`` Optuna trials,
    each a nested run) and the hyperparameters found."""
    if options.hpo_trials <= 0:
        return base, {}
    from hifi_solver.progress import progress_reporter
    from surrogate.tuning import HPO_MAX_TRAIN_ROWS, best_config, tune_hyperparameters

    experiment_id = mlflow.active_run().info.experiment_id
    started = time.perf_counter()
    epochs = options.hpo_trials * base.max_epochs
    with progress_reporter(epochs, f"hyperparameter trials ({options.hpo_trials}, epochs at most)",
                           unit="epoch") as advance:  # fmt: skip

        def log_trial(study: Any, trial: Any) -> None:
            with mlflow.start_run(run_name=f"trial {trial.number}", nested=True, experiment_id=experiment_id):
                mlflow.log_params(trial.params)
                mlflow.log_metric("validation_rmse", trial.value)
                mlflow.log_metrics({k: float(v) for k, v in trial.user_attrs.items()})

        study = tune_hyperparameters(data, options.hpo_trials, base=base, seed=options.seed,
                                     callbacks=[log_trial], progress=advance, pool=pool)  # fmt: skip
    timings["hpo"] = time.perf_counter() - started
    log(f"hyperparameters from {options.hpo_trials} trials in {timings['hpo']:.1f} s: {study.best_params}")
    trial_rows = min(int(data.splits["train"].sum()), HPO_MAX_TRAIN_ROWS)
    return best_config(study, base), dict(study.best_params) | {"best_validation_rmse": study.best_value,
                                                                 "trial_train_rows": trial_rows}  # fmt: skip


def _fit(mlflow: Any, data: Any, config: Any, timings: dict[str, float], log: Callable[[str], None],
         pool: Any) -> Any:  # fmt: skip
    """Both ensembles fitted (surrogate.building.fit_surrogate), their learning histories logged per epoch."""
    from hifi_solver.progress import progress_reporter
    from surrogate.building import fit_surrogate

    started = time.perf_counter()
    epochs = config.scalar.max_epochs + config.curve.max_epochs
    with progress_reporter(epochs, "ensemble training (at most)", unit="epoch") as advance:
        fit = fit_surrogate(data, config, progress=advance, pool=pool)
    timings["ensemble"] = time.perf_counter() - started
    timings |= {f"fit_{k}": v for k, v in fit.timings.items()}
    log(f"ensembles trained in {timings['ensemble']:.1f} s (scalar best epoch {fit.scalar_history.best_epoch}, "
        f"curve best epoch {fit.curve_history.best_epoch})")  # fmt: skip
    _log_histories(mlflow, {"scalar": fit.scalar_history, "curve": fit.curve_history})
    return fit


# MLflow's largest batch (mlflow.utils.validation.MAX_METRICS_PER_BATCH).
METRICS_PER_BATCH = 1000


def _log_histories(mlflow: Any, histories: Mapping[str, Any]) -> None:
    """The learning histories (name -> ensemble_training history) as metrics by epoch, in batches:
    a call per epoch was a store transaction per epoch, 7.4 s of a 27.6 s training (issue 32)."""
    from mlflow.entities import Metric

    stamp = int(time.time() * 1000)
    metrics = [
        Metric(f"{name}_{field}", float(value), stamp, epoch)
        for name, history in histories.items()
        for field in ("train_nll", "validation_nll", "validation_rmse")
        for epoch, value in enumerate(getattr(history, field))
    ]
    client, run_id = mlflow.MlflowClient(), mlflow.active_run().info.run_id
    for start in range(0, len(metrics), METRICS_PER_BATCH):
        client.log_batch(run_id, metrics=metrics[start : start + METRICS_PER_BATCH])


def _further_evaluations(report: TrainReport, data: Any, config: Any, test: np.ndarray, options: TrainOptions,
                         timings: dict[str, float]) -> None:  # fmt: skip
    """The optional figures of ``options`` into ``report``: the Gaussian process baseline, the
    learning curve and the held-out corner."""
    from hifi_solver.progress import progress_reporter
    from surrogate.building import fit_surrogate
    from surrogate.evaluation import HEADLINE_OUTPUTS, evaluate_surrogate, headline_nrmse, held_out_corner

    if options.baseline:
        started = time.perf_counter()
        names = tuple(data.scalar_names) if options.baseline_every_scalar else HEADLINE_OUTPUTS
        report.baseline = _gp_baseline(data, test, names, options.seed)
        timings["gp_baseline"] = time.perf_counter() - started
    if options.learning_curve:
        started = time.perf_counter()
        usable = len(data.ids)
        sizes = [*(n for n in LEARNING_ROWS if n < usable), usable]
        # in epochs (each size's scalar ensemble, its placeholder curve epoch): the large sizes
        # take the time, so a count of sizes would show no pace
        with progress_reporter(len(sizes) * (config.scalar.max_epochs + 1), "learning curve (epochs at most)",
                               unit="epoch") as advance:  # fmt: skip
            for rows in sizes:
                model = fit_surrogate(data, replace(config), train_fraction=rows / usable, curves=False,
                                      progress=advance).surrogate  # fmt: skip
                figures = evaluate_surrogate(model, data, test)
                report.learning_curve[str(rows)] = {
                    "train_rows": model.info["train_rows"],
                    "fmep_total_median_relative_error": figures.scalars["fmep_total"]["median_relative_error"],
                    **{f"nrmse_{k}": v for k, v in headline_nrmse(figures).items()},
                }
        timings["learning_curve"] = time.perf_counter() - started
    if options.corner:
        started = time.perf_counter()
        report.corner = held_out_corner(data, config, test, options.corner_path, options.corner_above)
        timings["corner"] = time.perf_counter() - started


def _save(mlflow: Any, fit: Any, evaluation: Any, report: TrainReport, data: Any, test: np.ndarray, out: Path) -> Path:
    """The surrogate and its model card saved under ``out``, the plots drawn; all logged. Returns the model folder."""
    from surrogate.pyfunc import model_card, save_card

    surrogate = fit.surrogate
    model_dir = surrogate.save(out / "surrogate")
    card = model_card(surrogate, evaluation.scalars)
    save_card(model_dir, card)
    for path in _plots(surrogate, data, test, report, fit, out / "plots"):
        mlflow.log_artifact(str(path), "plots")
    mlflow.log_text(card, "model_card.md")
    mlflow.log_metrics(_flat_metrics(report))
    mlflow.set_tag("mlflow.note.content", card)
    return model_dir


def _curve_compression(info: Mapping[str, Any]) -> dict[str, dict[str, float]]:
    """Per curve the components kept, the fraction of the train rows' variance they keep and the
    RMS error of decode(encode(curve)) on those rows [the curve's unit] (direct coding: every
    point, 1 and 0)."""
    return {name: {"components": components, "retained_variance": info["curve_retained_variance"][name],
                   "reconstruction_rmse": info["curve_reconstruction_rmse"][name]}
            for name, components in info["curve_components"].items()}  # fmt: skip


# The GP baseline's train rows at most: exact GP likelihoods cost O(n^3) each, minutes at 600 rows
# (with restarts), hours at 10 000; beyond it, a seeded sample of the train split (the figures say
# how many, ``gp_baseline_rows``).
GP_BASELINE_ROWS = 1500


def _gp_baseline(data: Any, test: np.ndarray, names: Sequence[str], seed: int) -> dict[str, dict[str, float]]:
    """The GP baseline's figures on the test rows for the scalars ``names``, physical units (sigma
    by the delta method), each with the train rows it was fitted on. One GP per output costs
    minutes at 600 rows, so a plain training fits the headline outputs only."""
    from hifi_solver.progress import progress_reporter
    from surrogate.baselines import fit_gp_baseline
    from surrogate.evaluation import scalar_figures
    from surrogate.features import InputScaler, OutputTransform

    train = np.flatnonzero(data.splits["train"])
    if train.size > GP_BASELINE_ROWS:
        train = np.sort(np.random.default_rng(seed).choice(train, GP_BASELINE_ROWS, replace=False))
    columns = [data.scalar_names.index(name) for name in names]
    x = InputScaler(data.space).transform(data.values)
    transform = OutputTransform.fit(data.scalars[train][:, columns], names)
    z = transform.transform(data.scalars[:, columns])
    with progress_reporter(len(names), f"GP baseline on {train.size} rows", unit="output") as advance:
        gp = fit_gp_baseline(x[train], z[train], names, seed=seed, progress=advance)
    z_mean, z_std = gp.predict(x[test])
    mean, std = transform.inverse(z_mean), transform.inverse_std(z_mean, z_std)
    truth = data.scalars[test][:, columns]
    return {name: {**scalar_figures(truth[:, k], mean[:, k], std[:, k]), "gp_baseline_rows": int(train.size)}
            for k, name in enumerate(names)}  # fmt: skip


def _register(mlflow: Any, surrogate: Any, model_dir: Path, data: Any, test: np.ndarray, report: TrainReport,
              log: Callable[[str], None]) -> None:  # fmt: skip
    """Log the pyfunc model, register it, and move the champion alias if it beats the champion."""
    import warnings

    import pandas as pd

    from pipelines.workflows.query import load_surrogate
    from surrogate.evaluation import evaluate_surrogate, headline_nrmse
    from surrogate.pyfunc import MODEL_CODE, pip_requirements, signature

    example = pd.DataFrame([{v.path: v.default for v in surrogate.space.variables}])
    with warnings.catch_warnings():
        # MLflow compares an input example's column index with a range, which pandas 3 deprecates.
        warnings.filterwarnings("ignore", message="Operation with range is deprecated")
        info = mlflow.pyfunc.log_model(
            name="model",
            python_model=str(MODEL_CODE),
            artifacts={"surrogate": str(model_dir)},
            signature=signature(surrogate),
            input_example=example,
            pip_requirements=pip_requirements(),
            registered_model_name=MODEL_NAME,
        )
    version = str(info.registered_model_version)
    report.model_uri, report.model_version = f"models:/{MODEL_NAME}/{version}", version
    client = mlflow.MlflowClient()
    challenger = headline_nrmse(evaluate_surrogate(surrogate, data, test))
    try:
        current = client.get_model_version_by_alias(MODEL_NAME, CHAMPION_ALIAS)
    except mlflow.exceptions.MlflowException:
        current = None
    champion_figures = None
    if current is not None:
        champion = load_surrogate(f"models:/{MODEL_NAME}/{current.version}")
        if champion.space.paths != surrogate.space.paths:
            wins, reason = False, "the champion has another design space; promote by hand if intended"
        else:
            champion_figures = headline_nrmse(evaluate_surrogate(champion, data, test))
            wins, reason = champion_decision(challenger, champion_figures)
    else:
        wins, reason = champion_decision(challenger, None)
    if wins:
        client.set_registered_model_alias(MODEL_NAME, CHAMPION_ALIAS, version)
    client.set_model_version_tag(MODEL_NAME, version, "dataset_digest", data.info["dataset_digest"])
    report.champion = {
        "promoted": wins,
        "reason": reason,
        "challenger_nrmse": challenger,
        "champion_version": None if current is None else str(current.version),
        "champion_nrmse": champion_figures,
    }
    mlflow.set_tags({"model_version": version, "champion": str(wins)})
    log(f"registered {MODEL_NAME} version {version}; champion: {'yes' if wins else 'no'} ({reason})")


def _log_dataset(mlflow: Any, data_dir: Path) -> None:
    from dataset.store import load_dataset
    from pipelines.tracking import log_dataset

    log_dataset(mlflow, load_dataset(data_dir, curves=False), data_dir, context="training")


def _flat_metrics(report: TrainReport) -> dict[str, float]:
    metrics = {}
    for prefix, table in (("test", report.ensemble), ("gp", report.baseline)):
        for name, figures in table.items():
            for key in ("r2", "nrmse", "median_relative_error", "coverage_1", "coverage_2", "nll", "spearman",
                        "miscalibration_area"):  # fmt: skip
                value = figures.get(key)
                if value is not None and math.isfinite(value):
                    metrics[f"{prefix}_{key}_{name}"] = value
    for name, figures in report.curves.items():
        metrics[f"test_curve_nrmse_{name}"] = figures["nrmse"]
    for name, figures in report.curve_compression.items():
        metrics[f"curve_retained_variance_{name}"] = figures["retained_variance"]
        metrics[f"curve_reconstruction_rmse_{name}"] = figures["reconstruction_rmse"]
    metrics |= {f"seconds_{k}": v for k, v in report.timings.items()}
    return metrics


def _plots(surrogate: Any, data: Any, test: np.ndarray, report: TrainReport, fit: Any, out: Path) -> list[Path]:
    """Parity plots of the scalars, curve overlays, the training history and the learning curve."""
    from pipelines.plotting import figure, save_png

    out.mkdir(parents=True, exist_ok=True)
    written = []
    prediction = surrogate.predict(data.values[test], curves=True)
    names = surrogate.scalar_names
    columns = 4
    rows = -(-len(names) // columns)
    fig, axes = figure(rows, columns, figsize=(3.2 * columns, 3.0 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names, strict=False):
        truth = data.scalars[test, data.scalar_names.index(name)]
        mean, std = prediction.mean[name], prediction.std[name]
        ax.errorbar(truth, mean, yerr=2 * std, fmt=".", ms=3, lw=0.5, alpha=0.7)
        low, high = float(min(truth.min(), mean.min())), float(max(truth.max(), mean.max()))
        ax.plot([low, high], [low, high], "k-", lw=0.8)
        ax.set(title=f"{name}\nR2 {report.ensemble[name]['r2']:.4f}", xlabel="solver", ylabel="surrogate (2 sigma)")
        ax.title.set_fontsize(8)
    for ax in list(axes.flat)[len(names) :]:
        ax.set_visible(False)
    written.append(save_png(fig, out / "parity.png"))

    shown = np.flatnonzero(test)[:4]
    at = {row: k for k, row in enumerate(np.flatnonzero(test))}
    fig, axes = figure(len(surrogate.curve_names), 1, figsize=(9, 2.4 * len(surrogate.curve_names)), sharex=True,
                       squeeze=False)  # fmt: skip
    for ax, name in zip(axes[:, 0], surrogate.curve_names, strict=True):
        for colour, row in enumerate(shown):
            k = at[row]
            mean, std = prediction.curve_mean[name][k], prediction.curve_std[name][k]
            ax.plot(data.crank_angle_deg, data.curves[name][row], color=f"C{colour}", lw=1.0)
            ax.plot(data.crank_angle_deg, mean, color=f"C{colour}", lw=1.0, ls="--")
            ax.fill_between(data.crank_angle_deg, mean - 2 * std, mean + 2 * std, color=f"C{colour}", alpha=0.15)
        ax.set_ylabel(name)
    axes[0, 0].set_title("test designs: solver (solid), surrogate (dashed, 2 sigma band)")
    axes[-1, 0].set_xlabel("crank angle [deg]")
    written.append(save_png(fig, out / "curves.png"))

    fig, ax = figure(figsize=(6, 4))
    for name, history in (("scalar", fit.scalar_history), ("curve", fit.curve_history)):
        ax.semilogy(history.validation_rmse, label=f"{name} ensemble")
        ax.axvline(history.best_epoch, color=ax.lines[-1].get_color(), lw=0.6, ls=":")
    ax.set(xlabel="epoch", ylabel="validation RMSE (standardised)", title="training history (dotted: kept epoch)")
    ax.legend()
    written.append(save_png(fig, out / "history.png"))

    if report.learning_curve:
        fig, ax = figure(figsize=(6, 4))
        counts = [entry["train_rows"] for entry in report.learning_curve.values()]
        keys = [k for k in next(iter(report.learning_curve.values())) if k.startswith("nrmse_")]
        for key in keys:
            ax.loglog(counts, [entry[key] for entry in report.learning_curve.values()], "o-", label=key[6:])
        ax.set(xlabel="training designs", ylabel="test NRMSE", title="learning curve")
        ax.legend()
        written.append(save_png(fig, out / "learning_curve.png"))
    return written
