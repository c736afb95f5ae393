"""The loop's cross-validated scalar ensemble (surrogate.scalar_ensemble and
surrogate.ensemble_training.fit_cv_ensemble)."""

from __future__ import annotations

import numpy as np
import pytest

from dataset.design_space import default_design_space
from dataset.store import load_dataset
from surrogate.ensemble_training import TrainConfig, fit_cv_ensemble
from surrogate.scalar_ensemble import ScalarEnsemble, calibrated_scale, fit_scalar_ensemble, usable_rows
from surrogate.testing import write_synthetic_store

NAMES = ("fmep_total", "moft_min_upper")


@pytest.fixture(scope="module")
def designs(tmp_path_factory):
    root = tmp_path_factory.mktemp("scalar-ensemble")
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


def test_it_learns_from_every_row(designs, report):
    """On 30 designs it never saw, the mean is far better than the training rows' mean."""
    train, test = _split(designs)
    space = default_design_space()
    model = fit_scalar_ensemble(train, space, NAMES, config=TrainConfig(seed=0, learning_rate=1e-2))
    assert model.info["rows"] == len(train)
    prediction = model.predict(test[list(space.paths)].to_numpy(dtype=float))
    for name in NAMES:
        truth = test[name].to_numpy(dtype=float)
        r2 = 1 - np.mean((prediction.mean[name] - truth) ** 2) / np.var(truth)
        report(f"cross-validated ensemble on 60 synthetic rows: held-out R2 of {name}", float(r2))
        # 0.7: the synthetic outputs are smooth functions of the design; 60 rows of 11 variables
        # explain most of their variance (a constant model scores 0).
        assert r2 > 0.7, name


def test_the_spread_scale_is_the_maximum_likelihood_factor(designs):
    rng = np.random.default_rng(0)
    mean, spread = rng.normal(size=(400, 2)), np.full((400, 2), 0.5)
    truth = mean + np.column_stack([2.0 * 0.5 * rng.normal(size=400), 0.5 * 0.5 * rng.normal(size=400)])
    scale = calibrated_scale(mean, spread, truth)
    # 400 normal draws: the sample RMS is within 3 standard errors (3 / sqrt(800) ~ 11 %) of the truth.
    assert abs(scale[0] / 2.0 - 1) < 0.11
    assert abs(scale[1] / 0.5 - 1) < 0.11
    assert calibrated_scale(mean[:1], spread[:1], truth[:1]).tolist() == [1.0, 1.0]  # one row calibrates nothing
    train, test = _split(designs)
    space = default_design_space()
    model = fit_scalar_ensemble(train, space, NAMES, config=TrainConfig(max_epochs=50), spread_scale=[2.0, 3.0])
    raw = ScalarEnsemble(model.space, model.transform, model.ensemble, np.ones(2), model.info)
    values = test[list(space.paths)].to_numpy(dtype=float)
    scaled, unscaled = model.predict(values).std["moft_min_upper"], raw.predict(values).std["moft_min_upper"]
    np.testing.assert_allclose(scaled, 3.0 * unscaled, rtol=1e-12)
    with pytest.raises(ValueError, match="spread_scale"):
        fit_scalar_ensemble(train, space, NAMES, config=TrainConfig(max_epochs=1), spread_scale=[1.0, -1.0])


def test_a_warm_start_begins_where_the_previous_fit_ended(designs):
    train, _ = _split(designs)
    space = default_design_space()
    previous = fit_scalar_ensemble(train, space, NAMES, config=TrainConfig(seed=0))
    one_epoch = TrainConfig(max_epochs=1, seed=1)
    warm = fit_scalar_ensemble(train, space, NAMES, config=one_epoch, previous=previous)
    cold = fit_scalar_ensemble(train, space, NAMES, config=one_epoch)
    assert warm.info["held_out_rmse"] < 0.5 * cold.info["held_out_rmse"]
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
        fit_cv_ensemble(np.zeros((1, 2)), np.zeros((1, 1)), config)
    with pytest.raises(ValueError, match="finite 2-D"):
        fit_cv_ensemble(np.full((3, 2), np.nan), np.zeros((3, 1)), config)
