"""Training of the MLP ensemble: Gaussian NLL, early stopping on the validation split, sigma calibration.

Each member minimises its Gaussian NLL; training stops on the validation RMSE of the mixture
mean, not on its NLL: with a few hundred rows the variance heads shrink on the training rows
long before the means stop improving, and the validation NLL then rises early (measured: best
NLL epoch 3 against best RMSE epoch ~100 for a 3-layer ensemble on 250 solver designs). The
variance level is recalibrated on its own split afterwards (:func:`calibrate_sigma_to_coverage`).

Imports no mlflow: tracking is the pipeline's, which reads the returned history.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from surrogate.model import EnsembleConfig, MLPEnsemble, resolve_device
from surrogate.threads import fixed_threads

__all__ = [
    "CVFit",
    "TrainConfig",
    "TrainHistory",
    "calibrate_sigma",
    "calibrate_sigma_to_coverage",
    "fit_cv_ensemble",
    "fit_ensemble",
    "interval_coverage",
    "miscalibration_areas",
    "predict",
]


# The training rows up to which a batch size is itself; beyond, batches grow with the rows so that
# an epoch keeps the steps it had there: the ensembles' matrices are small, so a step costs little
# more at a larger batch and a fit's cost grows far slower than its rows, and early stopping's
# patience in epochs keeps its meaning. The 10 000-design training (docs/benchmarks/surrogate)
# fitted its scalars on 5946 rows in 262 s (best epoch 700, the curve ensemble on the second core),
# against 581 s for ten trials on 1500, two at a time. Hyperparameters are tuned at these rows at
# most (surrogate.tuning.HPO_MAX_TRAIN_ROWS).
BATCH_REFERENCE_ROWS = 1500


def batch_rows(batch_size: int, rows: int) -> int:
    """The minibatch of a training on ``rows`` rows with TrainConfig.batch_size ``batch_size``."""
    return min(rows, max(batch_size, round(batch_size * rows / BATCH_REFERENCE_ROWS)))


@dataclass(frozen=True)
class TrainConfig:
    """Optimiser settings: Adam with ``learning_rate`` and ``weight_decay``, minibatches of
    ``batch_size`` rows (each member draws its own) up to BATCH_REFERENCE_ROWS training rows and
    in proportion beyond (:func:`batch_rows`), at most ``max_epochs``, stopped when the
    validation RMSE has not improved for ``patience`` epochs; the learning rate halves after
    ``patience // 4`` epochs without improvement; ``device`` "cpu", "auto" (CUDA when available)
    or "cuda"."""

    # Ten members, not the fewest allowed (five): the spread of five member means has four degrees
    # of freedom. Measured by validation/calibration_seeds.py on data/default-1000 (HPO
    # hyperparameters, seeds 0-2): fmep_total 1-sigma coverage 0.668-0.695 and miscalibration area
    # 0.009-0.020 with ten, 0.700-0.774 and 0.022-0.063 with five.
    members: int = 10
    width: int = 64
    depth: int = 2
    learning_rate: float = 3e-3
    weight_decay: float = 1e-5
    batch_size: int = 64
    max_epochs: int = 1000
    patience: int = 50
    seed: int = 0
    # The weight of the derivative term of Sobolev training, where the rows carry the solver's
    # derivatives (fit_ensemble's g_train): the loss adds gradient_weight times each member's mean
    # squared error of its mean's input gradient, in standardised output per network input.
    gradient_weight: float = 0.0
    # The CPU, not "auto": a GPU's kernels compute in another order than the CPU's (and than
    # another GPU's), so "auto" would train another model from the same seed wherever a GPU is.
    device: str = "cpu"

    def __post_init__(self) -> None:
        for name in ("learning_rate", "batch_size", "max_epochs", "patience"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} = {getattr(self, name)!r} is not allowed: expected > 0")
        for name in ("weight_decay", "gradient_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} = {getattr(self, name)!r} is not allowed: expected >= 0")


@dataclass
class TrainHistory:
    """Per epoch: the mean training NLL, the validation NLL and the validation RMSE of the mixture
    mean (per output, standardised units); and the best epoch (lowest validation RMSE)."""

    train_nll: list[float] = field(default_factory=list)
    validation_nll: list[float] = field(default_factory=list)
    validation_rmse: list[float] = field(default_factory=list)
    best_epoch: int = -1


def _optimiser(model: MLPEnsemble, config: TrainConfig) -> torch.optim.Optimizer:
    """AdamW over the ensemble's parameters. ``foreach``: one call per update op for all tensors
    instead of one per tensor; the same elementwise kernels, so the same bits (tested), with less
    of the Python overhead that dominates these small tensors' steps (torch's default on the CPU
    is the per-tensor loop)."""
    return torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay,
                             foreach=True)  # fmt: skip


def _member_nll(mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Gaussian NLL (without the constant log(2 pi) / 2), mean over rows and outputs, summed over members."""
    return (0.5 * (log_var + (target - mean) ** 2 / log_var.exp())).mean(dim=(1, 2)).sum()


