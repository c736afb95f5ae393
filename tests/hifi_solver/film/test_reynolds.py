"""Validation of the film operator and solvers (docs/model.md 6): references, orders, mass, Jacobians."""

from dataclasses import dataclass

import numpy as np
import pytest

from hifi_solver.film.cavitation import CAVITATION_MODELS, Haggstrom, HalfSommerfeld, LinearComplementarity
from hifi_solver.film.reynolds import (
    ROUNDOFF_FACTOR,
    FilmGrid,
    SmoothGap,
    assemble,
    balance_magnitude,
    flank_system,
    solve_stationary,
    solve_transient,
    tridiagonal_matrix,
)
from hifi_solver.integration import bdf_weights
from hifi_solver.reference import (
    double_parabolic_slider,
    inclined_slider_load,
    parabolic_slider_load,
    parallel_squeeze_load,
    parallel_squeeze_pressure,
)

ETA, SPEED = 0.01, 10.0


def fitted_order(sizes, errors) -> float:
    """Slope of log(error) against log(1 / N)."""
    return float(np.polyfit(np.log(1.0 / np.asarray(sizes)), np.log(errors), 1)[0])


# -- references -----------------------------------------------------------------------------------


@pytest.mark.parametrize("model", CAVITATION_MODELS)
def test_inclined_slider_matches_the_analytic_load(model, report):
    length, outlet, ratio = 1e-3, 1e-6, 2.0
    x = np.linspace(0.0, length, 401)
    film = solve_stationary(
        x, outlet * (ratio - (ratio - 1) * x / length), speed=SPEED, viscosity=ETA, cavitation=model
    )
    exact = inclined_slider_load(viscosity=ETA, speed=SPEED, length=length, outlet_gap=outlet, gap_ratio=ratio)
    error = abs(film.load / exact - 1)
    report(f"inclined slider load error, {model}, 401 nodes", error)
    # A converging gap has no sub-ambient pressure, so every model solves the same full film;
    # its second-order error at 400 cells is ~1.3e-5 (see the order test), asserted at 3e-5.
    assert error < 3e-5


def test_full_film_converges_at_second_order(report):
    sizes, errors = (51, 101, 201, 401, 801), []
    exact = inclined_slider_load(viscosity=ETA, speed=SPEED, length=1e-3, outlet_gap=1e-6, gap_ratio=2.0)
    for n in sizes:
        x = np.linspace(0.0, 1e-3, n)
        film = solve_stationary(x, 1e-6 * (2.0 - x / 1e-3), speed=SPEED, viscosity=ETA)
        errors.append(abs(film.load / exact - 1))
    order = fitted_order(sizes, errors)
    report("full-film (inclined slider) convergence order", order)
    assert order == pytest.approx(2.0, abs=0.15)  # central Poiseuille and face-averaged Couette terms


@pytest.mark.parametrize(("model", "expected"), [("haggstrom", 1.0), ("lcp", 2.0)])
def test_cavitating_film_convergence_order(model, expected, report):
    """Load on the double parabolic slider against a 12800-cell solution.

    Häggström transports the density front with the upwinded fill through the cavitated zone:
    first order. LCP carries pressure only where the film is full and ends it at p = 0 with a
    zero gradient, so its load converges at the full-film order; its fill is first order.
    """
    reference = solve_stationary(*double_parabolic_slider(6401), speed=SPEED, viscosity=ETA, cavitation=model)
    sizes, errors = (101, 201, 401, 801), []
    for n in sizes:
        film = solve_stationary(*double_parabolic_slider(n), speed=SPEED, viscosity=ETA, cavitation=model)
        errors.append(abs(film.load / reference.load - 1))
    order = fitted_order(sizes, errors)
    report(f"cavitating (double parabolic slider) load convergence order, {model}", order)
    assert order == pytest.approx(expected, abs=0.3)  # +-0.3: 4 refinements against a finite reference


