"""The viscous friction of a land (hifi_solver.film.friction.land_friction, the compiled kernel the
cycle solver runs) against the closed forms of simple films, and its derivatives against
central differences.

A smooth gap's shear factors are s_p = h / 2 and s_c = 1 / h. On a parallel gap with a linear
pressure the face differences and the nodal control volumes integrate exactly, so each term is
its closed form to round-off: Poiseuille -(h / 2)(p_end - p_start), Couette -eta U L / h, and no
pressure push; on a tilted gap under a constant pressure the push is -p (h_end - h_start).
"""

import numpy as np
import pytest

from hifi_solver.film.cavitation import Haggstrom
from hifi_solver.film.friction import land_friction
from hifi_solver.film.reynolds import FilmGrid

LAND = 0.2e-3  # [m], the default land's width
VISCOSITY = 0.01  # [Pa s]
# Round-off of sums over 41 nodes of terms of the size of the result.
EXACT = 1e-12


def _smooth_friction(grid, pressure, h, speed, *, factor=None, d_factor=None):
    """land_friction of a smooth gap h (N,) under ``pressure`` (N,)."""
    ones = np.ones_like(h)
    factor = ones if factor is None else factor
    return land_friction(
        grid,
        pressure,
        h,
        speed=speed,
        viscosity=VISCOSITY * ones,
        viscosity_factor=factor,
        d_viscosity_factor_dp=0.0 * ones if d_factor is None else d_factor,
        shear_poiseuille=(h / 2, 0.5 * ones),
        shear_couette=(1 / h, -1 / h**2),
    )


def test_a_parallel_gap_gives_the_closed_forms_of_poiseuille_and_couette_shear():
    grid = FilmGrid(np.linspace(0.0, LAND, 41))
    gap, speed, p_start, p_end = 2e-6, 8.0, 3e6, 0.5e6
    result = _smooth_friction(grid, np.linspace(p_start, p_end, 41), np.full(41, gap), speed)
    poiseuille, couette = -(gap / 2) * (p_end - p_start), -VISCOSITY * speed * LAND / gap
    assert result.poiseuille == pytest.approx(poiseuille, rel=EXACT)
    assert result.couette == pytest.approx(couette, rel=EXACT)
    assert abs(result.pressure_push) <= EXACT * abs(couette)
    assert result.force == pytest.approx(poiseuille + couette, rel=EXACT)
    assert result.d_speed == pytest.approx(couette / speed, rel=EXACT)


def test_a_tilted_gap_under_a_constant_pressure_is_pushed_by_its_rise():
    grid = FilmGrid(np.linspace(0.0, LAND, 41))
    h = np.linspace(1e-6, 4e-6, 41)
    result = _smooth_friction(grid, np.full(41, 2e6), h, 0.0)
    assert result.pressure_push == pytest.approx(-2e6 * (h[-1] - h[0]), rel=EXACT)
    assert abs(result.poiseuille) <= EXACT * abs(result.pressure_push)
    assert result.couette == 0.0


def test_the_derivatives_match_central_differences_through_the_haggstrom_factor():
    rng = np.random.default_rng(3)
    grid = FilmGrid(np.sort(rng.uniform(0.0, LAND, 31)))
    x = grid.nodes / LAND
    pressure = 1e6 * (0.2 + np.sin(np.pi * x) + 0.1 * rng.random(31))  # positive: no kink of max(p, 0)
    h = 1e-6 * (1.5 + x**2 + 0.1 * rng.random(31))
    speed = -6.0
    model = Haggstrom()

    def force(p, gap, u):
        factor, d_factor = model.fill(p)
        return _smooth_friction(grid, p, gap, u, factor=factor, d_factor=d_factor)

    result = force(pressure, h, speed)
    # Central differences of a smooth function: truncation (h^2) and round-off (1e-16 / step) both
    # near 1e-10 of the force at a relative step of 1e-5.
    tolerance = 1e-7 * abs(result.force)
    for name, state, step in (("d_pressure", pressure, 1e-5 * 1e6), ("d_gap", h, 1e-5 * 1e-6)):
        differences = np.empty(31)
        for i in range(31):
            up, down = state.copy(), state.copy()
            up[i] += step
            down[i] -= step
            args_up = (up, h) if name == "d_pressure" else (pressure, up)
            args_down = (down, h) if name == "d_pressure" else (pressure, down)
            differences[i] = (force(*args_up, speed).force - force(*args_down, speed).force) / (2 * step)
        np.testing.assert_allclose(getattr(result, name), differences, rtol=0, atol=tolerance / step, err_msg=name)
    # The force is linear in the speed and in the viscosity factor at fixed pressure.
    assert result.d_speed * speed == pytest.approx(result.couette, rel=EXACT)
    factor, _ = model.fill(pressure)
    assert result.d_viscosity_factor @ factor == pytest.approx(result.couette, rel=EXACT)
