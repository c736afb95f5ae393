"""The Gaussian-process baseline (surrogate.baselines) on the synthetic stand-in dataset."""

from __future__ import annotations

import numpy as np
import pytest

from surrogate.baselines import LENGTH_SCALE_BOUNDS, fit_gp_baseline
from surrogate.testing import SYNTHETIC_OUTPUTS, synthetic_problem, synthetic_truth


def test_gp_baseline_learns_the_smooth_function_on_the_same_splits(report):
    problem = synthetic_problem(300, seed=6, noise=0.02)
    x, y, z, transform = problem.x, problem.y, problem.z, problem.transform
    train, test = problem.splits["train"], problem.splits["test"]
    gp = fit_gp_baseline(x[train], z[train], SYNTHETIC_OUTPUTS, n_restarts=2, seed=0)
    mean, std = gp.predict(x[test])
    truth = y[test]
    total = ((truth - truth.mean(axis=0)) ** 2).sum(axis=0)
    r2 = 1 - ((transform.inverse(mean) - truth) ** 2).sum(axis=0) / total
    ceiling = 1 - ((synthetic_truth(x[test]) - truth) ** 2).sum(axis=0) / total
    for k, name in enumerate(SYNTHETIC_OUTPUTS):
        report(f"GP R2 {name}", float(r2[k]))
        report(f"noise ceiling R2 {name} (GP test rows)", float(ceiling[k]))
        # a GP with ARD Matern 5/2 on ~180 rows of a smooth function of 7 active inputs: within 0.02
        # of the noise ceiling (measured gaps under 0.01)
        assert r2[k] >= ceiling[k] - 0.02, (name, r2[k], ceiling[k])
    coverage = float(np.mean(np.abs(z[test] - mean) <= std))
    report("GP 1-sigma coverage (test, pooled)", coverage)
    # ~190 pooled values: binomial standard error ~3.4 %; the band is 68.3 % +- 4 standard errors
    assert 0.55 <= coverage <= 0.82
    # inputs 1, 5, 7 and 8 do not enter the synthetic function: the marginal likelihood sends their
    # length scales towards the upper bound: above 100, twice the widest active one measured (~50),
    # where a Matern 5/2 across [-1, 1] departs from its variance by under 4e-4 (1 - 5 (2/100)^2 / 6)
    scales = gp.length_scales()
    assert np.all(scales[:, [1, 5, 7, 8]] >= 0.1 * LENGTH_SCALE_BOUNDS[1])


def test_gp_baseline_rejects_bad_shapes_and_non_finite_rows():
    x = np.zeros((5, 2))
    with pytest.raises(ValueError, match="shape"):
        fit_gp_baseline(x, np.zeros((4, 1)), ("a",))
    y = np.ones((5, 1))
    y[2] = np.nan
    with pytest.raises(ValueError, match="finite"):
        fit_gp_baseline(x, y, ("a",))
