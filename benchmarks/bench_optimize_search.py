"""Trials per second of pipelines.optimization.search.search: 2000 trials of the default two-objective NSGA-II
on a surrogate trained on a synthetic dataset (CPU), in memory and with a journal file (the
resumable form the closed loop uses); target: thousands of trials in seconds. Prints JSON."""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

from pipelines.optimization.problem import Constraint, parse_operating
from pipelines.optimization.search import search
from surrogate.building import SurrogateConfig, fit_surrogate, prepare_data
from surrogate.ensemble_training import TrainConfig
from surrogate.testing import SYNTHETIC_OUTPUTS, synthetic_dataset

TRIALS = 2000


class TimedSurrogate:
    """A surrogate whose predict calls are timed, so that the sampler's share can be told apart."""

    def __init__(self, surrogate) -> None:
        self.surrogate = surrogate
        self.space = surrogate.space
        self.scalar_names = surrogate.scalar_names
        self.seconds = 0.0
        self.calls = 0

    def predict(self, values):
        started = time.perf_counter()
        prediction = self.surrogate.predict(values)
        self.seconds += time.perf_counter() - started
        self.calls += 1
        return prediction


def _timed_search(surrogate, **options) -> tuple[float, float, object]:
    timed = TimedSurrogate(surrogate)
    started = time.perf_counter()
    result = search(timed, **options)
    return time.perf_counter() - started, timed.seconds, result


def main() -> None:
    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    data = prepare_data(synthetic_dataset(300, seed=0), scalars=SYNTHETIC_OUTPUTS, curves=("friction_total",))
    # The default training (early stopping) of the scalar ensemble; the curve ensemble, which the
    # search never queries, is the one-epoch placeholder.
    config = SurrogateConfig(scalar=TrainConfig(device="cpu"), curve=TrainConfig(device="cpu"))
    surrogate = fit_surrogate(data, config, curves=False).surrogate
    operating = parse_operating([], surrogate.space)
    # The default design's predicted values as bounds (the synthetic data has no lower-land MOFT or
    # contact pressure, so the two default constraints it can express).
    default = surrogate.predict([[v.default for v in surrogate.space.variables]])
    constraints = [
        Constraint("moft_min_upper", float(default.mean["moft_min_upper"][0]), "min"),
        Constraint("oil_left_downstroke", float(default.mean["oil_left_downstroke"][0]), "max"),
    ]
    options = {"operating": operating, "constraints": constraints, "n_trials": TRIALS, "seed": 0}
    memory_seconds, memory_predict, result = _timed_search(surrogate, **options)
    with tempfile.TemporaryDirectory() as folder:
        storage = JournalStorage(JournalFileBackend(str(Path(folder) / "study.log")))
        journal_seconds, journal_predict, _ = _timed_search(surrogate, storage=storage, study_name="bench", **options)
    figures = {
        "benchmark": "optimize_search",
        "trials": TRIALS,
        "batch_size": 50,
        "trials_per_second": TRIALS / memory_seconds,
        "seconds": memory_seconds,
        "predict_seconds": memory_predict,
        "journal_trials_per_second": TRIALS / journal_seconds,
        "journal_seconds": journal_seconds,
        "journal_predict_seconds": journal_predict,
        "feasible": result.n_feasible,
        "front_size": len(result.front),
        "target": "thousands of trials in seconds",
    }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
