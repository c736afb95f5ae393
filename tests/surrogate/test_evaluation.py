"""Metrics of surrogate.evaluation against values computed by hand on tiny arrays."""

from __future__ import annotations

import math

import numpy as np
import pytest

from surrogate.evaluation import accuracy, calibration, miscalibration_area

# hand-computed values are exact rationals or short closed forms: only float64 rounding separates them
EXACT = 1e-12


def test_accuracy_matches_hand_computed_values():
    result = accuracy([1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0, 6.0])
    # error (0, 0, 0, 2): RMSE sqrt(4 / 4) = 1; sum of squares about the mean 2.5 is 5, so R2 = 1 - 4 / 5
    assert result.rmse == pytest.approx(1.0, rel=EXACT)
    assert result.r2 == pytest.approx(0.2, rel=EXACT)
    assert result.nrmse == pytest.approx(1.0 / 3.0, rel=EXACT)  # range of the truth is 3
    assert result.mape == pytest.approx(0.125, rel=EXACT)  # (2 / 4) / 4
    assert result.mape_rows == 4
    assert result.max_error == pytest.approx(2.0, rel=EXACT)


def test_mape_leaves_out_zero_truths_and_says_how_many_it_used():
    result = accuracy([0.0, 1.0, 2.0], [1.0, 1.5, 2.0])
    assert result.mape == pytest.approx(0.25, rel=EXACT)  # (0.5 / 1 + 0 / 2) / 2
    assert result.mape_rows == 2


def test_calibration_matches_hand_computed_values():
    truth = np.zeros(4)
    mean = np.array([0.5, 1.5, -2.5, 0.2])
    std = np.array([1.0, 1.0, 1.0, 2.0])
    result = calibration(truth, mean, std)
    # |error| / sigma = 0.5, 1.5, 2.5, 0.1
    assert result.coverage_1 == pytest.approx(0.5, rel=EXACT)
    assert result.coverage_2 == pytest.approx(0.75, rel=EXACT)
    nll = 0.5 * math.log(2 * math.pi) + math.log(2.0) / 4 + 0.5 * (0.25 + 2.25 + 6.25 + 0.01) / 4
    assert result.nll == pytest.approx(nll, rel=EXACT)
    # ranks of sigma (2, 2, 2, 4) and of |error| (2, 3, 4, 1): Pearson of the ranks is -3 / sqrt(3 * 5)
    assert result.spearman == pytest.approx(-3.0 / math.sqrt(15.0), rel=EXACT)
    assert math.isnan(calibration(truth, mean, np.ones(4)).spearman)


def test_miscalibration_area_matches_hand_computed_values():
    # levels 0, 0.5, 1: the central intervals are |z| <= 0, 0.6745 and infinity
    assert miscalibration_area([0.0, 0.0], [0.5, 1.0], [1.0, 1.0], levels=3) == pytest.approx(0.0, abs=EXACT)
    # both z inside the 50 % interval: observed 0, 1, 1 against 0, 0.5, 1; trapezoids 0.125 + 0.125
    assert miscalibration_area([0.0, 0.0], [0.1, 0.2], [1.0, 1.0], levels=3) == pytest.approx(0.25, rel=EXACT)


def test_miscalibration_area_is_small_for_calibrated_and_large_for_overconfident_sigma(report):
    rng = np.random.default_rng(0)
    truth = rng.standard_normal(20000)
    calibrated = miscalibration_area(truth, np.zeros_like(truth), np.ones_like(truth))
    overconfident = miscalibration_area(truth, np.zeros_like(truth), np.full_like(truth, 0.5))
    report("miscalibration area, calibrated N(0, 1), n = 20000", calibrated)
    report("miscalibration area, sigma halved", overconfident)
    # the empirical coverage curve deviates by ~1 / sqrt(n) ~ 0.007 at most levels
    assert calibrated < 0.01
    # halving sigma moves coverage at 68 % to 38 %: an area an order of magnitude above sampling noise
    assert overconfident > 0.1


def test_metrics_reject_unequal_and_non_finite_inputs():
    with pytest.raises(ValueError, match="sizes"):
        accuracy([1.0, 2.0], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="non-finite"):
        accuracy([1.0, np.nan], [1.0, 2.0])
    with pytest.raises(ValueError, match="positive"):
        calibration([1.0, 2.0], [1.0, 2.0], [1.0, 0.0])
