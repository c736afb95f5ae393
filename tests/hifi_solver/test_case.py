import dataclasses
import math
import re
from pathlib import Path

import pytest

from hifi_solver import SimulationCase, default_case
from hifi_solver.case import SECTIONS, parse_field_value

DESIGN_SPACE_PATHS = (
    "ring.land_width_upper",
    "ring.land_width_lower",
    "ring.land_opening_upper",
    "ring.land_opening_lower",
    "ring.land_spacing",
    "ring.land_offset",
    "ring.expander_load",
    "ring.radial_width",
    "ring.web_solid_fraction",
    "engine.speed_rpm",
    "oil.viscosity_scale",
)


def test_default_case_has_the_design_values():
    case = default_case()
    assert (case.engine.bore, case.engine.stroke, case.engine.rod_length) == (0.130, 0.160, 0.255)
    assert case.engine.speed_rpm == 1200.0
    assert case.ring.land_opening_upper == 1.2e-6
    assert case.interface.beta == 2e5
    assert case.interface.alpha == 0.01
    assert case.groove.clearance == 100e-6
    assert case.ring.expander_load == 750.0


def test_every_field_is_documented_with_unit_and_source():
    for path in SimulationCase.field_paths():
        meta = SimulationCase.field_info(path)
        assert meta["unit"], path
        assert meta["doc"], path
        assert meta["source"] in ("paper", "assumed", "paper, fitted", "numerics"), path


def test_design_space_paths_are_case_fields():
    assert set(DESIGN_SPACE_PATHS) <= set(SimulationCase.field_paths())


def test_replace_by_dotted_path_returns_a_new_valid_case():
    case = default_case()
    changed = case.replace(**{"ring.land_width_upper": 2e-4, "engine.speed_rpm": 1500})
    assert changed.ring.land_width_upper == 2e-4
    assert changed.engine.speed_rpm == 1500.0
    assert isinstance(changed.engine.speed_rpm, float)
    assert case.ring.land_width_upper == 0.25e-3  # frozen: the original is untouched
    with pytest.raises(dataclasses.FrozenInstanceError):
        case.ring.height = 1.0  # type: ignore[misc]


def test_unknown_path_is_refused():
    with pytest.raises(ValueError, match=r"ring\.land_widht_upper"):
        default_case().replace(**{"ring.land_widht_upper": 2e-4})


def test_toml_round_trip_is_exact(tmp_path):
    case = default_case().replace(
        **{
            "ring.land_width_upper": 0.1234567890123e-3,
            "oil.constant_viscosity": 0.03,
            "gas.crank_angle_deg": (0.0, 360.0, 720.0),
            "gas.pressure_above": (1e5, 2e5, 1e5),
            "gas.pressure_below": (0.0, 0.0, 0.0),
            "interface.cavitation": "lcp",
        }
    )
    path = tmp_path / "case.toml"
    case.to_toml(path)
    assert SimulationCase.from_toml(path) == case
    assert not list(tmp_path.glob(".*")), "the atomic write left its temporary file"


