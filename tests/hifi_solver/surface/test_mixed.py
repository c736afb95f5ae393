import time

import numpy as np
import pytest

from hifi_solver import default_case
from hifi_solver.surface.flow_factors import compute_flow_factors
from hifi_solver.surface.mixed import MixedLubrication, case_surface, groove_contact, mixed_lubrication
from hifi_solver.surface.tables import table_separations

METHODS = ("contact_pressure", "poiseuille", "couette", "mean_gap", "shear_poiseuille", "shear_couette")


@pytest.fixture(scope="module")
def small_case(tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("TLOCR_CACHE_DIR", str(cache))
        case = default_case().replace(
            **{"surface.pixels": 64, "surface.patch_size": 0.125e-3, "surface.separations": 24}
        )
        start = time.perf_counter()
        mixed = mixed_lubrication(case)
        built = time.perf_counter() - start
        yield case, mixed, built, patch


def test_smooth_gap_has_no_table():
    mixed = mixed_lubrication(default_case().replace(**{"surface.kind": "smooth"}))
    h = np.array([[0.5e-6, 1e-6], [2e-6, 4e-6]])
    expected = {"poiseuille": (h**3, 3 * h**2), "couette": (h, 1 + 0 * h), "mean_gap": (h, 1 + 0 * h),
                "shear_poiseuille": (h / 2, 0.5 + 0 * h), "shear_couette": (1 / h, -1 / h**2),
                "contact_pressure": (0 * h, 0 * h)}  # fmt: skip
    for name, (value, slope) in expected.items():
        found, derivative = getattr(mixed, name)(h)
        np.testing.assert_array_equal(found, value)
        np.testing.assert_array_equal(derivative, slope)
    assert groove_contact(default_case().replace(**{"surface.kind": "smooth"})).contact_pressure(h)[0].max() == 0


def test_cached_tables_load_fast(small_case, report):
    case, _, built, _ = small_case
    start = time.perf_counter()
    mixed_lubrication(case)
    loaded = time.perf_counter() - start
    report("64x64 tables, first build", built, "s")
    report("64x64 tables, cached load", loaded, "s")
    assert loaded < 0.1  # the bound


def test_every_function_is_c1_with_exact_derivatives(small_case, report):
    _, mixed, _, _ = small_case
    knots = mixed.curves["a11"].knots
    knots = knots[knots < 100e-6]  # the table and the first tail knots
    h = np.concatenate([np.geomspace(0.2 * knots[0], 100e-6, 400), knots])
    for name in METHODS:
        function = getattr(mixed, name)
        value, slope = function(h)
        step = 1e-6 * h
        central = (function(h + step)[0] - function(h - step)[0]) / (2 * step)
        # Central differences with step 1e-6 h: round-off is ~1e-10 of the slope scale, but the
        # second derivative jumps at the knots (C1, not C2), which costs up to ~1e-4 there.
        scale = np.abs(slope) + np.abs(value) / h
        alive = scale > 1e-250  # P_c underflows to zero far above the highest asperity
        error = np.max(np.abs(central - slope)[alive] / scale[alive])
        report(f"{name}: max |FD - derivative| / (|slope| + |value| / h)", float(error))
        assert error < 1e-4, name
        left, right = function(knots * (1 - 1e-9)), function(knots * (1 + 1e-9))
        # Value and slope continuous across every knot (C1): over the 2e-9 h wide step a smooth
        # function moves by ~2e-9 of its scale (x100 for the steep P_c), a jump would be >= 1e-3.
        value_scale = np.abs(left[0]) + np.abs(left[1]) * knots
        slope_scale = np.abs(left[1]) + np.abs(left[0]) / knots
        alive = value_scale > 1e-250
        value_jump = np.max((np.abs(right[0] - left[0]))[alive] / value_scale[alive])
        slope_jump = np.max((np.abs(right[1] - left[1]))[alive] / slope_scale[alive])
        assert value_jump < 1e-6, (name, value_jump)
        assert slope_jump < 1e-5, (name, slope_jump)


def test_monotone_where_physics_says_so_and_the_smooth_limit_beyond(small_case, report):
    case, mixed, _, _ = small_case
    h = np.geomspace(0.01e-6, 100e-6, 2000)
    pressure = mixed.contact_pressure(h)[0]
    touching = pressure > 0  # the exponential tail underflows to zero far above the highest asperity
    assert touching[: len(h) // 2].all()
    assert np.all(np.diff(pressure[touching]) < 0)
    assert np.all(np.diff(pressure) <= 0)
    assert np.all(np.diff(mixed.poiseuille(h)[0]) > 0)
    assert np.all(np.diff(mixed.mean_gap(h)[0]) > 0)
    assert np.all(mixed.poiseuille(h)[0] >= 1e-6 * h**3 * (1 - 1e-12))
    far = np.array([100e-6])
    assert mixed.poiseuille(far)[0][0] / far[0] ** 3 == pytest.approx(1, abs=1e-3)  # smooth limit far out
    # The tail against flow factors computed beyond the table (no contact there: rigid gap).
    heights, pixel = case_surface(case)
    last = table_separations(heights, case.surface.separations)[-1]
    beyond = np.array([1.5, 2.0, 4.0]) * last
    exact = compute_flow_factors(heights, pixel, beyond)
    for name, method, values in (("a11", "poiseuille", exact.a11), ("mean_gap", "mean_gap", exact.mean_gap),
                                 ("shear_c", "shear_couette", exact.shear_c)):  # fmt: skip
        error = np.max(np.abs(getattr(mixed, method)(beyond)[0] / values - 1))
        report(f"smooth-limit tail of {name}: max relative error at 1.5-4 x the last separation", float(error))
        # Two matched terms of the expansion in Sq / h leave an error of order (Sq / h)^4.
        assert error < 0.02, name


def test_sampled_tail_follows_the_smooth_limit_expansion(small_case, report):
    _, mixed, _, _ = small_case
    for name, curve in mixed.curves.items():
        h = np.geomspace(curve.table_end * 1.0001, 1e3 * curve.table_end, 3000)
        exact, exact_slope = curve.expansion(h)
        value, slope = curve(h)
        error = float(np.max(np.abs(value / exact - 1)))
        report(f"{name}: sampled tail vs its expansion, max relative error", error)
        # Cubic Hermite in log Q on knots 10 % apart: (0.1)^4 n / 64 < 1e-5 for |n| <= 3.
        assert error < 1e-5, name
        assert np.max(np.abs(slope - exact_slope) / (np.abs(exact) / h)) < 1e-3, name


def test_node_arrays_of_any_shape(small_case):
    _, mixed, _, _ = small_case
    h = np.full((3, 5, 2), 1e-6)
    for name in METHODS:
        value, slope = getattr(mixed, name)(h)
        assert value.shape == h.shape
        assert slope.shape == h.shape


def test_groove_contact_is_positive_and_decreasing(small_case):
    case, _, _, _ = small_case
    groove = groove_contact(case)
    h = np.geomspace(0.05e-6, 10e-6, 300)
    pressure, slope = groove.contact_pressure(h)
    assert np.all(pressure > 0)
    assert np.all(slope < 0)


def test_tables_that_are_not_monotone_are_refused(small_case):
    from hifi_solver.surface.tables import SurfaceTables

    d = np.array([1e-6, 2e-6, 3e-6])
    good = {
        "separation": d,
        "pressure": np.array([3e6, 1e6, 1e5]),
        "area_fraction": np.zeros(3),
        "plastic_fraction": np.zeros(3),
        "a11": d**3,
        "a22": d**3,
        "b12": d,
        "mean_gap": d,
        "shear_p": d / 2,
        "shear_c": 1 / d,
    }
    MixedLubrication.from_tables(SurfaceTables(**good))
    with pytest.raises(ValueError, match="contact pressure"):
        MixedLubrication.from_tables(SurfaceTables(**{**good, "pressure": np.array([1e6, 3e6, 1e5])}))
    with pytest.raises(ValueError, match="strictly increasing"):
        MixedLubrication.from_tables(SurfaceTables(**{**good, "separation": d[::-1].copy()}))
