"""Ensemble fits side by side: the scalar and the curve ensemble, or two hyperparameter trials.

A fit runs on one thread (surrogate.threads), so a second core is idle unless a second fit runs
in another process. :func:`fit_ensembles` runs the first of its jobs here, where its progress is
told epoch by epoch, and the others in a :func:`training_pool` at the same time. Each fit is
seeded and on one thread, so the models are the same bits with a pool or without (tested): the
worker count changes the time, never the answer.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from numpy.typing import NDArray

from surrogate.ensemble_training import TrainConfig, TrainHistory, fit_ensemble
from surrogate.model import MLPEnsemble

__all__ = ["FitJob", "FitOutcome", "fit_ensembles", "training_pool"]

# Fits that run at once: the pairs a training has (scalar and curve ensembles, trials two at a
# time), so more processes would idle.
MAX_SIDE_BY_SIDE = 2


@dataclass(frozen=True)
class FitJob:
    """The arguments of one :func:`surrogate.ensemble_training.fit_ensemble` call."""

    x_train: NDArray
    y_train: NDArray
    x_validation: NDArray
    y_validation: NDArray
    config: TrainConfig
    g_train: NDArray | None = None


@dataclass(frozen=True)
class FitOutcome:
    """A fitted ensemble, its history and the wall time of its fit [s]."""

    model: MLPEnsemble
    history: TrainHistory
    seconds: float


def _fit(job: FitJob, progress: Callable[[int], None] | None = None) -> FitOutcome:
    started = time.perf_counter()
    model, history = fit_ensemble(job.x_train, job.y_train, job.x_validation, job.y_validation, job.config,
                                  g_train=job.g_train, progress=progress)  # fmt: skip
    return FitOutcome(model, history, time.perf_counter() - started)


def fit_ensembles(jobs: Sequence[FitJob], *, pool: Any = None,
                  progress: Callable[[int], None] | None = None) -> list[FitOutcome]:  # fmt: skip
    """Every job's fit, in the jobs' order. The first runs here and tells ``progress(epochs)`` of
    each epoch; with a ``pool`` (:func:`training_pool`) the others run there meanwhile, each
    telling ``progress`` of its ``config.max_epochs`` when it is back; without one they run here
    after it. An error of any fit is raised once the others have ended."""
    if not jobs:
        return []
    if pool is None:
        return [_fit(job, progress) for job in jobs]
    others = [pool.submit(_fit, job) for job in jobs[1:]]
    try:
        outcomes = [_fit(jobs[0], progress)]
    finally:
        for future in others:
            future.exception()  # waits: no fit is left running behind an error
    for job, future in zip(jobs[1:], others, strict=True):
        outcomes.append(future.result())
        if progress is not None:
            progress(job.config.max_epochs)
    return outcomes


def _init_worker(parent: int) -> None:
    from dataset.runner import end_with_parent

    end_with_parent(parent)


@contextmanager
def training_pool(workers: int | None) -> Iterator[Any]:
    """A process pool for :func:`fit_ensembles`' other jobs where ``workers`` (None: one per
    core) allow two fits at once, else None. Processes are spawned, not forked: torch's thread
    pools do not survive a fork; each costs an import of torch (seconds) once per pool."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    workers = (os.cpu_count() or 1) if workers is None else workers
    if workers < 1:
        raise ValueError(f"workers = {workers!r} is not allowed: expected >= 1")
    side = min(workers, MAX_SIDE_BY_SIDE) - 1
    if side < 1:
        yield None
        return
    pool = ProcessPoolExecutor(max_workers=side, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_init_worker, initargs=(os.getpid(),))  # fmt: skip
    try:
        yield pool
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
