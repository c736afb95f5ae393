"""Analytic reference solutions, shared by the tests and the documentation.

Each function states the problem it solves exactly; the tests compare the discretised models
against them (DESIGN.md 6).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

# -- lubricant films (hifi_solver.reynolds) ------------------------------------------------------


def inclined_slider_load(
    *, viscosity: float, speed: float, length: float, outlet_gap: float, gap_ratio: float
) -> float:
    """Load per unit width [N/m] of an infinitely wide plane inclined slider, full film.

    Gap falling linearly from gap_ratio * outlet_gap to outlet_gap over ``length``, one surface
    sliding at ``speed`` toward the outlet, ambient pressure at both ends:
    w = 6 eta U L^2 / (h0^2 (k - 1)^2) (ln k - 2 (k - 1) / (k + 1)).
    """
    k = gap_ratio
    return 6 * viscosity * speed * length**2 / (outlet_gap**2 * (k - 1) ** 2) * (math.log(k) - 2 * (k - 1) / (k + 1))


def parabolic_slider_load(*, viscosity: float, speed: float, radius: float, min_gap: float) -> float:
    """Load per unit width [N/m] of a parabolic (cylinder-on-plane) slider, Reynolds cavitation conditions.

    Gap h0 + x^2 / (2 R), one surface sliding at ``speed``, flooded far upstream:
    w = 4.895 eta u_m R / h0 with the mean surface speed u_m = U / 2 (the rigid-cylinder result of
    Martin's problem with the Reynolds exit condition).
    """
    return 4.895 * viscosity * (speed / 2) * radius / min_gap


def parallel_squeeze_pressure(
    x: ArrayLike, *, viscosity: float, length: float, gap: float, approach_speed: float
) -> NDArray:
    """Pressure [Pa] between infinitely wide parallel plates of ``length`` approaching at ``approach_speed``.

    h constant in space, dh/dt = -V, p = 0 at x = 0 and x = L: p = 6 eta V x (L - x) / h^3, a
    parabola (so a 3-point finite-volume scheme reproduces it exactly on any grid).
    """
    x = np.asarray(x, dtype=float)
    return 6 * viscosity * approach_speed * x * (length - x) / gap**3


def parallel_squeeze_load(*, viscosity: float, length: float, gap: float, approach_speed: float) -> float:
    """Load per unit width [N/m] of the parallel squeeze film: eta V L^3 / h^3."""
    return viscosity * approach_speed * length**3 / gap**3


def double_parabolic_slider(nodes_per_pad: int) -> tuple[NDArray, NDArray]:
    """The bearing of the paper's Fig. 4: two 1 mm pads in series, h = h0 + delta xi^2, xi in [-1, 1].

    Pad 1: h0 = 3.0 um, delta = 5.0 um; pad 2: h0 = 3.2 um, delta = 4.8 um (the paper gives no
    geometry; unequal pads keep pad 2 from repeating pad 1). Returns nodes x [m] (2 n - 1,) and
    the gap h [m] at them; at 10 m/s the film ruptures on pad 1 and reforms on pad 2.
    """
    xi = np.linspace(-1.0, 1.0, nodes_per_pad)
    x_pad = (xi + 1.0) * 0.5e-3
    x = np.concatenate([x_pad, 1e-3 + x_pad[1:]])
    h = np.concatenate([3.0e-6 + 5.0e-6 * xi**2, (3.2e-6 + 4.8e-6 * xi**2)[1:]])
    return x, h
