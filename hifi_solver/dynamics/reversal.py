"""What the ring does at a reversal, measured on the solver's own steps (docs/model.md 6.6).

After each dead centre the boundary friction turns and the ring's moment with it; the paper's
Figs. 7 to 9 show the trailing land's film jumping up there (the MOFT "bump"). This module
measures, on a :class:`hifi_solver.results.CycleResult`'s step curves (the 1 deg fixed output
grid steps over them: humps of 8 to 56 nm on the steps read 0 to 15 nm there, docs/model.md 6.6):

- the **spike**: the trailing land's largest MOFT peak within ``SPIKE_WINDOW_DEG`` after the dead
  centre (the twist's answer to a sudden friction change, u_lim = 0 with the piston's sign);
- the **hump** and the **dip**: the trailing land's largest peak and the leading land's deepest
  trough in ``HUMP_WINDOW_DEG`` after it (the ring bouncing when it strikes a flank);
- the **flank strike**: the largest flank force in the 5 deg after the dead centre, its angle and
  the groove travel before it, and where the friction ramp over u_lim ends (|U_p| = u_lim).

A peak's amplitude is its prominence (scipy.signal.peak_prominences) over the steps within
``PROMINENCE_REACH_DEG`` of it: its height above the higher of the lowest points on either side
before the curve rises above it, so the film's slow trend through the reversal does not count.
The trailing land after TDC (down-stroke) is the upper one, after BDC the lower one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["DEAD_CENTRES_DEG", "Peak", "Reversal", "largest_peak", "reversals"]

# The dead centres of the reported cycle (0 deg = 720 deg is a TDC too, at the cycle's ends).
DEAD_CENTRES_DEG = {"BDC": 180.0, "TDC": 360.0}
# (trailing, leading) land's MOFT curve after each dead centre.
_LANDS = {"BDC": ("moft_lower", "moft_upper"), "TDC": ("moft_upper", "moft_lower")}
SPIKE_WINDOW_DEG = 0.3  # [deg] after the dead centre: the twist's own response (about 0.1 deg at 1200 rpm)
HUMP_WINDOW_DEG = (0.3, 5.0)  # [deg] after the dead centre: the groove crossing takes 1 to 2 deg
PROMINENCE_REACH_DEG = 3.0  # [deg] either side of a peak


@dataclass(frozen=True)
class Peak:
    """A peak (or a trough, with ``amplitude`` its depth) of a curve: amplitude [m] and angle [deg];
    amplitude 0 and angle NaN where the window holds none."""

    amplitude: float
    angle_deg: float


@dataclass(frozen=True)
class Reversal:
    """The measures of one dead centre (module docstring); forces per unit bore circumference [N/m]."""

    dead_centre: str
    angle_deg: float
    spike: Peak
    hump: Peak
    dip: Peak
    strike_force: float  # largest flank force in the 5 deg after the dead centre
    strike_deg: float  # its angle
    groove_travel: float  # range of z_g from the dead centre to the strike, over the clearance [-]
    ramp_end_deg: float  # first angle after the dead centre with |U_p| >= u_lim


def reversals(result: Any, case: Any, *, on_grid: bool = False) -> dict[str, Reversal]:
    """The :class:`Reversal` at BDC and TDC of a converged result of ``case`` (ValueError otherwise).

    ``on_grid``: the spike, hump and dip of the fixed output grid's curves instead of the steps'
    (what a dataset holds); the flank strike and the ramp are always the steps'.
    """
    if not result.converged or not result.step_curves:
        raise ValueError(f"result is not allowed: a converged run is needed, this one says {result.reason!r}")
    steps = result.extra["steps"]
    step_angles = result.step_curves["crank_angle_deg"]
    curves = result.curves if on_grid else result.step_curves
    angles = curves["crank_angle_deg"]
    flank_force = np.maximum(steps.flank_upper_force, steps.flank_lower_force)
    measured = {}
    for name, centre in DEAD_CENTRES_DEG.items():
        trailing, leading = (curves[land] for land in _LANDS[name])
        spike = largest_peak(angles, trailing, centre, centre + SPIKE_WINDOW_DEG)
        low, high = centre + HUMP_WINDOW_DEG[0], centre + HUMP_WINDOW_DEG[1]
        hump = largest_peak(angles, trailing, low, high)
        dip = largest_peak(angles, -leading, low, high)
        inside = np.flatnonzero((step_angles > centre) & (step_angles <= high))
        strike = inside[np.argmax(flank_force[inside])]
        travelled = inside[inside <= strike]
        travel = float(np.ptp(steps.z_g[travelled])) / case.groove.clearance
        ramp_end = _ramp_end(step_angles, steps.piston_speed, centre, case.interface.u_lim)
        measured[name] = Reversal(name, centre, spike, hump, dip, float(flank_force[strike]),
                                  float(step_angles[strike]), travel, ramp_end)  # fmt: skip
    return measured


def largest_peak(angles: NDArray, values: NDArray, low: float, high: float) -> Peak:
    """The most prominent local maximum of ``values`` (n,) at ``angles`` (n,) [deg] in (low, high]
    (prominence within PROMINENCE_REACH_DEG; module docstring)."""
    from scipy.signal import find_peaks, peak_prominences

    best = Peak(0.0, math.nan)
    for index in find_peaks(values)[0]:
        if not low < angles[index] <= high:
            continue
        near = np.flatnonzero(np.abs(angles - angles[index]) <= PROMINENCE_REACH_DEG)
        prominence = float(peak_prominences(values[near], [index - near[0]])[0][0])
        if prominence > best.amplitude:
            best = Peak(prominence, float(angles[index]))
    return best


def _ramp_end(angles: NDArray, piston_speed: NDArray, centre: float, u_lim: float) -> float:
    """The first angle after ``centre`` where |U_p| reaches u_lim (linear between the steps; NaN if never)."""
    if u_lim == 0.0:
        return centre
    speed = np.abs(piston_speed)
    reached = np.flatnonzero((angles > centre) & (speed >= u_lim))
    if reached.size == 0:
        return math.nan
    i = reached[0]  # > 0: the cycle starts at 0 deg, before every dead centre measured
    fraction = (u_lim - speed[i - 1]) / (speed[i] - speed[i - 1])
    return float(angles[i - 1] + fraction * (angles[i] - angles[i - 1]))