def test_parabolic_slider_with_reynolds_conditions(report):
    radius, min_gap, speed = 0.01, 1e-6, 2.0
    contact = np.sqrt(radius * min_gap)
    # Inlet 50 sqrt(R h0) upstream (the reference assumes a flooded inlet at infinity), nodes
    # clustered at the minimum gap by an asinh map.
    x = 2 * contact * np.sinh(np.linspace(np.arcsinh(-25.0), np.arcsinh(5.0), 1600))
    film = solve_stationary(x, min_gap + x**2 / (2 * radius), speed=speed, viscosity=ETA, cavitation="lcp")
    exact = parabolic_slider_load(viscosity=ETA, speed=speed, radius=radius, min_gap=min_gap)
    error = film.load / exact - 1
    report("parabolic slider (LCP) load error against 4.895 eta u_m R / h0", error)
    assert abs(error) < 3e-3  # docs/model.md 6: 0.3 %


def test_constant_gap_squeeze_is_exact_and_its_load_is_the_trapezoidal_parabola(report):
    length, gap, approach = 0.8e-3, 2e-6, 1e-3
    rng = np.random.default_rng(3)
    y = np.sort(np.concatenate([[0.0, length], rng.uniform(0.0, length, 40)]))  # non-uniform on purpose
    grid = FilmGrid(y)
    h = np.full(y.size, gap)
    viscosity = np.full(y.size, ETA)
    # Prescribed dh/dt = -V enters as the storage rate V_i dh/dt (history), the pressure is linear.
    system = flank_system(grid, np.zeros(y.size), h, viscosity=viscosity, rate=0.0, history=-grid.volumes * approach)
    pressure = np.zeros(y.size)
    pressure[1:-1] = -np.linalg.solve(tridiagonal_matrix(system.d_pressure).toarray(), system.residual)
    exact = parallel_squeeze_pressure(y, viscosity=ETA, length=length, gap=gap, approach_speed=approach)
    error = np.max(np.abs(pressure - exact)) / exact.max()
    report("constant-gap squeeze pressure, max relative error (non-uniform grid)", error)
    assert error < 1e-12  # exact for a parabola: only round-off remains
    # The trapezoidal rule on an exact parabola errs by sum dx^3 p'' / 12, known in closed form.
    curvature = 12 * ETA * approach / gap**3
    trapezoid = (
        parallel_squeeze_load(viscosity=ETA, length=length, gap=gap, approach_speed=approach)
        - np.sum(np.diff(y) ** 3) * curvature / 12
    )
    assert grid.integrate(pressure) == pytest.approx(trapezoid, rel=1e-12)


# -- mass conservation ---------------------------------------------------------------------------


@pytest.mark.parametrize("model", CAVITATION_MODELS)
def test_steady_flow_is_the_same_through_every_face(model, report):
    film = solve_stationary(*double_parabolic_slider(201), speed=SPEED, viscosity=ETA, cavitation=model)
    spread = np.ptp(film.face_flux) / abs(film.flow)
    report(f"steady face-flux spread, {model}", spread)
    assert spread < 1e-8  # docs/model.md 6; the Newton tolerance (1e-12 of the flux scale) sets ~1e-13


@pytest.mark.parametrize("model", CAVITATION_MODELS)
def test_transient_land_conserves_mass_with_the_time_scheme_weights(model, report):
    x = np.linspace(-0.125e-3, 0.125e-3, 61)
    half = 0.125e-3

    def gap_at(t):  # sliding over a parabolic land that squeezes and tilts
        return (
            1.0e-6
            + 0.5e-6 * np.sin(2 * np.pi * 50 * t)
            + 1.2e-6 * (x / half) ** 2
            + 0.3e-6 * np.sin(2 * np.pi * 100 * t) * (x / half)
        )

    times = np.concatenate([np.linspace(0.0, 2e-3, 31), 2e-3 + np.cumsum(np.geomspace(6e-5, 2e-4, 8))])
    film = solve_transient(
        x, times, gap_at, speed=lambda t: 5.0 * np.cos(2 * np.pi * 20 * t), viscosity=0.008, cavitation=model
    )
    error = np.max(np.abs(film.mass_error)) / np.max(np.abs(film.inflow))
    report(f"transient mass balance error per step, {model}", error)
    assert error < 1e-10  # docs/model.md 6; the flux residual tolerance (1e-12) bounds it
    # The same balance rebuilt here from the stored volumes and the BDF2 weights, independent of
    # the solver's own history bookkeeping (a swapped history would be off by ~1e-2).
    independent = []
    for n in range(1, times.size):
        weights = bdf_weights(times[n] - times[n - 1], times[n - 1] - times[n - 2] if n >= 2 else None)
        rate = sum(w * film.stored[n - k] for k, w in enumerate(weights))
        independent.append(rate + film.outflow[n] - film.inflow[n])
    assert np.max(np.abs(independent)) / np.max(np.abs(film.inflow)) < 1e-10
    assert np.ptp(film.stored) > 0.1 * film.stored.mean()  # the squeeze really moved oil in and out


