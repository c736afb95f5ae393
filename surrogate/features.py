"""Features of the surrogate: input scaling, output transforms, curve compression, row filter, splits.

Inputs are the design variables in their units; the network sees them mapped to [-1, 1] by
their design-space bounds (geometrically for log-scale variables). Outputs are the summary
scalars, log-transformed where they are positive and skewed, then standardised; curves are
compressed by PCA. Splits are a function of the design id only, so they stay fixed as a
dataset grows.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dataset.design_space import DesignSpace

__all__ = [
    "SPLITS",
    "CurveCompression",
    "InputScaler",
    "OutputTransform",
    "RowFilterReport",
    "fill_gaps",
    "latin_hypercube_rows",
    "split_masks",
    "split_of",
    "usable_rows",
]

# Residue of int(id[:8], 16) % 20 -> split. Test 20 % (so a 1000-design dataset gives the issue's
# >= 150 test designs with margin), calibration 10 % and validation 10 % (used for nothing else),
# train 60 %. The id is a SHA-256 prefix, so the residues are uniform and independent of the design.
SPLITS = {"test": range(4), "calibration": range(4, 6), "validation": range(6, 8), "train": range(8, 20)}

# Sample skewness above which a positive output is modelled on a log scale; 0.5 is the usual
# "moderately skewed" threshold, below it a log only distorts a nearly symmetric output.
LOG_SKEWNESS = 0.5


@dataclass(frozen=True)
class InputScaler:
    """Design values [their units] (n, d) <-> network inputs in [-1, 1] (n, d), by the space's bounds."""

    space: DesignSpace

    def transform(self, values: ArrayLike) -> NDArray:
        return 2.0 * self.unit(values) - 1.0

    def unit(self, values: ArrayLike) -> NDArray:
        """Design values [their units] (n, d) -> the space's unit cube (n, d) (log units where log-scaled)."""
        values = np.atleast_2d(np.asarray(values, dtype=float))
        if values.shape[1] != self.space.dimension:
            raise ValueError(
                f"values has {values.shape[1]} columns; expected {self.space.dimension} ({', '.join(self.space.paths)})"
            )
        return np.column_stack([v.to_unit(values[:, k]) for k, v in enumerate(self.space.variables)])

    def slope(self, values: ArrayLike) -> NDArray:
        """d(network input)/d(value) (n, d) [1/variable unit] at design values (n, d): the chain
        rule's factor that takes a derivative per variable unit to one per network input."""
        values = np.atleast_2d(np.asarray(values, dtype=float))
        columns = []
        for k, v in enumerate(self.space.variables):
            if v.log_scale:
                columns.append(2.0 / (values[:, k] * math.log(v.high / v.low)))
            else:
                columns.append(np.full(len(values), 2.0 / (v.high - v.low)))
        return np.column_stack(columns)

    def inverse(self, scaled: ArrayLike) -> NDArray:
        scaled = np.atleast_2d(np.asarray(scaled, dtype=float))
        unit = 0.5 * (scaled + 1.0)
        return np.column_stack([v.from_unit(unit[:, k]) for k, v in enumerate(self.space.variables)])


