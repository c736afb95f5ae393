"""Friction on the ring: viscous shear with the pressure push on the land faces, and boundary friction.

DESIGN.md 3.7 (paper eq. 6-8). All forces are the axial force on the ring per unit bore
circumference [N/m], positive up. On one land, with p_L = max(p, 0),

    F_h = integral over the land of [ -s_p dp_L/dzeta - eta(p) U s_c - p_L dh/dzeta ] dzeta

where s_p, s_c are the shear factors of the smooth ring face (h/2 and 1/h for a smooth gap),
eta(p) the cavitation-scaled viscosity and U the ring's speed on the liner. The last term, the
axial push of the pressure on the curved or twisted face, is as large as the viscous one. The
integrals are discretised on the film grid: face differences for the two gradient terms (the
same faces as the Reynolds fluxes) and the nodal control volumes for the Couette term.

Boundary friction: F_c = -mu_b W_c g(speed), g = clip(speed / u_lim, -1, 1), g = sign(speed)
for u_lim = 0, W_c the asperity load.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from hifi_solver.reynolds import FilmGrid

__all__ = ["LandFriction", "boundary_scaling", "land_friction"]


@dataclass(frozen=True)
class LandFriction:
    """Viscous force on one land [N/m] and its derivatives.

    force = poiseuille + couette + pressure_push. d_pressure (N,) is d force / d p at the nodes
    (through p_L and, for Häggström, through the viscosity factor), d_viscosity_factor (N,) the
    derivative with respect to the nodal viscosity factor (the LCP fill), d_gap (N,) with
    respect to the nodal gaps, d_speed with respect to U [N s/m^2].
    """

    force: float
    poiseuille: float
    couette: float
    pressure_push: float
    d_pressure: NDArray
    d_viscosity_factor: NDArray
    d_gap: NDArray
    d_speed: float


def land_friction(
    grid: FilmGrid,
    pressure: NDArray,
    h: NDArray,
    *,
    speed: float,
    viscosity: NDArray,
    viscosity_factor: NDArray,
    d_viscosity_factor_dp: NDArray,
    shear_poiseuille: tuple[NDArray, NDArray],
    shear_couette: tuple[NDArray, NDArray],
) -> LandFriction:
    """Viscous friction of one land (see the module docstring).

    pressure, h, viscosity (eta0 [Pa s]), viscosity_factor (eta / eta0) and its derivative with
    respect to p: nodal arrays (N,); shear factors (s_p [m], ds_p/dh) and (s_c [1/m], ds_c/dh)
    at the nodes; speed U [m/s], the ring's speed relative to the liner.
    """
    positive = pressure > 0.0
    p_load = np.where(positive, pressure, 0.0)
    s_p, ds_p = shear_poiseuille
    s_c, ds_c = shear_couette
    dp_load = np.diff(p_load)
    dh = np.diff(h)
    face_s_p = 0.5 * (s_p[:-1] + s_p[1:])
    face_p_load = 0.5 * (p_load[:-1] + p_load[1:])

    poiseuille = -float(face_s_p @ dp_load)
    couette_density = grid.volumes * viscosity * viscosity_factor * s_c  # [Pa s]
    couette = -speed * float(couette_density.sum())
    pressure_push = -float(face_p_load @ dh)

    # d/d p_L at node i from the faces i-1 (as its right node) and i (as its left node).
    d_p_load = _from_faces(-face_s_p, face_s_p) + _from_faces(-0.5 * dh, -0.5 * dh)
    d_pressure = d_p_load * positive - speed * grid.volumes * viscosity * s_c * d_viscosity_factor_dp
    d_gap = (
        _from_faces(-0.5 * dp_load, -0.5 * dp_load) * ds_p
        - speed * grid.volumes * viscosity * viscosity_factor * ds_c
        + _from_faces(-face_p_load, face_p_load)
    )
    return LandFriction(
        force=poiseuille + couette + pressure_push,
        poiseuille=poiseuille,
        couette=couette,
        pressure_push=pressure_push,
        d_pressure=d_pressure,
        d_viscosity_factor=-speed * grid.volumes * viscosity * s_c,
        d_gap=d_gap,
        d_speed=-float(couette_density.sum()),
    )


def _from_faces(as_right: NDArray, as_left: NDArray) -> NDArray:
    """Nodal sums of face contributions: node i gets as_right[i-1] (face i-1) + as_left[i] (face i)."""
    nodal = np.zeros(as_right.size + 1)
    nodal[1:] += as_right
    nodal[:-1] += as_left
    return nodal


def boundary_scaling(speed: float, u_lim: float) -> tuple[float, float]:
    """g(speed) = clip(speed / u_lim, -1, 1) (sign(speed) when u_lim = 0) and dg/dspeed [s/m]."""
    if u_lim == 0.0:
        return float(np.sign(speed)), 0.0
    ratio = speed / u_lim
    if abs(ratio) >= 1.0:
        return float(np.sign(ratio)), 0.0
    return ratio, 1.0 / u_lim