def test_lcp_solution_is_complementary(report):
    film = solve_stationary(*double_parabolic_slider(401), speed=SPEED, viscosity=ETA, cavitation="lcp")
    scale = film.pressure.max()
    assert film.pressure.min() >= -1e-10 * scale  # FB residual 1e-12 bounds the violation
    assert film.fill.min() >= 0.0
    assert film.fill.max() <= 1.0 + 1e-12
    violation = np.max(np.abs(film.pressure / scale * (1.0 - film.fill)))
    report("LCP complementarity violation max|p (1 - theta)| / p_max", violation)
    assert violation < 1e-10
    assert film.fill.min() < 0.7  # the case does cavitate


def test_haggstrom_approaches_lcp_as_beta_falls(report):
    x, h = double_parabolic_slider(401)
    pad_two = x >= 1e-3

    def pad_two_load(film):
        return FilmGrid(x[pad_two]).integrate(np.maximum(film.pressure[pad_two], 0.0))

    lcp = pad_two_load(solve_stationary(x, h, speed=SPEED, viscosity=ETA, cavitation="lcp"))
    differences = []
    for beta in (2e5, 5e4, 1e4):
        haggstrom = pad_two_load(solve_stationary(x, h, speed=SPEED, viscosity=ETA, beta=beta))
        differences.append(abs(haggstrom - lcp) / lcp)
        report(f"pad-2 load difference Häggström - LCP at beta = {beta:g} Pa", differences[-1])
    assert differences[0] > differences[1] > differences[2]
    assert lcp > 0.2 * pad_two_load(solve_stationary(x, h, speed=SPEED, viscosity=ETA, cavitation="half_sommerfeld"))


def test_half_sommerfeld_drops_negative_pressures_from_the_load():
    x, h = double_parabolic_slider(201)
    film = solve_stationary(x, h, speed=SPEED, viscosity=ETA, cavitation="half_sommerfeld")
    assert film.pressure.min() < 0
    assert film.load == pytest.approx(FilmGrid(x).integrate(np.maximum(film.pressure, 0)), rel=1e-15)
    np.testing.assert_array_equal(film.fill, 1.0)


# -- Jacobians ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RoughLikeGap:
    """A gap whose coefficients differ from the smooth ones, to exercise every derivative."""

    def poiseuille(self, h):
        return h**3 + 0.3e-6 * h**2, 3 * h**2 + 0.6e-6 * h

    def couette(self, h):
        return 2 * (h + 0.2e-6) - (h + 0.1e-6 * h / (h + 1e-6)), 1.0 - 0.1e-12 / (h + 1e-6) ** 2

    def mean_gap(self, h):
        return h + 0.2e-6, np.ones_like(h)


def _states(model):
    rng = np.random.default_rng(11)
    n = 25
    x = np.sort(np.concatenate([[0.0, 0.3e-3], rng.uniform(0.0, 0.3e-3, n - 2)]))
    h = 1.5e-6 + 1e-6 * rng.uniform(size=n)
    # Pressures across the Häggström transition and above it, away from its joints (f is C1
    # there; finite differences straddling a joint would see its second derivative jump).
    pressure = rng.choice([-1.5e5, -0.6e5, -0.3e5, 2e5, 8e5], size=n) + rng.uniform(-1e4, 1e4, n)
    pressure[[0, -1]] = [1e4, 0.0]
    fill = np.clip(0.6 + 0.5 * rng.uniform(size=n), None, 1.0) if model.complementarity else None
    return x, h, pressure, fill


