"""Synthetic stand-in datasets: known smooth functions of the design plus known Gaussian noise.

They have the columns of a real store (dataset.store.load_dataset) so that the surrogate's
accuracy and calibration can be asserted against a truth that is known exactly, without running
the solver (about 5 s a design).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dataset.design_space import DesignSpace, default_design_space
from dataset.store import Dataset
from hifi_solver import outputs

__all__ = [
    "SYNTHETIC_OUTPUTS",
    "SyntheticProblem",
    "synthetic_dataset",
    "synthetic_problem",
    "synthetic_simulate",
    "synthetic_truth",
    "write_synthetic_store",
]

SYNTHETIC_OUTPUTS = ("fmep_total", "moft_min_upper", "oil_left_downstroke")


def synthetic_truth(scaled: NDArray) -> NDArray:
    """Noise-free outputs (n, 3) at scaled inputs (n, d >= 11) in [-1, 1]: fmep_total [Pa] (log-normal
    like), moft_min_upper [m] and oil_left_downstroke [m]."""
    x = np.atleast_2d(scaled)
    fmep = 8.0e4 * np.exp(0.4 * x[:, 9] + 0.3 * x[:, 10] + 0.25 * x[:, 6] - 0.15 * x[:, 0] + 0.1 * x[:, 9] * x[:, 6])
    moft = 1.0e-6 * (1.5 + 0.4 * np.tanh(x[:, 10] - x[:, 6]) + 0.2 * x[:, 2] + 0.1 * np.sin(2.0 * x[:, 9]))
    oil = 2.0e-6 * (1.0 + 0.3 * x[:, 3] - 0.2 * x[:, 6] + 0.1 * x[:, 4] ** 2)
    return np.column_stack([fmep, moft, oil])


def synthetic_dataset(
    n: int, seed: int, noise: float = 0.02, space: DesignSpace | None = None, points: int = 73
) -> Dataset:
    """n designs uniform in the space; outputs synthetic_truth times exp(noise * N(0, 1)) each.

    Curves: friction_total [N] = fmep-scaled cosine harmonics of crank angle, and oil_left [m] with
    NaN where |sin(angle)| < 0.05 (the dead centres). Row 0 is "failed" and row 1 unconverged,
    so that filters have something to leave out.
    """
    from surrogate.features import InputScaler

    space = default_design_space() if space is None else space
    rng = np.random.default_rng(seed)
    values = space.values(rng.uniform(size=(n, space.dimension)))
    scaled = InputScaler(space).transform(values)
    outputs = synthetic_truth(scaled) * np.exp(noise * rng.standard_normal((n, len(SYNTHETIC_OUTPUTS))))
    ids = [hashlib.sha256(f"{seed} {k}".encode()).hexdigest()[:32] for k in range(n)]
    import pandas as pd

    frame = pd.DataFrame({"id": ids, "status": "ok", "converged": 1.0, "source": "lhs"})
    for k, path in enumerate(space.paths):
        frame[path] = values[:, k]
    for k, name in enumerate(SYNTHETIC_OUTPUTS):
        frame[name] = outputs[:, k]
    frame.loc[0, "status"] = "failed"
    frame.loc[1, "converged"] = 0.0
    angle = np.linspace(0.0, 720.0, points)
    phase = np.radians(angle)
    amplitude = outputs[:, :1] / 8.0e4
    friction = amplitude * (10.0 * np.cos(phase) + 3.0 * scaled[:, 2:3] * np.cos(2.0 * phase))
    oil = outputs[:, 2:3] * (1.0 + 0.2 * np.sin(phase))
    oil[:, np.abs(np.sin(phase)) < 0.05] = np.nan
    order = np.argsort(ids, kind="stable")
    frame = frame.iloc[order].reset_index(drop=True)
    curves = {"crank_angle_deg": np.tile(angle, (n, 1)), "friction_total": friction[order], "oil_left": oil[order]}
    return Dataset(frame, curves, {"space": space.to_dict(), "output_points": points})


@dataclass(frozen=True)
class SyntheticProblem:
    """A synthetic dataset ready to fit: scaled inputs x (n, d), outputs y (n, k) in physical units,
    their fitted transform (on the train split), z = transform(y), and the id splits."""

    x: NDArray
    y: NDArray
    z: NDArray
    transform: Any
    splits: dict[str, NDArray]


def synthetic_problem(n: int, seed: int, noise: float) -> SyntheticProblem:
    """:func:`synthetic_dataset` filtered to usable rows, scaled, transformed and split."""
    from surrogate.features import InputScaler, OutputTransform, split_masks, usable_rows

    data = synthetic_dataset(n, seed=seed, noise=noise)
    keep, _ = usable_rows(data.designs, SYNTHETIC_OUTPUTS)
    designs = data.designs[keep]
    space = default_design_space()
    x = InputScaler(space).transform(designs[list(space.paths)].to_numpy())
    y = designs[list(SYNTHETIC_OUTPUTS)].to_numpy()
    splits = split_masks(designs["id"].tolist())
    transform = OutputTransform.fit(y[splits["train"]], SYNTHETIC_OUTPUTS)
    return SyntheticProblem(x=x, y=y, z=transform.transform(y), transform=transform, splits=splits)


# [m] the liner plateau's height above the mean plane in the synthetic stand-in: a fixed offset of
# the order of the default liner's core upper limit (0.45 um), so that its plateau films differ.
_PLATEAU_HEIGHT = 0.23e-6


def _further_scalars(x: NDArray, fmep: NDArray, moft: NDArray, oil: NDArray) -> dict[str, NDArray]:
    """The rest of the solver's scalars as fixed smooth functions of the synthetic ones (n,)."""
    further = {
        "fmep_viscous": 0.8 * fmep,
        "fmep_boundary": 0.2 * fmep * np.exp(0.2 * x[:, 6]),
        "friction_work": fmep * 2.1e-3,
        "moft_min_lower": moft * (1.0 + 0.05 * x[:, 1]),
        "moft_plateau_min_upper": moft - _PLATEAU_HEIGHT,
        "moft_plateau_min_lower": moft * (1.0 + 0.05 * x[:, 1]) - _PLATEAU_HEIGHT,
        "moft_mean_upper": 1.3 * moft,
        "moft_mean_lower": 1.3 * moft * (1.0 + 0.05 * x[:, 1]),
        "oil_left_upstroke": 0.9 * oil * (1.0 + 0.1 * x[:, 5]),
        "contact_pressure_max": 1.0e7 * np.exp(0.3 * x[:, 6] - 0.2 * x[:, 10]),
    }
    # Any other registered output (a plug-in's, a test's) as a smooth function too, so that a
    # synthetic store has every column a solver's has.
    for k, name in enumerate(outputs.scalar_names()):
        if name not in further and name not in SYNTHETIC_OUTPUTS:
            further[name] = fmep * (1.0 + 0.1 * x[:, k % x.shape[1]])
    return further


