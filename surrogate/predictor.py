"""The trained surrogate: design values in, scalars and curves with standard deviations out.

A :class:`Surrogate` holds everything a prediction needs (the design space's input scaling, the
output transforms, the curve codecs, the two ensembles with their calibrated sigma scales and
the training inputs for the distance check), so that a saved one answers queries with no
dataset at hand. Scalars and curves have separate ensembles: the scalars are what the optimiser
queries by the hundred thousand, and a curve head would multiply the cost of every such query.

Inference is numpy (:class:`EnsembleWeights`): a query then needs no torch, whose import alone
costs a command-line query seconds; training stays in torch (surrogate.ensemble_training), and a test holds
the two forward passes equal.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dataset.design_space import DesignSpace
from surrogate.features import CurveCompression, InputScaler, OutputTransform
from surrogate.threads import one_blas_thread

__all__ = [
    "DirectCurves",
    "DomainCheck",
    "EnsembleWeights",
    "Prediction",
    "Surrogate",
    "nearest_distance",
]

# A query is "far from the training data" when its nearest training design is farther (in scaled
# inputs, [-1, 1] per variable) than this quantile of the training designs' own nearest-neighbour
# distances: then fewer than 1 % of the training designs are as isolated as the query.
FAR_QUANTILE = 0.99

_STATE = "ensembles.npz"
_BLOCK = 4096
_META = "surrogate.json"
# 3: the training inputs in the binary file (2 kept them in the JSON; still read).
_FORMAT = 3
_READABLE_FORMATS = (2, 3)

# The log-variance head is squashed into [LOG_VAR_MIN, LOG_VAR_MAX] (standardised units) so that
# early, wild predictions cannot drive the NLL to -inf (variance -> 0) or flatten its gradient.
# exp(-13.8) ~ (1e-3)^2: a member may claim 0.1 % of a standard deviation, far below any noise here.
# Defined here, where inference lives, and used by the torch module (surrogate.model) too.
LOG_VAR_MIN, LOG_VAR_MAX = -13.8, 4.0


@dataclass(frozen=True, eq=False)
class EnsembleWeights:
    """The weights of an MLP ensemble (surrogate.model.MLPEnsemble) as float32 arrays:
    ``weights[k]`` (members, fan_in, fan_out) and ``biases[k]`` (members, 1, fan_out) per layer."""

    weights: tuple[NDArray, ...]
    biases: tuple[NDArray, ...]

    @classmethod
    def from_module(cls, module: Any) -> EnsembleWeights:
        state = module.cpu_state()
        layers = len(module.weights)
        return cls(tuple(state[f"weights.{k}"].numpy() for k in range(layers)),
                   tuple(state[f"biases.{k}"].numpy() for k in range(layers)))  # fmt: skip

    @property
    def members(self) -> int:
        return self.weights[0].shape[0]

    @property
    def outputs(self) -> int:
        return self.weights[-1].shape[2] // 2

    def predict(self, x: NDArray) -> tuple[NDArray, NDArray]:
        """Mixture mean and std (n, outputs), standardised units, at scaled inputs x (n, inputs);
        the members' mean variance (aleatoric) plus the variance of their means (epistemic)."""
        x = np.asarray(x, dtype=np.float32)
        # Blocks of rows keep the (members, rows, width) activations in cache: 3x the designs per
        # second of one pass over 1e5 rows (benchmarks/bench_surrogate.py). One BLAS thread: on
        # more, the products of a few hundred rows come out with other last bits (surrogate.threads).
        with one_blas_thread():
            parts = [self._forward(x[start : start + _BLOCK]) for start in range(0, max(len(x), 1), _BLOCK)]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    def member_means(self, x: NDArray) -> NDArray:
        """Each member's mean (members, n, outputs), standardised units, at scaled inputs x (n, inputs)."""
        x = np.asarray(x, dtype=np.float32)
        with one_blas_thread():
            parts = [self._members(x[start : start + _BLOCK])[0] for start in range(0, max(len(x), 1), _BLOCK)]
        return np.concatenate(parts, axis=1).astype(np.float64)

    def _members(self, x: NDArray) -> tuple[NDArray, NDArray]:
        """Per member mean and log-variance (members, n, outputs), float32."""
        h = x[None, :, :]
        last = len(self.weights) - 1
        for k, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = h @ weight + bias
            if k < last:
                h = h * (0.5 + 0.5 * np.tanh(0.5 * h))  # SiLU, h sigmoid(h), by the cheaper tanh
        mean, raw = h[..., : self.outputs], h[..., self.outputs :]
        return mean, LOG_VAR_MIN + (LOG_VAR_MAX - LOG_VAR_MIN) * (0.5 + 0.5 * np.tanh(0.5 * raw))

    def _forward(self, x: NDArray) -> tuple[NDArray, NDArray]:
        mean, log_var = self._members(x)
        variance = np.exp(log_var).mean(axis=0) + mean.var(axis=0)
        return mean.mean(axis=0).astype(np.float64), np.sqrt(variance).astype(np.float64)


