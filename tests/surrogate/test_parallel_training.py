"""Fits side by side (surrogate.parallel_training): the same bits as one after the other, in the
trials, the ensembles and the optimiser's update; and the curve ensemble's output scaling."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import surrogate.ensemble_training as ensemble_training
from surrogate.building import SurrogateConfig, curve_standardiser, fit_surrogate, prepare_data
from surrogate.ensemble_training import TrainConfig, fit_ensemble
from surrogate.parallel_training import FitJob, fit_ensembles, training_pool
from surrogate.testing import write_synthetic_store
from surrogate.tuning import tune_hyperparameters

SHORT = TrainConfig(members=5, max_epochs=12, patience=4, learning_rate=1e-2, batch_size=32)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return prepare_data(write_synthetic_store(tmp_path_factory.mktemp("store") / "synthetic", 120, seed=4, noise=0.01))


@pytest.fixture(scope="module")
def pool():
    # One pool for the module: each spawned process imports torch once (seconds).
    with training_pool(2) as pool:
        assert pool is not None
        yield pool


def _same_weights(first, second):
    for name, tensor in first.cpu_state().items():
        torch.testing.assert_close(tensor, second.cpu_state()[name], rtol=0, atol=0)


def test_trials_side_by_side_are_the_trials_one_after_the_other(data, pool):
    counted = []
    alone = tune_hyperparameters(data, 3, base=SHORT, seed=1)
    paired = tune_hyperparameters(data, 3, base=SHORT, seed=1, pool=pool, progress=counted.append)
    assert [t.params for t in paired.trials] == [t.params for t in alone.trials]
    assert [t.value for t in paired.trials] == [t.value for t in alone.trials]  # exact: the same fits
    assert [t.user_attrs for t in paired.trials] == [t.user_attrs for t in alone.trials]
    assert sum(counted) == 3 * SHORT.max_epochs  # the side trial's epochs counted when it is back


def test_both_ensembles_side_by_side_are_the_same_surrogate(data, pool):
    config = SurrogateConfig(scalar=SHORT, curve=SHORT)
    alone = fit_surrogate(data, config)
    paired = fit_surrogate(data, config, pool=pool)
    for ensemble in ("scalar_ensemble", "curve_ensemble"):
        first, second = getattr(alone.surrogate, ensemble), getattr(paired.surrogate, ensemble)
        for a, b in zip(first.weights + first.biases, second.weights + second.biases, strict=True):
            np.testing.assert_array_equal(a, b)
    assert paired.curve_history.validation_rmse == alone.curve_history.validation_rmse
    assert set(paired.timings) == {"scalar_ensemble", "curve_ensemble"}


def test_an_error_on_the_side_is_raised_after_the_fits_end(pool):
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-1, 1, (40, 2)), rng.normal(size=(40, 1))
    bad = FitJob(x, y, x, np.full_like(y, np.nan), SHORT)  # a non-finite validation target
    with pytest.raises(ValueError, match="y_validation must be a finite"):
        fit_ensembles([FitJob(x, y, x, y, SHORT), bad], pool=pool)


def test_the_pool_is_none_for_one_worker_and_zero_workers_are_refused():
    with training_pool(1) as pool:
        assert pool is None
    with pytest.raises(ValueError, match="workers = 0 is not allowed"), training_pool(0):
        pass


def test_the_batched_update_gives_the_per_tensor_update_bit_for_bit(monkeypatch):
    """AdamW with foreach (one call per update op for all tensors) is the per-tensor loop's
    arithmetic: the same trained weights to the bit."""
    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, size=(96, 3))
    y = np.column_stack([np.sin(x[:, 0]), x[:, 1] * x[:, 2]])
    config = TrainConfig(members=5, depth=3, width=16, max_epochs=6, batch_size=16, weight_decay=1e-4)
    batched, _ = fit_ensemble(x, y, x, y, config)

    def per_tensor(model, config):
        return torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay,
                                 foreach=False)  # fmt: skip

    monkeypatch.setattr(ensemble_training, "_optimiser", per_tensor)
    looped, _ = fit_ensemble(x, y, x, y, config)
    _same_weights(batched, looped)


def test_curve_codes_share_their_curves_largest_spread():
    rng = np.random.default_rng(0)
    codes = rng.normal(size=(50, 5)) * np.array([10.0, 1.0, 0.1, 2.0, 0.0])
    transform = curve_standardiser(codes, [f"c{k}" for k in range(5)], [3, 2])
    std = codes.std(axis=0)
    np.testing.assert_allclose(transform.std, [std[0]] * 3 + [std[3]] * 2)
    np.testing.assert_allclose(transform.mean, codes.mean(axis=0))
    constant = curve_standardiser(np.ones((4, 2)), ["a", "b"], [2])
    assert constant.std == (1.0, 1.0)  # nothing to scale: kept finite
    with pytest.raises(ValueError, match=r"sizes \[2, 2\] and 5 names for 5 codes"):
        curve_standardiser(codes, [f"c{k}" for k in range(5)], [2, 2])