def test_partial_toml_keeps_defaults(tmp_path):
    path = tmp_path / "case.toml"
    path.write_text("[ring]\nland_width_upper = 2e-4\n")
    assert SimulationCase.from_toml(path) == default_case().replace(**{"ring.land_width_upper": 2e-4})


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[ring]\nland_widht_upper = 2e-4\n", "unknown field ring.land_widht_upper"),
        ("[rings]\nheight = 4e-3\n", "unknown section \\[rings\\]"),
        ("[ring]\nland_width_upper = -1e-4\n", "ring.land_width_upper = -0.0001"),
        ('[ring]\nland_width_upper = "wide"\n', "ring.land_width_upper = 'wide'.*not a number"),
        ('[interface]\ncavitation = "elrod"\n', "interface.cavitation = 'elrod'.*one of 'haggstrom'"),
        ("[numerics]\nland_nodes = 40.5\n", "numerics.land_nodes = 40.5.*not an integer"),
        ("[ring]\nheight = nan\n", "ring.height = nan.*not finite"),
        ("ring = 3\n", "ring must be a table"),
    ],
)
def test_bad_toml_is_refused_naming_the_field(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        SimulationCase.from_toml(path)


def test_missing_and_unparsable_files(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        SimulationCase.from_toml(tmp_path / "nope.toml")
    path = tmp_path / "broken.toml"
    path.write_text("[ring\n")
    with pytest.raises(ValueError, match="is not valid TOML"):
        SimulationCase.from_toml(path)


@pytest.mark.parametrize(
    ("changes", "path"),
    [
        ({"ring.land_spacing": 3.9e-3}, "ring.land_spacing"),  # upper land above the ring top
        ({"ring.land_offset": -1.9e-3}, "ring.land_spacing"),  # lower land below the ring bottom
        ({"ring.land_spacing": 0.2e-3}, "ring.land_spacing"),  # lands overlap
        ({"ring.inter_land_depth": 3.0e-3}, "ring.inter_land_depth"),
        ({"ring.web_solid_fraction": 0.0}, "ring.web_solid_fraction"),
        ({"ring.web_solid_fraction": 1.2}, "ring.web_solid_fraction"),
        ({"ring.land_opening_lower": -1e-7}, "ring.land_opening_lower"),
        ({"groove.clearance": 0.0}, "groove.clearance"),
        ({"engine.rod_length": 0.07}, "engine.rod_length"),
        ({"liner.temperature_mid": 150.0}, "oil.vogel_c"),  # T + c <= 0: 150 K is below the Vogel pole
        ({"interface.friction_speed": "ring", "interface.u_lim": 0.0}, "interface.u_lim"),
        ({"numerics.min_step_deg": 5.0}, "numerics.min_step_deg"),
        ({"surface.kind": "file"}, "surface.file"),
        ({"gas.crank_angle_deg": (0.0, 720.0)}, "gas.pressure_above"),
        (
            {"gas.crank_angle_deg": (10.0, 5.0), "gas.pressure_above": (0, 0), "gas.pressure_below": (0, 0)},
            "gas.crank_angle_deg",
        ),
    ],
)
def test_invalid_values_name_the_field_and_the_allowed_range(changes, path):
    with pytest.raises(ValueError, match=path.replace(".", "\\.")) as error:
        default_case().replace(**changes)
    assert "not allowed" in str(error.value)


def test_error_message_states_the_allowed_range():
    expected = "ring.web_solid_fraction = 0.0 is not allowed: out of range; expected in (0, 1]"
    with pytest.raises(ValueError, match=re.escape(expected)):
        default_case().replace(**{"ring.web_solid_fraction": 0.0})


def test_bool_is_not_a_number():
    with pytest.raises(ValueError, match="not a number"):
        default_case().replace(**{"ring.height": True})


def test_parse_field_value_types():
    assert parse_field_value("ring.land_width_upper", "2e-4") == 2e-4
    assert parse_field_value("numerics.land_nodes", "101") == 101
    assert parse_field_value("interface.cavitation", "lcp") == "lcp"
    assert parse_field_value("oil.constant_viscosity", "none") is None
    assert parse_field_value("gas.pressure_above", "1e5, 2e5") == (1e5, 2e5)
    with pytest.raises(ValueError, match=r"numerics\.land_nodes = 'many'"):
        parse_field_value("numerics.land_nodes", "many")
    with pytest.raises(ValueError, match="unknown case field"):
        parse_field_value("ring.nothing", "1")


def test_default_values_sit_inside_their_own_ranges():
    case = default_case()
    for cls in SECTIONS:
        for f in dataclasses.fields(cls):
            value = getattr(getattr(case, cls.section), f.name)
            if isinstance(value, float):
                assert math.isfinite(value)
                assert f.metadata["allowed"].admits(value), f"{cls.section}.{f.name}"


def test_a_case_file_names_surface_files_only_in_allowed_places(tmp_path, monkeypatch):
    """Someone else's case file cannot make the solver read a file outside its own folder (or a
    folder the user allows in $TLOCR_SURFACE_PATH); symbolic links are followed before the check."""
    monkeypatch.delenv("TLOCR_SURFACE_PATH", raising=False)
    outside = tmp_path / "private" / "notes.txt"
    outside.parent.mkdir()
    outside.write_text("SECRET-LINE-1\nSECRET-LINE-2\n")
    folder = tmp_path / "cases"
    (folder / "scans").mkdir(parents=True)
    (folder / "scans" / "liner.txt").write_text("0 1\n1 0\n")
    (folder / "scans" / "link.txt").symlink_to(outside)

    def case_file(name: str) -> Path:
        path = folder / "case.toml"
        path.write_text(f'[surface]\nkind = "file"\nfile = "{name}"\n')
        return path

    assert SimulationCase.from_toml(case_file("scans/liner.txt")).surface.file == str(folder / "scans" / "liner.txt")
    for name in ("../private/notes.txt", str(outside), "scans/link.txt", "/etc/passwd"):
        with pytest.raises(
            ValueError, match=r"surface\.file = .* is not allowed: a case file may name files in its own"
        ):
            SimulationCase.from_toml(case_file(name))
    with pytest.raises(ValueError, match=r"surface\.file = 'scans/none\.txt' is not allowed: no such file"):
        SimulationCase.from_toml(case_file("scans/none.txt"))
    monkeypatch.setenv("TLOCR_SURFACE_PATH", str(outside.parent))
    assert SimulationCase.from_toml(case_file("../private/notes.txt")).surface.file == str(outside)


def test_an_unreadable_surface_file_is_named_without_its_contents(tmp_path):
    from hifi_solver.surface.topography import read_height_map

    scan = tmp_path / "scan.plu"
    scan.write_text("SECRET-LINE-1\nSECRET-LINE-2\n")
    with pytest.raises(ValueError, match="cannot be read as a topography") as caught:
        read_height_map(scan)
    assert "SECRET" not in str(caught.value)