@dataclass(frozen=True)
class DirectCurves:
    """The identity "compression": every point of the curves (n, p) standardised on its own.

    ``mean`` and ``scale`` (p,) are the fitted rows' per-point mean and standard deviation
    (floored, so a point where every curve agrees does not divide by zero).
    """

    mean: NDArray
    scale: NDArray
    retained_variance: float = 1.0
    reconstruction_rmse: float = 0.0

    @classmethod
    def fit(cls, curves: ArrayLike) -> DirectCurves:
        from surrogate.features import fill_gaps

        curves = fill_gaps(curves)
        scale = curves.std(axis=0)
        return cls(curves.mean(axis=0), np.maximum(scale, 1e-9 * max(float(scale.max()), 1e-300)))

    @property
    def n_components(self) -> int:
        return self.mean.shape[0]

    def encode(self, curves: ArrayLike) -> NDArray:
        from surrogate.features import fill_gaps

        return (fill_gaps(curves) - self.mean) / self.scale

    def decode(self, coefficients: ArrayLike) -> NDArray:
        return np.atleast_2d(coefficients) * self.scale + self.mean

    def point_std(self, coefficient_std: ArrayLike) -> NDArray:
        """Std (n, p) of the points from the std (n, p) of their standardised values."""
        return np.atleast_2d(coefficient_std) * self.scale


@dataclass(frozen=True)
class Prediction:
    """Means and standard deviations in physical units: ``mean``/``std`` name -> (n,) for the
    scalars, ``curve_mean``/``curve_std`` name -> (n, p) on ``crank_angle_deg`` (p,) (empty when
    curves were not asked for)."""

    mean: dict[str, NDArray]
    std: dict[str, NDArray]
    curve_mean: dict[str, NDArray] = field(default_factory=dict)
    curve_std: dict[str, NDArray] = field(default_factory=dict)
    crank_angle_deg: NDArray | None = None


@dataclass(frozen=True)
class DomainCheck:
    """Of n query designs: ``outside`` (n,) bool, some value outside its variable's bounds (with
    ``violations``, one message per offending value), ``distance`` (n,) to the nearest training
    design in scaled inputs, ``far`` (n,) bool, distance above ``threshold``."""

    outside: NDArray
    violations: tuple[str, ...]
    distance: NDArray
    far: NDArray
    threshold: float


