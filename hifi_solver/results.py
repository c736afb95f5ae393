"""The result of one cycle simulation (docs/model.md 4): arrays over crank angle, scalars, diagnostics."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hifi_solver import outputs

__all__ = ["CycleResult", "Sensitivities"]


@dataclass(frozen=True)
class Sensitivities:
    """The derivatives of a run's summary scalars with respect to case fields.

    ``values`` {name: value} the run's scalars; ``derivatives`` {path: {name: d value / d field}}
    [output unit per field unit]; ``steps`` {path: h} the absolute step of each field [field
    unit]; ``grid_steps`` the run's accepted steps; ``failures`` {path: reason} the fields whose
    derivatives could not be computed (NaN); ``periodicity`` {path: the largest change, between
    the last two periods, of the derivatives of the periodic scalars times |x| over the scalar}
    (how far the tangent is from periodic; empty where not measured); ``method`` in words.
    """

    values: dict[str, float]
    derivatives: dict[str, dict[str, float]]
    steps: dict[str, float]
    grid_steps: int
    failures: dict[str, str]
    periodicity: dict[str, float] = field(default_factory=dict)
    method: str = ""


@dataclass(frozen=True)
class CycleResult:
    """Arrays on the output grid (the curves of hifi_solver.outputs), the scalars of :meth:`summary`
    (its scalars) and the solver's diagnostics.

    ``step_curves``: the same curves on the solver's own steps of the reported cycle (nonuniform
    ``crank_angle_deg`` from 0 to 720), which keep the fast dynamics that the fixed grid can step
    over (hifi_solver.dynamics.metrics.cycle_result); empty for a run that failed.

    ``converged`` is False when the run failed or did not become periodic; ``reason`` says why
    (for people) and ``timed_out`` whether it stopped at numerics.wall_time_limit.
    ``sensitivities``: the scalars' derivatives where the run was asked for them
    (:func:`hifi_solver.dynamics.cycle.simulate_cycle`'s ``sensitivities``), else None.
    """

    curves: dict[str, NDArray]
    scalars: dict[str, float]
    diagnostics: dict[str, float]
    converged: bool
    reason: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    timed_out: bool = False
    step_curves: dict[str, NDArray] = field(default_factory=dict)
    sensitivities: Sensitivities | None = None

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

    def to_frame(self, *, on_steps: bool = False) -> Any:
        """The curves as a pandas DataFrame, one row per output crank angle, or with ``on_steps`` one
        per solver step (ValueError for a run without steps)."""
        import pandas as pd

        if on_steps and not self.step_curves:
            raise ValueError("on_steps = True is not allowed: this run has no steps (it failed)")
        curves = self.step_curves if on_steps else self.curves
        return pd.DataFrame({name: curves[name] for name in outputs.curve_names()})

    @classmethod
    def failed(cls, points: int, reason: str, diagnostics: dict[str, float], *, timed_out: bool = False
               ) -> CycleResult:  # fmt: skip
        """A result with NaN curves and scalars for a run that stopped (at its wall-clock limit if ``timed_out``)."""
        grid = np.linspace(0.0, 720.0, points)
        curves = {name: np.full(points, math.nan) for name in outputs.curve_names()}
        curves["crank_angle_deg"] = grid
        scalars = dict.fromkeys(outputs.scalar_names(), math.nan)
        return cls(
            curves=curves, scalars=scalars, diagnostics=diagnostics, converged=False, reason=reason, timed_out=timed_out
        )