@dataclass(frozen=True)
class OutputTransform:
    """Physical outputs (n, k) <-> standardised z (n, k): z = (g(y) - mean) / std, g = log or identity.

    ``log`` (k,) says which outputs use g = log; ``mean`` and ``std`` (k,) are those of g(y) on the
    rows it was fitted on.
    """

    names: tuple[str, ...]
    log: tuple[bool, ...]
    mean: tuple[float, ...]
    std: tuple[float, ...]

    @classmethod
    def fit(cls, values: ArrayLike, names: Sequence[str]) -> OutputTransform:
        """Log where every value is positive and the sample skewness exceeds LOG_SKEWNESS."""
        values = np.asarray(values, dtype=float)
        if values.ndim != 2 or values.shape[1] != len(names) or values.shape[0] < 2:
            raise ValueError(f"values has shape {values.shape}; expected (n >= 2, {len(names)})")
        if not np.all(np.isfinite(values)):
            bad = [n for n, ok in zip(names, np.isfinite(values).all(axis=0), strict=True) if not ok]
            raise ValueError(f"values of {', '.join(bad)} are not all finite; filter the rows first")
        log = []
        for column in values.T:
            centred = column - column.mean()
            spread = centred.std()
            skewness = float(np.mean(centred**3) / spread**3) if spread > 0 else 0.0
            log.append(bool(np.all(column > 0) and skewness > LOG_SKEWNESS))
        g = np.where(log, np.log(np.where(log, values, 1.0)), values)
        std = g.std(axis=0)
        if np.any(std == 0):
            flat = [n for n, s in zip(names, std, strict=True) if s == 0]
            raise ValueError(f"outputs {', '.join(flat)} are constant on the fitted rows; nothing to learn")
        return cls(tuple(names), tuple(log), tuple(g.mean(axis=0).tolist()), tuple(std.tolist()))

    def transform(self, values: ArrayLike) -> NDArray:
        values = np.atleast_2d(np.asarray(values, dtype=float))
        log = np.asarray(self.log)
        if np.any(values[:, log] <= 0):
            raise ValueError("values of a log-transformed output must be positive")
        g = np.where(log, np.log(np.where(log, values, 1.0)), values)
        return (g - np.asarray(self.mean)) / np.asarray(self.std)

    def slope(self, values: ArrayLike) -> NDArray:
        """dz/dy (n, k) [1/output unit] at physical outputs (n, k): 1/std, or 1/(y std) where g = log."""
        values = np.atleast_2d(np.asarray(values, dtype=float))
        return np.where(np.asarray(self.log), 1.0 / values, 1.0) / np.asarray(self.std)

    def inverse(self, z: ArrayLike) -> NDArray:
        g = np.atleast_2d(np.asarray(z, dtype=float) * np.asarray(self.std) + np.asarray(self.mean))
        log = np.asarray(self.log)
        g[:, log] = np.exp(g[:, log])  # only there: an identity output's value would overflow exp
        return g

    def to_dict(self) -> dict[str, list]:
        """Its fields as JSON lists (:meth:`from_dict` reads them back)."""
        return {"names": list(self.names), "log": list(self.log), "mean": list(self.mean), "std": list(self.std)}

    @classmethod
    def from_dict(cls, data: dict[str, list]) -> OutputTransform:
        return cls(**{k: tuple(v) for k, v in data.items()})

    def inverse_std(self, z_mean: ArrayLike, z_std: ArrayLike) -> NDArray:
        """Physical standard deviation (n, k) of a prediction with mean and std (n, k) in z.

        First order (delta method): dy/dz = std for identity outputs and y std for log outputs.
        """
        slope = np.asarray(self.std) * np.where(np.asarray(self.log), self.inverse(z_mean), 1.0)
        return np.abs(slope) * np.asarray(z_std, dtype=float)


def fill_gaps(curves: ArrayLike) -> NDArray:
    """Curves (n, p) on the periodic crank-angle grid with NaN points filled by linear interpolation.

    oil_left is undefined (NaN) near the dead centres, where the sliding speed is near zero. PCA
    needs complete rows, so the gaps are filled from their neighbours (periodically, since the
    grid covers one cycle) rather than masked: the kept points would otherwise depend on which
    rows are in the dataset. Evaluation compares only the points where the truth is finite.
    The grid's last point (720 deg) is the first (0 deg) again, so the period is points - 1 intervals.
    """
    curves = np.array(np.atleast_2d(curves), dtype=float)
    cycle = np.arange(curves.shape[1] - 1)  # the distinct points; the last repeats the first
    for row, curve in enumerate(curves):
        if np.isfinite(curve).all():
            continue
        core = curve[:-1].copy()
        if not np.isfinite(core[0]):
            core[0] = curve[-1]
        finite = np.isfinite(core)
        if finite.sum() < 2:
            raise ValueError(f"curves row {row} has {int(finite.sum())} finite points; at least 2 are needed")
        core = np.interp(cycle, cycle[finite], core[finite], period=len(cycle))
        curves[row, :-1] = core
        if not np.isfinite(curve[-1]):
            curves[row, -1] = core[0]
    return curves


