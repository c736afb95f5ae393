"""Accuracy and calibration metrics of a surrogate's predictions, per output, in physical units.

Accuracy: R2, RMSE, NRMSE (RMSE over the range of the true values), MAPE, maximum absolute
error. Calibration of a Gaussian prediction (mean, standard deviation): the fractions of true
values within 1 and 2 sigma, the miscalibration area, the mean negative log-likelihood and the
Spearman rank correlation of sigma with the absolute error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Accuracy", "Calibration", "accuracy", "calibration", "miscalibration_area"]


@dataclass(frozen=True)
class Accuracy:
    """Of predictions against n true values: r2 [-], rmse, max_error [output unit], nrmse [-] (RMSE
    over max - min of the truth), mape [-] (mean |error| / |truth|, a fraction, over the
    ``mape_rows`` rows whose truth is not zero)."""

    r2: float
    rmse: float
    nrmse: float
    mape: float
    mape_rows: int
    max_error: float


@dataclass(frozen=True)
class Calibration:
    """Of Gaussian predictions: coverage_1 and coverage_2 (fractions within 1 and 2 sigma), the
    miscalibration_area [-], nll (mean negative log-likelihood per value, in nats, for the output's
    unit) and spearman (rank correlation of sigma with |error|; NaN when sigma or the error is
    the same for every value, where a rank correlation is undefined)."""

    coverage_1: float
    coverage_2: float
    miscalibration_area: float
    nll: float
    spearman: float


def _vectors(**arrays: ArrayLike) -> list[NDArray]:
    vectors = [np.asarray(a, dtype=float).ravel() for a in arrays.values()]
    sizes = {name: v.size for name, v in zip(arrays, vectors, strict=True)}
    if len(set(sizes.values())) != 1 or vectors[0].size < 2:
        raise ValueError(f"sizes {sizes} must be equal and >= 2")
    for name, v in zip(arrays, vectors, strict=True):
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} has non-finite values; compare only the finite points")
    return vectors


def accuracy(truth: ArrayLike, predicted: ArrayLike) -> Accuracy:
    """Accuracy of predicted (n,) against truth (n,), both in the output's physical unit."""
    truth, predicted = _vectors(truth=truth, predicted=predicted)
    error = predicted - truth
    spread = np.sum((truth - truth.mean()) ** 2)
    span = truth.max() - truth.min()
    if spread == 0:
        raise ValueError("truth is constant: R2 and NRMSE are undefined")
    rmse = float(np.sqrt(np.mean(error**2)))
    nonzero = truth != 0
    mape = float(np.mean(np.abs(error[nonzero]) / np.abs(truth[nonzero]))) if nonzero.any() else math.nan
    return Accuracy(
        r2=float(1 - np.sum(error**2) / spread),
        rmse=rmse,
        nrmse=rmse / float(span),
        mape=mape,
        mape_rows=int(nonzero.sum()),
        max_error=float(np.max(np.abs(error))),
    )


def miscalibration_area(truth: ArrayLike, mean: ArrayLike, std: ArrayLike, levels: int = 101) -> float:
    """Mean |observed - expected| fraction of values inside the central Gaussian intervals, over
    ``levels`` expected probabilities evenly in [0, 1] (trapezoidal area between the curve and the
    diagonal); 0 for perfect calibration, at most 0.5."""
    from scipy.special import erfinv

    truth, mean, std = _vectors(truth=truth, mean=mean, std=std)
    if np.any(std <= 0):
        raise ValueError("std must be positive")
    z = np.abs(truth - mean) / std
    expected = np.linspace(0.0, 1.0, levels)
    half_width = math.sqrt(2.0) * erfinv(expected)  # the central interval holding probability p: |z| <= this
    observed = np.mean(z[None, :] <= half_width[:, None], axis=1)
    return float(np.trapezoid(np.abs(observed - expected), expected))


def calibration(truth: ArrayLike, mean: ArrayLike, std: ArrayLike) -> Calibration:
    """Calibration of Gaussian predictions mean, std (n,) against truth (n,), one physical unit."""
    from scipy.stats import spearmanr

    truth, mean, std = _vectors(truth=truth, mean=mean, std=std)
    if np.any(std <= 0):
        raise ValueError("std must be positive")
    error = np.abs(truth - mean)
    nll = np.mean(0.5 * np.log(2 * math.pi * std**2) + 0.5 * (error / std) ** 2)
    return Calibration(
        coverage_1=float(np.mean(error <= std)),
        coverage_2=float(np.mean(error <= 2 * std)),
        miscalibration_area=miscalibration_area(truth, mean, std),
        nll=float(nll),
        spearman=float(spearmanr(std, error).statistic) if np.ptp(std) > 0 and np.ptp(error) > 0 else math.nan,
    )
