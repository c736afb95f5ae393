"""From a dataset to a trained :class:`~surrogate.core.Surrogate`, and its evaluation on held-out rows.

:func:`prepare_data` filters a loaded store to usable rows (status ok, converged, finite
outputs), reporting what it left out, and splits them by design id. :func:`fit_surrogate`
trains the scalar and curve ensembles on the train split with early stopping on the
validation split, and calibrates their sigma on the calibration split. :func:`evaluate_surrogate`
measures a surrogate on any rows in physical units. No mlflow here: tracking is the pipeline's.
"""

from __future__ import annotations

import math
import time
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dataset.design_space import DesignSpace
from hifi_solver import outputs
from surrogate.core import (
    DirectCurves,
    EnsembleWeights,
    Surrogate,
    far_threshold,
    stack_codes,
)
from surrogate.evaluate import accuracy, calibration
from surrogate.features import (
    CurveCompression,
    InputScaler,
    OutputTransform,
    RowFilterReport,
    latin_hypercube_rows,
    split_masks,
    usable_rows,
)
from surrogate.threads import fixed_threads
from surrogate.train import TrainConfig, TrainHistory, calibrate_sigma, fit_ensemble

__all__ = [
    "HEADLINE_OUTPUTS",
    "FitResult",
    "SurrogateConfig",
    "SurrogateData",
    "SurrogateEvaluation",
    "corner_model",
    "evaluate_surrogate",
    "fit_surrogate",
    "held_out_corner",
    "prepare_data",
]

# The outputs a model must predict well to be champion (issue 8): friction, both MOFT minima and
# the oil left on the down-stroke (what reaches the combustion chamber).
HEADLINE_OUTPUTS = ("fmep_total", "moft_min_upper", "moft_min_lower", "oil_left_downstroke")


@dataclass(frozen=True)
class SurrogateData:
    """Usable rows of a dataset: ``values`` (n, d) in the space's variable order [their units],
    ``scalars`` (n, k) [physical units], ``curves`` name -> (n, p) on ``crank_angle_deg`` (p,),
    ``splits`` name -> (n,) bool, ``lhs`` (n,) bool (rows sampled from the space), and the
    ``filter_report`` of the rows left out."""

    space: DesignSpace
    ids: tuple[str, ...]
    values: NDArray
    scalar_names: tuple[str, ...]
    scalars: NDArray
    curves: dict[str, NDArray]
    crank_angle_deg: NDArray
    splits: dict[str, NDArray]
    lhs: NDArray
    filter_report: RowFilterReport
    piston_speed: NDArray | None = None  # (n, p) [m/s], for the FMEP of a predicted friction curve
    info: dict[str, Any] = field(default_factory=dict)

    def column(self, path: str) -> NDArray:
        """Values (n,) of one design variable."""
        return self.values[:, self.space.paths.index(path)]


def prepare_data(dataset: Any, scalars: Sequence[str] | None = None, curves: Sequence[str] | None = None
                 ) -> SurrogateData:  # fmt: skip
    """The usable rows of a loaded store (``dataset.store.load_dataset``) for these outputs (None:
    the learned scalars and curves of hifi_solver.outputs)."""
    from dataset.store import dataset_digest

    scalars = outputs.scalar_names(learned=True) if scalars is None else tuple(scalars)
    curves = outputs.curve_names(learned=True) if curves is None else tuple(curves)
    designs, stored_curves, metadata = dataset
    space = DesignSpace.from_dict(metadata["space"])
    missing = [name for name in curves if name not in stored_curves]
    if missing:
        raise ValueError(f"the dataset has no curve(s) {', '.join(missing)}")
    keep, report = usable_rows(designs, scalars)
    for name in curves:
        core = stored_curves[name][keep]
        if not outputs.CURVE_REGISTRY[name].may_be_nan and not np.all(np.isfinite(core)):
            raise ValueError(f"curve {name} has non-finite points on usable rows; the store is damaged")
    if keep.sum() < 20:
        raise ValueError(f"the dataset has {int(keep.sum())} usable rows; at least 20 are needed to train")
    rows = designs[keep]
    ids = tuple(rows["id"].tolist())
    info = {
        "dataset_digest": dataset_digest(designs),
        "solver_version": metadata.get("solver_version"),
        "rows": len(designs),
        "usable_rows": int(keep.sum()),
        "left_out": dict(report.reasons),
    }
    base_toml = metadata.get("solver_config")
    if isinstance(base_toml, str):
        info["base_case"] = base_toml
    return SurrogateData(
        space=space,
        ids=ids,
        values=rows[list(space.paths)].to_numpy(dtype=float),
        scalar_names=tuple(scalars),
        scalars=rows[list(scalars)].to_numpy(dtype=float),
        curves={name: np.asarray(stored_curves[name])[keep] for name in curves},
        crank_angle_deg=np.asarray(stored_curves["crank_angle_deg"])[keep][0],
        splits=split_masks(ids),
        lhs=latin_hypercube_rows(rows),
        filter_report=report,
        piston_speed=np.asarray(stored_curves["piston_speed"])[keep] if "piston_speed" in stored_curves else None,
        info=info,
    )