@pytest.mark.parametrize("model", [Haggstrom(), LinearComplementarity(pressure_scale=5e5), HalfSommerfeld()],
                         ids=lambda m: m.name)  # fmt: skip
@pytest.mark.parametrize("speed", [3.0, -2.0])
@pytest.mark.parametrize("gap", [SmoothGap(), RoughLikeGap()], ids=["smooth", "rough"])
def test_jacobian_blocks_match_finite_differences(model, speed, gap):
    x, h, pressure, fill = _states(model)
    grid = FilmGrid(x)
    viscosity = np.full(x.size, ETA) * (1 + 0.2 * np.sin(np.arange(x.size)))
    history = 1e-3 * np.cos(np.arange(x.size))

    def system_at(p=pressure, g=h, theta=fill):
        return assemble(grid, p, g, speed=speed, viscosity=viscosity, gap=gap, model=model, fill=theta,
                        rate=250.0, history=history)  # fmt: skip

    base = system_at()

    def central(perturb, size, step):
        columns = []
        for j in range(size):
            plus, minus = perturb(j, step[j]), perturb(j, -step[j])
            columns.append((plus - minus) / (2 * step[j]))
        return np.array(columns).T

    interior = np.arange(1, x.size - 1)
    dp = 1e-3 * np.maximum(np.abs(pressure), 1e3)

    def by_pressure(j, delta):
        p = pressure.copy()
        p[interior[j]] += delta
        return system_at(p=p).residual

    # Relative to the column scale: central differences err by O(step^2) of the smooth parts.
    def assert_block(analytic, numeric, what):
        scale = np.max(np.abs(numeric)) + 1e-300
        np.testing.assert_allclose(analytic, numeric, rtol=0, atol=1e-6 * scale, err_msg=what)

    assert_block(tridiagonal_matrix(base.d_pressure).toarray(), central(by_pressure, interior.size, dp[interior]),
                 "d residual / d pressure")  # fmt: skip

    dh = 1e-6 * h

    def by_gap(j, delta):
        g = h.copy()
        g[j] += delta
        return system_at(g=g).residual

    assert_block(tridiagonal_matrix(base.d_gap, columns="all").toarray(), central(by_gap, x.size, dh),
                 "d residual / d gap")  # fmt: skip

    step = 1e-6 * abs(speed)
    numeric_speed = (
        assemble(grid, pressure, h, speed=speed + step, viscosity=viscosity, gap=gap, model=model, fill=fill,
                 rate=250.0, history=history).residual
        - assemble(grid, pressure, h, speed=speed - step, viscosity=viscosity, gap=gap, model=model, fill=fill,
                   rate=250.0, history=history).residual
    ) / (2 * step)  # fmt: skip
    assert_block(base.d_speed, numeric_speed, "d residual / d speed")

    if model.complementarity:
        df = np.full(interior.size, 1e-6)

        def by_fill(j, delta):
            theta = fill.copy()
            theta[interior[j]] += delta
            return system_at(theta=theta).residual

        assert_block(
            tridiagonal_matrix(base.d_fill).toarray(), central(by_fill, interior.size, df), "d residual / d fill"
        )
        _, dphi_dp, dphi_dfill = model.fischer_burmeister(pressure[interior], fill[interior])
        step = 1e-3
        numeric_p = (model.fischer_burmeister(pressure[interior] + step, fill[interior])[0]
                     - model.fischer_burmeister(pressure[interior] - step, fill[interior])[0]) / (2 * step)  # fmt: skip
        assert_block(dphi_dp, numeric_p, "d phi / d pressure")
        numeric_fill = (model.fischer_burmeister(pressure[interior], fill[interior] + 1e-7)[0]
                        - model.fischer_burmeister(pressure[interior], fill[interior] - 1e-7)[0]) / 2e-7  # fmt: skip
        assert_block(dphi_dfill, numeric_fill, "d phi / d fill")