@dataclass(frozen=True, eq=False)
class Surrogate:
    """A trained surrogate over ``space`` (its variables are the inputs, in their units)."""

    space: DesignSpace
    scalar_transform: OutputTransform
    scalar_ensemble: EnsembleWeights
    scalar_sigma_scale: NDArray  # (k,) calibration factors, standardised units
    curve_names: tuple[str, ...]
    curve_codecs: tuple[Any, ...]  # CurveCompression or DirectCurves, one per curve
    curve_transform: OutputTransform  # of the concatenated codes
    curve_ensemble: EnsembleWeights
    curve_sigma_scale: NDArray
    crank_angle_deg: NDArray  # (p,)
    training_inputs: NDArray  # (n_train, d) scaled
    far_threshold: float
    info: Mapping[str, Any] = field(default_factory=dict)  # provenance: dataset digest, solver version, metrics

    @property
    def scalar_names(self) -> tuple[str, ...]:
        return self.scalar_transform.names

    @property
    def curve_mode(self) -> str:
        return "direct" if isinstance(self.curve_codecs[0], DirectCurves) else "pca"

    # -- queries ---------------------------------------------------------------------------------

    def design_matrix(self, designs: Mapping[str, ArrayLike] | Any) -> NDArray:
        """Values (n, d) in the space's variable order from a mapping path -> values (or a DataFrame).

        Every variable must be given, and nothing else; values must be finite numbers.
        """
        given = list(designs.keys()) if hasattr(designs, "keys") else list(designs)
        unknown = [name for name in given if name not in self.space.paths]
        missing = [path for path in self.space.paths if path not in given]
        if unknown:
            raise ValueError(
                f"unknown design variable(s) {', '.join(map(repr, unknown))}; "
                f"expected the variables {', '.join(self.space.paths)}"
            )
        if missing:
            raise ValueError(f"missing design variable(s) {', '.join(missing)}: every variable of the space is needed")
        columns = []
        for path in self.space.paths:
            try:
                column = np.atleast_1d(np.asarray(designs[path], dtype=float))
            except (TypeError, ValueError):
                raise ValueError(f"{path} = {designs[path]!r} is not allowed: expected a number") from None
            if not np.all(np.isfinite(column)):
                bad = float(column[~np.isfinite(column)][0])
                raise ValueError(f"{path} = {bad!r} is not allowed: expected a finite number")
            columns.append(column)
        if len({c.shape for c in columns}) != 1:
            raise ValueError("design variables must all have the same number of values")
        return np.column_stack(columns)

    def predict(self, values: ArrayLike, *, curves: bool = False) -> Prediction:
        """Prediction at design values (n, d) [the variables' units]."""
        x = InputScaler(self.space).transform(values)
        z_mean, z_std = self.scalar_ensemble.predict(x)
        z_std = z_std * self.scalar_sigma_scale
        mean = self.scalar_transform.inverse(z_mean)
        std = self.scalar_transform.inverse_std(z_mean, z_std)
        names = self.scalar_names
        prediction = Prediction(
            {n: mean[:, k] for k, n in enumerate(names)}, {n: std[:, k] for k, n in enumerate(names)}
        )
        if not curves:
            return prediction
        c_mean, c_std = self.curve_ensemble.predict(x)
        c_std = c_std * self.curve_sigma_scale
        code_mean = self.curve_transform.inverse(c_mean)
        code_std = self.curve_transform.inverse_std(c_mean, c_std)
        start = 0
        with one_blas_thread():  # decoding is a matrix product too (surrogate.threads)
            for name, codec in zip(self.curve_names, self.curve_codecs, strict=True):
                stop = start + codec.n_components
                prediction.curve_mean[name] = codec.decode(code_mean[:, start:stop])
                prediction.curve_std[name] = codec.point_std(code_std[:, start:stop])
                start = stop
        return Prediction(prediction.mean, prediction.std, prediction.curve_mean, prediction.curve_std,
                          self.crank_angle_deg)  # fmt: skip

    def check_domain(self, values: ArrayLike) -> DomainCheck:
        """Box check against the space's bounds and nearest-neighbour distance to the training designs."""
        values = np.atleast_2d(np.asarray(values, dtype=float))
        violations = []
        outside = np.zeros(len(values), bool)
        for k, variable in enumerate(self.space.variables):
            bad = (values[:, k] < variable.low) | (values[:, k] > variable.high)
            outside |= bad
            for row in np.flatnonzero(bad):
                violations.append(
                    f"design {row}: {variable.path} = {values[row, k]:.6g} is outside the design space "
                    f"[{variable.low:.6g}, {variable.high:.6g}] {variable.unit}"
                )
        distance = nearest_distance(InputScaler(self.space).transform(values), self.training_inputs)
        return DomainCheck(outside, tuple(violations), distance, distance > self.far_threshold, self.far_threshold)

    # -- persistence -----------------------------------------------------------------------------

    def save(self, directory: str | Path) -> Path:
        """Write the surrogate into ``directory`` (created): weights as .npz, the rest as JSON."""
        import io

        from hifi_solver.files import write_atomic

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        arrays = {}
        for name in ("scalar_ensemble", "curve_ensemble"):
            ensemble = getattr(self, name)
            arrays |= {f"{name}.weights.{k}": w for k, w in enumerate(ensemble.weights)}
            arrays |= {f"{name}.biases.{k}": b for k, b in enumerate(ensemble.biases)}
        # In the binary file, not the JSON: a 10 000-design model's ~6000 training inputs were 1.3 MB
        # of JSON text, whose parsing every `tlocr query` paid.
        arrays["training_inputs"] = self.training_inputs
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        write_atomic(directory / _STATE, buffer.getvalue())
        meta = {
            "format": _FORMAT,
            "space": self.space.to_dict(),
            "scalar_transform": self.scalar_transform.to_dict(),
            "scalar_layers": len(self.scalar_ensemble.weights),
            "scalar_sigma_scale": self.scalar_sigma_scale.tolist(),
            "curve_names": list(self.curve_names),
            "curve_codecs": [_codec_dict(c) for c in self.curve_codecs],
            "curve_transform": self.curve_transform.to_dict(),
            "curve_layers": len(self.curve_ensemble.weights),
            "curve_sigma_scale": self.curve_sigma_scale.tolist(),
            "crank_angle_deg": self.crank_angle_deg.tolist(),
            "far_threshold": self.far_threshold,
            "info": dict(self.info),
        }
        write_atomic(directory / _META, json.dumps(meta))
        return directory

    @classmethod
    def load(cls, directory: str | Path) -> Surrogate:
        """A surrogate saved by :meth:`save` (model files are code: load only trusted ones)."""
        directory = Path(directory)
        try:
            meta = json.loads((directory / _META).read_text())
        except FileNotFoundError:
            raise ValueError(f"{str(directory)!r} holds no surrogate (no {_META})") from None
        if meta.get("format") not in _READABLE_FORMATS:
            raise ValueError(f"{str(directory)!r} holds a surrogate of format {meta.get('format')!r}; expected one "
                             f"of {list(_READABLE_FORMATS)}")  # fmt: skip
        ensembles = {}
        with np.load(directory / _STATE) as arrays:
            # format 2 kept them in the JSON
            training_inputs = arrays["training_inputs"] if meta["format"] >= 3 else np.asarray(meta["training_inputs"])
            for name in ("scalar_ensemble", "curve_ensemble"):
                layers = range(meta[name.replace("ensemble", "layers")])
                ensembles[name] = EnsembleWeights(tuple(arrays[f"{name}.weights.{k}"] for k in layers),
                                                  tuple(arrays[f"{name}.biases.{k}"] for k in layers))  # fmt: skip
        return cls(
            space=DesignSpace.from_dict(meta["space"]),
            scalar_transform=OutputTransform.from_dict(meta["scalar_transform"]),
            scalar_ensemble=ensembles["scalar_ensemble"],
            scalar_sigma_scale=np.asarray(meta["scalar_sigma_scale"]),
            curve_names=tuple(meta["curve_names"]),
            curve_codecs=tuple(_codec_from_dict(c) for c in meta["curve_codecs"]),
            curve_transform=OutputTransform.from_dict(meta["curve_transform"]),
            curve_ensemble=ensembles["curve_ensemble"],
            curve_sigma_scale=np.asarray(meta["curve_sigma_scale"]),
            crank_angle_deg=np.asarray(meta["crank_angle_deg"]),
            training_inputs=training_inputs,
            far_threshold=float(meta["far_threshold"]),
            info=meta["info"],
        )