def _member_gradient_error(gradient: torch.Tensor, target: torch.Tensor, known: torch.Tensor,
                           log_var: torch.Tensor) -> torch.Tensor:  # fmt: skip
    """Half the squared error of the known entries of the input gradients (members, rows, k, d),
    each over its row's and output's predicted variance (members, rows, k), mean over the known
    entries, summed over members.

    Weighted by the precision as the values are in the NLL: an unweighted error fades beside the
    values' 1/sigma^2 as sigma shrinks, and the derivatives then barely move the mean. The variance
    is held fixed here (detached): the derivatives inform the mean; the variance is the values' to
    learn.
    """
    precision = torch.exp(-log_var.detach()).unsqueeze(-1)
    squared = torch.where(known, (gradient - target) ** 2 * precision, torch.zeros_like(gradient))
    return 0.5 * (squared.sum(dim=(1, 2, 3)) / known.sum().clamp(min=1)).sum()


def fit_ensemble(
    x_train: ArrayLike,
    y_train: ArrayLike,
    x_validation: ArrayLike,
    y_validation: ArrayLike,
    config: TrainConfig,
    *,
    g_train: ArrayLike | None = None,
    progress: Callable[[int], None] | None = None,
) -> tuple[MLPEnsemble, TrainHistory]:
    """Ensemble trained on scaled inputs (n, d) and standardised outputs (n, k); returns it on the CPU
    with the weights of the epoch of lowest validation RMSE, and the history. ``progress(epochs)``
    is told of each epoch, and at an early stop of the epochs it no longer needs, so that its
    count ends at ``config.max_epochs``.

    ``g_train`` (n, k, d): the outputs' derivatives with respect to the inputs in the same units
    (NaN where unknown); with ``config.gradient_weight`` > 0 the members also fit them (Sobolev
    training: the mean squared error of the mean's input gradient over the known entries, times
    the weight, added to the NLL). Early stopping still measures the values alone.

    Deterministic for a seed on one device: the weights, the shuffles and nothing else are random.
    On the CPU it runs on one thread whatever the machine, since torch's reductions add in another
    order on more (surrogate.threads), and with torch's deterministic algorithms, so that an op
    without a deterministic kernel fails instead of changing bits from run to run.
    """
    device = resolve_device(config.device)
    if device.type != "cpu":
        return _fit(x_train, y_train, x_validation, y_validation, config, device, progress)
    deterministic = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        with fixed_threads():
            return _fit(x_train, y_train, x_validation, y_validation, config, device, g_train, progress)
    finally:
        torch.use_deterministic_algorithms(deterministic)


