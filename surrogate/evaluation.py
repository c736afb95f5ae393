"""Evaluating a surrogate: accuracy and calibration metrics of its predictions, per output, in
physical units, on held-out rows, at a held-out corner, and of scalars derived from its curves.

Accuracy: R2, RMSE, NRMSE (RMSE over the range of the true values), MAPE, maximum absolute
error. Calibration of a Gaussian prediction (mean, standard deviation): the fractions of true
values within 1 and 2 sigma, the miscalibration area, the mean negative log-likelihood and the
Spearman rank correlation of sigma with the absolute error.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from surrogate.building import SurrogateConfig, SurrogateData, corner_model
from surrogate.features import InputScaler
from surrogate.predictor import Surrogate

__all__ = [
    "HEADLINE_OUTPUTS",
    "Accuracy",
    "Calibration",
    "SurrogateEvaluation",
    "accuracy",
    "calibration",
    "evaluate_surrogate",
    "fmep_from_friction",
    "headline_nrmse",
    "held_out_corner",
    "miscalibration_area",
    "scalar_figures",
]

# The outputs a model must predict well to be champion (issue 8): friction, both MOFT minima and
# the oil left on the down-stroke (what reaches the combustion chamber).
HEADLINE_OUTPUTS = ("fmep_total", "moft_min_upper", "moft_min_lower", "oil_left_downstroke")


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
    """The miscalibration area (surrogate.ensemble_training.miscalibration_areas) of Gaussian
    predictions mean, std (n,) against truth (n,): the mean |observed - expected| fraction of values
    inside the central intervals of ``levels`` probabilities evenly in [0, 1]; 0 for perfect
    calibration, at most 0.5."""
    from surrogate.ensemble_training import miscalibration_areas

    truth, mean, std = _vectors(truth=truth, mean=mean, std=std)
    if np.any(std <= 0):
        raise ValueError("std must be positive")
    return float(miscalibration_areas(np.abs(truth - mean) / std, levels))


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


@dataclass(frozen=True)
class SurrogateEvaluation:
    """A surrogate measured on ``rows`` designs: per scalar output the accuracy and calibration
    figures (physical units; sigma by the delta method), the median relative error, and the
    median sigma in standardised units; per curve the NRMSE (RMSE over the truth's range on the
    evaluated rows, finite points only); and the error of scalars derived from predicted curves."""

    rows: int
    scalars: dict[str, dict[str, float]]
    curves: dict[str, dict[str, float]]
    derived: dict[str, dict[str, float]]

    def table(self) -> Any:
        """The scalar figures as a DataFrame, one row per output."""
        import pandas as pd

        return pd.DataFrame(self.scalars).T


def scalar_figures(truth: NDArray, mean: NDArray, std: NDArray) -> dict[str, float]:
    """Accuracy and calibration figures of one output's predictions (n,), physical units."""
    figures = vars(accuracy(truth, mean)) | vars(calibration(truth, mean, std))
    relative = np.abs(mean - truth) / np.abs(truth)
    figures["median_relative_error"] = float(np.median(relative[np.isfinite(relative)]))
    figures["p95_relative_error"] = float(np.percentile(relative[np.isfinite(relative)], 95))
    return figures


def fmep_from_friction(
    friction: NDArray, piston_speed: NDArray, crank_angle_deg: NDArray, speed_rpm: NDArray, swept_volume: float
) -> NDArray:
    """FMEP [Pa] (n,) of friction curves [N] (n, p) against the piston speed [m/s] (n, p).

    The ring's power against the piston is -F U_p; over one cycle at ``speed_rpm`` (n,) the
    time of crank angle theta is theta / (6 n). The ring's groove motion (the solver integrates
    against the sliding speed) is left out, so this is a derived estimate, compared to the truth's
    own derived value as well as to the solver's FMEP.
    """
    time = np.radians(crank_angle_deg)[None, :] / (2 * math.pi * np.asarray(speed_rpm)[:, None] / 60.0)
    power = -friction * piston_speed
    work = np.sum(0.5 * (power[:, 1:] + power[:, :-1]) * np.diff(time, axis=1), axis=1)
    return work / swept_volume