# -- bad input ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("x", "h", "kwargs", "name"),
    [
        ([0.0, 2e-4, 1e-4], [1e-6] * 3, {}, "x"),
        ([0.0, 1e-4, 2e-4], [1e-6, 0.0, 1e-6], {}, "h"),
        ([0.0, 1e-4, 2e-4], [1e-6, np.nan, 1e-6], {}, "h"),
        ([0.0, 1e-4, np.inf], [1e-6] * 3, {}, "x"),
        ([0.0, 1e-4, 2e-4], [1e-6] * 4, {}, "h"),
        ([0.0, 1e-4, 2e-4], [1e-6] * 3, {"cavitation": "elrod"}, "cavitation"),
        ([0.0, 1e-4, 2e-4], [1e-6] * 3, {"viscosity": [0.01, 0.01]}, "viscosity"),
        ([0.0, 1e-4, 2e-4], [1e-6] * 3, {"beta": -1.0}, "beta"),
        ([0.0, 1e-4, 2e-4], [1e-6] * 3, {"a11": [1e-18, -1e-18, 1e-18]}, "a11"),
        ([0.0, 1e-4, 2e-4], [1e-6] * 3, {"speed": float("nan")}, "speed"),
    ],
)
def test_bad_input_names_the_argument(x, h, kwargs, name):
    arguments = {"speed": 1.0, "viscosity": 0.01, **kwargs}
    with pytest.raises(ValueError, match=rf"^{name} = "):
        solve_stationary(x, h, **arguments)


def test_transient_with_boundary_pressures_that_change_in_time(report):
    x = np.linspace(0.0, 0.25e-3, 41)
    times = np.linspace(0.0, 1e-3, 21)
    film = solve_transient(
        x, times, lambda t: 1.2e-6 + 1.2e-6 * ((x - 0.125e-3) / 0.125e-3) ** 2, speed=lambda t: 2.0,
        viscosity=0.008, pressure_ends=lambda t: (2e5 * t / 1e-3, 1e5),
    )  # fmt: skip
    np.testing.assert_allclose(film.pressure[:, 0], 2e5 * times / 1e-3, rtol=1e-15)
    np.testing.assert_allclose(film.pressure[:, -1], 1e5, rtol=1e-15)
    error = np.max(np.abs(film.mass_error)) / np.max(np.abs(film.inflow))
    report("transient mass balance error with moving boundary pressures", error)
    assert error < 1e-10


def test_small_beta_converges_through_continuation_when_newton_alone_fails(report):
    x, h = double_parabolic_slider(401)
    direct = solve_stationary(x, h, speed=SPEED, viscosity=ETA, beta=2e5)
    small = solve_stationary(x, h, speed=SPEED, viscosity=ETA, beta=2e3)
    report("Newton iterations at beta = 2e5 Pa, 801 nodes", direct.iterations)
    report("Newton iterations (continuation steps) at beta = 2e3 Pa, 801 nodes",
           f"{small.iterations} ({small.continuation_steps})")  # fmt: skip
    assert direct.continuation_steps == 0
    assert small.continuation_steps > 0  # 60 Newton iterations from ambient pressure do not suffice here
    assert np.ptp(small.face_flux) / abs(small.flow) < 1e-8  # and the continued solution is converged


