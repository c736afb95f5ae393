"""Hyperparameters of the scalar ensemble from an Optuna study: minimise the validation RMSE.

Each trial trains the ensemble on the train split with early stopping on the validation split;
its value is the best validation RMSE of the mixture mean (standardised units), the figure
early stopping uses. The test and
calibration splits are never seen. Callbacks receive each finished trial (the pipeline logs them
as nested MLflow runs); no mlflow here.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from surrogate.building import SurrogateData, gradient_targets, nested_subset
from surrogate.ensemble_training import BATCH_REFERENCE_ROWS, TrainConfig, fit_ensemble
from surrogate.features import InputScaler, OutputTransform

__all__ = ["HPO_MAX_TRAIN_ROWS", "SEARCH_SPACE", "best_config", "tune_hyperparameters"]

# Train rows a trial learns from at most: those at which a batch size means itself
# (surrogate.ensemble_training.BATCH_REFERENCE_ROWS). Ten trials on them took 802 s in the
# 10 000-design training (docs/benchmarks/surrogate, with another job on the second core), above
# issue 32's 600 s for the whole training: fewer rows would fit it, not yet measured.
HPO_MAX_TRAIN_ROWS = BATCH_REFERENCE_ROWS

# name -> (suggest method, arguments). Widths stop at 64 and depths at 3, so that the largest
# ensemble of the default ten members still answers 1e5 designs per second on one core
# (benchmarks/bench_surrogate.py; the cost grows with members x width^2: ten of width 128 would
# answer about half as many as the five of width 128 measured at 1.1e5 per second).
SEARCH_SPACE: dict[str, tuple[str, dict[str, Any]]] = {
    "width": ("suggest_categorical", {"choices": [32, 64]}),
    "depth": ("suggest_int", {"low": 2, "high": 3}),
    "learning_rate": ("suggest_float", {"low": 5e-4, "high": 1e-2, "log": True}),
    "weight_decay": ("suggest_float", {"low": 1e-7, "high": 1e-3, "log": True}),
    "batch_size": ("suggest_categorical", {"choices": [16, 32, 64]}),
}


def tune_hyperparameters(
    data: SurrogateData,
    n_trials: int,
    *,
    base: TrainConfig | None = None,
    seed: int = 0,
    callbacks: Sequence[Callable[[Any, Any], None]] = (),
    progress: Callable[[int], None] | None = None,
    max_train_rows: int | None = HPO_MAX_TRAIN_ROWS,
) -> Any:
    """An Optuna study (TPE, seeded) of ``n_trials`` trainings; returns the study.

    Each trial trains on at most ``max_train_rows`` of the train split (the first by id, a random
    subset; None: all of it): the trials rank hyperparameters, and their cost would otherwise grow
    with the rows while the ranking barely moves.

    Each trial's user attributes hold its best epoch and the epochs it ran. ``progress(epochs)``
    counts the trials' epochs as :func:`fit_ensemble` does, ``n_trials * base.max_epochs`` in all
    (the search space leaves max_epochs alone), so that a long first trial shows its pace.
    """
    import optuna

    if n_trials < 1:
        raise ValueError(f"n_trials = {n_trials!r} is not allowed: expected >= 1")
    base = TrainConfig() if base is None else base
    train, validation = data.splits["train"], data.splits["validation"]
    if max_train_rows is not None and train.sum() > max_train_rows:
        train = nested_subset(data.ids, train, max_train_rows)
    x = InputScaler(data.space).transform(data.values)
    transform = OutputTransform.fit(data.scalars[train], data.scalar_names)
    z = transform.transform(data.scalars)
    gradients = gradient_targets(data, transform, base.gradient_weight)
    g_train = None if gradients is None else gradients[train]

    def objective(trial: Any) -> float:
        options = {name: getattr(trial, method)(name, **kwargs) for name, (method, kwargs) in SEARCH_SPACE.items()}
        _, history = fit_ensemble(x[train], z[train], x[validation], z[validation], replace(base, **options),
                                  g_train=g_train, progress=progress)  # fmt: skip
        trial.set_user_attr("best_epoch", history.best_epoch)
        trial.set_user_attr("epochs", len(history.validation_nll))
        trial.set_user_attr("validation_nll", history.validation_nll[history.best_epoch])
        return float(np.min(history.validation_rmse))

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    _drop_tracebacks(optuna)
    study = optuna.create_study(direction="minimize", sampler=optuna.samplers.TPESampler(seed=seed))
    study.optimize(objective, n_trials=n_trials, callbacks=list(callbacks))
    return study


class _NoTraceback(logging.Filter):
    """Keeps a record's message, drops its traceback: a failed trial's error reaches the caller,
    which reports it (the command line in one line, with its traceback under --debug)."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.exc_info, record.exc_text = None, None
        return True


def _drop_tracebacks(optuna: Any) -> None:
    root = logging.getLogger(optuna.logging.__name__.split(".")[0])
    for handler in root.handlers:
        if not any(isinstance(f, _NoTraceback) for f in handler.filters):
            handler.addFilter(_NoTraceback())


def best_config(study: Any, base: TrainConfig | None = None) -> TrainConfig:
    """``base`` with the study's best hyperparameters."""
    base = TrainConfig() if base is None else base
    return replace(base, **study.best_params)