def _fit(x_train: ArrayLike, y_train: ArrayLike, x_validation: ArrayLike, y_validation: ArrayLike,
         config: TrainConfig, device: torch.device, g_train: ArrayLike | None,
         progress: Callable[[int], None] | None) -> tuple[MLPEnsemble, TrainHistory]:  # fmt: skip
    """fit_ensemble's training on ``device``, under the thread settings its caller chose."""
    arrays = [np.asarray(a, dtype=np.float32) for a in (x_train, y_train, x_validation, y_validation)]
    for name, array in zip(("x_train", "y_train", "x_validation", "y_validation"), arrays, strict=True):
        if array.ndim != 2 or not np.all(np.isfinite(array)):
            raise ValueError(f"{name} must be a finite 2-D array; got shape {array.shape}")
    xt, yt, xv, yv = (torch.from_numpy(a).to(device) for a in arrays)
    if len(xt) != len(yt) or len(xv) != len(yv) or len(xv) == 0:
        raise ValueError(f"rows: x_train {len(xt)}, y_train {len(yt)}, x_validation {len(xv)}, y_validation {len(yv)}")
    sobolev = g_train is not None and config.gradient_weight > 0
    if sobolev:
        g = np.asarray(g_train, dtype=np.float32)
        if g.shape != (*arrays[1].shape, arrays[0].shape[1]):
            raise ValueError(f"g_train has shape {g.shape}; expected (rows, outputs, inputs) = "
                             f"{(*arrays[1].shape, arrays[0].shape[1])}")  # fmt: skip
        known = torch.from_numpy(np.isfinite(g)).to(device)
        gt = torch.from_numpy(np.nan_to_num(g)).to(device)
    shape = EnsembleConfig(xt.shape[1], yt.shape[1], config.members, config.width, config.depth)
    model = MLPEnsemble(shape, seed=config.seed).to(device)
    optimiser = _optimiser(model, config)
    # Halving the step on a plateau lets the last epochs refine the mean instead of jittering
    # around it (median test error -10 % on the synthetic problem at 1000 rows).
    schedule = torch.optim.lr_scheduler.ReduceLROnPlateau(optimiser, factor=0.5, patience=max(config.patience // 4, 1))
    generator = torch.Generator().manual_seed(config.seed + 1)
    rows = len(xt)
    batch = batch_rows(config.batch_size, rows)
    history = TrainHistory()
    best_loss, best_state, stale = float("inf"), copy.deepcopy(model.state_dict()), 0
    for epoch in range(config.max_epochs):
        model.train()
        order = torch.stack([torch.randperm(rows, generator=generator) for _ in range(config.members)]).to(device)
        total = 0.0
        for start in range(0, rows - batch + 1, batch):
            index = order[:, start : start + batch]
            if sobolev:
                mean, log_var, gradient = model.forward_with_gradient(xt[index])
                loss = _member_nll(mean, log_var, yt[index]) + config.gradient_weight * _member_gradient_error(
                    gradient, gt[index], known[index], log_var
                )
            else:
                mean, log_var = model(xt[index])
                loss = _member_nll(mean, log_var, yt[index])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) / config.members
        history.train_nll.append(total / (rows // batch))
        model.eval()
        with torch.no_grad():
            mean, log_var = model(xv)
            history.validation_nll.append(float(_member_nll(mean, log_var, yv)) / config.members)
            validation = float(torch.sqrt(torch.mean((mean.mean(dim=0) - yv) ** 2)))
        history.validation_rmse.append(validation)
        schedule.step(validation)
        if progress is not None:
            progress(1)
        if validation < best_loss:
            best_loss, best_state, stale = validation, copy.deepcopy(model.state_dict()), 0
            history.best_epoch = epoch
        else:
            stale += 1
            if stale >= config.patience:
                if progress is not None:
                    progress(config.max_epochs - epoch - 1)
                break
    model.load_state_dict(best_state)
    return model.cpu(), history


# Folds of the cross-validated ensemble: each member leaves one of them out, so each learns from
# 80 % of the rows (a bootstrap resample holds 63 % of them, unique) and each row is left out by
# members // CV_FOLDS members.
CV_FOLDS = 5


@dataclass(frozen=True)
class CVFit:
    """What :func:`fit_cv_ensemble` measured: the epochs it ran and the best one (lowest
    cross-validated RMSE of the member means on the rows they left out, standardised units), and
    that RMSE."""

    epochs: int
    best_epoch: int
    held_out_rmse: float


def fit_cv_ensemble(x: ArrayLike, y: ArrayLike, config: TrainConfig, *, initial: MLPEnsemble | None = None,
                    folds: ArrayLike | None = None) -> tuple[MLPEnsemble, CVFit]:  # fmt: skip
    """Ensemble trained on every row by cross-validation, for scaled inputs x (n, d) and
    standardised outputs y (n, k); returns it on the CPU and its fit.

    For a small, growing set of deterministic solver runs (the optimisation loop): no row is held
    out of the ensemble, yet each member leaves out one of CV_FOLDS folds of the rows (member m
    fold m mod CV_FOLDS; ``folds`` (n,) the fold of each row, in 0 .. CV_FOLDS - 1, default a
    seeded permutation), and the rows a member left out stop the
    training (the epoch of lowest held-out RMSE over all members is kept). The members fit their
    means by least squares, full batch; their variance heads are not trained, since a
    deterministic solver has no noise to learn and the model's uncertainty is the members'
    disagreement. Its calibration is the caller's: the members that left a row out share their
    training rows, so their spread there is not the spread of the whole ensemble at a new design
    (measured on 60 synthetic rows: it made the whole ensemble's spread 72 times too wide).
    ``initial``, an ensemble of the
    same shape (the previous round's), is the starting point instead of fresh weights: a grown set
    of rows is then fitted in fewer epochs; keep each row's fold from fit to fit then, or a member
    is stopped on rows its starting weights were fitted to. Deterministic for a seed
    (``config.seed``).
    """
    arrays = [np.asarray(a, dtype=np.float32) for a in (x, y)]
    for name, array in zip(("x", "y"), arrays, strict=True):
        if array.ndim != 2 or not np.all(np.isfinite(array)):
            raise ValueError(f"{name} must be a finite 2-D array; got shape {array.shape}")
    if len(arrays[0]) != len(arrays[1]) or len(arrays[0]) < 2:
        raise ValueError(f"rows: x {len(arrays[0])}, y {len(arrays[1])}; expected equal and >= 2")
    deterministic = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        with fixed_threads():
            return _fit_cv(*arrays, config, initial, folds)
    finally:
        torch.use_deterministic_algorithms(deterministic)


def _fit_cv(x: NDArray, y: NDArray, config: TrainConfig, initial: MLPEnsemble | None, folds: ArrayLike | None
            ) -> tuple[MLPEnsemble, CVFit]:  # fmt: skip
    rows = len(x)
    shape = EnsembleConfig(x.shape[1], y.shape[1], config.members, config.width, config.depth)
    model = MLPEnsemble(shape, seed=config.seed)
    if initial is not None:
        if initial.config != shape:
            raise ValueError(f"initial has the shape {initial.config}; expected {shape}")
        model.load_state_dict(initial.cpu_state())
    if folds is None:
        fold = np.empty(rows, int)
        fold[np.random.default_rng(config.seed).permutation(rows)] = np.arange(rows) % CV_FOLDS
    else:
        fold = np.asarray(folds)
        if fold.shape != (rows,) or not np.all((fold >= 0) & (fold < CV_FOLDS)):
            raise ValueError(f"folds must be {rows} integers in 0 .. {CV_FOLDS - 1}")
    held = np.stack([fold == m % CV_FOLDS for m in range(config.members)])  # (members, rows)
    # A fold of every row (a handful of rows) would leave its members nothing to learn: they then
    # hold nothing out.
    held[held.all(axis=1)] = False
    seen = ~held
    weight = torch.from_numpy((seen / seen.sum(axis=1, keepdims=True)).astype(np.float32))[:, :, None]
    left_out = torch.from_numpy(held.astype(np.float32))[:, :, None]
    held_total = float(left_out.sum()) * y.shape[1]
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    optimiser = _optimiser(model, config)
    schedule = torch.optim.lr_scheduler.ReduceLROnPlateau(optimiser, factor=0.5, patience=max(config.patience // 4, 1))
    best_loss, best_state, best_epoch, stale, epoch = float("inf"), model.cpu_state(), -1, 0, 0
    for epoch in range(config.max_epochs):
        mean, _ = model(xt)
        squared = (mean - yt) ** 2
        loss = (weight * squared).sum(dim=1).mean(dim=1).sum()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        # With nothing held out (a handful of rows in one fold), the training loss is all there is.
        watched = float((left_out * squared.detach()).sum()) / held_total if held_total else float(loss)
        schedule.step(watched)
        if watched < best_loss:
            best_loss, best_state, best_epoch, stale = watched, model.cpu_state(), epoch, 0
        else:
            stale += 1
            if stale >= config.patience:
                break
    model.load_state_dict(best_state)
    return model, CVFit(epoch + 1, best_epoch, float(np.sqrt(best_loss)))


def predict(model: MLPEnsemble, x: ArrayLike, device: str = "cpu") -> tuple[NDArray, NDArray]:
    """Mixture mean and standard deviation (n, k), standardised units, at scaled inputs x (n, d).

    Runs on ``device`` (the model is moved there, as torch's Module.to does, in place).
    """
    target = resolve_device(device)
    model = model.to(target)
    mean, std = model.predict(torch.as_tensor(np.asarray(x, dtype=np.float32), device=target))
    return mean.cpu().double().numpy(), std.cpu().double().numpy()


def interval_coverage(standardised_error: ArrayLike, levels: int = 101) -> tuple[NDArray, NDArray]:
    """The expected probabilities (levels,) evenly in [0, 1] and the observed fraction (..., levels)
    of the absolute standardised errors |y - mu| / sigma (..., n) inside each one's central
    Gaussian interval, |z| <= sqrt(2) erfinv(p): the coverage curve of a Gaussian prediction.

    By counting in the sorted errors (NaN sorts last and is inside no interval), not by comparing
    every error with every level: the calibration searches 241 factors per output, and the
    comparisons held 241 x 101 x n booleans per output."""
    from scipy.special import erfinv

    error = np.asarray(standardised_error, dtype=float)
    expected = np.linspace(0.0, 1.0, levels)
    half_width = math.sqrt(2.0) * erfinv(expected)
    rows = np.sort(error.reshape(-1, error.shape[-1]), axis=-1)
    inside = np.array([np.searchsorted(row, half_width, side="right") for row in rows])
    observed = inside.reshape(*error.shape[:-1], levels) / error.shape[-1]
    return expected, observed


def miscalibration_areas(standardised_error: ArrayLike, levels: int = 101) -> NDArray:
    """The miscalibration area (...) of absolute standardised errors (..., n): the mean |observed -
    expected| over :func:`interval_coverage`'s curve (trapezoidal area between it and the
    diagonal); 0 for perfect calibration, at most 0.5."""
    expected, observed = interval_coverage(standardised_error, levels)
    return np.trapezoid(np.abs(observed - expected), expected, axis=-1)


# The factors calibrate_sigma_to_coverage tries, times the maximum-likelihood one: 2^(k/80) from a
# quarter to twice, 0.87 % apart, 1 among them (so that its pick is never worse on the split than
# the likelihood's); wider than the shifts measured (0.77 to 1.0 on the 10 000-design dataset).
COVERAGE_FACTORS = 2.0 ** (np.arange(-160, 81) / 80)


def calibrate_sigma_to_coverage(mean: ArrayLike, std: ArrayLike, target: ArrayLike) -> NDArray:
    """Scale factor (k,) per output for the predicted std: the one whose intervals cover the
    calibration split's values as a Gaussian's would at every level (the least miscalibration
    area, :func:`miscalibration_areas`),
    among COVERAGE_FACTORS times :func:`calibrate_sigma`'s; the nearest to it where several tie.

    The likelihood's factor is the RMS standardised error, which a few large errors pull up where
    the errors have heavier tails than a Gaussian: the 10 000-design model's moft_min_lower then
    covered 0.80 of the test designs at 1 sigma (issue 32). The intervals a user reads are the
    coverage's. All arrays (n, k), in the same units.
    """
    likelihood = calibrate_sigma(mean, std, target)
    error = np.abs(np.asarray(target, dtype=float) - np.asarray(mean, dtype=float)) / np.asarray(std, dtype=float)
    scale = np.empty_like(likelihood)
    for k in range(error.shape[1]):
        if not likelihood[k] > 0:  # every error zero: nothing to widen or narrow
            scale[k] = likelihood[k]
            continue
        factors = likelihood[k] * COVERAGE_FACTORS
        area = miscalibration_areas(error[None, :, k] / factors[:, None])
        nearest = np.lexsort((np.abs(np.log(COVERAGE_FACTORS)), area))[0]
        scale[k] = factors[nearest]
    return scale


def calibrate_sigma(mean: ArrayLike, std: ArrayLike, target: ArrayLike) -> NDArray:
    """Scale factor (k,) per output for the predicted std, fitted by maximum likelihood on a calibration split.

    For a Gaussian with std s * sigma the likelihood is maximal at s^2 = mean(((y - mu) / sigma)^2);
    all arrays (n, k), in the same units.
    """
    mean, std, target = (np.asarray(a, dtype=float) for a in (mean, std, target))
    if mean.shape != std.shape or mean.shape != target.shape or mean.ndim != 2 or len(mean) == 0:
        raise ValueError(f"shapes mean {mean.shape}, std {std.shape}, target {target.shape}: expected equal (n, k)")
    if np.any(std <= 0):
        raise ValueError("std must be positive")
    return np.sqrt(np.mean(((target - mean) / std) ** 2, axis=0))
