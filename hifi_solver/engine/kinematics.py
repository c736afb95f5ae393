"""Crank-slider kinematics of the piston (docs/model.md 3.1).

Crank angle theta is 0 at TDC; a four-stroke cycle is 720 deg. With crank radius r = stroke/2
and rod length l the pin height above the crank axis is

    x(theta) = r cos(theta) + sqrt(l^2 - r^2 sin^2(theta)),

and the piston speed U_p = dx/dt is positive up. All functions take crank angles in degrees
as arrays of any shape and return arrays of the same shape; the arithmetic is the compiled
:func:`hifi_solver._kernels.crank_slider`, which the cycle solver calls at every step.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hifi_solver.case import Engine

__all__ = [
    "angular_speed",
    "crank_slider",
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


def crank_slider(crank_angle_deg: ArrayLike, engine: Engine) -> tuple[NDArray, NDArray, NDArray]:
    """Pin height x [m], piston speed U_p [m/s] and acceleration a_p [m/s2] at crank angles [deg]."""
    from hifi_solver._kernels import crank_slider as kernel

    angles = np.asarray(crank_angle_deg, dtype=float)
    flat = kernel(np.ascontiguousarray(angles.ravel()), engine.stroke, engine.rod_length, angular_speed(engine))
    position, speed, acceleration = (values.reshape(angles.shape) for values in flat)
    return position, speed, acceleration


def piston_position(crank_angle_deg: ArrayLike, engine: Engine) -> NDArray:
    """Pin height x above the crank axis [m]; r + l at TDC, l - r at BDC."""
    return crank_slider(crank_angle_deg, engine)[0]


def ring_travel(crank_angle_deg: ArrayLike, engine: Engine) -> NDArray:
    """Distance [m] of the piston below its TDC position, 0 at TDC and the stroke at BDC."""
    return engine.stroke / 2 + engine.rod_length - piston_position(crank_angle_deg, engine)


def piston_speed(crank_angle_deg: ArrayLike, engine: Engine) -> NDArray:
    """Piston speed U_p = dx/dt [m/s], positive up."""
    return crank_slider(crank_angle_deg, engine)[1]


def piston_acceleration(crank_angle_deg: ArrayLike, engine: Engine) -> NDArray:
    """Piston acceleration a_p = d2x/dt2 [m/s2], positive up (constant engine speed)."""
    return crank_slider(crank_angle_deg, engine)[2]
