"""Gaussian processes of a few dozen solver runs: the optimisation loop's model of its region.

The loop (pipelines.optimization.loop) chooses every design from a model refitted on every solver run.
Where the runs are few, a Gaussian process predicts the outputs a constraint reads better than the
scalar ensemble (validation/loop_model_accuracy.py: standardised RMSE 0.028 / 0.033 against the
ensemble's 0.080 / 0.052 for the two MOFT minima on 40 runs of the first region), and its spread
is a posterior, not a calibrated guess. :class:`RegionGP` keeps the ensemble's contract
(``scalar_names``, ``members``, ``member_means``, ``predict``, ``spread_scale``, ``info``), so that
the loop's choice reads either:

- one independent GP per output (BoTorch's ``SingleTaskGP``, batched over the outputs): Matern-5/2
  with a length scale per input and the dimension-scaled log-normal length-scale prior (Hvarfner et
  al. 2024, BoTorch's default), on the space's unit cube, the outputs standardised by
  surrogate.features.OutputTransform (log where skewed). Hyperparameters by maximum marginal
  likelihood, each output its own noise variance no lower than NOISE_FLOOR and with no prior:
  a smooth output (FMEP, whose solver noise is about 1e-5 of its spread) fits the floor, a
  kinked one (the peak contact pressure) a noise of its own;
- MEMBERS posterior sample paths by Matheron's rule (Wilson et al. 2020, BoTorch's
  ``draw_matheron_paths``): each a deterministic function of the design, the draw that Thompson
  sampling needs and that a polish can follow, consistent between any two calls.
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
from surrogate.predictor import Prediction

__all__ = ["MEMBERS", "NOISE_FLOOR", "RegionGP", "fit_region_gp"]

_STATE, _META = "region_gp.pt", "region_gp.json"

# Posterior sample paths per fit: the loop's batch takes one per design, in a random order.
MEMBERS = 16
# The least noise variance of an output, standardised: a noise standard deviation of 1e-3 of the
# output's spread over the fitted rows (BoTorch's default floor, 1e-4, is 1 % of the spread, about
# 7 Pa of FMEP on the loop's first runs against the 3 Pa that 0.1 % of the optimum asks for).
NOISE_FLOOR = 1e-6
# Rows of a larger dataset beyond this are left out, the farthest from ``centre`` first: an exact
# GP's cost grows as rows^3 and the loop asks about its region only.
MAX_ROWS = 800
# Designs per posterior evaluation: the posterior of n designs at once forms their n x n covariance.
_CHUNK = 256


@dataclass(frozen=True, eq=False)
class RegionGP:
    """Scalars ``transform.names`` at designs of ``space`` [the variables' units] by the fitted
    ``model`` (a BoTorch SingleTaskGP) of the rows ``inputs`` (n, d) [unit cube] and ``targets``
    (n, k) [standardised by ``transform``], with the sample ``paths`` drawn so far (member ->
    path). ``spread_scale`` (k,) widens (or narrows) the posterior's spread about its mean, the
    standard deviation and the paths' deviations alike, to the calibration of the loop's own
    record (surrogate.scalar_ensemble.calibrated_scale): a posterior whose hyperparameters were
    fitted to a few dozen rows is often overconfident. ``info`` what the fit found."""

    space: DesignSpace
    transform: OutputTransform
    inputs: NDArray
    targets: NDArray
    model: Any
    spread_scale: NDArray
    info: dict[str, Any] = field(default_factory=dict)
    paths: dict[int, Any] = field(default_factory=dict, repr=False)

    @property
    def scalar_names(self) -> tuple[str, ...]:
        return self.transform.names

    @property
    def members(self) -> int:
        return MEMBERS

    @property
    def length_scales(self) -> NDArray:
        """Each output's fitted length scale per variable (k, d) [unit cube]."""
        return self.model.covar_module.lengthscale.detach().numpy().reshape(len(self.scalar_names), -1)

    def member_means(self, values: ArrayLike, member: int | None = None) -> NDArray:
        """Each sample path's value (members, n, k) [the outputs' units] at designs (n, d), or path
        ``member``'s alone (n, k)."""
        import torch

        if member is None:
            return np.stack([self.member_means(values, j) for j in range(self.members)])
        x = torch.as_tensor(InputScaler(self.space).unit(values), dtype=torch.float64)
        centre, _ = self._posterior(x)
        with torch.no_grad():
            z = self._path(member)(x).numpy()[0].T  # (n, k)
        return self.transform.inverse(centre + self.spread_scale * (z - centre))

    def _path(self, member: int) -> Any:
        """Sample path ``member``, drawn when first asked for from the seed (info's seed, member):
        the same path whichever members were drawn before it."""
        if not 0 <= member < self.members:
            raise ValueError(f"member = {member!r} is not allowed: expected 0 .. {self.members - 1}")
        if member not in self.paths:
            self.paths[member] = _draw_path(self.model, [self.info["seed"], member])
        return self.paths[member]

    def predict(self, values: ArrayLike) -> Prediction:
        """Posterior mean and standard deviation, name -> (n,) [the outputs' units] (the standard
        deviation of a log output by the delta method, OutputTransform.inverse_std)."""
        import torch

        z, spread = self._posterior(torch.as_tensor(InputScaler(self.space).unit(values), dtype=torch.float64))
        mean, std = self.transform.inverse(z), self.transform.inverse_std(z, self.spread_scale * spread)
        names = self.scalar_names
        return Prediction({n: mean[:, k] for k, n in enumerate(names)}, {n: std[:, k] for k, n in enumerate(names)})

    def _posterior(self, x: Any) -> tuple[NDArray, NDArray]:
        """The posterior's mean and standard deviation (n, k) [standardised] at ``x`` (n, d) [unit cube]."""
        import torch

        means, variances = [], []
        with torch.no_grad():
            for start in range(0, len(x), _CHUNK):
                posterior = self.model.posterior(x[start : start + _CHUNK])
                means.append(posterior.mean.numpy())
                variances.append(posterior.variance.numpy())
        return np.concatenate(means), np.sqrt(np.maximum(np.concatenate(variances), 0.0))

    def save(self, directory: str | Path) -> Path:
        """Write into ``directory`` (created), each file atomically: the model's state (its training
        rows and hyperparameters, torch) and the rest as JSON. The paths are not kept: a loaded
        model draws the same ones from the seed in ``info``."""
        import torch

        from hifi_solver.files import write_atomic

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        buffer = io.BytesIO()
        rows = {"inputs": torch.from_numpy(self.inputs), "targets": torch.from_numpy(self.targets)}
        torch.save({"state": self.model.state_dict(), **rows}, buffer)
        write_atomic(directory / _STATE, buffer.getvalue())
        meta = {"space": self.space.to_dict(), "transform": self.transform.to_dict(),
                "spread_scale": self.spread_scale.tolist(), "info": self.info}  # fmt: skip
        write_atomic(directory / _META, json.dumps(meta))
        return directory

    @staticmethod
    def saved_in(directory: str | Path) -> bool:
        """Whether ``directory`` holds a model of this kind (:meth:`save`)."""
        return (Path(directory) / _META).is_file()

    @classmethod
    def load(cls, directory: str | Path) -> RegionGP:
        import torch

        directory = Path(directory)
        meta = json.loads((directory / _META).read_text())
        # Tensors only: a model folder is read without unpickling arbitrary objects.
        saved = torch.load(directory / _STATE, weights_only=True)
        transform = OutputTransform.from_dict(meta["transform"])
        inputs, targets = saved["inputs"].numpy(), saved["targets"].numpy()
        model = _model(inputs, targets)
        model.load_state_dict(saved["state"])
        model.eval()
        return cls(DesignSpace.from_dict(meta["space"]), transform, inputs, targets, model,
                   np.asarray(meta["spread_scale"]), meta["info"])  # fmt: skip


def _model(inputs: NDArray, targets: NDArray) -> Any:
    """An unfitted batch of independent GPs, one per column of ``targets`` (n, k), on ``inputs`` (n, d)."""
    import torch
    from botorch.models import SingleTaskGP
    from botorch.models.utils.gpytorch_modules import get_covar_module_with_dim_scaled_prior
    from gpytorch.constraints import GreaterThan
    from gpytorch.likelihoods import GaussianLikelihood

    x, z = (torch.as_tensor(a, dtype=torch.float64) for a in (inputs, targets))
    outputs = torch.Size([z.shape[1]])
    likelihood = GaussianLikelihood(batch_shape=outputs, noise_constraint=GreaterThan(NOISE_FLOOR))
    kernel = get_covar_module_with_dim_scaled_prior(ard_num_dims=x.shape[1], batch_shape=outputs,
                                                    use_rbf_kernel=False)  # fmt: skip
    return SingleTaskGP(x, z, likelihood=likelihood, covar_module=kernel)


def _draw_path(model: Any, seed: Sequence[int]) -> Any:
    """One posterior sample path of ``model``, seeded by ``seed`` (integers)."""
    import torch
    from botorch.sampling.pathwise import draw_matheron_paths

    with torch.random.fork_rng():
        torch.manual_seed(int(np.random.SeedSequence(list(seed)).generate_state(1)[0]))
        return draw_matheron_paths(model, sample_shape=torch.Size([1]))


def fit_region_gp(designs: Any, space: DesignSpace, names: Sequence[str], *, seed: int = 0,
                  centre: ArrayLike | None = None, previous: RegionGP | None = None,
                  spread_scale: ArrayLike | None = None) -> RegionGP:  # fmt: skip
    """Fit the outputs ``names`` on the usable rows of ``designs`` (a loaded dataset's designs;
    surrogate.scalar_ensemble.usable_rows): at most MAX_ROWS of them, the nearest in the unit cube
    to the design ``centre`` (d,) [the variables' units] where there are more. ``previous`` (a
    RegionGP of the same space and outputs) starts the hyperparameters' search from its answer;
    ``seed`` seeds the search's restarts and the paths; ``spread_scale`` (k,) the calibration
    (default 1: the posterior's own spread)."""
    import torch
    from botorch.fit import fit_gpytorch_mll
    from gpytorch.mlls import ExactMarginalLogLikelihood

    from surrogate.scalar_ensemble import checked_spread_scale, usable_rows

    rows = usable_rows(designs, names)
    if len(rows) < 2:
        raise ValueError(f"{len(rows)} usable row(s) for {', '.join(names)}: the Gaussian process needs at least 2")
    unit = InputScaler(space).unit(rows[list(space.paths)].to_numpy(dtype=float))
    outputs = rows[list(names)].to_numpy(dtype=float)
    # In the order of their coordinates: the fit is one of the set of rows, whichever order a
    # store or a study keeps them in (the factorisations' last bits, and so the designs a polish
    # finds, follow the order).
    order = np.lexsort(unit.T[::-1])
    unit, outputs = unit[order], outputs[order]
    if len(rows) > MAX_ROWS:
        if centre is None:
            raise ValueError(f"{len(rows)} usable rows: above MAX_ROWS = {MAX_ROWS} a centre must choose them")
        distance = np.linalg.norm(unit - InputScaler(space).unit(np.asarray(centre, dtype=float)[None, :]), axis=1)
        keep = np.argsort(distance, kind="stable")[:MAX_ROWS]
        unit, outputs = unit[keep], outputs[keep]
    transform = OutputTransform.fit(outputs, names)
    targets = transform.transform(outputs)
    model = _model(unit, targets)
    if previous is not None:
        if previous.scalar_names != tuple(names) or previous.space.paths != space.paths:
            raise ValueError("previous predicts other outputs or another space; expected the same")
        hyper = {k: v for k, v in previous.model.state_dict().items() if k.endswith(("raw_lengthscale", "raw_noise"))}
        model.load_state_dict(hyper, strict=False)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        fit_gpytorch_mll(ExactMarginalLogLikelihood(model.likelihood, model))
    model.eval()
    scale = checked_spread_scale(spread_scale, len(names))
    noise = model.likelihood.noise.detach().numpy().reshape(-1)
    info = {"rows": len(unit), "seed": seed, "noise": dict(zip(names, noise.tolist(), strict=True)),
            "spread_scale": scale.tolist()}  # fmt: skip
    return RegionGP(space, transform, unit, targets, model, scale, info)