@dataclass(frozen=True)
class CurveCompression:
    """PCA of curves (n, p): mean (p,), components (m, p) orthonormal rows, and what they retain.

    ``retained_variance`` is the fraction of the fitted rows' variance the m components keep;
    ``reconstruction_rmse`` [the curve's unit] is the RMS error of decode(encode(curve)) on them.
    """

    mean: NDArray
    components: NDArray
    retained_variance: float
    reconstruction_rmse: float

    @classmethod
    def fit(cls, curves: ArrayLike, variance: float = 0.999, max_components: int = 32) -> CurveCompression:
        """The fewest components (at most max_components) keeping ``variance`` of the variance."""
        if not 0 < variance <= 1:
            raise ValueError(f"variance = {variance!r} is not allowed: expected in (0, 1]")
        curves = fill_gaps(curves)
        mean = curves.mean(axis=0)
        _, singular, vt = np.linalg.svd(curves - mean, full_matrices=False)
        energy = singular**2
        if energy.sum() == 0:
            raise ValueError("curves are all the same; nothing to compress")
        cumulative = np.cumsum(energy) / energy.sum()
        count = min(int(np.searchsorted(cumulative, variance * (1 - 1e-12)) + 1), max_components, len(singular))
        partial = cls(mean, vt[:count], float(cumulative[count - 1]), 0.0)
        error = partial.decode(partial.encode(curves)) - curves
        return cls(mean, vt[:count], float(cumulative[count - 1]), float(np.sqrt(np.mean(error**2))))

    @property
    def n_components(self) -> int:
        return self.components.shape[0]

    def encode(self, curves: ArrayLike) -> NDArray:
        """Coefficients (n, m) of curves (n, p) (gaps filled first)."""
        curves = fill_gaps(curves)
        if curves.shape[1] != self.mean.shape[0]:
            fitted = self.mean.shape[0]
            raise ValueError(f"curves have {curves.shape[1]} points; the compression was fitted on {fitted}")
        return (curves - self.mean) @ self.components.T

    def decode(self, coefficients: ArrayLike) -> NDArray:
        """Curves (n, p) from coefficients (n, m)."""
        return np.atleast_2d(coefficients) @ self.components + self.mean

    def point_std(self, coefficient_std: ArrayLike) -> NDArray:
        """Std (n, p) of decoded points from the std (n, m) of independent coefficients."""
        return np.sqrt(np.atleast_2d(coefficient_std) ** 2 @ self.components**2)


@dataclass(frozen=True)
class RowFilterReport:
    """How many rows a filter kept and, by reason, how many it left out."""

    kept: int
    left_out: int
    reasons: Mapping[str, int]


def usable_rows(designs: Any, outputs: Sequence[str] = ()) -> tuple[NDArray, RowFilterReport]:
    """Boolean mask (n,) of rows with status "ok", converged == 1 and finite ``outputs``, and a report.

    A row left out for several reasons is counted under the first: status, then converged, then
    non-finite output.
    """
    missing = [name for name in ("status", "converged", *outputs) if name not in designs]
    if missing:
        raise ValueError(f"designs lacks the column(s) {', '.join(missing)}; expected a loaded dataset's designs")
    status_ok = (designs["status"] == "ok").to_numpy()
    converged = (designs["converged"] == 1).to_numpy()
    finite = np.ones(len(designs), bool)
    for name in outputs:
        finite &= np.isfinite(designs[name].to_numpy(dtype=float))
    keep = status_ok & converged & finite
    reasons = {
        "status not ok": int(np.sum(~status_ok)),
        "not converged": int(np.sum(status_ok & ~converged)),
        "non-finite output": int(np.sum(status_ok & converged & ~finite)),
    }
    return keep, RowFilterReport(int(keep.sum()), int((~keep).sum()), reasons)


def latin_hypercube_rows(designs: Any) -> NDArray:
    """Boolean mask (n,) of the rows sampled from the design space (``source`` "lhs"), which headline
    metrics use; a dataset without a ``source`` column holds only such rows."""
    if "source" not in designs:
        return np.ones(len(designs), bool)
    return (designs["source"] == "lhs").to_numpy()


def split_of(design_id: str) -> str:
    """The split ("test", "calibration", "validation" or "train") of a design by its id (hex)."""
    try:
        residue = int(design_id[:8], 16) % 20
    except (TypeError, ValueError):
        raise ValueError(f"design_id = {design_id!r} is not allowed: expected a hexadecimal id") from None
    return next(name for name, residues in SPLITS.items() if residue in residues)


def split_masks(ids: Sequence[str]) -> dict[str, NDArray]:
    """Split name -> boolean mask (n,) over the ids."""
    names = np.array([split_of(i) for i in ids])
    return {name: names == name for name in SPLITS}