def synthetic_simulate(case: Any) -> Any:
    """A stand-in for hifi_solver.simulate_cycle: the noise-free synthetic outputs of the case's
    design values (default space), as a converged CycleResult. Picklable, so the
    dataset runner's processes can run it; tests of the optimisation loop use it as "the solver"."""
    from hifi_solver.outputs import curve_names
    from hifi_solver.results import CycleResult
    from surrogate.features import InputScaler

    space = default_design_space()
    x = InputScaler(space).transform([[case.get(path) for path in space.paths]])
    fmep, moft, oil = synthetic_truth(x).T
    scalars = {"fmep_total": float(fmep[0]), "moft_min_upper": float(moft[0]), "oil_left_downstroke": float(oil[0])}
    scalars |= {name: float(value[0]) for name, value in _further_scalars(x, fmep, moft, oil).items()}
    # Curves shaped like a synthetic store's (synthetic_dataset, write_synthetic_store), so that a
    # store made by this stand-in alone can be trained on.
    angle = np.linspace(0.0, 720.0, case.numerics.output_points)
    phase = np.radians(angle)
    speed = 10.0 * case.engine.speed_rpm / 1200.0 * np.sin(phase)
    curves = {name: np.zeros_like(angle) for name in curve_names()} | {
        "crank_angle_deg": angle,
        "piston_speed": speed,
        "sliding_speed": speed,
        "friction_total": fmep[0] / 8.0e4 * (10.0 * np.cos(phase) + 3.0 * x[0, 2] * np.cos(2.0 * phase)),
        "oil_left": oil[0] * (1.0 + 0.2 * np.sin(phase)),
        "moft_upper": moft[0] * (1.2 + 0.2 * np.cos(phase)),
        "moft_lower": scalars["moft_min_lower"] * (1.2 + 0.2 * np.cos(2 * phase)),
    }
    curves |= {f"moft_plateau_{land}": curves[f"moft_{land}"] - _PLATEAU_HEIGHT for land in ("upper", "lower")}
    return CycleResult(curves, scalars, {"wall_time": 0.0}, True)


