import numpy as np
import pytest

from hifi_solver import default_case
from hifi_solver.engine.kinematics import (
    angular_speed,
    cycle_period,
    piston_acceleration,
    piston_position,
    piston_speed,
    ring_travel,
)

ENGINE = default_case().engine
ANGLES = np.linspace(0.0, 720.0, 1441)


def _complex_step(function, angles_deg, step_deg=1e-30):
    """d/dtheta [per deg] by complex step: exact to round-off for analytic functions."""
    return np.imag(function(angles_deg + 1j * step_deg)) / step_deg


def _position_complex(angles_deg):
    theta = np.asarray(angles_deg) * (np.pi / 180)  # np.radians refuses complex input
    r, rod = ENGINE.stroke / 2, ENGINE.rod_length
    return r * np.cos(theta) + np.sqrt(rod**2 - (r * np.sin(theta)) ** 2)


def test_position_matches_the_crank_slider_formula():
    np.testing.assert_allclose(piston_position(ANGLES, ENGINE), _position_complex(ANGLES), rtol=1e-15)


def test_speed_is_the_time_derivative_of_position():
    deg_per_second = np.degrees(angular_speed(ENGINE))
    expected = _complex_step(_position_complex, ANGLES) * deg_per_second
    scale = np.abs(expected).max()
    # 1e-6 relative to the speed amplitude (docs/model.md 6: to 1e-6); complex step is exact, so the
    # agreement is to round-off, far inside that.
    np.testing.assert_allclose(piston_speed(ANGLES, ENGINE), expected, rtol=0, atol=1e-6 * scale)


def test_acceleration_is_the_time_derivative_of_speed():
    h = 1e-4  # [deg]; central differences err by ~h^2 |x'''| / 6, about 1e-9 relative here
    deg_per_second = np.degrees(angular_speed(ENGINE))
    expected = (piston_speed(ANGLES + h, ENGINE) - piston_speed(ANGLES - h, ENGINE)) / (2 * h) * deg_per_second
    scale = np.abs(expected).max()
    np.testing.assert_allclose(piston_acceleration(ANGLES, ENGINE), expected, rtol=0, atol=1e-6 * scale)


def test_dead_centres_and_peak_speed_of_the_paper_engine(report):
    r, rod = ENGINE.stroke / 2, ENGINE.rod_length
    assert piston_position(0.0, ENGINE) == pytest.approx(rod + r, rel=1e-15)
    assert piston_position(180.0, ENGINE) == pytest.approx(rod - r, rel=1e-15)
    assert ring_travel(0.0, ENGINE) == pytest.approx(0.0, abs=1e-15)
    assert ring_travel(180.0, ENGINE) == pytest.approx(ENGINE.stroke, rel=1e-14)
    assert piston_speed(np.array([0.0, 180.0, 360.0]), ENGINE) == pytest.approx(0.0, abs=1e-12)

    fine = np.linspace(0.0, 360.0, 360001)
    speed = piston_speed(fine, ENGINE)
    peak = np.abs(speed).max()
    peak_angle = fine[np.argmax(np.abs(speed[: len(fine) // 2]))]
    # The peak lies between the mean speed times pi/2 (pure harmonic motion, rod -> infinity)
    # and a few percent above it for l/r = 3.19.
    mean_speed = 2 * ENGINE.stroke * ENGINE.speed_rpm / 60
    assert np.pi / 2 * mean_speed < peak < 1.1 * np.pi / 2 * mean_speed
    # Up the stroke (180-360 deg) the piston moves up: positive speed.
    assert np.all(speed[(fine > 181) & (fine < 359)] > 0)
    report("TDC pin height", float(piston_position(0.0, ENGINE)), "m")
    report("BDC pin height", float(piston_position(180.0, ENGINE)), "m")
    report("peak piston speed at 1200 rpm", float(peak), "m/s")
    report("crank angle of the peak speed on the down-stroke", float(peak_angle), "deg")
    report("cycle period", cycle_period(ENGINE), "s")


def test_functions_keep_array_shapes():
    angles = np.linspace(0, 720, 12).reshape(3, 4)
    for function in (piston_position, piston_speed, piston_acceleration, ring_travel):
        assert function(angles, ENGINE).shape == (3, 4)
