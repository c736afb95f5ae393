import numpy as np
import pytest

from dataset.design_space import DesignSpace, DesignVariable, default_design_space
from hifi_solver import default_case

DESIGN_TABLE = {  # docs/model.md 3.11: path -> (low, high, default)
    "ring.land_width_upper": (0.10e-3, 0.40e-3, 0.25e-3),
    "ring.land_width_lower": (0.10e-3, 0.40e-3, 0.25e-3),
    "ring.land_opening_upper": (0.2e-6, 3.0e-6, 1.2e-6),
    "ring.land_opening_lower": (0.2e-6, 3.0e-6, 1.2e-6),
    "ring.land_spacing": (1.2e-3, 2.6e-3, 1.8e-3),
    "ring.land_offset": (-0.3e-3, 0.3e-3, 0.0),
    "ring.expander_load": (400.0, 1400.0, 750.0),
    "ring.radial_width": (2.0e-3, 3.5e-3, 2.8e-3),
    "ring.web_solid_fraction": (0.3, 0.8, 0.5),
    "engine.speed_rpm": (800.0, 2000.0, 1200.0),
    "oil.viscosity_scale": (0.6, 1.5, 1.0),
}


def test_default_space_is_the_design_table_and_its_defaults_are_the_default_case():
    space = default_design_space()
    assert {v.path: (v.low, v.high, v.default) for v in space.variables} == DESIGN_TABLE
    case = default_case()
    for variable in space.variables:
        assert case.get(variable.path) == variable.default


def test_every_corner_of_the_default_space_is_a_valid_case():
    default_design_space().check_corners()


def test_unit_cube_round_trip_and_log_scale():
    variable = DesignVariable("ring.expander_load", 400.0, 1600.0, 800.0, log_scale=True)
    assert variable.from_unit(np.array(0.5)) == pytest.approx(800.0, rel=1e-14)  # geometric mean
    u = np.linspace(0, 1, 7)
    np.testing.assert_allclose(variable.to_unit(variable.from_unit(u)), u, atol=1e-15)


def test_values_map_to_cases():
    space = default_design_space()
    values = space.values(np.full((1, space.dimension), 0.5))[0]
    case = space.case(values)
    assert case.ring.land_spacing == pytest.approx(1.9e-3)
    assert case.engine.speed_rpm == pytest.approx(1400.0)


def test_toml_round_trip(tmp_path):
    space = default_design_space()
    path = tmp_path / "space.toml"
    path.write_text(space.to_toml())
    assert DesignSpace.from_toml(path) == space


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"path": "ring.land_widht_upper", "low": 1e-4, "high": 2e-4, "default": 1.5e-4}, "unknown case field"),
        ({"path": "ring.land_width_upper", "low": -1e-4, "high": 2e-4, "default": 1e-4}, "outside the field's range"),
        ({"path": "ring.land_width_upper", "low": 3e-4, "high": 2e-4, "default": 2.5e-4}, "must be below"),
        ({"path": "ring.land_width_upper", "low": 1e-4, "high": 2e-4, "default": 3e-4}, "expected in \\[low, high\\]"),
        ({"path": "interface.cavitation", "low": 0, "high": 1, "default": 0}, "numeric case field"),
    ],
)
def test_bad_variables_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DesignVariable(**kwargs)


def test_a_space_whose_corner_is_invalid_is_refused():
    space = DesignSpace((
        DesignVariable("ring.land_spacing", 1.2e-3, 3.5e-3, 1.8e-3),
        DesignVariable("ring.land_offset", -0.3e-3, 0.3e-3, 0.0),
    ))  # fmt: skip
    with pytest.raises(ValueError, match="corner"):
        space.check_corners()
