"""A scalar ensemble trained on every solver run by cross-validation: the optimisation loop's model.

The loop (pipelines.optimization.loop) refits its model after every batch of a few solver runs. The full
:class:`surrogate.predictor.Surrogate` is the wrong tool there: it holds rows out for early stopping,
calibration and test (60 % of a few dozen runs would train it), learns curves the loop never reads,
and is trained from scratch under MLflow. A :class:`ScalarEnsemble` learns only the scalars the
loop asks for, from every usable row, each member on four fifths of them, the rows it left out
stopping it (surrogate.ensemble_training.fit_cv_ensemble), and each refit starts from the previous weights.
Its members are what Thompson sampling draws from: ``member_means`` gives each member's
prediction with the members' spread around their mean scaled by ``spread_scale``, which the loop
calibrates on its own record: the previous models' predictions of the designs it then solved
(:func:`calibrated_scale`).
"""

from __future__ import annotations

import io
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dataset.design_space import DesignSpace
from surrogate.features import InputScaler, OutputTransform
from surrogate.predictor import EnsembleWeights, Prediction

__all__ = ["ScalarEnsemble", "calibrated_scale", "checked_spread_scale", "fit_scalar_ensemble", "usable_rows"]

_WEIGHTS, _META = "scalar_ensemble.npz", "scalar_ensemble.json"


@dataclass(frozen=True, eq=False)
class ScalarEnsemble:
    """Scalars ``transform.names`` predicted at designs of ``space`` [the variables' units] by the
    members of ``ensemble``; ``spread_scale`` (k,) widens (or narrows) the members' spread about
    their mean to its calibration (:func:`calibrated_scale`); ``info`` what the fit measured."""

    space: DesignSpace
    transform: OutputTransform
    ensemble: EnsembleWeights
    spread_scale: NDArray
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def scalar_names(self) -> tuple[str, ...]:
        return self.transform.names

    @property
    def members(self) -> int:
        return self.ensemble.members

    def _standardised(self, values: ArrayLike) -> tuple[NDArray, NDArray]:
        """Member means with the calibrated spread (members, n, k) and their mean (n, k), standardised."""
        z = self.ensemble.member_means(InputScaler(self.space).transform(values))
        centre = z.mean(axis=0)
        return centre + self.spread_scale * (z - centre), centre

    def member_means(self, values: ArrayLike, member: int | None = None) -> NDArray:
        """Each member's prediction (members, n, k) [the outputs' units] at designs (n, d), or
        member ``member``'s alone (n, k)."""
        z, _ = self._standardised(values)
        if member is not None:
            return self.transform.inverse(z[member])
        return np.stack([self.transform.inverse(m) for m in z])

    def predict(self, values: ArrayLike) -> Prediction:
        """Mean and standard deviation of the members' predictions (calibrated), name -> (n,)."""
        z, centre = self._standardised(values)
        mean = self.transform.inverse(centre)
        std = self.transform.inverse_std(centre, z.std(axis=0))
        names = self.scalar_names
        return Prediction({n: mean[:, k] for k, n in enumerate(names)}, {n: std[:, k] for k, n in enumerate(names)})

    def save(self, directory: str | Path) -> Path:
        """Write into ``directory`` (created), each file atomically: weights .npz, the rest JSON."""
        from hifi_solver.files import write_atomic

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        buffer = io.BytesIO()
        np.savez(buffer, **{f"weights.{k}": w for k, w in enumerate(self.ensemble.weights)},
                 **{f"biases.{k}": b for k, b in enumerate(self.ensemble.biases)})  # fmt: skip
        write_atomic(directory / _WEIGHTS, buffer.getvalue())
        meta = {"space": self.space.to_dict(), "transform": self.transform.to_dict(),
                "layers": len(self.ensemble.weights), "spread_scale": self.spread_scale.tolist(),
                "info": self.info}  # fmt: skip
        write_atomic(directory / _META, json.dumps(meta))
        return directory

    @staticmethod
    def saved_in(directory: str | Path) -> bool:
        """Whether ``directory`` holds a model of this kind (:meth:`save`)."""
        return (Path(directory) / _META).is_file()

    @classmethod
    def load(cls, directory: str | Path) -> ScalarEnsemble:
        directory = Path(directory)
        meta = json.loads((directory / _META).read_text())
        with np.load(directory / _WEIGHTS) as arrays:
            layers = range(meta["layers"])
            weights = EnsembleWeights(tuple(arrays[f"weights.{k}"] for k in layers),
                                      tuple(arrays[f"biases.{k}"] for k in layers))  # fmt: skip
        transform = OutputTransform.from_dict(meta["transform"])
        return cls(DesignSpace.from_dict(meta["space"]), transform, weights, np.asarray(meta["spread_scale"]),
                   meta["info"])  # fmt: skip


