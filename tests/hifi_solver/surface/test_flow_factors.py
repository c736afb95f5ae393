import numpy as np
import pytest

from hifi_solver.reference import ridge_flow_factors, sinusoid_gap_moments
from hifi_solver.surface.flow_factors import cell_flow_factors, compute_flow_factors
from hifi_solver.surface.topography import synthetic_liner

H0, AMPLITUDE = 1e-6, 0.5e-6  # [m] mean gap and ridge amplitude of the sinusoid tests
PIXEL = 2e-6  # [m]


def _ridges(pixels: int, across: int = 4) -> np.ndarray:
    """Heights of transverse ridges (varying along x) sampled at pixel centres; mean zero."""
    x = (np.arange(pixels) + 0.5) / pixels
    return np.repeat((-AMPLITUDE * np.cos(2 * np.pi * x))[:, None], across, axis=1)


def _relative(found: dict, expected: dict, names=("a11", "b12", "shear_p", "shear_c")) -> dict:
    return {name: abs(found[name] / expected[name] - 1) for name in names}


def test_smooth_gap_is_exact(report):
    separations = np.array([0.5e-6, 1e-6, 3e-6])
    factors = compute_flow_factors(np.zeros((8, 8)), PIXEL, separations)
    d = separations
    for name, expected in (("a11", d**3), ("a22", d**3), ("b12", d), ("mean_gap", d), ("shear_p", d / 2),
                           ("shear_c", 1 / d)):  # fmt: skip
        # Round-off only: a constant gap has zero correctors.
        np.testing.assert_allclose(getattr(factors, name), expected, rtol=1e-12, err_msg=name)
    report("smooth gap a11 / h^3 - 1 (max)", float(np.max(np.abs(factors.a11 / d**3 - 1))))


@pytest.mark.parametrize("direction", ["transverse", "longitudinal"])
def test_one_dimensional_sinusoid_matches_the_limits(direction, report):
    heights = _ridges(64)
    normal_x = 1.0
    if direction == "longitudinal":
        heights, normal_x = heights.T.copy(), 0.0
    found = cell_flow_factors(np.clip(H0 - heights, 0, None), PIXEL)
    expected = ridge_flow_factors(sinusoid_gap_moments(H0, AMPLITUDE), normal_x)
    errors = _relative(found, expected)
    for name, error in errors.items():
        report(f"{direction} sinusoid {name} relative error", error)
    # The bound. The half-cell face fluxes make a 1D gap exact on the pixels, and the pixel
    # means of a smooth periodic function converge spectrally, so the error is near round-off.
    assert max(errors.values()) < 1e-3, errors


def test_closed_line_stops_the_flow_across_it_but_not_along_it():
    gap = np.clip(H0 - _ridges(32), 0, None)
    gap[5, :] = 0.0  # a closed line across the sliding direction: no percolation along x
    found = cell_flow_factors(gap, PIXEL)
    # Zero up to the round-off of the corrector solve (1e-12 of the open-gap values).
    assert abs(found["a11"]) < 1e-12 * H0**3
    assert abs(found["b12"]) < 1e-12 * H0
    assert found["a22"] > 0.5 * H0**3  # the open rows still conduct along y
    assert found["open_fraction"] == pytest.approx(31 / 32)


def test_nearly_closed_rough_gap_is_solved_without_a_singular_system():
    surface = synthetic_liner(patch_size=64 * PIXEL, pixels=64, rk=0.6e-6, rpk=0.2e-6, rvk=1.5e-6,
                              honing_angle_deg=40.0, seed=3)  # fmt: skip
    d = np.quantile(surface.heights, [0.2, 0.5, 0.8])  # 80 %, 50 %, 20 % of the pixels closed
    factors = compute_flow_factors(surface.heights, PIXEL, d)
    for name in ("a11", "a22", "b12", "shear_p", "shear_c"):
        values = getattr(factors, name)
        assert np.all(np.isfinite(values)), (name, values)
        assert np.all(values >= 0), (name, values)
    assert np.all(np.diff(factors.a11) > 0)