def test_squeeze_term_is_second_order_in_time(report):
    """Parallel plates with a prescribed h(t): exact in space, so the pressure error at the end is
    the variable-step BDF2 approximation of dh/dt alone; its order must be 2."""
    length, h0, omega = 0.5e-3, 2e-6, 2 * np.pi * 50
    x = np.linspace(0.0, length, 11)

    def gap_at(t):
        return np.full(x.size, h0 * (1 + 0.3 * np.sin(omega * t)))

    end = 3.1e-3
    errors, sizes = [], (20, 40, 80, 160)
    for count in sizes:
        # Steps alternating by a factor 1.5 (variable-step BDF2), ending at `end`.
        pattern = np.tile([1.0, 1.5], count // 2)
        times = np.concatenate([[0.0], np.cumsum(pattern) / pattern.sum() * end])
        film = solve_transient(x, times, gap_at, speed=lambda t: 0.0, viscosity=ETA, cavitation="half_sommerfeld")
        rate = h0 * 0.3 * omega * np.cos(omega * end)
        exact = parallel_squeeze_pressure(x, viscosity=ETA, length=length, gap=gap_at(end)[0], approach_speed=-rate)
        errors.append(abs(film.pressure[-1][5] - exact[5]) / np.abs(exact).max())
    order = fitted_order(sizes, errors)
    report("BDF2 squeeze film, fitted order in time", order)
    assert order == pytest.approx(2.0, abs=0.2)  # BDF2's local differentiation error is O(dt^2)


# -- round-off: fine grids, large gap ratios, long inlets (issue 17) ---------------------------------
#
# On 10^4 to 4 10^4 nodes with gap ratios of 10^3 to 10^4 the terms of a balance row cancel to
# ~1e-11 of the flux scale, above the 1e-12 tolerance: Newton stagnated there and each of these
# cases raised "did not converge" until the round-off bound (reynolds.ROUNDOFF_FACTOR) let it stop.

EPS = float(np.finfo(float).eps)


def inclined_slider(gap_ratio, nodes, length=1e-3, outlet=1e-6):
    """Uniform nodes and the gap of the inclined slider of inclined_slider_load (full film at any ratio)."""
    x = np.linspace(0.0, length, nodes)
    return x, outlet * (gap_ratio - (gap_ratio - 1) * x / length)


def long_inlet_slider(reach, nodes, *, radius=0.01, min_gap=1e-6, uniform=False):
    """The cylinder-on-plane gap h0 + x^2 / (2 R) from ``reach`` contact half-widths sqrt(R h0) upstream
    to 5 downstream (gap ratio 1 + reach^2 / 2), the nodes uniform or clustered at h0 by an asinh map."""
    contact = np.sqrt(radius * min_gap)
    if uniform:
        x = contact * np.linspace(-reach, 5.0, nodes)
    else:
        x = 2 * contact * np.sinh(np.linspace(np.arcsinh(-reach / 2), np.arcsinh(2.5), nodes))
    return x, min_gap + x**2 / (2 * radius)


def roundoff_figures(film, h, speed, cavitation):
    """The solution's balance rows against their terms: max |r| / (eps sum|terms|) over the rows,
    and the largest row magnitude relative to the flow (its round-off is the faces' precision)."""
    x = film.x
    grid, viscosity = FilmGrid(x), np.full(x.size, ETA)
    model = LinearComplementarity(pressure_scale=film.pressure.max()) if cavitation == "lcp" else Haggstrom()
    residual = assemble(grid, film.pressure, h, speed=speed, viscosity=viscosity, gap=SmoothGap(), model=model,
                        fill=film.fill).residual  # fmt: skip
    magnitude = balance_magnitude(grid, film.pressure, film.fill, h, speed=speed, viscosity=viscosity, gap=SmoothGap())
    return float(np.max(np.abs(residual) / (EPS * magnitude))), float(magnitude.max() / abs(film.flow))


def assert_faces_agree_to_roundoff(film, largest_magnitude, report, what):
    spread = np.ptp(film.face_flux) / abs(film.flow)
    report(f"face-flux spread, {what}", spread)
    # Each face flux carries the rounding of its own terms, a few eps of the largest row's
    # magnitudes: ROUNDOFF_FACTOR eps of it bounds the spread (1e-7 of the flow on the 2e4-node
    # slider of gap ratio 1e4). The first iterate within the row bound, before its refining
    # Newton step, misses it (1.5e-7 there): its row errors are coherent and add up face by face.
    assert spread <= ROUNDOFF_FACTOR * EPS * largest_magnitude


def test_balance_magnitude_is_the_sum_of_the_row_terms():
    x = np.array([0.0, 1e-4, 3e-4])
    h, pressure, fill = np.full(3, 1e-6), np.array([1e5, -2e5, 0.0]), np.array([1.0, 0.5, 0.25])
    conductance = 1e-18 / (12 * ETA)
    # Face 0: conductance (|p0| + |p1|) / dx0 + |u / 2 b fill_0|; face 1 the same with fill_1 (u > 0).
    faces = conductance * np.array([3e5 / 1e-4, 2e5 / 2e-4]) + 0.5 * 3.0 * 1e-6 * fill[:2]
    magnitude = balance_magnitude(FilmGrid(x), pressure, fill, h, speed=3.0, viscosity=np.full(3, ETA),
                                  gap=SmoothGap(), storage=np.array([0.0, -7e-9, 0.0]))  # fmt: skip
    np.testing.assert_allclose(magnitude, [faces.sum() + 7e-9], rtol=1e-15)
    upwind_left = balance_magnitude(FilmGrid(x), pressure, fill, h, speed=-3.0, viscosity=np.full(3, ETA),
                                    gap=SmoothGap())  # fmt: skip
    np.testing.assert_allclose(upwind_left, [faces.sum() + 0.5 * 3.0 * 1e-6 * (fill[2] - fill[0])], rtol=1e-15)


def test_fine_grid_full_film_of_gap_ratio_1e4_converges_at_roundoff(report):
    """20 001 nodes, gap falling 10^4-fold: both models raised at a stagnated 2.1-2.4e-12 before."""
    x, h = inclined_slider(1e4, 20001)
    films = {model: solve_stationary(x, h, speed=SPEED, viscosity=ETA, cavitation=model)
             for model in ("lcp", "haggstrom")}  # fmt: skip
    for model, film in films.items():
        ratio, largest = roundoff_figures(film, h, SPEED, model)
        report(f"max |row residual| / (eps sum|terms|), inclined slider 1e4, 20001 nodes, {model}", ratio)
        # The case is one that float64 cannot take to the tolerance (its rows stagnate at 0.45-0.58
        # eps of their terms), and the accepted rows are inside the bound.
        assert 0.1 < ratio <= ROUNDOFF_FACTOR
        assert_faces_agree_to_roundoff(film, largest, report, f"inclined slider 1e4, 20001 nodes, {model}")
    # A converging gap never cavitates: both models solve the same full film, so they agree to
    # the round-off of two solves (1e-14 measured), far inside 1e-10.
    assert films["lcp"].fill.min() == pytest.approx(1.0, abs=1e-12)
    assert films["haggstrom"].load == pytest.approx(films["lcp"].load, rel=1e-10)


def test_fine_grid_inclined_slider_keeps_second_order_down_to_roundoff(report):
    """Gap ratio 10^3 on 10^4 to 4 10^4 nodes (the finest raised before): the load error against
    the analytic one keeps falling at second order, so no round-off spoils the accepted solutions."""
    exact = inclined_slider_load(viscosity=ETA, speed=SPEED, length=1e-3, outlet_gap=1e-6, gap_ratio=1e3)
    sizes, errors = (10001, 20001, 40001), []
    for n in sizes:
        film = solve_stationary(*inclined_slider(1e3, n), speed=SPEED, viscosity=ETA)
        errors.append(abs(film.load / exact - 1))
    order = fitted_order(sizes, errors)
    report("inclined slider 1e3 load error at 40001 nodes", errors[-1])
    report("inclined slider 1e3, 1e4-4e4 nodes, fitted order", order)
    assert order == pytest.approx(2.0, abs=0.1)  # 3 fine grids deep in the asymptotic range
    assert errors[-1] < 1e-4  # 4.2e-5 measured: the 4e4-node solution is the accurate one


def test_long_inlet_cavitating_lcp_film_converges_at_roundoff(report):
    """A flooded inlet 150 contact half-widths upstream (gap ratio 11 251), 20 001 nodes: LCP
    raised at a stagnated 1.7e-12 before; now it meets the analytic load and conserves mass."""
    x, h = long_inlet_slider(150, 20001)
    film = solve_stationary(x, h, speed=2.0, viscosity=ETA, cavitation="lcp")
    exact = parabolic_slider_load(viscosity=ETA, speed=2.0, radius=0.01, min_gap=1e-6)
    error = film.load / exact - 1
    report("long-inlet parabolic slider (LCP, 20001 nodes) load error against 4.895 eta u_m R / h0", error)
    assert abs(error) < 3e-3  # docs/model.md 6: 0.3 %
    ratio, largest = roundoff_figures(film, h, 2.0, "lcp")
    report("max |row residual| / (eps sum|terms|), long-inlet slider, 20001 nodes, lcp", ratio)
    assert 0.1 < ratio <= ROUNDOFF_FACTOR  # at round-off (0.78 measured), inside the bound
    assert_faces_agree_to_roundoff(film, largest, report, "long-inlet slider, 20001 nodes, lcp")
    scale = film.pressure.max()
    assert film.pressure.min() >= -1e-10 * scale  # the FB rows still meet the 1e-12 tolerance
    assert 0.0 <= film.fill.min() < 0.7  # the film does rupture
    assert film.fill.max() <= 1.0 + 1e-12
    assert np.max(np.abs(film.pressure / scale * (1.0 - film.fill))) < 1e-10


def test_transient_steps_on_a_fine_grid_converge_at_roundoff(report):
    """Häggström on a squeezing inclined slider of gap ratio 10^3, 10 001 nodes: the steady start
    converged before, but its first BDF step raised at a stagnated 1.05e-12."""
    x, h = inclined_slider(1e3, 10001)
    times = np.linspace(0.0, 5e-4, 5)
    film = solve_transient(x, times, lambda t: h + 0.05e-6 * np.sin(2 * np.pi * 100 * t), speed=lambda t: SPEED,
                           viscosity=ETA)  # fmt: skip
    error = np.max(np.abs(film.mass_error)) / np.max(np.abs(film.inflow))
    report("transient mass balance error per step, inclined slider 1e3, 10001 nodes", error)
    assert error < 1e-10  # docs/model.md 6, as on coarse grids: accepting round-off costs no mass


@pytest.mark.parametrize("model", ["lcp", "haggstrom"])
def test_unconverged_newton_still_raises_on_a_fine_grid(model):
    """Two iterations leave the residual orders of magnitude above the fine grid's round-off bound."""
    x, h = long_inlet_slider(150, 20001)
    with pytest.raises(RuntimeError, match=r"did not converge in 2 iterations \(scaled residual .*round-off bound"):
        solve_stationary(x, h, speed=2.0, viscosity=ETA, cavitation=model, max_iterations=2)


@pytest.mark.slow
@pytest.mark.parametrize("model", ["lcp", "haggstrom"])
@pytest.mark.parametrize("nodes", [10001, 40001])
@pytest.mark.parametrize(("reach", "uniform"), [(50, False), (50, True), (150, False), (150, True)])
def test_long_inlets_and_fine_grids_converge_and_meet_the_references(model, nodes, reach, uniform, report):
    """The table of issue 17: every case with 40 001 nodes raised before (both models)."""
    x, h = long_inlet_slider(reach, nodes, uniform=uniform)
    film = solve_stationary(x, h, speed=2.0, viscosity=ETA, cavitation=model)
    what = f"long-inlet slider, reach {reach}, {nodes} nodes, {'uniform' if uniform else 'asinh'}, {model}"
    _, largest = roundoff_figures(film, h, 2.0, model)
    assert_faces_agree_to_roundoff(film, largest, report, what)
    exact = parabolic_slider_load(viscosity=ETA, speed=2.0, radius=0.01, min_gap=1e-6)
    error = film.load / exact - 1
    report(f"load error against 4.895 eta u_m R / h0, {what}", error)
    # LCP has the reference's Reynolds conditions (docs/model.md 6: 0.3 %); Häggström's film ends over
    # its transition width beta instead and carries 0.25-0.43 % less, asserted at 1 %.
    assert abs(error) < (3e-3 if model == "lcp" else 1e-2)
