"""The loop's trust region: a box in the unit cube of the ring variables that moves to the best
verified design, grows after improving rounds and shrinks after failing ones (TuRBO's rules), and
the smaller box of the model mean's step, sized by the ratio of verified to predicted decrease
(pipelines.optimization.loop)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "LENGTH_INIT",
    "LENGTH_MAX",
    "LENGTH_MIN",
    "RATIO_GOOD",
    "RATIO_POOR",
    "STEP_INIT",
    "SUCCESS_TOLERANCE",
    "TrustRegion",
    "box",
    "failure_tolerance",
    "step_after",
]

# The trust region, a box of side ``length`` in the unit cube of the ring variables (log units for
# a log-scaled one). TuRBO's rules with its tolerances: double after 3 improving rounds in a row,
# halve after ceil(max(4, d) / batch) rounds without, restart below 2^-7 of the cube. Its first
# side, 0.4, is half TuRBO's 0.8: TuRBO's lengths are weighted by the GP's length scales, whose
# geometric mean is then 0.8, while an unweighted box of side 0.8 about the default design would
# span most of the cube, and the region is to start local.
LENGTH_INIT, LENGTH_MIN, LENGTH_MAX = 0.4, 0.5**7, 1.6
SUCCESS_TOLERANCE = 3
# The box of the model mean's design (TrustRegion.step): its first side, and the ratios of the
# verified to the predicted decrease above which it doubles and below which it halves.
STEP_INIT = 0.1
RATIO_GOOD, RATIO_POOR = 0.75, 0.25


@dataclass(frozen=True)
class TrustRegion:
    """Side ``length`` of the box (unit cube), the improving and non-improving rounds in a row,
    the restarts so far, and the side ``step`` of the smaller box about the same centre in which
    the model's mean chooses its design (:func:`step_after`)."""

    length: float = LENGTH_INIT
    successes: int = 0
    failures: int = 0
    restarts: int = 0
    step: float = STEP_INIT

    def after(self, improved: bool, failure_tolerance: int, ratio: float | None = None) -> TrustRegion:
        """The region after a round that ``improved`` the best design or did not, whose design of
        the model's mean reached ``ratio`` of its predicted decrease (None: no such design)."""
        successes, failures = (self.successes + 1, 0) if improved else (0, self.failures + 1)
        length = self.length
        if successes >= SUCCESS_TOLERANCE:
            length, successes = min(2.0 * length, LENGTH_MAX), 0
        elif failures >= failure_tolerance:
            length, failures = length / 2.0, 0
        if length < LENGTH_MIN:
            return TrustRegion(LENGTH_INIT, 0, 0, self.restarts + 1)
        step = self.step if ratio is None else step_after(self.step, ratio)
        return TrustRegion(length, successes, failures, self.restarts, min(step, length))


def step_after(step: float, ratio: float) -> float:
    """The mean's box after its design reached ``ratio`` of the decrease the mean predicted (the
    trust-region ratio test of TREGO, Diouane et al. 2023, and of SQP): twice the side at
    RATIO_GOOD or more, half below RATIO_POOR (an infeasible or failed design's ratio is -inf),
    never below LENGTH_MIN."""
    if ratio >= RATIO_GOOD:
        return 2.0 * step
    return max(step / 2.0, LENGTH_MIN) if ratio < RATIO_POOR else step


def failure_tolerance(dimension: int, batch: int) -> int:
    """TuRBO's rounds without improvement before the region halves: ceil(max(4, d) / batch)."""
    return math.ceil(max(4, dimension) / batch)


def box(centre: NDArray, length: float) -> tuple[NDArray, NDArray]:
    """Lower and upper corners (d,) of the trust region: the box of side ``length`` about ``centre``
    (unit cube), moved (not cut) to lie inside the cube where it fits, so that a centre on a bound
    keeps a full-sized region."""
    half = min(length, 1.0) / 2.0
    low = np.clip(centre - half, 0.0, max(1.0 - 2.0 * half, 0.0))
    return low, np.minimum(low + 2.0 * half, 1.0)