def test_isotropic_surface_has_a11_equal_a22_within_its_sampling_scatter(report):
    rng = np.random.default_rng(7)
    ratios = []
    for _ in range(8):
        # Isotropic Gaussian roughness: white noise smoothed by an isotropic Gaussian kernel.
        noise = rng.standard_normal((32, 32))
        k = np.fft.fftfreq(32)
        kernel = np.exp(-((np.pi * 3.0) ** 2) * (k[:, None] ** 2 + k[None, :] ** 2) / 2)
        heights = np.fft.ifft2(np.fft.fft2(noise) * kernel).real
        heights *= 0.3e-6 / heights.std()
        found = cell_flow_factors(np.clip(1e-6 - heights, 0, None), PIXEL)
        ratios.append(found["a11"] / found["a22"] - 1)
    ratios = np.array(ratios)
    standard_error = ratios.std(ddof=1) / np.sqrt(ratios.size)
    report("isotropic a11/a22 - 1, mean of 8 surfaces", float(ratios.mean()))
    report("isotropic a11/a22 - 1, standard error", float(standard_error))
    # Three standard errors: a true anisotropy would show as a mean offset beyond the scatter.
    assert abs(ratios.mean()) < 3 * standard_error
    assert ratios.std(ddof=1) < 0.2  # a 32 x 32 patch is a fair sample: scatter of a few %


def test_rotating_a_cross_hatch_by_90_degrees_swaps_a11_and_a22(report):
    surface = synthetic_liner(patch_size=64 * PIXEL, pixels=64, rk=0.6e-6, rpk=0.2e-6, rvk=1.5e-6,
                              honing_angle_deg=40.0, seed=1)  # fmt: skip
    d = np.array([0.4e-6, 1.0e-6])
    plain = compute_flow_factors(surface.heights, PIXEL, d)
    rotated = compute_flow_factors(np.rot90(surface.heights), PIXEL, d)
    report("cross-hatch a22/a11 at 1 um", float(plain.a22[1] / plain.a11[1]))
    assert np.all(plain.a22 > 1.2 * plain.a11)  # the valleys run mostly across the sliding direction
    # The rotation maps the pixel grid onto itself: equal up to the direct solver's round-off.
    np.testing.assert_allclose(rotated.a11, plain.a22, rtol=1e-9)
    np.testing.assert_allclose(rotated.a22, plain.a11, rtol=1e-9)


def test_oblique_ridges_converge_at_second_order(report):
    # Ridges along the lattice direction normal to (1, 2): a 2D gap on the grid with a 1D exact
    # answer, h = h0 + A cos(2 pi (x + 2 y) / L).
    normal_x = 1 / np.sqrt(5)
    expected = ridge_flow_factors(sinusoid_gap_moments(H0, AMPLITUDE), normal_x)
    sizes, errors = [16, 32, 64, 128], {name: [] for name in ("a11", "b12", "shear_p", "shear_c")}
    for n in sizes:
        x = (np.arange(n) + 0.5) / n
        gap = H0 + AMPLITUDE * np.cos(2 * np.pi * (x[:, None] + 2 * x[None, :]))
        found = cell_flow_factors(gap, PIXEL * 64 / n)
        for name, error in _relative(found, expected).items():
            errors[name].append(error)
    for name, values in errors.items():
        order = -np.polyfit(np.log(sizes), np.log(values), 1)[0]
        report(f"oblique ridges {name} fitted order", float(order))
        report(f"oblique ridges {name} error at 128^2", values[-1])
        # Second-order finite volumes; 0.3 leaves room for the pre-asymptotic coarsest grid.
        assert abs(order - 2) < 0.3, (name, order, values)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="strictly increasing"):
        compute_flow_factors(np.zeros((4, 4)), PIXEL, [2e-6, 1e-6])
    with pytest.raises(ValueError, match="non-finite"):
        compute_flow_factors(np.full((4, 4), np.nan), PIXEL, [1e-6])
    with pytest.raises(ValueError, match="pixel_size"):
        compute_flow_factors(np.zeros((4, 4)), -1.0, [1e-6])
    with pytest.raises(ValueError, match="negative"):
        cell_flow_factors(-np.ones((4, 4)), PIXEL)


