"""Building the surrogate: from a dataset to a trained :class:`~surrogate.predictor.Surrogate`.

:func:`prepare_data` filters a loaded store to usable rows (status ok, converged, finite
outputs), reporting what it left out, and splits them by design id. :func:`fit_surrogate`
trains the scalar and curve ensembles on the train split with early stopping on the
validation split, and calibrates their sigma on the calibration split (surrogate.evaluation
measures the result). No mlflow here: tracking is the pipeline's.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dataset.design_space import DesignSpace
from hifi_solver import outputs
from surrogate.ensemble_training import TrainConfig, TrainHistory, calibrate_sigma_to_coverage
from surrogate.features import (
    CurveCompression,
    InputScaler,
    OutputTransform,
    RowFilterReport,
    latin_hypercube_rows,
    split_masks,
    usable_rows,
)
from surrogate.parallel_training import FitJob, fit_ensembles
from surrogate.predictor import (
    DirectCurves,
    EnsembleWeights,
    Surrogate,
    far_threshold,
    stack_codes,
)
from surrogate.threads import fixed_threads

__all__ = [
    "FitResult",
    "SurrogateConfig",
    "SurrogateData",
    "check_gradient_weight",
    "corner_model",
    "fit_surrogate",
    "gradient_targets",
    "nested_subset",
    "prepare_data",
    "require_split_rows",
    "scaled_derivatives",
    "stored_curves_needed",
]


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
    # (n, k, d) d(scalar)/d(variable) [scalar unit per variable unit], NaN where the store holds
    # none; None for a store without sensitivities (dataset.store.sensitivity_metadata)
    derivatives: NDArray | None = None

    def column(self, path: str) -> NDArray:
        """Values (n,) of one design variable."""
        return self.values[:, self.space.paths.index(path)]


def stored_curves_needed(curves: Sequence[str] | None = None) -> tuple[str, ...]:
    """The stored curves :func:`prepare_data` reads for these learned ``curves`` (None: the learned
    curves of hifi_solver.outputs): them, the crank angle and the piston speed."""
    curves = outputs.curve_names(learned=True) if curves is None else tuple(curves)
    return tuple(dict.fromkeys(("crank_angle_deg", "piston_speed", *curves)))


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
    derivatives = _derivatives(rows, metadata, scalars, space)
    if derivatives is not None:
        info["rows_with_derivatives"] = int(np.isfinite(derivatives).all(axis=(1, 2)).sum())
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
        derivatives=derivatives,
    )


def nested_subset(ids: Sequence[str], mask: NDArray, count: int) -> NDArray:
    """The first ``count`` rows of ``mask`` (n,) by sorted id, as a mask (n,).

    The ids are hashes, so their order is random and independent of the design: a prefix of the
    sorted ids is a random subset, and the subsets of growing counts are nested.
    """
    order = np.flatnonzero(mask)[np.argsort(np.asarray(ids)[mask], kind="stable")]
    subset = np.zeros_like(mask)
    subset[order[:count]] = True
    return subset


def _derivatives(rows: Any, metadata: dict[str, Any], scalars: Sequence[str], space: DesignSpace) -> NDArray | None:
    """The store's sensitivity columns of the learned ``scalars`` for the space's variables as
    (n, k, d), NaN where a pair is not stored; None when the store holds no sensitivities."""
    from hifi_solver.dynamics.sensitivity import column_name

    if not (metadata.get("sensitivities") or {}).get("columns"):
        return None
    out = np.full((len(rows), len(scalars), space.dimension), np.nan)
    for j, name in enumerate(scalars):
        for i, path in enumerate(space.paths):
            column = column_name(name, path)
            if column in rows:
                out[:, j, i] = rows[column].to_numpy(dtype=float)
    return out


def check_gradient_weight(data: SurrogateData, weight: float) -> None:
    """ValueError for a Sobolev ``weight`` > 0 on data without derivatives: it would train on the
    values alone while saying otherwise."""
    if weight > 0 and data.derivatives is None:
        raise ValueError(f"gradient_weight = {weight!r} needs a dataset with sensitivities "
                         "(tlocr generate --sensitivities); this one has none")  # fmt: skip


def gradient_targets(data: SurrogateData, transform: OutputTransform, weight: float) -> NDArray | None:
    """The Sobolev targets (:func:`scaled_derivatives`) of a training with ``weight`` > 0, None for
    0 (:func:`check_gradient_weight` first)."""
    check_gradient_weight(data, weight)
    return scaled_derivatives(data, transform) if weight > 0 else None


def scaled_derivatives(data: SurrogateData, transform: OutputTransform) -> NDArray | None:
    """``data.derivatives`` in the network's units, dz/dx (n, k, d): standardised output (``transform``)
    per network input (:class:`InputScaler`), by the chain rule; None without derivatives."""
    if data.derivatives is None:
        return None
    output_slope = transform.slope(data.scalars)  # dz/dy (n, k)
    input_slope = InputScaler(data.space).slope(data.values)  # dx/dvalue (n, d)
    return data.derivatives * output_slope[:, :, None] / input_slope[:, None, :]


# Rows each split needs: two, so that early stopping and the sigma calibration have a spread.
MIN_SPLIT_ROWS = 2


def require_split_rows(splits: dict[str, NDArray]) -> None:
    """ValueError naming the first split (name -> (n,) bool) with fewer than MIN_SPLIT_ROWS rows."""
    for name, mask in splits.items():
        if mask.sum() < MIN_SPLIT_ROWS:
            raise ValueError(f"the {name} split has {int(mask.sum())} rows; at least {MIN_SPLIT_ROWS} are needed")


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


def curve_standardiser(codes: NDArray, names: Sequence[str], sizes: Sequence[int]) -> OutputTransform:
    """The curve ensemble's output scaling (no log) of codes (n, m), consecutive blocks of
    ``sizes`` codes per curve: each code less its mean, over the largest spread of its curve's
    codes, so that a code's share of the loss and of early stopping's RMSE is its share of the
    curve's spread (a PCA code's: its component's), as in the curve's own RMSE. A code on its own
    unit scale would weigh a last component, a thousandth of its curve's spread, as much as the
    first, and early stopping would wait on the components that least move the curve. A constant
    curve keeps the scale 1."""
    if sum(sizes) != codes.shape[1] or len(names) != codes.shape[1]:
        raise ValueError(f"sizes {list(sizes)} and {len(names)} names for {codes.shape[1]} codes; expected both "
                         "to match")  # fmt: skip
    blocks = np.split(codes.std(axis=0), np.cumsum(sizes)[:-1])
    scale = np.repeat([block.max() if block.size else 1.0 for block in blocks], sizes)
    scale = np.where(scale > 0, scale, 1.0)
    return OutputTransform(tuple(names), (False,) * codes.shape[1], tuple(codes.mean(axis=0).tolist()),
                           tuple(scale.tolist()))  # fmt: skip


def fit_surrogate(
    data: SurrogateData,
    config: SurrogateConfig | None = None,
    *,
    exclude: NDArray | None = None,
    train_fraction: float = 1.0,
    curves: bool = True,
    progress: Callable[[int], None] | None = None,
    pool: Any = None,
) -> FitResult:
    """Train on ``data``'s train split (less the rows ``exclude`` (n,) marks, and keeping the first
    ``train_fraction`` of the train ids), stop early on the validation split, calibrate on the
    calibration split (both also less ``exclude``). Without ``curves`` the curve ensemble is a
    placeholder trained for one epoch (for learning curves and HPO, which measure scalars). With
    a ``pool`` (surrogate.parallel_training.training_pool) the curve ensemble trains there while
    the scalar one trains here: the same model, sooner.

    Runs on one thread (surrogate.threads): the PCA's SVD and the calibration's products, like
    the training, give other bits on more, so that the model would depend on the machine.
    ``progress(epochs)`` counts the epochs of both ensembles (see
    :func:`surrogate.parallel_training.fit_ensembles`); all told,
    ``config.scalar.max_epochs`` plus the curve ensemble's."""
    with fixed_threads():
        return _fit_surrogate(data, config, exclude, train_fraction, curves, progress, pool)


