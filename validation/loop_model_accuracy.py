"""How well the loop's model predicts from a few solver runs, against a Gaussian process; prints JSON.

The optimisation loop (pipelines.optimization.loop) chooses designs from a scalar ensemble refitted on every
solver run (surrogate.scalar_ensemble); Optuna's GPSampler chooses from a Gaussian process. This
solves ``--designs`` ring designs of a scrambled Sobol' sample of the loop's first trust region
(a box of side LENGTH_INIT about the default design, the default operating point) into a store in
``--out`` (resumable: stored designs are not solved again), fits on the first n of them for each
``--rows`` n, and prints the RMSE on the others, per output, in the standardised units of the
fitted rows (the output transform of the n rows: log where skewed, then z-scores), for:

- ``ensemble``: the loop's model, fit_scalar_ensemble with the loop's settings (its learning
  rate, its patience for a first fit);
- ``gaussian_process``: scikit-learn's GaussianProcessRegressor per output, a constant times a
  Matern 5/2 kernel with one length scale per variable plus a small white noise, on inputs
  standardised by the fitted rows, hyperparameters by maximum likelihood (3 starts, seeded),
  the model family of GPSampler.

Usage: ``python validation/loop_model_accuracy.py [--out results/loop-model] [--designs 80]
[--rows 20 40]``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def _sample(space, designs: int) -> np.ndarray:
    """Ring values (designs, 9) of the loop's first trust region [their units]."""
    from pipelines.optimization.acquisition import sobol_points
    from pipelines.optimization.trust_region import LENGTH_INIT, box

    centre = np.array([v.to_unit(np.array([v.default]))[0] for v in space.variables])
    low, high = box(centre, LENGTH_INIT)
    unit = low + (high - low) * sobol_points(space.dimension, designs, np.random.default_rng(7))
    return np.column_stack([v.from_unit(unit[:, k]) for k, v in enumerate(space.variables)])


def _gaussian_process(x: np.ndarray, y: np.ndarray, x_test: np.ndarray) -> np.ndarray:
    import warnings

    from sklearn.exceptions import ConvergenceWarning
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

    mean, scale = x.mean(axis=0), x.std(axis=0)
    kernel = ConstantKernel() * Matern(length_scale=np.ones(x.shape[1]), nu=2.5) + WhiteKernel(1e-4)
    predictions = []
    for k in range(y.shape[1]):
        gp = GaussianProcessRegressor(kernel, normalize_y=True, n_restarts_optimizer=2, random_state=0)
        with warnings.catch_warnings():  # a length scale at its bound is an answer, not a failure
            warnings.simplefilter("ignore", ConvergenceWarning)
            gp.fit((x - mean) / scale, y[:, k])
        predictions.append(gp.predict((x_test - mean) / scale))
    return np.column_stack(predictions)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/loop-model"))
    parser.add_argument("--designs", type=int, default=80)
    parser.add_argument("--rows", type=int, nargs="+", default=[20, 40])
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    if not all(2 <= n < args.designs for n in args.rows):
        raise SystemExit(f"--rows {args.rows}: each must be in 2 .. --designs - 1 ({args.designs - 1})")

    from dataset.design_space import DesignSpace, default_design_space
    from dataset.runner import add_designs
    from dataset.store import StoreWriter, load_dataset, new_metadata
    from hifi_solver.case import default_case
    from pipelines.optimization.loop import LEARNING_RATE
    from pipelines.optimization.problem import DEFAULT_CONSTRAINT_KINDS, ring_variables
    from surrogate.ensemble_training import TrainConfig
    from surrogate.features import InputScaler, OutputTransform
    from surrogate.scalar_ensemble import fit_scalar_ensemble

    space = DesignSpace(ring_variables(default_design_space()))
    store = args.out / "store"
    if not store.exists():
        with StoreWriter(store, new_metadata(space, default_case(), 0, [])):
            pass
    values = _sample(space, args.designs)
    rows = add_designs(store, values, workers=args.workers, progress=sys.stderr.isatty())
    designs = load_dataset(store, curves=False).designs.set_index("id").loc[[r["id"] for r in rows]].reset_index()
    names = sorted({"fmep_total"} | {name for name, _ in DEFAULT_CONSTRAINT_KINDS})
    figures: dict = {"designs": args.designs, "outputs": names, "rows": {}}
    for n in args.rows:
        train, test = designs.iloc[:n], designs.iloc[n:]
        transform = OutputTransform.fit(train[names].to_numpy(dtype=float), names)
        truth = transform.transform(test[names].to_numpy(dtype=float))
        x, x_test = (InputScaler(space).transform(d[list(space.paths)].to_numpy(dtype=float)) for d in (train, test))
        config = TrainConfig(learning_rate=LEARNING_RATE, patience=100)
        model = fit_scalar_ensemble(train, space, names, config=config)
        ensemble = transform.transform(np.column_stack([model.predict(test[list(space.paths)]).mean[m] for m in names]))
        gp = _gaussian_process(x, transform.transform(train[names].to_numpy(dtype=float)), x_test)
        figures["rows"][str(n)] = {
            label: dict(zip(names, np.sqrt(np.mean((prediction - truth) ** 2, axis=0)).round(4).tolist(), strict=True))
            for label, prediction in (("ensemble", ensemble), ("gaussian_process", gp))
        }
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
