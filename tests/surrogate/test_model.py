"""The batched MLP ensemble (surrogate.model) and its training and sigma calibration (surrogate.ensemble_training)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from surrogate.ensemble_training import TrainConfig, calibrate_sigma, calibrate_sigma_to_coverage, fit_ensemble, predict
from surrogate.evaluation import accuracy, calibration
from surrogate.model import EnsembleConfig, MLPEnsemble, resolve_device
from surrogate.testing import SYNTHETIC_OUTPUTS, synthetic_problem, synthetic_truth

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def test_batched_forward_is_each_member_mlp_and_one_pass_serves_a_batch():
    model = MLPEnsemble(EnsembleConfig(inputs=3, outputs=2, members=5, width=8, depth=2), seed=1)
    x = torch.randn(7, 3)
    mean, log_var = model(x)
    assert mean.shape == (5, 7, 2)
    for m in range(5):
        h = x
        for k, (weight, bias) in enumerate(zip(model.weights, model.biases, strict=True)):
            h = h @ weight[m] + bias[m]
            if k < len(model.weights) - 1:
                h = torch.nn.functional.silu(h)
        # float32 products of the same numbers in another order: agree to a few ulps (1e-6 relative)
        torch.testing.assert_close(mean[m], h[:, :2], rtol=1e-6, atol=1e-6)
    mixture_mean, std = model.predict(x)
    torch.testing.assert_close(mixture_mean, mean.mean(dim=0))
    torch.testing.assert_close(std**2, log_var.exp().mean(dim=0) + mean.var(dim=0, unbiased=False))


def test_configuration_and_device_are_checked():
    with pytest.raises(ValueError, match="members"):
        EnsembleConfig(inputs=2, outputs=1, members=4)
    with pytest.raises(ValueError, match="width"):
        EnsembleConfig(inputs=2, outputs=1, width=129)
    with pytest.raises(ValueError, match="device"):
        resolve_device("tpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu").type == "cpu"


def test_training_is_deterministic_for_a_seed_and_the_saved_state_is_on_the_cpu():
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, size=(40, 2))
    y = np.sin(x[:, :1])
    config = TrainConfig(max_epochs=3, batch_size=16, device="cpu", seed=7)
    first, history = fit_ensemble(x, y, x, y, config)
    second, _ = fit_ensemble(x, y, x, y, config)
    assert len(history.validation_nll) == 3
    for name, tensor in first.cpu_state().items():
        assert tensor.device.type == "cpu"
        torch.testing.assert_close(tensor, second.cpu_state()[name], rtol=0, atol=0)
    other, _ = fit_ensemble(x, y, x, y, TrainConfig(max_epochs=3, batch_size=16, device="cpu", seed=8))
    assert not torch.equal(first.weights[0], other.weights[0])


def test_the_coverage_scale_finds_a_gaussian_spread_and_covers_heavy_tails_better():
    from surrogate.evaluation import calibration

    rng = np.random.default_rng(5)
    n = 20000
    std = rng.uniform(0.5, 2.0, size=(n, 1))
    gaussian = 3.0 * std * rng.standard_normal((n, 1))
    # the empirical coverage curve of 2e4 draws is within ~1/sqrt(n) of the Gaussian's, so the
    # factor lands within a grid step (0.9 %) or two of the true 3
    np.testing.assert_allclose(calibrate_sigma_to_coverage(np.zeros((n, 1)), std, gaussian), [3.0], rtol=0.02)
    heavy = std * rng.standard_t(3, size=(n, 1))  # Student's t: a few large errors
    mean = np.zeros((n, 1))
    likelihood, coverage = calibrate_sigma(mean, std, heavy), calibrate_sigma_to_coverage(mean, std, heavy)
    by_likelihood = calibration(heavy[:, 0], 0.0 * heavy[:, 0], likelihood[0] * std[:, 0])
    by_coverage = calibration(heavy[:, 0], 0.0 * heavy[:, 0], coverage[0] * std[:, 0])
    assert coverage[0] < likelihood[0]  # the tails pull the likelihood's factor up
    assert by_coverage.miscalibration_area <= by_likelihood.miscalibration_area  # 1 is among the factors
    assert abs(by_coverage.coverage_1 - 0.6827) < abs(by_likelihood.coverage_1 - 0.6827)
    np.testing.assert_array_equal(calibrate_sigma_to_coverage(mean[:4], std[:4], mean[:4]), [0.0])


def test_the_coverage_curve_counts_what_comparing_every_error_with_every_level_counts():
    import math

    from scipy.special import erfinv

    from surrogate.ensemble_training import interval_coverage

    rng = np.random.default_rng(2)
    error = np.abs(rng.standard_normal((4, 3, 200)))
    error[0, 0, :10] = np.nan  # inside no interval
    error[1, 1, :40] = 1.0  # ties
    error[2, 2, :5] = np.inf  # outside every interval but p = 1's
    error[3] = np.round(error[3], 1)
    expected, observed = interval_coverage(error)
    half_width = math.sqrt(2.0) * erfinv(expected)
    np.testing.assert_array_equal(observed, np.mean(error[..., None, :] <= half_width[:, None], axis=-1))
    np.testing.assert_array_equal(interval_coverage(error[0, 0])[1], observed[0, 0])


def test_calibrate_sigma_is_the_maximum_likelihood_scale():
    mean = np.zeros((4, 1))
    std = np.array([[1.0], [2.0], [1.0], [2.0]])
    target = np.array([[1.0], [-4.0], [3.0], [2.0]])  # z = 1, -2, 3, 1: mean z^2 = 15 / 4
    np.testing.assert_allclose(calibrate_sigma(mean, std, target), [np.sqrt(15.0 / 4.0)], rtol=1e-15)
    with pytest.raises(ValueError, match="positive"):
        calibrate_sigma(mean, np.zeros((4, 1)), target)


def test_ensemble_learns_a_smooth_function_with_calibrated_uncertainty(report):
    problem = synthetic_problem(1000, seed=5, noise=0.02)
    x, y, z, transform, splits = problem.x, problem.y, problem.z, problem.transform, problem.splits
    train, validation, calibrating, test = (splits[k] for k in ("train", "validation", "calibration", "test"))
    config = TrainConfig(max_epochs=400, patience=50, device="cpu", seed=0)
    model, history = fit_ensemble(x[train], z[train], x[validation], z[validation], config)
    mean, std = predict(model, x)
    scale = calibrate_sigma(mean[calibrating], std[calibrating], z[calibrating])

    predicted = transform.inverse(mean[test])
    truth = y[test]
    total = ((truth - truth.mean(axis=0)) ** 2).sum(axis=0)
    r2 = 1 - ((predicted - truth) ** 2).sum(axis=0) / total
    # the noise-free function's own R2 against the noisy targets: the ceiling any model can reach
    ceiling = 1 - ((synthetic_truth(x[test]) - truth) ** 2).sum(axis=0) / total
    for k, name in enumerate(SYNTHETIC_OUTPUTS):
        report(f"ensemble R2 {name}", float(r2[k]))
        report(f"noise ceiling R2 {name}", float(ceiling[k]))
        report(f"sigma scale {name}", float(scale[k]))
        # within 0.03 of the ceiling: 600 training rows of an 11-D function with one tanh/sin output
        # leave a measured gap of ~0.02 on moft_min_upper, under 0.002 on the others
        assert r2[k] >= ceiling[k] - 0.03, (name, r2[k], ceiling[k])
    error = np.abs(z[test] - mean[test])
    within_1 = float(np.mean(error <= scale * std[test]))
    within_2 = float(np.mean(error <= 2 * scale * std[test]))
    report("calibrated 1-sigma coverage (test, pooled)", within_1)
    report("calibrated 2-sigma coverage (test, pooled)", within_2)
    report("best epoch", float(history.best_epoch))
    # the bands (68.3 % and 95.4 % nominal); ~570 pooled values give a binomial standard
    # error of ~2 %, so a calibrated model lands inside with ~4 standard errors to spare
    assert 0.60 <= within_1 <= 0.76
    assert 0.90 <= within_2 <= 0.98

    sigma = transform.inverse_std(mean[test], scale * std[test])  # physical units, first order
    for k, name in enumerate(SYNTHETIC_OUTPUTS):
        fit = accuracy(truth[:, k], predicted[:, k])
        calibrated = calibration(truth[:, k], predicted[:, k], sigma[:, k])
        report(f"ensemble NRMSE {name}", fit.nrmse)
        report(f"ensemble MAPE {name}", fit.mape)
        report(f"ensemble miscalibration area {name}", calibrated.miscalibration_area)
        report(f"ensemble Spearman(sigma, |error|) {name}", calibrated.spearman)
        np.testing.assert_allclose(fit.r2, r2[k], rtol=1e-12)  # one R2, two routes: only rounding differs
        # the 0.05 plus the sampling noise of a coverage curve from ~190 values (~0.03)
        assert calibrated.miscalibration_area <= 0.08, (name, calibrated.miscalibration_area)


def test_batches_keep_their_size_up_to_the_reference_rows_and_grow_in_proportion_beyond():
    from surrogate.ensemble_training import BATCH_REFERENCE_ROWS, batch_rows

    assert batch_rows(64, 20) == 20  # never more than the rows
    assert batch_rows(64, BATCH_REFERENCE_ROWS) == 64  # the tuned size where it was tuned
    assert batch_rows(64, 4 * BATCH_REFERENCE_ROWS) == 256  # an epoch keeps its steps
    assert batch_rows(16, 3 * BATCH_REFERENCE_ROWS) == 48
