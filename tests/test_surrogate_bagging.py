"""The loop's bagged scalar ensemble (surrogate.bagging, surrogate.train.fit_bagged_ensemble)."""

from __future__ import annotations

import numpy as np
import pytest

from dataset.design_space import default_design_space
from dataset.store import load_dataset
from surrogate.bagging import ScalarEnsemble, fit_scalar_ensemble, usable_rows
from surrogate.synthetic import write_synthetic_store
from surrogate.train import TrainConfig, fit_bagged_ensemble

NAMES = ("fmep_total", "moft_min_upper")


@pytest.fixture(scope="module")
def designs(tmp_path_factory):
    root = tmp_path_factory.mktemp("bagging")
    write_synthetic_store(root / "store", 90, seed=3, noise=0.0)
    return load_dataset(root / "store").designs


def _split(designs):
    rows = usable_rows(designs, NAMES)
    return rows.iloc[:60], rows.iloc[60:]


def test_the_same_seed_gives_the_same_ensemble_bit_for_bit(designs):
    train, _ = _split(designs)
    config = TrainConfig(max_epochs=200, seed=4)
    space = default_design_space()
    a, b = (fit_scalar_ensemble(train, space, NAMES, config=config) for _ in range(2))
    for wa, wb in zip(a.ensemble.weights, b.ensemble.weights, strict=True):
        assert np.array_equal(wa, wb)
    assert np.array_equal(a.spread_scale, b.spread_scale)


def test_it_learns_and_its_calibrated_spread_covers_held_out_errors(designs, report):
    """On 30 designs it never saw: the mean is far better than the training mean, and the
    calibrated spread is nearer the held-out errors than the members' raw spread."""
    train, test = _split(designs)
    space = default_design_space()
    model = fit_scalar_ensemble(train, space, NAMES, config=TrainConfig(seed=0))
    values = test[list(space.paths)].to_numpy(dtype=float)
    prediction = model.predict(values)
    raw = ScalarEnsemble(model.space, model.transform, model.ensemble, np.ones(len(NAMES)), model.info)
    raw_std = raw.predict(values).std
    for name in NAMES:
        truth = test[name].to_numpy(dtype=float)
        error = prediction.mean[name] - truth
        r2 = 1 - np.mean(error**2) / np.var(truth)
        report(f"bagged ensemble on 60 synthetic rows: held-out R2 of {name}", float(r2))
        # 0.7: the synthetic outputs are smooth functions of the design; 60 rows of 11 variables
        # explain most of their variance (a constant model scores 0).
        assert r2 > 0.7, name
        calibrated = abs(np.log(np.sqrt(np.mean((error / prediction.std[name]) ** 2))))
        uncalibrated = abs(np.log(np.sqrt(np.mean((error / raw_std[name]) ** 2))))
        report(f"bagged ensemble: |log RMS z| of {name}, calibrated / raw", float(calibrated), float(uncalibrated))
        assert calibrated < uncalibrated or np.isclose(model.spread_scale[NAMES.index(name)], 1.0), name


def test_a_warm_start_begins_where_the_previous_fit_ended(designs):
    train, _ = _split(designs)
    space = default_design_space()
    previous = fit_scalar_ensemble(train, space, NAMES, config=TrainConfig(seed=0))
    one_epoch = TrainConfig(max_epochs=1, seed=1)
    warm = fit_scalar_ensemble(train, space, NAMES, config=one_epoch, previous=previous)
    cold = fit_scalar_ensemble(train, space, NAMES, config=one_epoch)
    assert warm.info["out_of_bag_rmse"] < 0.5 * cold.info["out_of_bag_rmse"]
    with pytest.raises(ValueError, match="other outputs"):
        fit_scalar_ensemble(train, space, NAMES[:1], config=one_epoch, previous=previous)


def test_save_and_load_give_the_same_predictions(designs, tmp_path):
    train, test = _split(designs)
    space = default_design_space()
    model = fit_scalar_ensemble(train, space, NAMES, config=TrainConfig(max_epochs=50))
    loaded = ScalarEnsemble.load(model.save(tmp_path / "model"))
    values = test[list(space.paths)].to_numpy(dtype=float)
    assert np.array_equal(model.member_means(values), loaded.member_means(values))
    assert loaded.info == model.info


def test_bad_shapes_are_refused():
    config = TrainConfig(max_epochs=1)
    with pytest.raises(ValueError, match="expected equal and >= 2"):
        fit_bagged_ensemble(np.zeros((1, 2)), np.zeros((1, 1)), config)
    with pytest.raises(ValueError, match="finite 2-D"):
        fit_bagged_ensemble(np.full((3, 2), np.nan), np.zeros((3, 1)), config)
