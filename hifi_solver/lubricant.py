"""Lubricant properties: Vogel viscosity, the liner temperature, Häggström cavitation scaling.

DESIGN.md 3.2 and 3.4. Temperatures are in kelvin. The Häggström model (paper eq. 2-4) scales
density and viscosity together by the smooth step

    f(p) = 1                      p > 0
           3 s^2 - 2 s^3          -beta < p <= 0,  s = (p + beta) / beta
           0                      p <= -beta

as rho = (f + alpha) rho0 / (1 + alpha) and eta = (f + alpha) eta0 / (1 + alpha). f and its
first derivative are continuous everywhere, which is what lets Newton converge through the
cavitation boundary.
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline

from hifi_solver.case import Engine, Liner, Oil

__all__ = [
    "cavitation_scale",
    "haggstrom_fraction",
    "liner_temperature",
    "oil_viscosity",
    "vogel_viscosity",
]


def vogel_viscosity(temperature: ArrayLike, a: float, b: float, c: float) -> NDArray:
    """Vogel law eta0 = a exp(b / (T + c)) [Pa s]; T, b, c in kelvin. Needs T + c > 0."""
    temperature = np.asarray(temperature, dtype=float)
    offset = temperature + c
    if np.any(offset <= 0):
        raise ValueError(
            f"temperature = {temperature.min():g} K is not allowed: the Vogel law needs T + c > 0 (c = {c:g} K)"
        )
    return a * np.exp(b / offset)


def oil_viscosity(temperature: ArrayLike, oil: Oil) -> NDArray:
    """Full-film viscosity eta0 [Pa s] of the case's oil at the given temperatures [K]."""
    temperature = np.asarray(temperature, dtype=float)
    if oil.constant_viscosity is not None:
        base = np.full_like(temperature, oil.constant_viscosity)
    else:
        base = vogel_viscosity(temperature, oil.vogel_a, oil.vogel_b, oil.vogel_c)
    return oil.viscosity_scale * base


def liner_temperature(travel: ArrayLike, liner: Liner, engine: Engine) -> NDArray:
    """Liner temperature [K] at distance ``travel`` [m] below the ring's TDC position.

    A natural cubic spline through the TDC (0), mid-stroke (stroke/2) and BDC (stroke) values.
    Beyond the stroke (film nodes above TDC or below BDC) it continues linearly with the end
    slope, which keeps it twice continuously differentiable since a natural spline has zero
    curvature at its ends.
    """
    spline = _liner_spline(liner, engine)
    travel = np.asarray(travel, dtype=float)
    inside = np.clip(travel, 0.0, engine.stroke)
    end_slope = np.where(travel < 0.0, spline(0.0, 1), spline(engine.stroke, 1))
    return spline(inside) + end_slope * (travel - inside)


@functools.lru_cache(maxsize=64)
def _liner_spline(liner: Liner, engine: Engine) -> CubicSpline:
    """The spline of one liner and engine, built once (the cycle solver asks at every step)."""
    knots = np.array([0.0, engine.stroke / 2, engine.stroke])
    values = np.array([liner.temperature_tdc, liner.temperature_mid, liner.temperature_bdc])
    return CubicSpline(knots, values, bc_type="natural")


def haggstrom_fraction(pressure: ArrayLike, beta: float) -> tuple[NDArray, NDArray]:
    """The Häggström step f(p) and its derivative df/dp [1/Pa] (paper eq. 2)."""
    pressure = np.asarray(pressure, dtype=float)
    s = np.clip((pressure + beta) / beta, 0.0, 1.0)
    fraction = s * s * (3.0 - 2.0 * s)
    derivative = 6.0 * s * (1.0 - s) / beta
    return fraction, derivative


def cavitation_scale(fraction: ArrayLike, alpha: float) -> NDArray:
    """Density and viscosity factor (f + alpha) / (1 + alpha) of the Häggström model (eq. 3-4)."""
    return (np.asarray(fraction, dtype=float) + alpha) / (1.0 + alpha)
