"""Baseline for the surrogate's scalars: one scikit-learn Gaussian process per output.

Kernel: constant * Matern(nu = 2.5) with one length scale per input dimension, plus a white
(noise) kernel; targets normalised by the regressor, hyperparameters by maximum marginal
likelihood with optimiser restarts. It works on the same scaled inputs and transformed outputs
as the ensemble, so the two are compared on the same splits and in the same units.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["GPBaseline", "fit_gp_baseline"]

# Inputs are scaled to [-1, 1]: length scales from 1e-2 (finer than any sample spacing) to 1e3
# (an input the output does not depend on); white noise from 1e-8 to 1 of the normalised variance.
LENGTH_SCALE_BOUNDS = (1e-2, 1e3)
NOISE_BOUNDS = (1e-8, 1.0)


@dataclass(frozen=True)
class GPBaseline:
    """Fitted regressors, one per output ``names``, on scaled inputs (n, d) -> transformed outputs."""

    names: tuple[str, ...]
    regressors: tuple[Any, ...]

    def predict(self, x: ArrayLike) -> tuple[NDArray, NDArray]:
        """Mean and standard deviation (n, k) at scaled inputs x (n, d), in the fitted outputs' units."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        results = [regressor.predict(x, return_std=True) for regressor in self.regressors]
        return np.column_stack([m for m, _ in results]), np.column_stack([s for _, s in results])

    def length_scales(self) -> NDArray:
        """Fitted Matern length scales (k, d) [scaled input units]."""
        return np.array([r.kernel_.k1.k2.length_scale for r in self.regressors])


def fit_gp_baseline(x: ArrayLike, y: ArrayLike, names: Sequence[str], n_restarts: int = 3, seed: int = 0,
                    progress: Callable[[int], None] | None = None) -> GPBaseline:  # fmt: skip
    """One GP per column of y (n, k) on scaled inputs x (n, d); deterministic for a seed.
    ``progress`` is called with 1 after each output's fit."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

    x = np.atleast_2d(np.asarray(x, dtype=float))
    y = np.asarray(y, dtype=float)
    if y.ndim != 2 or y.shape != (len(x), len(names)) or len(x) < 2:
        raise ValueError(f"y has shape {y.shape}; expected ({len(x)} >= 2, {len(names)}) to match x and names")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("x and y must be finite; filter the rows first")
    if n_restarts < 0:
        raise ValueError(f"n_restarts = {n_restarts!r} is not allowed: expected >= 0")
    regressors = []
    for k in range(y.shape[1]):
        kernel = ConstantKernel(1.0, (1e-3, 1e3)) * Matern(
            length_scale=np.ones(x.shape[1]), length_scale_bounds=LENGTH_SCALE_BOUNDS, nu=2.5
        ) + WhiteKernel(1e-3, NOISE_BOUNDS)
        regressor = GaussianProcessRegressor(
            kernel, normalize_y=True, n_restarts_optimizer=n_restarts, random_state=seed + k
        )
        with warnings.catch_warnings():
            # A length scale at its upper bound says the output does not depend on that input (a
            # finding about the data, not a failed fit); every other warning stays an error.
            warnings.filterwarnings(
                "ignore", message=r".*length_scale is close to the specified upper bound", category=ConvergenceWarning
            )
            # Likewise a noise level at its lower bound: the output is (nearly) noise-free, as a
            # deterministic solver's outputs are.
            warnings.filterwarnings(
                "ignore", message=r".*noise_level is close to the specified lower bound", category=ConvergenceWarning
            )
            regressors.append(regressor.fit(x, y[:, k]))
        if progress is not None:
            progress(1)
    return GPBaseline(tuple(names), tuple(regressors))
