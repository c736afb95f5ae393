import numpy as np
import pytest

from hifi_solver.reference import hertz_load, hertz_sphere
from hifi_solver.surface.contact import composite_modulus, contact_curve, solve_contact, upside_down
from hifi_solver.surface.topography import synthetic_liner

E_STAR = 80.9e9  # [Pa] the default liner/ring composite modulus
RADIUS = 10e-3  # [m] sphere radius of the Hertz tests
PATCH = 1e-3  # [m]


def _sphere(pixels: int) -> tuple[np.ndarray, float]:
    pixel = PATCH / pixels
    x = (np.arange(pixels) - pixels // 2) * pixel
    return -(x[:, None] ** 2 + x[None, :] ** 2) / (2 * RADIUS), pixel


def _rough(seed: int = 0, pixels: int = 64) -> tuple[np.ndarray, float]:
    surface = synthetic_liner(patch_size=pixels * 2e-6, pixels=pixels, rk=0.6e-6, rpk=0.2e-6, rvk=1.5e-6,
                              honing_angle_deg=40.0, seed=seed)  # fmt: skip
    return surface.heights, surface.pixel_size[0]


def test_composite_modulus_of_the_default_materials():
    assert composite_modulus(120e9, 0.25, 200e9, 0.3) == pytest.approx(80.9e9, rel=1e-3)  # docs/model.md 3.10


@pytest.mark.parametrize("radius_over_patch", [0.03, 0.06, 0.09])
def test_periodic_hertz_contact_radius_and_peak_pressure(radius_over_patch, report):
    heights, pixel = _sphere(128)
    # The periodic solver shifts the approach (docs/model.md 6), so compare against Hertz at the same load.
    approach = (radius_over_patch * PATCH) ** 2 / RADIUS
    solution, _ = solve_contact(heights, pixel, -approach, e_star=E_STAR, hardness=None)
    load = solution.pressure.sum() * pixel**2
    expected = hertz_sphere(load=load, radius=RADIUS, e_star=E_STAR)
    radius = np.sqrt(np.count_nonzero(solution.pressure > 0) * pixel**2 / np.pi)
    radius_error = radius / expected["contact_radius"] - 1
    peak_error = solution.pressure.max() / expected["peak_pressure"] - 1
    report(f"Hertz periodic a/L={radius / PATCH:.3f}: contact radius error", radius_error)
    report(f"Hertz periodic a/L={radius / PATCH:.3f}: peak pressure error", peak_error)
    assert radius / PATCH <= 0.105  # the range a/L <= 0.1 (the approach only sets it roughly)
    # The 2 %: with a >= 10 pixels, counting contact pixels resolves a to ~1 %.
    assert abs(radius_error) < 0.02
    assert abs(peak_error) < 0.02


@pytest.mark.parametrize("approach", [0.5e-6, 1e-6, 2e-6])
def test_free_boundary_hertz_load_versus_approach(approach, report):
    heights, pixel = _sphere(128)
    solution, _ = solve_contact(heights, pixel, -approach, e_star=E_STAR, hardness=None, boundary="free")
    load = solution.pressure.sum() * pixel**2
    error = load / hertz_load(approach=approach, radius=RADIUS, e_star=E_STAR) - 1
    report(f"Hertz free boundary, approach {approach * 1e6:g} um: load error", error)
    assert abs(error) < 0.02  # the bound; ~0.3 % at these resolutions


def test_no_local_pressure_exceeds_the_hardness(report):
    heights, pixel = _rough()
    hardness = 1e9
    solution, _ = solve_contact(heights, pixel, 0.3e-6, e_star=E_STAR, hardness=hardness)
    plastic_share = float(np.mean(solution.plastic))
    report("rough contact at 0.3 um: plastic share of the patch", plastic_share)
    assert plastic_share > 0.01  # the cap is active, so the check below means something
    # The solver truncates the pixel forces at the hardness: exact up to round-off.
    assert solution.pressure.max() <= hardness * (1 + 1e-12)
    assert np.all(solution.gap >= 0)


def test_contact_pressure_decreases_with_separation_and_vanishes_above_the_highest_asperity(report):
    heights, pixel = _rough(seed=2)
    top = heights.max()
    separations = np.concatenate([np.linspace(0.2e-6, top * 0.999, 12), [top, top + 0.2e-6]])
    curve = contact_curve(heights, pixel, separations, e_star=E_STAR, hardness=3e9)
    touching = separations < top
    report("rough P_c at the smallest separation", float(curve.pressure[0]), "Pa")
    assert np.all(np.diff(curve.pressure[touching]) < 0)
    assert np.all(curve.pressure[touching] > 0)
    assert np.all(curve.pressure[~touching] == 0)
    np.testing.assert_allclose(curve.gaps[-1], separations[-1] - (heights - heights.mean()), rtol=0, atol=1e-18)
    # Without plastic flow the mean deformed gap is the separation (zero-mean deflection), with it above.
    elastic = curve.plastic_fraction == 0
    # The offset secant stops at the solver's penetration tolerance, 1e-5 of the relief (~5e-11 m here).
    tolerance = 1e-5 * np.ptp(heights)
    np.testing.assert_allclose(curve.mean_gap[elastic], separations[elastic], rtol=0, atol=tolerance)
    assert np.all(curve.mean_gap >= separations - tolerance)


def test_upside_down_surface_is_the_softer_contact(report):
    heights, pixel = _rough(seed=4, pixels=128)
    flipped = upside_down(heights)
    assert abs(flipped.mean()) < 1e-20
    pressure = 10e6  # [Pa]: compare the stiffness dP/dd where both carry this mean pressure
    stiffness = []
    for surface in (heights, flipped):
        d = np.linspace(np.quantile(surface, 0.8), surface.max(), 16)
        curve = contact_curve(surface, pixel, d, e_star=E_STAR, hardness=3e9)
        log_p = np.log(np.maximum(curve.pressure, 1e-300))
        where = np.interp(np.log(pressure), log_p[::-1], d[::-1])
        slope = np.gradient(log_p, d)
        stiffness.append(pressure * -np.interp(where, d, slope))
    report("contact stiffness dP/dd at 10 MPa, liner", float(stiffness[0]), "Pa/m")
    report("contact stiffness dP/dd at 10 MPa, upside down (groove)", float(stiffness[1]), "Pa/m")
    assert stiffness[1] < stiffness[0]


def test_bad_input_is_refused(tmp_path):
    heights, pixel = _rough(pixels=32)
    with pytest.raises(ValueError, match="hardness"):
        contact_curve(heights, pixel, [1e-6], e_star=E_STAR, hardness=0.0)
    with pytest.raises(ValueError, match="hardness"):
        contact_curve(heights, pixel, [1e-6], e_star=E_STAR, hardness=-1e9)
    with pytest.raises(ValueError, match="strictly increasing"):
        contact_curve(heights, pixel, [1e-6, 1e-6], e_star=E_STAR, hardness=3e9)
    with pytest.raises(ValueError, match="e_star"):
        contact_curve(heights, pixel, [1e-6], e_star=0.0, hardness=3e9)
    bad = heights.copy()
    bad[3, 4] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        contact_curve(bad, pixel, [1e-6], e_star=E_STAR, hardness=3e9)
    with pytest.raises(ValueError, match="boundary"):
        solve_contact(heights, pixel, 1e-6, e_star=E_STAR, hardness=None, boundary="mirror")