def _moving_ridges_mean_flux(*, speed, gradient, viscosity, periods, nodes_per_period, steps):
    """Time-averaged flux [m^2/s] at a fixed point under transverse ridges moving at ``speed``, smooth face at rest.

    Fine-scale 1D Reynolds, h(x, t) = H(x - U t) with H = H0 + A cos(2 pi x / lambda), on
    ``periods`` ridge wavelengths with p = 0 and p = -G L at the ends; vertex-centred finite
    volumes whose cell balance integrates dh/dt exactly: -U (H(x_e - U t) - H(x_w - U t)).
    """
    from scipy.linalg import solve_banded

    wavelength = nodes_per_period * PIXEL
    length = periods * wavelength
    nodes = periods * nodes_per_period + 1
    x = np.linspace(0.0, length, nodes)
    faces = (x[:-1] + x[1:]) / 2
    dx = x[1] - x[0]

    def ridge(position):
        return H0 + AMPLITUDE * np.cos(2 * np.pi * position / wavelength)

    middle = nodes // 2  # the face between nodes middle and middle + 1, where the flux is sampled
    fluxes = []
    period = wavelength / speed
    for t in np.arange(steps) * period / steps:
        gap = ridge(faces - speed * t)
        conductance = gap**3 / (12 * viscosity * dx)
        couette = speed * gap / 2
        storage = -speed * (gap[1:] - gap[:-1])  # cell integral of dh/dt, exact
        # Interior balance: q_e - q_w + storage = 0 with q = -c (p_right - p_left) + couette.
        n = nodes - 2
        bands = np.zeros((3, n))
        bands[0, 1:] = -conductance[1:-1]
        bands[1] = conductance[:-1] + conductance[1:]
        bands[2, :-1] = -conductance[1:-1]
        rhs = -(couette[1:] - couette[:-1]) - storage
        rhs[-1] += conductance[-1] * (-gradient * length)
        pressure = np.concatenate([[0.0], solve_banded((1, 1), bands, rhs), [-gradient * length]])
        fluxes.append(-conductance[middle] * (pressure[middle + 1] - pressure[middle]) + couette[middle])
    return float(np.mean(fluxes))


def test_moving_roughness_flux_needs_two_h_t_minus_b12(report):
    speed, gradient, viscosity = 5.0, 2e9, 0.01  # [m/s], [Pa/m], [Pa s]: Poiseuille and Couette comparable
    simulated = _moving_ridges_mean_flux(
        speed=speed, gradient=gradient, viscosity=viscosity, periods=3, nodes_per_period=256, steps=64
    )
    factors = cell_flow_factors(np.clip(H0 - _ridges(256), 0, None), PIXEL)
    poiseuille = factors["a11"] * gradient / (12 * viscosity)
    moving = poiseuille + speed / 2 * (2 * factors["mean_gap"] - factors["b12"])
    at_rest = poiseuille + speed / 2 * factors["b12"]
    report("moving ridges: |q_sim / q(2 h_T - b12) - 1|", abs(simulated / moving - 1))
    report("moving ridges: |q_sim / q(b12) - 1|", abs(simulated / at_rest - 1))
    # The bound; both sides sample smooth periodic functions, so they agree to round-off.
    assert abs(simulated / moving - 1) < 1e-6
    assert abs(simulated / at_rest - 1) > 1e-2  # the at-rest coefficient is wrong by U (h_T - b12) / 2
