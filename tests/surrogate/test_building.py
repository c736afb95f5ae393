"""The trained surrogate (surrogate.predictor), building it (surrogate.building) and its evaluation
(surrogate.evaluation) on a synthetic store."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hifi_solver.outputs import scalar_names
from surrogate.building import SurrogateConfig, corner_model, fit_surrogate, prepare_data
from surrogate.ensemble_training import TrainConfig
from surrogate.evaluation import evaluate_surrogate, fmep_from_friction, held_out_corner, standardised_std
from surrogate.features import CurveCompression
from surrogate.predictor import DirectCurves, Surrogate
from surrogate.testing import write_synthetic_store

FAST = TrainConfig(max_epochs=150, patience=30, device="cpu", learning_rate=1e-2, batch_size=32)


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return prepare_data(write_synthetic_store(tmp_path_factory.mktemp("store") / "synthetic", 300, seed=2, noise=0.01))


@pytest.fixture(scope="module")
def fitted(data):
    with torch.random.fork_rng():
        torch.set_num_threads(1)
        return fit_surrogate(data, SurrogateConfig(scalar=FAST, curve=FAST))


def test_prepare_data_reports_the_rows_it_leaves_out(data):
    # synthetic_dataset marks row 0 failed and row 1 unconverged
    assert data.filter_report.left_out == 2
    assert data.filter_report.reasons == {"status not ok": 1, "not converged": 1, "non-finite output": 0}
    assert data.values.shape == (298, 11)
    assert data.scalars.shape == (298, len(scalar_names(learned=True)))
    assert set(data.curves) == {"friction_total", "moft_upper", "moft_lower", "oil_left"}
    assert sum(mask.sum() for mask in data.splits.values()) == 298


def test_fit_evaluate_and_round_trip(fitted, data, tmp_path, report):
    surrogate = fitted.surrogate
    assert surrogate.info["train_rows"] == int(data.splits["train"].sum())
    test = data.splits["test"]
    evaluation = evaluate_surrogate(surrogate, data, test)
    for name in ("fmep_total", "moft_min_upper", "oil_left_downstroke"):
        figures = evaluation.scalars[name]
        report(f"synthetic store, 300 rows: test R2 {name}", figures["r2"])
        # the synthetic outputs are smooth with 1 % noise; 180 training rows in 11-D reach R2 ~0.9 or
        # better with this short training (measured 0.93-0.99); 0.8 fails a model that learned nothing
        assert figures["r2"] > 0.8, (name, figures["r2"])
    for name, figures in evaluation.curves.items():
        report(f"synthetic store: test curve NRMSE {name}", figures["nrmse"])
        assert figures["nrmse"] < 0.1, (name, figures["nrmse"])  # same reasoning: a learned curve, loosely
    saved = Surrogate.load(surrogate.save(tmp_path / "model"))
    values = data.values[:7]
    first, second = surrogate.predict(values, curves=True), saved.predict(values, curves=True)
    for name in surrogate.scalar_names:
        np.testing.assert_array_equal(first.mean[name], second.mean[name])  # the same float32 weights
        np.testing.assert_array_equal(first.std[name], second.std[name])
    for name in surrogate.curve_names:
        np.testing.assert_array_equal(first.curve_mean[name], second.curve_mean[name])
    assert saved.info["curve_mode"] == "pca"
    np.testing.assert_array_equal(saved.training_inputs, surrogate.training_inputs)


def test_a_format_2_model_with_its_training_inputs_in_the_json_still_loads(fitted, tmp_path):
    import json

    surrogate = fitted.surrogate
    folder = surrogate.save(tmp_path / "model")
    meta = json.loads((folder / "surrogate.json").read_text())
    assert meta["format"] == 3
    assert "training_inputs" not in meta
    meta |= {"format": 2, "training_inputs": surrogate.training_inputs.tolist()}
    (folder / "surrogate.json").write_text(json.dumps(meta))
    with np.load(folder / "ensembles.npz") as arrays:  # as format 2 wrote it: the weights alone
        np.savez(folder / "ensembles.npz", **{k: arrays[k] for k in arrays.files if k != "training_inputs"})
    old = Surrogate.load(folder)
    np.testing.assert_array_equal(old.training_inputs, surrogate.training_inputs)
    default = surrogate.design_matrix({v.path: v.default for v in surrogate.space.variables})
    # the distance check reads the training inputs
    np.testing.assert_array_equal(old.check_domain(default).distance, surrogate.check_domain(default).distance)
    meta["format"] = 1
    (folder / "surrogate.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"format 1; expected one of \[2, 3\]"):
        Surrogate.load(folder)


def test_design_matrix_names_bad_input(fitted):
    surrogate = fitted.surrogate
    design = {v.path: v.default for v in surrogate.space.variables}
    assert surrogate.design_matrix(design).shape == (1, 11)
    with pytest.raises(ValueError, match=r"unknown design variable.*ring\.colour"):
        surrogate.design_matrix(design | {"ring.colour": 1.0})
    missing = dict(design)
    del missing["ring.expander_load"]
    with pytest.raises(ValueError, match=r"missing design variable.*ring\.expander_load"):
        surrogate.design_matrix(missing)
    with pytest.raises(ValueError, match=r"ring\.expander_load = 'much' is not allowed: expected a number"):
        surrogate.design_matrix(design | {"ring.expander_load": "much"})
    with pytest.raises(ValueError, match=r"ring\.expander_load = nan is not allowed: expected a finite number"):
        surrogate.design_matrix(design | {"ring.expander_load": float("nan")})


def test_domain_check_flags_the_box_and_distance(fitted, data):
    surrogate = fitted.surrogate
    inside = data.values[data.splits["train"]][:5]
    check = surrogate.check_domain(inside)
    assert not check.outside.any()
    assert not check.far.any()
    np.testing.assert_allclose(check.distance, 0.0, atol=1e-12)  # training designs are their own neighbours
    outside = inside.copy()
    outside[0, surrogate.space.paths.index("ring.expander_load")] = 5000.0
    check = surrogate.check_domain(outside)
    assert check.outside.tolist() == [True, False, False, False, False]
    assert "ring.expander_load = 5000 is outside the design space [400, 1400]" in check.violations[0]
    assert check.far[0]  # 3.6 scaled units beyond the box: farther than any training neighbour


def test_curve_codecs_round_trip_and_propagate_std():
    rng = np.random.default_rng(0)
    basis = np.sin(np.outer(np.arange(1, 4), np.linspace(0, np.pi, 21)))
    curves = rng.normal(size=(40, 3)) @ basis
    pca = CurveCompression.fit(curves, variance=1.0)
    assert pca.n_components == 3  # rank 3 data: three components hold all of it
    np.testing.assert_allclose(pca.decode(pca.encode(curves)), curves, atol=1e-12)
    # independent coefficient stds: point variance is the sum of component^2 * std^2
    std = np.array([[0.1, 0.2, 0.3]])
    np.testing.assert_allclose(pca.point_std(std) ** 2, std**2 @ pca.components**2, rtol=1e-14)
    direct = DirectCurves.fit(curves)
    np.testing.assert_allclose(direct.decode(direct.encode(curves)), curves, atol=1e-12)
    np.testing.assert_allclose(direct.point_std(np.ones((1, 21))), direct.scale[None, :], rtol=0)


def test_fmep_from_friction_is_the_work_against_the_piston():
    # F = -c U gives power c U^2; with U = V sin(theta) over 720 deg at n rpm the work is c V^2 T / 2 over T = 120 / n
    angle = np.linspace(0.0, 720.0, 2001)
    speed = 7.0 * np.sin(np.radians(angle))[None, :]
    c, rpm, swept = 3.0, 1200.0, 2.0e-3
    fmep = fmep_from_friction(-c * speed, speed, angle, np.array([rpm]), swept)
    expected = c * 7.0**2 * (120.0 / rpm) / 2 / swept
    np.testing.assert_allclose(fmep, expected, rtol=1e-5)  # trapezoid on 2000 intervals: error ~ (pi/1000)^2


def test_exclusion_and_train_fraction_shrink_the_training_rows(data):
    config = SurrogateConfig(scalar=TrainConfig(max_epochs=2, device="cpu"), curve=TrainConfig(max_epochs=1))
    corner = data.column("ring.expander_load") > 1300.0
    fit = fit_surrogate(data, config, exclude=corner, curves=False)
    assert fit.train.sum() == (data.splits["train"] & ~corner).sum()
    assert not (fit.train & corner).any()
    assert not (fit.calibration & corner).any()
    quarter = fit_surrogate(data, config, train_fraction=0.25, curves=False)
    half = fit_surrogate(data, config, train_fraction=0.5, curves=False)
    assert quarter.train.sum() == round(0.25 * data.splits["train"].sum())
    assert np.all(half.train[quarter.train])  # nested subsets: a learning curve adds rows, never swaps them
    with pytest.raises(ValueError, match="train_fraction"):
        fit_surrogate(data, config, train_fraction=0.0)


def test_held_out_corner_measures_sigma_and_error_of_a_model_without_the_corner(data):
    config = SurrogateConfig(scalar=TrainConfig(max_epochs=3, device="cpu"), curve=TrainConfig(max_epochs=1))
    test = data.splits["test"]
    corner = data.column("ring.expander_load") > 1300.0
    result = held_out_corner(data, config, test, "ring.expander_load", 1300.0)
    # the corner side is every Latin hypercube design there, whatever its split: the model saw none
    sides = {"inside": test & ~corner, "corner": data.lhs & corner, "corner_of_rows": test & corner}
    assert {side: result[f"rows_{side}"] for side in sides} == {side: rows.sum() for side, rows in sides.items()}
    assert result["rows_corner"] > result["rows_corner_of_rows"] > 0
    # Training is deterministic: the same model again, and its figures recomputed here.
    model = corner_model(data, config, "ring.expander_load", 1300.0)
    rows = data.lhs & corner
    prediction = model.predict(data.values[rows])
    transform = model.scalar_transform
    for k, name in enumerate(model.scalar_names):
        # |z - z_predicted| with z = (g(y) - mean) / std: the mean cancels.
        g = np.log if transform.log[k] else np.asarray
        error = np.abs(g(data.scalars[rows, k]) - g(prediction.mean[name])) / transform.std[k]
        np.testing.assert_allclose(result[name]["median_error_corner"], np.median(error), rtol=1e-9)
        sigma = standardised_std(model, data.values[rows])[:, k]
        assert result[name]["median_sigma_corner"] == np.median(sigma)
    with pytest.raises(ValueError, match=r"both sides of ring\.expander_load = 5000"):
        held_out_corner(data, config, test, "ring.expander_load", 5000.0)


def test_numpy_inference_is_the_torch_forward_pass():
    from surrogate.model import EnsembleConfig, MLPEnsemble
    from surrogate.predictor import EnsembleWeights

    module = MLPEnsemble(EnsembleConfig(inputs=4, outputs=3, members=5, width=16, depth=3), seed=3)
    x = np.random.default_rng(1).uniform(-1, 1, size=(50, 4)).astype(np.float32)
    with torch.no_grad():
        mean, std = module.predict(torch.from_numpy(x))
    numpy_mean, numpy_std = EnsembleWeights.from_module(module).predict(x)
    # the same float32 arithmetic in another library: agreement to a few float32 ulps
    np.testing.assert_allclose(numpy_mean, mean.numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(numpy_std, std.numpy(), rtol=1e-5, atol=1e-6)


def test_hyperparameter_trials_count_their_epochs_to_the_total(data):
    """tune_hyperparameters' progress counts every trial's epochs, early stops included, to
    n_trials * max_epochs: the bar of `tlocr train --hpo-trials` moves within a trial and ends full."""
    from surrogate.tuning import tune_hyperparameters

    counted = []
    config = TrainConfig(members=5, max_epochs=12, patience=3)
    study = tune_hyperparameters(data, 2, base=config, seed=0, progress=counted.append)
    assert len(study.trials) == 2
    assert sum(counted) == 2 * config.max_epochs
    assert len(counted) > 2  # epoch by epoch, not a trial at a time
