"""The contract every registered cavitation model must meet (hifi_solver.film.cavitation.Cavitation).

A new model registered in hifi_solver/film/cavitation.py is tested here without a line added.
"""

import numpy as np
import pytest

from hifi_solver.case import Interface
from hifi_solver.film.cavitation import CAVITATION_MODELS, cavitation_model

PRESSURE_SCALE = 5e5  # [Pa] of the film the models are built for
# Pressures across the Häggström transition (beta = 2e5 Pa by default) and well above and below it.
PRESSURES = np.array([-5e5, -1.9e5, -1.2e5, -0.6e5, -0.1e5, 0.0, 0.3e5, 2e5, 8e5])
FILLS = np.array([0.2, 0.5, 0.9, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
# Central differences of step h = 0.01 Pa. Where a piecewise cubic joins a constant (f'' jumps, by
# 6 / beta^2 for Häggström) the difference is off by about h |f''| / 4 ~ 4e-13 1/Pa, and round-off
# adds eps / h ~ 2e-14: both below 1e-6 of the derivative's scale (7e-6 1/Pa).
STEP, TOLERANCE = 0.01, 1e-6


@pytest.fixture(params=list(CAVITATION_MODELS), ids=list(CAVITATION_MODELS))
def model(request):
    return cavitation_model(request.param, Interface(), pressure_scale=PRESSURE_SCALE)


def _central(function, pressure):
    return (function(pressure + STEP) - function(pressure - STEP)) / (2 * STEP)


def test_is_registered_under_its_name_and_built_from_the_case(model):
    assert CAVITATION_MODELS[model.name] is type(model)
    assert isinstance(model.complementarity, bool)
    assert isinstance(model.starts_full_film, bool)
    codes = [m.kernel_code for m in CAVITATION_MODELS.values() if m.kernel_code is not None]
    assert len(codes) == len(set(codes)), "two models share a compiled kernel code"


def test_fill_and_viscosity_factor_derivatives_match_differences(model):
    if model.complementarity:
        with pytest.raises(TypeError):
            model.fill(PRESSURES)  # its fill is an unknown of its own
        factor, d_factor = model.viscosity_factor(PRESSURES, FILLS)
        np.testing.assert_array_equal(d_factor, 0.0)  # at fixed fill
        assert factor.shape == PRESSURES.shape
        return
    fill, d_fill = model.fill(PRESSURES)
    scale = np.max(np.abs(d_fill)) or 1.0
    np.testing.assert_allclose(d_fill, _central(lambda p: model.fill(p)[0], PRESSURES), atol=TOLERANCE * scale)
    factor, d_factor = model.viscosity_factor(PRESSURES, fill)
    scale = np.max(np.abs(d_factor)) or 1.0
    np.testing.assert_allclose(
        d_factor, _central(lambda p: model.viscosity_factor(p, model.fill(p)[0])[0], PRESSURES), atol=TOLERANCE * scale
    )
    assert np.all((fill > 0) & (fill <= 1)), "a fill is a density ratio in (0, 1]"


def test_continuation_leads_to_the_model_itself(model):
    steps = model.continuation(PRESSURE_SCALE)
    if steps:
        assert steps[-1] == model
        assert all(type(step) is type(model) for step in steps)


def test_complementarity_models_give_their_rows(model):
    if not model.complementarity:
        pytest.skip("its fill follows the pressure: no complementarity rows")
    phi, d_pressure, d_fill = model.fischer_burmeister(PRESSURES.clip(0.0), FILLS)
    assert phi.shape == d_pressure.shape == d_fill.shape == PRESSURES.shape
    assert np.all(model.complementarity_magnitude(PRESSURES.clip(0.0), FILLS) >= np.abs(phi))


def test_an_unknown_name_names_the_registered_ones():
    with pytest.raises(ValueError, match="cavitation = 'jfo' is not allowed: expected one of haggstrom, lcp"):
        cavitation_model("jfo")
