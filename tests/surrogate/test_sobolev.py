"""Gradient-enhanced (Sobolev) training: the network's input gradient, the chain rule of the
scalings, and the gain from fitting the solver's derivatives."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from dataset.design_space import default_design_space
from surrogate.building import _derivatives, scaled_derivatives
from surrogate.ensemble_training import TrainConfig, fit_ensemble, predict
from surrogate.features import InputScaler, OutputTransform
from surrogate.model import EnsembleConfig, MLPEnsemble

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def test_the_forward_mode_gradient_is_autograd_s_jacobian_and_the_forward_unchanged():
    model = MLPEnsemble(EnsembleConfig(inputs=4, outputs=3, members=5, width=16, depth=3), seed=2).double()
    x = torch.rand(6, 4, dtype=torch.float64) * 2 - 1
    mean, log_var, gradient = model.forward_with_gradient(x)
    plain_mean, plain_log_var = model(x)
    # silu(h) as h * sigmoid(h) against torch's fused silu: a few ulps of float64
    torch.testing.assert_close(mean, plain_mean, rtol=1e-14, atol=1e-14)
    torch.testing.assert_close(log_var, plain_log_var, rtol=1e-14, atol=1e-14)
    jacobian = torch.autograd.functional.jacobian(lambda inputs: model(inputs)[0], x)  # (m, n, k, n, d)
    per_row = torch.stack([jacobian[:, row, :, row, :] for row in range(len(x))], dim=1)
    assert gradient.shape == (5, 6, 3, 4)
    torch.testing.assert_close(gradient, per_row, rtol=1e-12, atol=1e-14)


def test_the_scalings_slopes_are_their_derivatives():
    space = default_design_space()
    rng = np.random.default_rng(0)
    values = space.values(rng.uniform(0.05, 0.95, (5, space.dimension)))
    scaler = InputScaler(space)
    step = 1e-6 * np.abs(values)
    for k in range(space.dimension):
        shifted = values.copy()
        shifted[:, k] += step[:, k]
        difference = (scaler.transform(shifted) - scaler.transform(values))[:, k] / step[:, k]
        # forward differences of a log at a relative step 1e-6: error ~ 5e-7 relative
        np.testing.assert_allclose(scaler.slope(values)[:, k], difference, rtol=2e-6)
    outputs = np.exp(rng.normal(size=(40, 2))) * [1.0, 5.0]
    outputs[:, 1] = rng.normal(size=40)  # one log output, one not
    transform = OutputTransform.fit(outputs, ["skewed", "symmetric"])
    assert transform.log == (True, False)
    shifted = outputs * (1 + 1e-7)
    difference = (transform.transform(shifted) - transform.transform(outputs)) / (1e-7 * outputs)
    np.testing.assert_allclose(transform.slope(outputs), difference, rtol=1e-6)


def test_the_store_s_sensitivity_columns_become_an_array_by_output_and_variable():
    from hifi_solver.dynamics.sensitivity import column_name

    space = default_design_space()
    paths = space.paths
    rows = pd.DataFrame({column_name("fmep_total", path): [float(i), float(i) + 0.5] for i, path in enumerate(paths)})
    metadata = {"sensitivities": {"columns": list(rows.columns)}}
    found = _derivatives(rows, metadata, ("fmep_total", "moft_min_upper"), space)
    assert found.shape == (2, 2, space.dimension)
    np.testing.assert_array_equal(found[0, 0], np.arange(space.dimension))
    assert np.isnan(found[:, 1]).all()  # not stored: unknown, not zero
    assert _derivatives(rows, {}, ("fmep_total",), space) is None


def _problem(rows: int, seed: int):
    """y = sin(2 x0) + x1^2 - 0.5 x0 x1 on [-1, 1]^2, its gradient, rows drawn uniformly."""
    x = np.random.default_rng(seed).uniform(-1, 1, (rows, 2))
    y = np.sin(2 * x[:, 0]) + x[:, 1] ** 2 - 0.5 * x[:, 0] * x[:, 1]
    gradient = np.stack([2 * np.cos(2 * x[:, 0]) - 0.5 * x[:, 1], 2 * x[:, 1] - 0.5 * x[:, 0]], axis=1)
    return x, y[:, None], gradient[:, None, :]


def test_fitting_the_derivatives_learns_from_fewer_rows(report):
    x, y, gradient = _problem(12, 0)
    xv, yv, _ = _problem(12, 1)
    xt, yt, _ = _problem(400, 2)
    config = TrainConfig(members=5, width=32, depth=2, batch_size=12, max_epochs=1500, patience=200, seed=0)
    errors = {}
    for weight in (0.0, 1.0):
        model, _ = fit_ensemble(x, y, xv, yv, TrainConfig(**{**config.__dict__, "gradient_weight": weight}),
                                g_train=gradient)  # fmt: skip
        mean, _ = predict(model, xt)
        errors[weight] = float(np.sqrt(np.mean((mean - yt) ** 2)))
    report("test RMSE on 12 rows, plain / with derivatives", f"{errors[0.0]:.4f} / {errors[1.0]:.4f}")
    # Each row then holds three facts instead of one: the error at least halves (measured: see the report).
    assert errors[1.0] < 0.5 * errors[0.0]
    # Unknown derivatives (NaN) are left out, not taken for zero: all unknown is plain training.
    unknown = np.full_like(gradient, np.nan)
    model, _ = fit_ensemble(x, y, xv, yv, TrainConfig(**{**config.__dict__, "gradient_weight": 1.0, "max_epochs": 50}),
                            g_train=unknown)  # fmt: skip
    plain, _ = fit_ensemble(x, y, xv, yv, TrainConfig(**{**config.__dict__, "max_epochs": 50}))
    # Not bit for bit: the Sobolev pass computes silu as h * sigmoid(h), torch's fused silu rounds
    # otherwise in float32 (1e-7), and 50 epochs of Adam carry that to a few 1e-6 of the outputs.
    torch.testing.assert_close(predict(model, xt)[0], predict(plain, xt)[0], rtol=1e-5, atol=1e-6)


def test_a_gradient_target_of_the_wrong_shape_and_a_negative_weight_are_refused():
    x, y, gradient = _problem(12, 0)
    with pytest.raises(ValueError, match="gradient_weight"):
        TrainConfig(gradient_weight=-1.0)
    with pytest.raises(ValueError, match="g_train has shape"):
        fit_ensemble(x, y, x, y, TrainConfig(members=5, max_epochs=1, gradient_weight=1.0), g_train=gradient[:, :, :1])


def test_scaled_derivatives_follow_the_chain_rule():
    from surrogate.building import SurrogateData
    from surrogate.features import RowFilterReport

    space = default_design_space()
    rng = np.random.default_rng(3)
    values = space.values(rng.uniform(0.05, 0.95, (30, space.dimension)))
    weights = rng.normal(size=space.dimension)
    unit = InputScaler(space).unit(values)
    scalars = np.exp(unit @ weights)[:, None]  # y = exp(w . u(x)): dy/dx = y w_i du_i/dx_i
    slope = InputScaler(space).slope(values) / 2  # du/dx
    derivatives = (scalars * weights * slope)[:, None, :]
    data = SurrogateData(space, tuple(str(i) for i in range(30)), values, ("y",), scalars, {}, np.zeros(1), {},
                         np.ones(30, bool), RowFilterReport(30, 0, {}), derivatives=derivatives)  # fmt: skip
    transform = OutputTransform.fit(scalars, ["y"])
    assert transform.log == (True,)  # exp of a sum: skewed, so the log scaling and its chain rule
    scaled = scaled_derivatives(data, transform)
    # z = (log y - mean) / std = (w . u - mean) / std, u = (x_s + 1) / 2: dz/dx_s = w / (2 std)
    expected = np.broadcast_to(weights / (2 * transform.std[0]), (30, space.dimension))
    np.testing.assert_allclose(scaled[:, 0, :], expected, rtol=1e-12)  # exact up to round-off
