"""The failure risk of a design: a logistic regression on the dataset's failed rows, and the
largest failure probability a candidate may have."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    import pandas as pd

    from dataset.design_space import DesignSpace


__all__ = ["FAILURE_REGULARISATION", "MAX_FAILURE_PROBABILITY", "FailureClassifier"]

# Issue 9: a design whose solve is predicted to fail more often than this is not a candidate.
MAX_FAILURE_PROBABILITY = 0.1


# Inverse L2 regularisation strength of the failure classifier's logistic regression on inputs
# scaled to [-1, 1]: scikit-learn's default, weak enough that 100+ rows decide the coefficients.
FAILURE_REGULARISATION = 1.0


@dataclass(frozen=True, eq=False)
class FailureClassifier:
    """Probability that the high-fidelity solve of a design fails, from a dataset's rows.

    A row failed when its status is not "ok" or it did not converge. With both outcomes present
    the model is an L2-regularised logistic regression on the design values scaled to [-1, 1] by
    the space's bounds (maximum likelihood on log loss, so its probabilities are calibrated to the
    data's failure rate rather than to a balanced one). With no failure (or no success) at all
    there is nothing to separate: the probability is then the constant Laplace estimate
    (failures + 1) / (rows + 2), the posterior mean under a uniform prior, which stays honest
    about a rare-failure rate that 0 / rows would call impossible.
    """

    space: DesignSpace
    rows: int
    failures: int
    model: Any = None  # sklearn LogisticRegression, None for the constant estimate

    @classmethod
    def fit(cls, designs: pd.DataFrame, space: DesignSpace, *, regularisation: float = FAILURE_REGULARISATION
            ) -> FailureClassifier:  # fmt: skip
        """Fit on ``designs`` (a loaded dataset's designs: status, converged and the variable paths)."""
        from sklearn.linear_model import LogisticRegression

        from surrogate.features import InputScaler
        from surrogate.threads import fixed_threads

        missing = [name for name in ("status", "converged", *space.paths) if name not in designs]
        if missing:
            raise ValueError(f"designs lacks the column(s) {', '.join(missing)}; expected a loaded dataset's designs")
        if len(designs) == 0:
            raise ValueError("designs has 0 rows: a failure classifier needs at least one")
        if not (math.isfinite(regularisation) and regularisation > 0):
            raise ValueError(f"regularisation = {regularisation!r} is not allowed: expected a finite number > 0")
        failed = ((designs["status"] != "ok") | (designs["converged"] != 1)).to_numpy()
        values = designs[list(space.paths)].to_numpy(dtype=float)
        if not np.all(np.isfinite(values)):
            row = int(np.flatnonzero(~np.all(np.isfinite(values), axis=1))[0])
            raise ValueError(f"designs row {row} has non-finite design values; the store is damaged")
        rows, failures = len(designs), int(failed.sum())
        if failures in (0, rows):
            return cls(space, rows, failures)
        model = LogisticRegression(C=regularisation, max_iter=2000)
        with fixed_threads():  # its solver's products, like the surrogate's (surrogate.threads)
            model.fit(InputScaler(space).transform(values), failed.astype(int))
        return cls(space, rows, failures, model)

    @property
    def constant(self) -> float | None:
        """The Laplace estimate when there is no model, else None."""
        return (self.failures + 1) / (self.rows + 2) if self.model is None else None

    def probability(self, values: ArrayLike) -> NDArray:
        """Failure probability (n,) of designs ``values`` (n, d) in the space's order [their units]."""
        from surrogate.features import InputScaler
        from surrogate.threads import fixed_threads

        scaled = InputScaler(self.space).transform(values)
        if self.model is None:
            return np.full(len(scaled), self.constant)
        with fixed_threads():
            return self.model.predict_proba(scaled)[:, 1]