def write_synthetic_store(path: Any, n: int, seed: int, noise: float = 0.02, points: int = 73) -> Any:
    """A dataset store at ``path`` (as `tlocr generate` writes one) of :func:`synthetic_dataset` rows,
    completed with every scalar the surrogate predicts and every stored curve.

    The extra outputs are fixed smooth functions of the synthetic ones (so that the store has the
    columns a real one has, for the pipeline's tests); returns the loaded Dataset.
    """
    from pathlib import Path

    from dataset.store import StoreWriter, load_dataset, new_metadata
    from hifi_solver.case import default_case
    from hifi_solver.outputs import curve_names
    from surrogate.features import InputScaler

    data = synthetic_dataset(n, seed=seed, noise=noise, points=points)
    space = default_design_space()
    frame = data.designs
    x = InputScaler(space).transform(frame[list(space.paths)].to_numpy())
    fmep, moft, oil = (frame[name].to_numpy() for name in SYNTHETIC_OUTPUTS)
    # Noisy like the rest, so that no output is an exact function (a GP would chase it to round-off).
    rng = np.random.default_rng([seed, 1])
    scalars = _further_scalars(x, fmep, moft, oil)
    scalars = {name: values * np.exp(noise * rng.standard_normal(n)) for name, values in scalars.items()}
    angle = data.curves["crank_angle_deg"]
    phase = np.radians(angle)
    speed = frame["engine.speed_rpm"].to_numpy()[:, None] / 1200.0
    curves = dict(data.curves) | {
        "piston_speed": 10.0 * speed * np.sin(phase),
        "sliding_speed": 10.0 * speed * np.sin(phase),
        "moft_upper": moft[:, None] * (1.2 + 0.2 * np.cos(phase)),
        "moft_lower": scalars["moft_min_lower"][:, None] * (1.2 + 0.2 * np.cos(2 * phase)),
    }
    curves |= {f"moft_plateau_{land}": curves[f"moft_{land}"] - _PLATEAU_HEIGHT for land in ("upper", "lower")}
    metadata = new_metadata(space, default_case().replace(**{"numerics.output_points": points}), seed, [n])
    # One array for the curves the synthetic rows leave at zero: a fresh one per row and curve, each
    # kept alive by its row's view until the flush, made the memory grow as n^2 (24 GB at 10 000 rows).
    zeros = np.zeros_like(angle)
    with StoreWriter(Path(path), metadata, flush_rows=max(n, 1)) as writer:
        for row in range(n):
            record = frame.iloc[row].to_dict() | {name: values[row] for name, values in scalars.items()}
            record |= {"block": 0, "index": row, "reason": ""}
            record |= {name: curves.get(name, zeros)[row] for name in curve_names()}
            writer.add(record)
    return load_dataset(path)
