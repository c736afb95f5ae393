"""The result of one cycle simulation (docs/model.md 4): arrays over crank angle, scalars, diagnostics."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["CURVES", "SCALARS", "CycleResult"]

# The scalars of a result's summary (a failed run reports them as NaN).
# MOFT is measured from the liner's mean plane, moft_plateau from its plateau (the core profile's
# upper limit, ISO 13565-2), which is how close the ring runs to the asperity tops.
SCALARS = (
    "fmep_total", "fmep_viscous", "fmep_boundary", "friction_work", "moft_min_upper", "moft_min_lower",
    "moft_plateau_min_upper", "moft_plateau_min_lower", "moft_mean_upper", "moft_mean_lower", "oil_left_downstroke",
    "oil_left_upstroke", "contact_pressure_max",
)  # fmt: skip

# The arrays of a result, all on the fixed crank-angle grid (output_points over 0..720 deg).
CURVES = (
    "crank_angle_deg",  # [deg]
    "piston_speed",  # U_p [m/s], positive up
    "sliding_speed",  # U = U_p + dz_g/dt, the ring's speed on the liner [m/s]
    "moft_upper",  # minimum film (mean separation) on the upper land [m]
    "moft_lower",  # minimum film on the lower land [m]
    "moft_plateau_upper",  # minimum film above the liner's plateau, upper land [m]
    "moft_plateau_lower",  # and lower land [m]
    "friction_total",  # [N] whole ring, axial force on the ring, positive up
    "friction_viscous",  # [N]
    "friction_boundary",  # [N]
    "twist",  # phi [rad]
    "groove_position",  # z_g [m], 0 on the lower flank
    "oil_left",  # film left behind the trailing land [m]; NaN where |U| is near zero
)


@dataclass(frozen=True)
class CycleResult:
    """Arrays (CURVES) on the output grid, the scalars of :meth:`summary` and the solver's diagnostics.

    ``converged`` is False when the run failed or did not become periodic; ``reason`` says why.
    """

    curves: dict[str, NDArray]
    scalars: dict[str, float]
    diagnostics: dict[str, float]
    converged: bool
    reason: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def __getattr__(self, name: str) -> NDArray:
        curves = self.__dict__.get("curves", {})
        if name in curves:
            return curves[name]
        raise AttributeError(name)

    def summary(self) -> dict[str, float]:
        """Scalars and diagnostics as floats: fmep_total, fmep_viscous, fmep_boundary [Pa],
        friction_work [J], moft_min_upper/lower [m], oil_left_downstroke/upstroke [m],
        contact_pressure_max [Pa], converged (1/0), wall_time [s], and more."""
        return {**self.scalars, **self.diagnostics, "converged": float(self.converged)}

    def to_frame(self) -> Any:
        """The curves as a pandas DataFrame, one row per output crank angle."""
        import pandas as pd

        return pd.DataFrame({name: self.curves[name] for name in CURVES})

    @classmethod
    def failed(cls, points: int, reason: str, diagnostics: dict[str, float]) -> CycleResult:
        """A result with NaN curves and scalars for a run that stopped."""
        grid = np.linspace(0.0, 720.0, points)
        curves = {name: np.full(points, math.nan) for name in CURVES}
        curves["crank_angle_deg"] = grid
        scalars = dict.fromkeys(SCALARS, math.nan)
        return cls(curves=curves, scalars=scalars, diagnostics=diagnostics, converged=False, reason=reason)
