"""What a cycle simulation reports: the record of each accepted step, and the cycle's figures.

:class:`StepRecord` holds one step (floats) or, built from a run's records with
:func:`columns`, the same fields as arrays over the steps. :func:`cycle_metrics` computes friction
work, FMEP, MOFT, oil left and the mass balance of one period on the solver's own steps
(docs/model.md 3.7, 4); :func:`cycle_result` puts a cycle on the fixed output grid and on the steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from hifi_solver import outputs
from hifi_solver.case import SimulationCase
from hifi_solver.dynamics.coupled import OUTPUTS
from hifi_solver.engine.kinematics import CYCLE_DEG, piston_speed
from hifi_solver.results import CycleResult

__all__ = ["StepRecord", "columns", "cycle_metrics", "cycle_result"]


class StepRecord(NamedTuple):
    """One accepted step (or, from :func:`columns`, every step's values as arrays).

    Forces per unit bore circumference [N/m], positive up; films per unit width. The fields
    after ``piston_speed`` are the coupled system's outputs (hifi_solver.dynamics.coupled.OUTPUTS).
    """

    time: float  # [s]
    crank_angle_deg: float  # [deg]
    piston_speed: float  # U_p [m/s]
    moft_upper: float  # minimum land gap [m]
    moft_lower: float
    viscous_upper: float  # viscous force of a land
    viscous_lower: float
    flux_first_upper: float  # film flux through a land's first (lower) face [m^2/s]
    flux_first_lower: float
    flux_last_upper: float  # through its last (upper) face
    flux_last_lower: float
    stored_upper: float  # film volume of the interior control volumes [m^2]
    stored_lower: float
    balance_upper: float  # sum of the land's balance rows [m^2/s]
    balance_lower: float
    contact_max_upper: float  # largest asperity contact pressure [Pa]
    contact_max_lower: float
    hydrodynamic_load_upper: float
    hydrodynamic_load_lower: float
    contact_load_upper: float
    contact_load_lower: float
    viscous: float  # both lands
    boundary: float  # asperity friction
    contact_load: float
    flank_upper_force: float
    flank_lower_force: float
    flank_upper_gap_min: float  # [m]
    flank_lower_gap_min: float
    radial_load: float
    moment: float  # [N m/m]
    sliding_speed: float  # U = U_p + v_z [m/s]
    friction: float  # viscous + boundary
    h_r: float  # the rigid state (ring.py)
    z_g: float
    phi: float
    v_r: float
    v_z: float
    omega: float


if StepRecord._fields[3:] != OUTPUTS:  # the record reads the outputs vector by position
    raise ImportError("StepRecord's fields must follow hifi_solver.dynamics.coupled.OUTPUTS")


def columns(records: list[StepRecord]) -> StepRecord:
    """The records of consecutive steps as one StepRecord of arrays (steps,)."""
    return StepRecord(*np.array(records, dtype=float).T)


def _trapezoid(values: NDArray, times: NDArray) -> float:
    return float(np.sum(0.5 * (values[1:] + values[:-1]) * np.diff(times)))


def trailing_outflow(steps: StepRecord) -> NDArray:
    """|flux| leaving the trailing land at its trailing edge [m^2/s]: the upper land's top face on
    the down-stroke (U < 0, oil carried up past the ring), the lower land's bottom face on the up-stroke."""
    return np.where(steps.sliding_speed < 0, np.abs(steps.flux_last_upper), np.abs(steps.flux_first_lower))


def cycle_metrics(case: SimulationCase, steps: StepRecord, plateau_height: float) -> dict[str, float]:
    """Friction work [J], FMEP [Pa], MOFT [m], oil left [m] and mass balance of consecutive steps:
    every scalar of hifi_solver.outputs, and the diagnostics of the mass balance.

    MOFT is the mean separation: the land's distance to the liner's mean plane. The film above
    the plateau subtracts ``plateau_height`` [m], the core profile's upper limit above that plane
    (hifi_solver.surface.mixed.MixedLubrication.plateau_height): on a negatively skewed honed liner the
    mean plane lies well below the plateau the ring runs on.
    """
    engine = case.engine
    times = steps.time
    circumference = math.pi * engine.bore
    swept = math.pi / 4 * engine.bore**2 * engine.stroke
    sliding = steps.sliding_speed
    metrics: dict[str, float] = {}
    for part, force in (("friction", steps.friction), ("viscous", steps.viscous), ("boundary", steps.boundary)):
        metrics[f"work_{part}"] = -_trapezoid(force * circumference * sliding, times)
    metrics["friction_work"] = metrics["work_friction"]
    metrics["fmep_total"] = metrics["work_friction"] / swept
    metrics["fmep_viscous"] = metrics["work_viscous"] / swept
    metrics["fmep_boundary"] = metrics["work_boundary"] / swept
    for land in ("upper", "lower"):
        moft = getattr(steps, f"moft_{land}")
        first, last = getattr(steps, f"flux_first_{land}"), getattr(steps, f"flux_last_{land}")
        # The smallest sample, not an interpolation between the steps: at the default step
        # tolerance the steps' own time error dominates (README, "The solver").
        metrics[f"moft_min_{land}"] = float(moft.min())
        metrics[f"moft_plateau_min_{land}"] = metrics[f"moft_min_{land}"] - plateau_height
        metrics[f"moft_mean_{land}"] = _trapezoid(moft, times) / (times[-1] - times[0])
        edge_flux = np.maximum(np.abs(first), np.abs(last))
        stored = getattr(steps, f"stored_{land}")
        net_in = _trapezoid(first - last, times)
        metrics[f"mass_balance_error_{land}"] = abs(net_in - (stored[-1] - stored[0])) / _trapezoid(edge_flux, times)
        # The same balance step by step with the time scheme's own weights (the Newton tolerance
        # bounds it), relative to the largest flux through the land's edges.
        balance = getattr(steps, f"balance_{land}")
        metrics[f"step_balance_error_{land}"] = float(np.max(np.abs(balance)) / edge_flux.max())
    outflow = trailing_outflow(steps)
    for stroke, mask in (("downstroke", sliding < 0), ("upstroke", sliding > 0)):
        carried = _trapezoid(np.where(mask, outflow, 0.0), times)
        swept_length = _trapezoid(np.where(mask, np.abs(sliding), 0.0), times)
        metrics[f"oil_left_{stroke}"] = carried / swept_length
    metrics["contact_pressure_max"] = float(max(steps.contact_max_upper.max(), steps.contact_max_lower.max()))
    return metrics


def cycle_result(case: SimulationCase, steps: StepRecord, metrics: dict[str, float], diagnostics: dict[str, float],
                 converged: bool, reason: str, plateau_height: float) -> CycleResult:  # fmt: skip
    """The cycle of ``steps`` (720 deg) on the fixed output grid and on the solver's own steps, with
    its scalars and the run's diagnostics.

    The fixed grid (``numerics.output_points`` angles) is what datasets and the surrogate learn: a
    linear interpolation of the steps, which can step over the fast dynamics after a reversal
    (ring bounce, flank strike) that the steps resolve. The step curves keep them, and their
    minima are the summary's. ``plateau_height`` [m] as for :func:`cycle_metrics`.
    """
    angles = steps.crank_angle_deg - steps.crank_angle_deg[0]
    grid = np.linspace(0.0, CYCLE_DEG, case.numerics.output_points)
    curves = _curves(case, steps, plateau_height, grid, lambda values: np.interp(grid, angles, values))
    on_steps = _curves(case, steps, plateau_height, angles, lambda values: np.array(values, dtype=float))  # copies
    missing = [name for name in outputs.scalar_names() if name not in metrics]
    if missing:
        raise KeyError(f"registered output(s) {', '.join(missing)} not computed by cycle_metrics")
    scalars = {name: metrics[name] for name in outputs.scalar_names()}
    result = CycleResult(curves=curves, scalars=scalars, diagnostics=diagnostics, converged=converged, reason=reason,
                         step_curves=on_steps)  # fmt: skip
    result.extra["steps"] = steps  # the reported cycle at the solver's own steps
    return result


def _curves(case: SimulationCase, steps: StepRecord, plateau_height: float, angles: NDArray,
            sample: Callable[[NDArray], NDArray]) -> dict[str, NDArray]:  # fmt: skip
    """The curves of hifi_solver.outputs at ``angles`` [deg from the cycle's start], ``sample`` taking
    an array over the steps there."""
    circumference = math.pi * case.engine.bore
    sliding = steps.sliding_speed
    speed_floor = 0.01 * float(np.max(np.abs(steps.piston_speed)))
    oil = sample(trailing_outflow(steps) / np.maximum(np.abs(sliding), 1e-300))
    oil[np.abs(sample(sliding)) < speed_floor] = math.nan
    return {
        "crank_angle_deg": angles,
        "piston_speed": np.asarray(piston_speed(angles, case.engine)),
        "sliding_speed": sample(sliding),
        "moft_upper": sample(steps.moft_upper),
        "moft_lower": sample(steps.moft_lower),
        "moft_plateau_upper": sample(steps.moft_upper) - plateau_height,
        "moft_plateau_lower": sample(steps.moft_lower) - plateau_height,
        "friction_total": sample(steps.friction) * circumference,
        "friction_viscous": sample(steps.viscous) * circumference,
        "friction_boundary": sample(steps.boundary) * circumference,
        "twist": sample(steps.phi),
        "groove_position": sample(steps.z_g),
        "oil_left": oil,
    }
