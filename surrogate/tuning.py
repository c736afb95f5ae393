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
from surrogate.ensemble_training import BATCH_REFERENCE_ROWS, TrainConfig
from surrogate.features import InputScaler, OutputTransform

__all__ = ["HPO_MAX_TRAIN_ROWS", "SEARCH_SPACE", "TRIALS_PER_ROUND", "best_config", "tune_hyperparameters"]

# Train rows a trial learns from at most: those at which a batch size means itself
# (surrogate.ensemble_training.BATCH_REFERENCE_ROWS). Ten trials on them, two at a time, took 581 s
# of the 10 000-design training's 853 s (docs/benchmarks/surrogate), above issue 32's 600 s for the
# whole training. Fewer rows would shorten each epoch, not necessarily the epochs a trial runs to
# its best: not measured to the end.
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


# Trials asked together and trained side by side (surrogate.parallel_training): fixed rather than
# the worker count, since the sampler sees the trials told before each round, so another round
# size would be another search; with one worker a round's trials run one after the other.
TRIALS_PER_ROUND = 2


def tune_hyperparameters(
    data: SurrogateData,
    n_trials: int,
    *,
    base: TrainConfig | None = None,
    seed: int = 0,
    callbacks: Sequence[Callable[[Any, Any], None]] = (),
    progress: Callable[[int], None] | None = None,
    max_train_rows: int | None = HPO_MAX_TRAIN_ROWS,
    pool: Any = None,
) -> Any:
    """An Optuna study (TPE, seeded) of ``n_trials`` trainings; returns the study.

    Trials are asked TRIALS_PER_ROUND at a time and trained side by side on ``pool``
    (surrogate.parallel_training.training_pool; None: one after the other, the same study).
    Each trains on at most ``max_train_rows`` of the train split (the first by id, a random
    subset; None: all of it): the trials rank hyperparameters, and their cost would otherwise grow
    with the rows while the ranking barely moves.

    Each trial's user attributes hold its best epoch and the epochs it ran; ``callbacks(study,
    trial)`` get each finished trial, in order. ``progress(epochs)`` counts the trials' epochs as
    :func:`surrogate.parallel_training.fit_ensembles` does, ``n_trials * base.max_epochs`` in all
    (the search space leaves max_epochs alone), so that a long first round shows its pace. A
    trial's error fails its round's trials and is raised.
    """
    import optuna

    from surrogate.parallel_training import FitJob, fit_ensembles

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

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    _drop_tracebacks(optuna)
    study = optuna.create_study(direction="minimize", sampler=optuna.samplers.TPESampler(seed=seed))
    while len(study.trials) < n_trials:
        trials = [study.ask() for _ in range(min(TRIALS_PER_ROUND, n_trials - len(study.trials)))]
        jobs = []
        for trial in trials:
            options = {name: getattr(trial, method)(name, **kwargs) for name, (method, kwargs) in SEARCH_SPACE.items()}
            jobs.append(FitJob(x[train], z[train], x[validation], z[validation], replace(base, **options), g_train))
        try:
            outcomes = fit_ensembles(jobs, pool=pool, progress=progress)
        except BaseException:
            for trial in trials:
                study.tell(trial, state=optuna.trial.TrialState.FAIL)
            raise
        for trial, outcome in zip(trials, outcomes, strict=True):
            history = outcome.history
            trial.set_user_attr("best_epoch", history.best_epoch)
            trial.set_user_attr("epochs", len(history.validation_nll))
            trial.set_user_attr("validation_nll", history.validation_nll[history.best_epoch])
            frozen = study.tell(trial, float(np.min(history.validation_rmse)))
            for callback in callbacks:
                callback(study, frozen)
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