def evaluate_surrogate(surrogate: Surrogate, data: SurrogateData, rows: NDArray) -> SurrogateEvaluation:
    """Figures of ``surrogate`` on the rows (n,) bool of ``data``."""
    rows = np.asarray(rows, bool)
    if rows.sum() < 2:
        raise ValueError(f"{int(rows.sum())} rows to evaluate; at least 2 are needed")
    prediction = surrogate.predict(data.values[rows], curves=True)
    z_std = standardised_std(surrogate, data.values[rows])
    scalars = {}
    for k, name in enumerate(data.scalar_names):
        if name not in prediction.mean:
            continue
        truth = data.scalars[rows, k]
        scalars[name] = scalar_figures(truth, prediction.mean[name], prediction.std[name])
        scalars[name]["median_sigma_standardised"] = float(np.median(z_std[:, surrogate.scalar_names.index(name)]))
    curves = {}
    for name in surrogate.curve_names:
        truth = data.curves[name][rows]
        finite = np.isfinite(truth)
        error = prediction.curve_mean[name][finite] - truth[finite]
        rmse = float(np.sqrt(np.mean(error**2)))
        curves[name] = {"rmse": rmse, "nrmse": rmse / float(np.ptp(truth[finite]))}
    derived = {}
    for curve, scalar in (("moft_upper", "moft_min_upper"), ("moft_lower", "moft_min_lower")):
        if curve in prediction.curve_mean and scalar in data.scalar_names:
            truth = data.scalars[rows, data.scalar_names.index(scalar)]
            predicted = prediction.curve_mean[curve].min(axis=1)
            from_truth = data.curves[curve][rows].min(axis=1)
            derived[f"{scalar} (min of curve)"] = _derived(truth, predicted, from_truth)
    base = data.info.get("base_case")
    if "friction_total" in prediction.curve_mean and data.piston_speed is not None and base:
        engine = tomllib.loads(base)["engine"]
        swept = math.pi / 4 * engine["bore"] ** 2 * engine["stroke"]
        speed = data.column("engine.speed_rpm")[rows] if "engine.speed_rpm" in data.space.paths else None
        speed = np.full(int(rows.sum()), engine["speed_rpm"]) if speed is None else speed
        piston, angle = data.piston_speed[rows], data.crank_angle_deg
        truth = data.scalars[rows, data.scalar_names.index("fmep_total")]
        predicted = fmep_from_friction(prediction.curve_mean["friction_total"], piston, angle, speed, swept)
        from_truth = fmep_from_friction(data.curves["friction_total"][rows], piston, angle, speed, swept)
        derived["fmep_total (from friction curve)"] = _derived(truth, predicted, from_truth)
    return SurrogateEvaluation(int(rows.sum()), scalars, curves, derived)


def _derived(truth: NDArray, predicted: NDArray, from_truth: NDArray) -> dict[str, float]:
    """Median relative error of a scalar derived from predicted curves, and of the same derivation
    applied to the true curves (the derivation's own error on the output grid)."""
    return {
        "median_relative_error": float(np.median(np.abs(predicted - truth) / np.abs(truth))),
        "median_relative_error_true_curves": float(np.median(np.abs(from_truth - truth) / np.abs(truth))),
    }


def standardised_std(surrogate: Surrogate, values: NDArray) -> NDArray:
    """Calibrated sigma (n, k) of the scalars in standardised units (scale-free across designs)."""
    _, std = surrogate.scalar_ensemble.predict(InputScaler(surrogate.space).transform(values))
    return std * surrogate.scalar_sigma_scale


def held_out_corner(
    data: SurrogateData, config: SurrogateConfig, rows: NDArray, path: str, above: float
) -> dict[str, Any]:
    """A model trained, stopped and calibrated without the corner ``path`` > ``above``
    (:func:`corner_model`), measured per scalar by the median calibrated sigma and the median
    absolute error, both in standardised units (scale-free across designs), on three sides
    (``rows_<side>`` designs each):

    - ``inside``: the rows of ``rows`` (n,) bool outside the corner;
    - ``corner``: every Latin hypercube row in the corner, whatever its split, since the model has
      seen none of them (the largest sample of its extrapolation);
    - ``corner_of_rows``: the rows of ``rows`` in the corner.

    The errors say whether sigma should grow there: the corner is where the model extrapolates,
    not necessarily where it errs more."""
    corner = data.column(path) > above
    sides = {"inside": rows & ~corner, "corner": data.lhs & corner, "corner_of_rows": rows & corner}
    if not sides["inside"].any() or not sides["corner_of_rows"].any():
        raise ValueError(f"the rows need designs on both sides of {path} = {above:g}")
    model = corner_model(data, config, path, above)
    result: dict[str, Any] = {"path": path, "above": above} | {f"rows_{side}": int(mask.sum())
                                                                for side, mask in sides.items()}  # fmt: skip
    columns = [data.scalar_names.index(name) for name in model.scalar_names]
    figures = {}
    for side, mask in sides.items():
        prediction = model.predict(data.values[mask])
        mean = np.column_stack([prediction.mean[name] for name in model.scalar_names])
        truth = data.scalars[mask][:, columns]
        error = np.abs(model.scalar_transform.transform(mean) - model.scalar_transform.transform(truth))
        figures[side] = {"sigma": standardised_std(model, data.values[mask]), "error": error}
    for k, name in enumerate(model.scalar_names):
        result[name] = {f"median_{figure}_{side}": float(np.median(values[:, k]))
                        for side, by_figure in figures.items() for figure, values in by_figure.items()}  # fmt: skip
    return result


def headline_nrmse(evaluation: SurrogateEvaluation) -> dict[str, float]:
    """NRMSE of each headline output."""
    return {name: evaluation.scalars[name]["nrmse"] for name in HEADLINE_OUTPUTS if name in evaluation.scalars}
