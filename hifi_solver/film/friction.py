"""Friction on the ring: viscous shear with the pressure push on the land faces, and boundary friction.

docs/model.md 3.7 (paper eq. 6-8). All forces are the axial force on the ring per unit bore
circumference [N/m], positive up. On one land, with p_L = max(p, 0),

    F_h = integral over the land of [ -s_p dp_L/dzeta - eta(p) U s_c - p_L dh/dzeta ] dzeta

where s_p, s_c are the shear factors of the smooth ring face (h/2 and 1/h for a smooth gap),
eta(p) the cavitation-scaled viscosity and U the ring's speed on the liner. The last term, the
axial push of the pressure on the curved or twisted face, is as large as the viscous one. The
integrals are discretised on the film grid: face differences for the two gradient terms (the
same faces as the Reynolds fluxes) and the nodal control volumes for the Couette term.

Boundary friction: F_c = -mu_b W_c g, W_c the asperity load. The magnitude of g ramps as the
paper's, clip(|u| / u_lim, 0, 1) (1 for u_lim = 0), on the piston's speed u (or the ring's, with
``interface.friction_speed = "ring"``); its sign is always the ring's sliding speed's on the
liner, so the asperity force opposes sliding and its power is never positive, also while the
ring crosses its groove near a dead centre against the piston's motion
(hifi_solver._kernels.boundary_scaling, applied in the coupled system). Both are computed by
the compiled kernels of :mod:`hifi_solver._kernels`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from hifi_solver.film.reynolds import FilmGrid

__all__ = ["LandFriction", "land_friction"]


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
    from hifi_solver._kernels import land_friction as kernel

    s_p, ds_p = shear_poiseuille
    s_c, ds_c = shear_couette
    arrays = (pressure, h, viscosity, viscosity_factor, d_viscosity_factor_dp, s_p, ds_p, s_c, ds_c)
    contiguous = [np.ascontiguousarray(np.broadcast_to(a, grid.volumes.shape), dtype=float) for a in arrays]
    poiseuille, couette, pressure_push, d_pressure, d_factor, d_gap, d_speed = kernel(
        grid.volumes, *contiguous[:2], float(speed), *contiguous[2:]
    )
    return LandFriction(
        force=poiseuille + couette + pressure_push,
        poiseuille=poiseuille,
        couette=couette,
        pressure_push=pressure_push,
        d_pressure=d_pressure,
        d_viscosity_factor=d_factor,
        d_gap=d_gap,
        d_speed=d_speed,
    )