def _fit_surrogate(data: SurrogateData, config: SurrogateConfig | None, exclude: NDArray | None,
                   train_fraction: float, curves: bool, progress: Callable[[int], None] | None,
                   pool: Any) -> FitResult:  # fmt: skip
    config = SurrogateConfig() if config is None else config
    if not 0 < train_fraction <= 1:
        raise ValueError(f"train_fraction = {train_fraction!r} is not allowed: expected in (0, 1]")
    keep = np.ones(len(data.ids), bool) if exclude is None else ~np.asarray(exclude, bool)
    train, validation, calibrating = (data.splits[k] & keep for k in ("train", "validation", "calibration"))
    if train_fraction < 1:
        train = nested_subset(data.ids, train, max(2, round(train_fraction * train.sum())))
    require_split_rows({"train": train, "validation": validation, "calibration": calibrating})
    x = InputScaler(data.space).transform(data.values)
    transform = OutputTransform.fit(data.scalars[train], data.scalar_names)
    z = transform.transform(data.scalars)
    gradients = gradient_targets(data, transform, config.scalar.gradient_weight)
    names = tuple(data.curves)
    if config.curve_mode == "pca":
        codecs = tuple(
            CurveCompression.fit(data.curves[n][train], config.pca_variance, config.max_components) for n in names
        )
    else:
        codecs = tuple(DirectCurves.fit(data.curves[n][train]) for n in names)
    codes = stack_codes(codecs, [data.curves[n] for n in names])
    code_names = [f"{n}[{k}]" for n, codec in zip(names, codecs, strict=True) for k in range(codec.n_components)]
    curve_transform = curve_standardiser(codes[train], code_names, [codec.n_components for codec in codecs])
    c = curve_transform.transform(codes)
    curve_config = config.curve if curves else replace(config.curve, max_epochs=1)
    jobs = [
        FitJob(x[train], z[train], x[validation], z[validation], config.scalar,
               None if gradients is None else gradients[train]),
        FitJob(x[train], c[train], x[validation], c[validation], curve_config),
    ]  # fmt: skip
    scalar_fit, curve_fit = fit_ensembles(jobs, pool=pool, progress=progress)
    timings = {"scalar_ensemble": scalar_fit.seconds, "curve_ensemble": curve_fit.seconds}
    scalar_model, scalar_history = scalar_fit.model, scalar_fit.history
    curve_model, curve_history = curve_fit.model, curve_fit.history
    scalar_scale = _sigma_scale(scalar_model, x[calibrating], z[calibrating])
    curve_scale = _sigma_scale(curve_model, x[calibrating], c[calibrating])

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
    return calibrate_sigma_to_coverage(mean, std, target)


def corner_model(data: SurrogateData, config: SurrogateConfig, path: str, above: float) -> Surrogate:
    """The scalar model trained, stopped and calibrated without the rows of the corner ``path`` > ``above``."""
    return fit_surrogate(data, config, exclude=data.column(path) > above, curves=False).surrogate
