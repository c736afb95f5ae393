"""Time integration weights shared by the film tests and the cycle solver.

Variable-step BDF2 approximates dy/dt at t_n from y_n, y_{n-1}, y_{n-2} with the step ratio
omega = dt_n / dt_{n-1}:

    dy/dt ~ [ (1 + 2 omega)/(1 + omega) y_n - (1 + omega) y_{n-1} + omega^2/(1 + omega) y_{n-2} ] / dt_n.

It is zero-stable only for omega < 1 + sqrt(2) (docs/model.md 3.9); callers cap the ratio at 2.
"""

from __future__ import annotations

import math

__all__ = ["MAX_STEP_RATIO", "bdf_weights"]

MAX_STEP_RATIO = 2.0


def bdf_weights(dt: float, dt_previous: float | None) -> tuple[float, ...]:
    """Weights (w_0, w_1[, w_2]) with dy/dt ~ sum_k w_k y_{n-k}, in 1/s.

    ``dt_previous`` None gives backward Euler (the first step).
    """
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt = {dt!r} is not allowed: expected a positive finite step")
    if dt_previous is None:
        return (1.0 / dt, -1.0 / dt)
    ratio = dt / dt_previous
    if not 0 < ratio < 1 + math.sqrt(2):
        raise ValueError(f"step ratio = {ratio:g} is not allowed: BDF2 is zero-stable only below 1 + sqrt(2)")
    return (
        (1 + 2 * ratio) / (1 + ratio) / dt,
        -(1 + ratio) / dt,
        ratio**2 / (1 + ratio) / dt,
    )