@dataclass(frozen=True)
class SurrogateConfig:
    """How to train: the optimiser settings of the scalar and the curve ensembles, and how curves
    are coded: ``curve_mode`` "pca" (the fewest components keeping ``pca_variance``, at most
    ``max_components`` per curve) or "direct" (every point)."""

    scalar: TrainConfig = field(default_factory=TrainConfig)
    curve: TrainConfig = field(default_factory=TrainConfig)
    curve_mode: str = "pca"
    pca_variance: float = 0.9999
    max_components: int = 12

    def __post_init__(self) -> None:
        if self.curve_mode not in ("pca", "direct"):
            raise ValueError(f"curve_mode = {self.curve_mode!r} is not allowed: expected 'pca' or 'direct'")


@dataclass(frozen=True)
class FitResult:
    """A trained surrogate with the training histories, the rows it was fitted on (``train``,
    ``validation`` and ``calibration`` masks (n,)) and the wall time of each stage [s]."""

    surrogate: Surrogate
    scalar_history: TrainHistory
    curve_history: TrainHistory
    train: NDArray
    validation: NDArray
    calibration: NDArray
    timings: dict[str, float]


def _standardiser(codes: NDArray, names: Sequence[str]) -> OutputTransform:
    """Plain standardisation (no log) of codes (n, m), a floor keeping constant codes finite."""
    std = codes.std(axis=0)
    std = np.where(std > 0, std, 1.0)
    return OutputTransform(tuple(names), (False,) * codes.shape[1], tuple(codes.mean(axis=0).tolist()),
                           tuple(std.tolist()))  # fmt: skip


def fit_surrogate(
    data: SurrogateData,
    config: SurrogateConfig | None = None,
    *,
    exclude: NDArray | None = None,
    train_fraction: float = 1.0,
    curves: bool = True,
) -> FitResult:
    """Train on ``data``'s train split (less the rows ``exclude`` (n,) marks, and keeping the first
    ``train_fraction`` of the train ids), stop early on the validation split, calibrate on the
    calibration split (both also less ``exclude``). Without ``curves`` the curve ensemble is a
    placeholder trained for one epoch (for learning curves and HPO, which measure scalars).

    Runs on one thread (surrogate.threads): the PCA's SVD and the calibration's products, like
    the training, give other bits on more, so that the model would depend on the machine."""
    with fixed_threads():
        return _fit_surrogate(data, config, exclude, train_fraction, curves)