def usable_rows(designs: Any, names: Sequence[str]) -> Any:
    """The rows of a loaded dataset's designs a model learns from: solved, converged, every output
    in ``names`` finite."""
    ok = (designs["status"] == "ok") & (designs["converged"] == 1)
    for name in names:
        ok &= np.isfinite(designs[name].to_numpy(dtype=float))
    return designs[ok]


def checked_spread_scale(spread_scale: ArrayLike | None, outputs: int) -> NDArray:
    """A model's ``spread_scale`` (outputs,): 1 where None, else positive finite numbers or a ValueError."""
    scale = np.ones(outputs) if spread_scale is None else np.asarray(spread_scale, dtype=float)
    if scale.shape != (outputs,) or not np.all(np.isfinite(scale) & (scale > 0)):
        raise ValueError(f"spread_scale = {scale.tolist()} is not allowed: expected {outputs} positive numbers")
    return scale


def calibrated_scale(mean: ArrayLike, spread: ArrayLike, truth: ArrayLike) -> NDArray:
    """Spread scale (k,) from predictions made before the truth was known: ``mean`` and the
    members' raw (unscaled) ``spread`` (n, k) [the outputs' units] of n designs, and their solver
    values ``truth`` (n, k). The maximum-likelihood factor (surrogate.ensemble_training.calibrate_sigma) per
    output over its finite rows, 1 for an output with fewer than two."""
    from surrogate.ensemble_training import calibrate_sigma

    mean, spread, truth = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (mean, spread, truth))
    scale = np.ones(mean.shape[1])
    for k in range(mean.shape[1]):
        ok = np.isfinite(mean[:, k]) & np.isfinite(truth[:, k]) & (spread[:, k] > 0)
        if ok.sum() >= 2:
            scale[k] = calibrate_sigma(mean[ok, k : k + 1], spread[ok, k : k + 1], truth[ok, k : k + 1])[0]
    return scale


def fit_scalar_ensemble(designs: Any, space: DesignSpace, names: Sequence[str], *, config: Any = None,
                        previous: ScalarEnsemble | None = None, spread_scale: ArrayLike | None = None
                        ) -> ScalarEnsemble:  # fmt: skip
    """Fit on every usable row of ``designs`` (a loaded dataset's designs) the outputs ``names``.

    ``config`` a surrogate.ensemble_training.TrainConfig (default: its defaults); ``previous`` an ensemble of the
    same space, outputs and shape whose weights start the fit; ``spread_scale`` (k,) its
    calibration (default 1: the members' raw spread). The output transform (log or identity,
    standardisation) is refitted on the rows each time, so that a refit sees the outputs' current
    range; the previous weights then start from a slightly shifted target, which a few epochs absorb.
    """
    from surrogate.ensemble_training import CV_FOLDS, TrainConfig, fit_cv_ensemble
    from surrogate.model import EnsembleConfig, MLPEnsemble

    config = config or TrainConfig()
    rows = usable_rows(designs, names)
    if len(rows) < 2:
        raise ValueError(f"{len(rows)} usable row(s) for {', '.join(names)}: the ensemble needs at least 2")
    values = rows[list(space.paths)].to_numpy(dtype=float)
    outputs = rows[list(names)].to_numpy(dtype=float)
    transform = OutputTransform.fit(outputs, names)
    initial = None
    if previous is not None:
        if previous.scalar_names != tuple(names) or previous.space.paths != space.paths:
            raise ValueError("previous predicts other outputs or another space; expected the same")
        shape = EnsembleConfig(space.dimension, len(names), config.members, config.width, config.depth)
        initial = MLPEnsemble(shape)
        state = {f"weights.{k}": w for k, w in enumerate(previous.ensemble.weights)}
        state |= {f"biases.{k}": b for k, b in enumerate(previous.ensemble.biases)}
        import torch

        initial.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in state.items()})
    # A row's fold follows from its id, so that it stays in its fold from one refit to the next.
    folds = np.array([int(key[:8], 16) % CV_FOLDS for key in rows["id"]])
    model, fit = fit_cv_ensemble(InputScaler(space).transform(values), transform.transform(outputs), config,
                                 initial=initial, folds=folds)  # fmt: skip
    scale = checked_spread_scale(spread_scale, len(names))
    info = {"rows": len(rows), "epochs": fit.epochs, "best_epoch": fit.best_epoch, "held_out_rmse": fit.held_out_rmse,
            "spread_scale": scale.tolist()}  # fmt: skip
    return ScalarEnsemble(space, transform, EnsembleWeights.from_module(model), scale, info)
