"""Global sensitivity of the surrogate's objectives: Sobol' first- and total-order indices over
the ring variables at the operating points."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from hifi_solver.outputs import Direction
from pipelines.optimization.failure import MAX_FAILURE_PROBABILITY
from pipelines.optimization.problem import (
    Objective,
    OperatingPoint,
    check_outputs,
    check_search_inputs,
    design_matrix,
    ring_variables,
)

if TYPE_CHECKING:
    import pandas as pd


__all__ = ["sobol_sensitivity"]


def sobol_sensitivity(
    surrogate: Any,
    *,
    operating: Sequence[OperatingPoint],
    output: str,
    n: int = 1024,
    seed: int = 0,
    bootstrap: int = 200,
    confidence: float = 0.95,
) -> pd.DataFrame:
    """First- and total-order Sobol indices of the predicted mean of ``output`` (averaged over the
    operating points, as an objective) with respect to each ring variable, the ring variables
    independent and uniform on the space's unit cube (uniform within their bounds; log-uniform for
    a log-scale variable), the operating variables fixed.

    ``scipy.stats.sobol_indices`` (Saltelli 2010 estimators) on a scrambled Sobol' sample of
    n (a power of 2) rows per matrix, n (r + 2) designs in all, predicted in one surrogate call.
    The intervals are percentile bootstrap intervals at ``confidence`` from ``bootstrap``
    resamples of the n rows (seeded): SciPy's own ``SobolResult.bootstrap`` draws from NumPy's
    global random state, and its BCa jackknife would need n - 1 rows, which ``sobol_indices``
    refuses. Returns a DataFrame, one row per ring variable: ``variable``, ``first_order``,
    ``first_order_low``, ``first_order_high``, ``total_order``, ``total_order_low``,
    ``total_order_high``.
    """
    import pandas as pd
    from scipy.stats import bootstrap as bootstrap_interval
    from scipy.stats import qmc, sobol_indices

    check_outputs(surrogate, [output])
    if not (isinstance(n, int) and n >= 2 and n & (n - 1) == 0):
        raise ValueError(f"n = {n!r} is not allowed: expected a power of 2 >= 2")
    if not (isinstance(bootstrap, int) and bootstrap >= 2):
        raise ValueError(f"bootstrap = {bootstrap!r} is not allowed: expected an integer >= 2")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence = {confidence!r} is not allowed: expected in (0, 1)")
    # The direction plays no part in the indices: any output the surrogate predicts may be analysed.
    check_search_inputs(surrogate, operating, [Objective(output, Direction.MINIMIZE)], (), 0.0,
                         MAX_FAILURE_PROBABILITY)  # fmt: skip
    ring = ring_variables(surrogate.space)
    r = len(ring)
    unit = qmc.Sobol(d=2 * r, scramble=True, rng=np.random.default_rng(seed)).random(n)
    a_unit, b_unit = unit[:, :r], unit[:, r:]
    # AB^(i): A with column i taken from B, the i-th block of n rows.
    ab_unit = np.tile(a_unit, (r, 1))
    for i in range(r):
        ab_unit[i * n : (i + 1) * n, i] = b_unit[:, i]
    stacked = np.vstack([a_unit, b_unit, ab_unit])
    ring_values = np.column_stack([v.from_unit(stacked[:, i]) for i, v in enumerate(ring)])
    prediction = surrogate.predict(design_matrix(surrogate.space, ring_values, operating))
    values = np.asarray(prediction.mean[output], dtype=float).reshape(len(operating), -1).mean(axis=0)
    if not np.all(np.isfinite(values)):
        raise RuntimeError(f"the surrogate predicted a non-finite mean of {output}")
    f_a, f_b, f_ab = values[:n], values[n : 2 * n], values[2 * n :].reshape(r, 1, n)

    def indices(rows: NDArray) -> NDArray:
        result = sobol_indices(func={"f_A": f_a[None, rows], "f_B": f_b[None, rows], "f_AB": f_ab[..., rows]}, n=n)
        return np.concatenate([np.atleast_1d(result.first_order), np.atleast_1d(result.total_order)])

    estimate = indices(np.arange(n))
    interval = bootstrap_interval(
        (np.arange(n),),
        indices,
        n_resamples=bootstrap,
        vectorized=False,
        confidence_level=confidence,
        method="percentile",
        rng=np.random.default_rng(seed),
    ).confidence_interval
    return pd.DataFrame(
        {
            "variable": [v.path for v in ring],
            "first_order": estimate[:r],
            "first_order_low": interval.low[:r],
            "first_order_high": interval.high[:r],
            "total_order": estimate[r:],
            "total_order_low": interval.low[r:],
            "total_order_high": interval.high[r:],
        }
    )
