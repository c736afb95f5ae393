import numpy as np
import pytest

from hifi_solver import default_case
from hifi_solver.case import ZERO_CELSIUS
from hifi_solver.engine.lubricant import (
    cavitation_scale,
    haggstrom_fraction,
    liner_temperature,
    oil_viscosity,
    vogel_viscosity,
)

CASE = default_case()


@pytest.mark.parametrize(("celsius", "paper_viscosity"), [(115.0, 0.0067), (150.0, 0.0036)])
def test_vogel_reproduces_the_papers_viscosities(celsius, paper_viscosity, report):
    eta = float(oil_viscosity(celsius + ZERO_CELSIUS, CASE.oil))
    report(f"Vogel viscosity at {celsius:g} degC", eta, "Pa s")
    assert eta == pytest.approx(paper_viscosity, rel=0.01)  # docs/model.md 3.2: fitted to these, 1 %


def test_viscosity_scale_and_constant_viscosity():
    warm = 380.0
    scaled = CASE.replace(**{"oil.viscosity_scale": 1.5})
    assert oil_viscosity(warm, scaled.oil) == pytest.approx(1.5 * oil_viscosity(warm, CASE.oil), rel=1e-15)
    constant = CASE.replace(**{"oil.constant_viscosity": 0.03})
    np.testing.assert_array_equal(oil_viscosity([300.0, 400.0], constant.oil), [0.03, 0.03])


def test_vogel_refuses_temperatures_below_its_pole():
    with pytest.raises(ValueError, match="T \\+ c > 0"):
        vogel_viscosity(100.0, 1e-4, 900.0, -168.95)


def test_liner_temperature_passes_through_the_three_points():
    liner, engine = CASE.liner, CASE.engine
    at = liner_temperature([0.0, engine.stroke / 2, engine.stroke], liner, engine)
    np.testing.assert_allclose(at, [liner.temperature_tdc, liner.temperature_mid, liner.temperature_bdc], rtol=1e-14)


def test_liner_temperature_continues_smoothly_beyond_the_stroke():
    liner, engine = CASE.liner, CASE.engine
    h = 1e-6  # [m]
    for end in (0.0, engine.stroke):
        below, at, above = liner_temperature([end - h, end, end + h], liner, engine)
        left, right = (at - below) / h, (above - at) / h
        # One-sided slopes differ by h T'' + O(h^2); T'' = 0 at a natural spline's end, so
        # they agree to far better than the 1e-6 relative asserted (round-off is ~1e-8 here).
        assert abs(right - left) <= 1e-6 * abs(left), (end, left, right)


def test_haggstrom_step_values_and_derivative():
    beta = 2e5
    f, df = haggstrom_fraction(np.array([-3e5, -beta, -beta / 2, 0.0, 1e5]), beta)
    np.testing.assert_allclose(f, [0.0, 0.0, 0.5, 1.0, 1.0], atol=1e-15)
    assert df[2] == pytest.approx(1.5 / beta, rel=1e-14)  # 6 s (1 - s) / beta at s = 1/2
    p = np.linspace(-1.5 * beta, 0.5 * beta, 2001)
    f, df = haggstrom_fraction(p, beta)
    numeric = np.gradient(f, p)
    # Central differences err by at most h max|f''| / 2 = 3 h / beta^2 where f'' jumps (at the
    # joints) and by h^2 max|f'''| / 6 elsewhere; assert the larger bound.
    spacing = p[1] - p[0]
    np.testing.assert_allclose(df[1:-1], numeric[1:-1], rtol=0, atol=3 * spacing / beta**2)


@pytest.mark.parametrize("joint", [0.0, -2e5])
def test_haggstrom_step_is_continuously_differentiable_at_its_joints(joint):
    beta = 2e5
    eps = 1e-9 * beta
    f, df = haggstrom_fraction(np.array([joint - eps, joint, joint + eps]), beta)
    # f and f' are continuous: across a jump of 2 eps they change by O(eps) and O(eps) / beta^2.
    assert np.ptp(f) < 1e-8
    assert np.ptp(df) * beta < 1e-7


def test_cavitation_scale_limits():
    alpha = 0.01
    np.testing.assert_allclose(cavitation_scale([0.0, 1.0], alpha), [alpha / (1 + alpha), 1.0], rtol=1e-15)