def _fit_surrogate(data: SurrogateData, config: SurrogateConfig | None, exclude: NDArray | None,
                   train_fraction: float, curves: bool) -> FitResult:  # fmt: skip
    config = SurrogateConfig() if config is None else config
    if not 0 < train_fraction <= 1:
        raise ValueError(f"train_fraction = {train_fraction!r} is not allowed: expected in (0, 1]")
    keep = np.ones(len(data.ids), bool) if exclude is None else ~np.asarray(exclude, bool)
    train, validation, calibrating = (data.splits[k] & keep for k in ("train", "validation", "calibration"))
    if train_fraction < 1:
        # The ids are hashes, so their order is random and independent of the design; a prefix of
        # the sorted train ids is a random subset that grows with the fraction (nested subsets).
        order = np.flatnonzero(train)[np.argsort(np.asarray(data.ids)[train], kind="stable")]
        subset = np.zeros_like(train)
        subset[order[: max(2, round(train_fraction * len(order)))]] = True
        train = subset
    for name, mask in (("train", train), ("validation", validation), ("calibration", calibrating)):
        if mask.sum() < 2:
            raise ValueError(f"the {name} split has {int(mask.sum())} rows; at least 2 are needed")
    timings = {}
    x = InputScaler(data.space).transform(data.values)
    transform = OutputTransform.fit(data.scalars[train], data.scalar_names)
    z = transform.transform(data.scalars)
    started = time.perf_counter()
    scalar_model, scalar_history = fit_ensemble(x[train], z[train], x[validation], z[validation], config.scalar)
    timings["scalar_ensemble"] = time.perf_counter() - started
    scalar_scale = _sigma_scale(scalar_model, x[calibrating], z[calibrating])

    started = time.perf_counter()
    names = tuple(data.curves)
    if config.curve_mode == "pca":
        codecs = tuple(
            CurveCompression.fit(data.curves[n][train], config.pca_variance, config.max_components) for n in names
        )
    else:
        codecs = tuple(DirectCurves.fit(data.curves[n][train]) for n in names)
    codes = stack_codes(codecs, [data.curves[n] for n in names])
    code_names = [f"{n}[{k}]" for n, codec in zip(names, codecs, strict=True) for k in range(codec.n_components)]
    curve_transform = _standardiser(codes[train], code_names)
    c = curve_transform.transform(codes)
    curve_config = config.curve if curves else replace(config.curve, max_epochs=1)
    curve_model, curve_history = fit_ensemble(x[train], c[train], x[validation], c[validation], curve_config)
    curve_scale = _sigma_scale(curve_model, x[calibrating], c[calibrating])
    timings["curve_ensemble"] = time.perf_counter() - started

    info = dict(data.info) | {
        "train_rows": int(train.sum()),
        "validation_rows": int(validation.sum()),
        "calibration_rows": int(calibrating.sum()),
        "curve_mode": config.curve_mode,
        "curve_components": {n: codec.n_components for n, codec in zip(names, codecs, strict=True)},
        "curve_retained_variance": {n: codec.retained_variance for n, codec in zip(names, codecs, strict=True)},
        "curve_reconstruction_rmse": {n: codec.reconstruction_rmse for n, codec in zip(names, codecs, strict=True)},
    }
    surrogate = Surrogate(
        space=data.space,
        scalar_transform=transform,
        scalar_ensemble=EnsembleWeights.from_module(scalar_model),
        scalar_sigma_scale=scalar_scale,
        curve_names=names,
        curve_codecs=codecs,
        curve_transform=curve_transform,
        curve_ensemble=EnsembleWeights.from_module(curve_model),
        curve_sigma_scale=curve_scale,
        crank_angle_deg=data.crank_angle_deg,
        training_inputs=x[train],
        far_threshold=far_threshold(x[train]),
        info=info,
    )
    return FitResult(surrogate, scalar_history, curve_history, train, validation, calibrating, timings)


def _sigma_scale(model: Any, x: NDArray, target: NDArray) -> NDArray:
    mean, std = EnsembleWeights.from_module(model).predict(x)
    return calibrate_sigma(mean, std, target)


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


def corner_model(data: SurrogateData, config: SurrogateConfig, path: str, above: float) -> Surrogate:
    """The scalar model trained, stopped and calibrated without the rows of the corner ``path`` > ``above``."""
    return fit_surrogate(data, config, exclude=data.column(path) > above, curves=False).surrogate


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
