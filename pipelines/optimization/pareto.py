"""Pareto tools: the non-dominated rows, the candidates for verification chosen from a front
(separated, crowding-ordered), the least violating ones, and the hypervolume of two objectives."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipelines.optimization.problem import DEFAULT_OBJECTIVES, Objective

if TYPE_CHECKING:
    import pandas as pd

    from dataset.design_space import DesignVariable


__all__ = ["MIN_SEPARATION", "hypervolume_2d", "least_violating_candidates", "non_dominated", "select_candidates"]

# Least distance between two single-objective candidates in the unit cube of the ring variables:
# a tenth of a variable's range (log range for log-scaled ones), so that K candidates probe K
# neighbourhoods of the predicted optimum instead of K copies of it.
MIN_SEPARATION = 0.1


def non_dominated(values: NDArray) -> NDArray:
    """Mask (n,) of the rows of ``values`` (n, m), all minimised, that no other row dominates
    (no worse in every objective and better in one); equal rows are all kept."""
    keep = np.ones(len(values), bool)
    for k in range(len(values)):
        no_worse = np.all(values <= values[k], axis=1)
        better = np.any(values < values[k], axis=1)
        keep[k] = not np.any(no_worse & better)
    return keep


def select_candidates(front: pd.DataFrame, k: int, objectives: Sequence[Objective] = DEFAULT_OBJECTIVES, *,
                      variables: Sequence[DesignVariable] = ()) -> pd.DataFrame:  # fmt: skip
    """K diverse rows of a predicted front (``<name>_mean`` columns per objective).

    Rows with equal objective values are reduced to the first (they add no diversity). The best
    row of each objective is always kept; the rest is chosen by crowding-distance truncation in
    objective space normalised to [0, 1] per objective over the front: the row with the smallest
    crowding distance (NSGA-II's: per objective, the gap between its two neighbours, summed; the
    extremes infinite) is dropped and the distances recomputed until k rows remain. Ties drop the
    later row. A front with k rows or fewer is returned whole. Sorted as the front.

    With one objective there is no trade-off to spread along, and the best rows of a converged
    search are near copies of one design; diversity is then sought in the design: best first,
    a row is taken when it lies at least MIN_SEPARATION from every row taken, in ``variables``
    (the front's columns of these design variables) scaled to [0, 1] by their bounds (log for
    log-scaled ones); the best rows left fill up to k if too few are that far apart. Without
    ``variables``, the k best rows.
    """
    if not (isinstance(k, int) and k >= len(objectives)):
        raise ValueError(
            f"k = {k!r} is not allowed: expected an integer >= {len(objectives)} (the best design of each objective)"
        )
    names = [f"{o.name}_mean" for o in objectives]
    missing = [name for name in names if name not in front]
    if missing:
        raise ValueError(f"front lacks the column(s) {', '.join(missing)}; expected a SearchResult.front")
    unique = front.drop_duplicates(subset=names).reset_index(drop=True)
    if len(unique) <= k:
        return unique
    if len(objectives) == 1:  # the front is sorted best first
        return unique.iloc[_separated_best(unique, k, variables)].reset_index(drop=True)
    values = unique[names].to_numpy(dtype=float)
    span = values.max(axis=0) - values.min(axis=0)
    normalised = (values - values.min(axis=0)) / np.where(span > 0, span, 1.0)
    sign = np.array([o.sign for o in objectives])
    extremes = {int(np.argmin(values[:, j] * sign[j])) for j in range(len(objectives))}
    remaining = list(range(len(unique)))
    while len(remaining) > k:
        distance = _crowding_distance(normalised[remaining])
        for position, row in enumerate(remaining):
            if row in extremes:
                distance[position] = math.inf
        # The smallest distance; among equal ones the latest row (argmin on the reversed order).
        drop = len(remaining) - 1 - int(np.argmin(distance[::-1]))
        del remaining[drop]
    return unique.iloc[remaining].reset_index(drop=True)


def least_violating_candidates(rows: pd.DataFrame, k: int, variables: Sequence[DesignVariable]) -> pd.DataFrame:
    """K rows of NoFeasibleDesign.least_violating (least violation first), at least MIN_SEPARATION
    apart in ``variables`` as select_candidates takes them for one objective. When no trial is
    predicted feasible but a verified design is, the model is wrong near the constraints' edges:
    solving these designs is what teaches it there."""
    if not (isinstance(k, int) and k >= 1):
        raise ValueError(f"k = {k!r} is not allowed: expected an integer >= 1")
    return rows.iloc[_separated_best(rows, min(k, len(rows)), variables)].reset_index(drop=True)


def _separated_best(front: pd.DataFrame, k: int, variables: Sequence[DesignVariable]) -> list[int]:
    """Positions of k rows of a front sorted best first (see select_candidates), in front order."""
    if not variables:
        return list(range(k))
    unit = np.column_stack([v.to_unit(front[v.path].to_numpy(dtype=float)) for v in variables])
    taken: list[int] = []
    for row in range(len(front)):
        if len(taken) == k:
            break
        if not taken or np.min(np.linalg.norm(unit[taken] - unit[row], axis=1)) >= MIN_SEPARATION:
            taken.append(row)
    taken += [row for row in range(len(front)) if row not in taken][: k - len(taken)]
    return sorted(taken)


def _crowding_distance(points: NDArray) -> NDArray:
    """NSGA-II crowding distance (n,) of points (n, m) already normalised: per objective the gap
    between a point's two neighbours in sorted order, summed; the first and last are infinite."""
    n, m = points.shape
    distance = np.zeros(n)
    for j in range(m):
        order = np.argsort(points[:, j], kind="stable")
        sorted_values = points[order, j]
        gaps = np.full(n, math.inf)
        gaps[1:-1] = sorted_values[2:] - sorted_values[:-2]
        distance[order] += gaps
    return distance


def hypervolume_2d(points: ArrayLike, reference: ArrayLike) -> float:
    """Exact area [product of the objectives' units] dominated by ``points`` (n, 2), both
    objectives minimised, and bounded by ``reference`` (2,): a sweep over the points sorted by the
    first objective, adding the rectangle each point adds below the best second objective so far.
    Points not strictly better than the reference in both objectives add nothing."""
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    reference = np.asarray(reference, dtype=float)
    if reference.shape != (2,) or not np.all(np.isfinite(reference)):
        raise ValueError(f"reference = {reference.tolist()!r} is not allowed: expected two finite numbers")
    if not np.all(np.isfinite(points)):
        raise ValueError("points has non-finite values: expected finite objective values")
    inside = points[np.all(points < reference, axis=1)]
    area, ceiling = 0.0, reference[1]
    for first, second in inside[np.lexsort((inside[:, 1], inside[:, 0]))]:
        if second < ceiling:
            area += (reference[0] - first) * (ceiling - second)
            ceiling = second
    return float(area)
