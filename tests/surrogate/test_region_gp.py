"""The loop's Gaussian processes (surrogate.region_gp), and the contract every model of the loop's
region keeps (the GP and the scalar ensemble alike): what pipelines.optimization.acquisition.choose reads."""

from __future__ import annotations

import numpy as np
import pytest

from dataset.design_space import default_design_space
from dataset.store import load_dataset
from surrogate.ensemble_training import TrainConfig
from surrogate.region_gp import MEMBERS, RegionGP, fit_region_gp
from surrogate.scalar_ensemble import ScalarEnsemble, fit_scalar_ensemble, usable_rows
from surrogate.testing import write_synthetic_store
from surrogate.threads import fixed_threads

NAMES = ("fmep_total", "moft_min_upper")


@pytest.fixture(scope="module")
def designs(tmp_path_factory):
    root = tmp_path_factory.mktemp("region-gp")
    write_synthetic_store(root / "store", 70, seed=5, noise=0.0)
    return usable_rows(load_dataset(root / "store", curves=False).designs, NAMES)


def _values(designs):
    return designs[list(default_design_space().paths)].to_numpy(dtype=float)


@pytest.fixture(scope="module")
def gp(designs):
    with fixed_threads():
        return fit_region_gp(designs.iloc[:50], default_design_space(), NAMES, seed=2)


LOADERS = {"gp": RegionGP, "ensemble": ScalarEnsemble}


@pytest.fixture(scope="module", params=sorted(LOADERS))
def model(request, designs, gp):
    if request.param == "gp":
        return "gp", gp
    config = TrainConfig(max_epochs=100, seed=0)
    return "ensemble", fit_scalar_ensemble(designs.iloc[:50], default_design_space(), NAMES, config=config)


def test_every_model_of_the_region_keeps_the_loop_s_contract(model, designs, tmp_path):
    """Names, members, member_means of all and of one member, predict, spread_scale, info's rows,
    save and load giving the same predictions."""
    kind, fitted = model
    values = _values(designs.iloc[50:])
    n, k = len(values), len(NAMES)
    assert fitted.scalar_names == NAMES
    assert fitted.info["rows"] == 50
    assert fitted.spread_scale.shape == (k,)
    every = fitted.member_means(values)
    assert every.shape == (fitted.members, n, k)
    assert np.array_equal(fitted.member_means(values, 3), every[3])
    prediction = fitted.predict(values)
    for name in NAMES:
        assert prediction.mean[name].shape == prediction.std[name].shape == (n,)
        assert np.all(prediction.std[name] > 0)
    assert np.ptp(every, axis=0).max() > 0  # the members differ: they are draws, not copies
    fitted.save(tmp_path / "model")
    assert LOADERS[kind].saved_in(tmp_path / "model")
    assert not LOADERS["gp" if kind == "ensemble" else "ensemble"].saved_in(tmp_path / "model")
    loaded = LOADERS[kind].load(tmp_path / "model")
    assert np.array_equal(loaded.member_means(values, 3), every[3])
    assert np.array_equal(loaded.predict(values).mean[NAMES[0]], prediction.mean[NAMES[0]])


def test_the_gp_predicts_designs_it_never_saw_and_knows_its_error(gp, designs, report):
    """On 20 held-out designs of smooth synthetic outputs: a small error, and a posterior spread of
    the error's size (neither ten times over- nor underconfident)."""
    test = designs.iloc[50:]
    prediction = gp.predict(_values(test))
    for name in NAMES:
        truth = test[name].to_numpy(dtype=float)
        error = prediction.mean[name] - truth
        r2 = 1 - np.mean(error**2) / np.var(truth)
        report(f"region GP on 50 synthetic rows: held-out R2 of {name}", float(r2))
        # The cross-validated ensemble reaches 0.96 to 0.996 on 60 rows of this store's kind (its own
        # test asks 0.7); the GP, the better model of few rows, at least 0.98 on 50.
        assert r2 > 0.98, name
        ratio = np.sqrt(np.mean(error**2)) / np.sqrt(np.mean(prediction.std[name] ** 2))
        report(f"region GP: RMSE over RMS posterior spread of {name}", float(ratio))
        assert 0.1 < ratio < 10.0, name


def test_the_gp_s_paths_are_functions_drawn_from_the_seed(gp, designs):
    """A path's values do not depend on which points are asked together or which paths were drawn
    before it, and its deviations from the mean are scaled by spread_scale."""
    values = _values(designs.iloc[50:])
    fresh = fit_region_gp(designs.iloc[:50], default_design_space(), NAMES, seed=2)
    assert np.allclose(fresh.member_means(values[:5], MEMBERS - 1), gp.member_means(values, MEMBERS - 1)[:5],
                       rtol=1e-12, atol=0)  # fmt: skip
    with pytest.raises(ValueError, match="member"):
        gp.member_means(values, MEMBERS)
    wide = RegionGP(gp.space, gp.transform, gp.inputs, gp.targets, gp.model, np.array([2.0, 3.0]), gp.info)
    z, zw = (gp.transform.transform(m.member_means(values, 1)) for m in (gp, wide))
    mean = gp.transform.transform(np.column_stack([gp.predict(values).mean[n] for n in NAMES]))
    assert np.allclose(zw - mean, np.array([2.0, 3.0]) * (z - mean), rtol=1e-9, atol=1e-12)
    for name in NAMES:
        assert np.allclose(wide.predict(values).std[name], gp.predict(values).std[name] * wide.spread_scale[
            NAMES.index(name)], rtol=1e-6)  # fmt: skip


def test_the_fit_is_one_of_the_set_of_rows_not_of_their_order(gp, designs):
    """The rows shuffled: the same model to the last bit (a store and a study keep them in other orders)."""
    shuffled = designs.iloc[:50].sample(frac=1.0, random_state=3)
    with fixed_threads():
        again = fit_region_gp(shuffled, default_design_space(), NAMES, seed=2)
    values = _values(designs.iloc[50:])
    for name in NAMES:
        assert np.array_equal(again.predict(values).mean[name], gp.predict(values).mean[name]), name
    assert np.array_equal(again.member_means(values, 3), gp.member_means(values, 3))


def test_a_large_dataset_keeps_the_rows_nearest_the_centre(designs, monkeypatch):
    import surrogate.region_gp

    monkeypatch.setattr(surrogate.region_gp, "MAX_ROWS", 20)
    space = default_design_space()
    with pytest.raises(ValueError, match="centre"):
        fit_region_gp(designs, space, NAMES)
    centre = _values(designs.iloc[:1])[0]
    fitted = fit_region_gp(designs, space, NAMES, centre=centre)
    assert fitted.info["rows"] == 20
    unit = np.column_stack([v.to_unit(_values(designs)[:, k]) for k, v in enumerate(space.variables)])
    distance = np.linalg.norm(unit - unit[0], axis=1)
    kept = np.sort(np.linalg.norm(fitted.inputs - unit[0], axis=1))
    assert np.allclose(kept, np.sort(distance)[:20])


def test_bad_input_is_refused_by_name(designs):
    space = default_design_space()
    with pytest.raises(ValueError, match="at least 2"):
        fit_region_gp(designs.iloc[:1], space, NAMES)
    with pytest.raises(ValueError, match="spread_scale"):
        fit_region_gp(designs.iloc[:10], space, NAMES, spread_scale=[1.0, 0.0])
