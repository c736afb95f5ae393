"""Lubricant properties: Vogel viscosity, the liner temperature, Häggström cavitation scaling.

docs/model.md 3.2 and 3.4. Temperatures are in kelvin. The Häggström model (paper eq. 2-4) scales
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
import math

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
    return _viscosity(temperature, math.nan, a, b, c, 1.0)


def oil_viscosity(temperature: ArrayLike, oil: Oil) -> NDArray:
    """Full-film viscosity eta0 [Pa s] of the case's oil at the given temperatures [K]."""
    constant = math.nan if oil.constant_viscosity is None else oil.constant_viscosity
    return _viscosity(temperature, constant, oil.vogel_a, oil.vogel_b, oil.vogel_c, oil.viscosity_scale)


def _viscosity(temperature: ArrayLike, constant: float, a: float, b: float, c: float, scale: float) -> NDArray:
    from hifi_solver._kernels import oil_viscosity as kernel

    temperature = np.asarray(temperature, dtype=float)
    if math.isnan(constant) and np.any(temperature + c <= 0):
        raise ValueError(
            f"temperature = {temperature.min():g} K is not allowed: the Vogel law needs T + c > 0 (c = {c:g} K)"
        )
    flat = kernel(np.ascontiguousarray(temperature.ravel()), constant, a, b, c, scale)
    return flat.reshape(temperature.shape)


def liner_temperature(travel: ArrayLike, liner: Liner, engine: Engine) -> NDArray:
    """Liner temperature [K] at distance ``travel`` [m] below the ring's TDC position.

    A natural cubic spline through the TDC (0), mid-stroke (stroke/2) and BDC (stroke) values.
    Beyond the stroke (film nodes above TDC or below BDC) it continues linearly with the end
    slope, which keeps it twice continuously differentiable since a natural spline has zero
    curvature at its ends.
    """
    from hifi_solver._kernels import spline_linear_ends

    breaks, coefficients = _liner_spline(liner, engine)
    travel = np.asarray(travel, dtype=float)
    return spline_linear_ends(breaks, coefficients, np.ascontiguousarray(travel.ravel())).reshape(travel.shape)


@functools.lru_cache(maxsize=64)
def _liner_spline(liner: Liner, engine: Engine) -> tuple[NDArray, NDArray]:
    """Breaks and piece coefficients of one liner's spline, built once (the solver asks every step)."""
    knots = np.array([0.0, engine.stroke / 2, engine.stroke])
    values = np.array([liner.temperature_tdc, liner.temperature_mid, liner.temperature_bdc])
    spline = CubicSpline(knots, values, bc_type="natural")
    return np.ascontiguousarray(spline.x), np.ascontiguousarray(spline.c)


def haggstrom_fraction(pressure: ArrayLike, beta: float) -> tuple[NDArray, NDArray]:
    """The Häggström step f(p) and its derivative df/dp [1/Pa] (paper eq. 2)."""
    from hifi_solver._kernels import haggstrom_fraction as kernel

    pressure = np.asarray(pressure, dtype=float)
    fraction, derivative = kernel(np.ascontiguousarray(pressure.ravel()), float(beta))
    return fraction.reshape(pressure.shape), derivative.reshape(pressure.shape)


def cavitation_scale(fraction: ArrayLike, alpha: float) -> NDArray:
    """Density and viscosity factor (f + alpha) / (1 + alpha) of the Häggström model (eq. 3-4)."""
    from hifi_solver._kernels import cavitation_scale as kernel

    fraction = np.asarray(fraction, dtype=float)
    return kernel(np.ascontiguousarray(fraction.ravel()), float(alpha)).reshape(fraction.shape)
