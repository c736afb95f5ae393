"""Crank-slider kinematics of the piston (DESIGN.md 3.1).

Crank angle theta is 0 at TDC; a four-stroke cycle is 720 deg. With crank radius r = stroke/2
and rod length l the pin height above the crank axis is

    x(theta) = r cos(theta) + sqrt(l^2 - r^2 sin^2(theta)),

and the piston speed U_p = dx/dt is positive up. All functions take crank angles in degrees
as arrays of any shape and return arrays of the same shape.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hifi_solver.case import Engine

__all__ = [
    "angular_speed",
    "cycle_period",
    "piston_acceleration",
    "piston_position",
    "piston_speed",
    "ring_travel",
]

CYCLE_DEG = 720.0


def angular_speed(engine: Engine) -> float:
    """Crank angular speed omega [rad/s]."""
    return 2.0 * np.pi * engine.speed_rpm / 60.0


def cycle_period(engine: Engine) -> float:
    """Duration of one 720 deg cycle [s]."""
    return CYCLE_DEG / 360.0 * 60.0 / engine.speed_rpm


def _rod_term(engine: Engine, theta: NDArray) -> NDArray:
    r, rod = engine.stroke / 2, engine.rod_length
    return np.sqrt(rod**2 - (r * np.sin(theta)) ** 2)


def piston_position(crank_angle_deg: ArrayLike, engine: Engine) -> NDArray:
    """Pin height x above the crank axis [m]; r + l at TDC, l - r at BDC."""
    theta = np.radians(crank_angle_deg)
    return engine.stroke / 2 * np.cos(theta) + _rod_term(engine, theta)


def ring_travel(crank_angle_deg: ArrayLike, engine: Engine) -> NDArray:
    """Distance [m] of the piston below its TDC position, 0 at TDC and the stroke at BDC."""
    return engine.stroke / 2 + engine.rod_length - piston_position(crank_angle_deg, engine)


def piston_speed(crank_angle_deg: ArrayLike, engine: Engine) -> NDArray:
    """Piston speed U_p = dx/dt [m/s], positive up."""
    theta = np.radians(crank_angle_deg)
    r = engine.stroke / 2
    dx_dtheta = -r * np.sin(theta) - r**2 * np.sin(theta) * np.cos(theta) / _rod_term(engine, theta)
    return angular_speed(engine) * dx_dtheta


def piston_acceleration(crank_angle_deg: ArrayLike, engine: Engine) -> NDArray:
    """Piston acceleration a_p = d2x/dt2 [m/s2], positive up (constant engine speed)."""
    theta = np.radians(crank_angle_deg)
    r = engine.stroke / 2
    root = _rod_term(engine, theta)
    sin, cos = np.sin(theta), np.cos(theta)
    d2x_dtheta2 = -r * cos - r**2 * np.cos(2 * theta) / root - r**4 * sin**2 * cos**2 / root**3
    return angular_speed(engine) ** 2 * d2x_dtheta2