# Rows of queries a brute-force distance block takes at once: blocks of at most ~4e6 numbers.
_DISTANCE_BLOCK_VALUES = 4_000_000


def nearest_distance(points: ArrayLike, training_inputs: ArrayLike) -> NDArray:
    """The Euclidean distance (m,) of each of ``points`` (m, d) to its nearest of ``training_inputs`` (n, d).

    Brute force in blocks, not a KD-tree: a query holds a few designs against about a thousand
    training designs, and scipy.spatial alone would cost a command-line query a third of a second
    to import (issue 21).
    """
    points, training = np.atleast_2d(np.asarray(points, float)), np.asarray(training_inputs, float)
    rows = max(1, _DISTANCE_BLOCK_VALUES // max(training.size, 1))
    nearest = np.empty(len(points))
    for start in range(0, len(points), rows):
        block = points[start : start + rows]
        squared = ((block[:, None, :] - training[None, :, :]) ** 2).sum(axis=2)
        nearest[start : start + rows] = np.sqrt(squared.min(axis=1))
    return nearest


def far_threshold(training_inputs: NDArray) -> float:
    """The FAR_QUANTILE of the training designs' nearest-neighbour distances (scaled inputs)."""
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(training_inputs).query(training_inputs, k=2)
    return float(np.quantile(distance[:, 1], FAR_QUANTILE))


def _codec_dict(codec: Any) -> dict[str, Any]:
    if isinstance(codec, DirectCurves):
        return {"kind": "direct", "mean": codec.mean.tolist(), "scale": codec.scale.tolist()}
    return {
        "kind": "pca",
        "mean": codec.mean.tolist(),
        "components": codec.components.tolist(),
        "retained_variance": codec.retained_variance,
        "reconstruction_rmse": codec.reconstruction_rmse,
    }


def _codec_from_dict(data: Mapping[str, Any]) -> Any:
    if data["kind"] == "direct":
        return DirectCurves(np.asarray(data["mean"]), np.asarray(data["scale"]))
    return CurveCompression(np.asarray(data["mean"]), np.asarray(data["components"]), data["retained_variance"],
                            data["reconstruction_rmse"])  # fmt: skip


def stack_codes(codecs: Sequence[Any], curves: Sequence[NDArray]) -> NDArray:
    """Concatenated codes (n, sum m) of curves (one (n, p) array per codec)."""
    return np.hstack([codec.encode(c) for codec, c in zip(codecs, curves, strict=True)])
