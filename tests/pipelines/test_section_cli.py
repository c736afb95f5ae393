"""`tlocr section`: properties on stdout, PNG plots, one-line errors with exit status 2."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from pipelines.cli import main

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
COARSE = (
    "60e-6"  # [m] a quick mesh: these tests check the command, tests/hifi_solver/structure/test_section.py the numbers
)


def test_section_prints_properties_and_writes_plots(tmp_path, capsys):
    assert main(["section", "--out", str(tmp_path), "--mesh-size", COARSE]) == 0
    out = capsys.readouterr().out
    for label in ("twist stiffness K_phi", "centroid above mid-height", "mass per unit bore circumference"):
        assert label in out
    for name in ("section_mesh.png", "section_deformed.png"):
        assert (tmp_path / name).read_bytes().startswith(PNG_SIGNATURE)
        assert str(tmp_path / name) in out


def test_section_json_is_one_object_with_the_properties(tmp_path, capsys):
    argv = ["section", "--out", str(tmp_path), "--mesh-size", COARSE, "--json", "--set", "ring.land_offset=2e-4"]
    assert main(argv) == 0
    values = json.loads(capsys.readouterr().out)
    assert values["twist_stiffness"] > 0
    assert values["mesh_size"] == pytest.approx(60e-6)
    # Lands pushed in by R_t open their films; offset lands make the section asymmetric.
    assert values["upper_land_mean_opening"] > 0
    assert values["lower_land_mean_opening"] > 0
    assert values["centroid_axial"] != 0
    assert len(values["plots"]) == 2


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["--set", "ring.web_solid_fraction=0"], "ring.web_solid_fraction"),
        (["--set", "ring.land_spacing=0.2e-3"], "ring.land_spacing"),
        (["--mesh-size", "1e-3"], "mesh_size"),
        (["--mesh-size", "-1"], "--mesh-size"),
        (["--set", "ring.radial_width=0.2"], "ring.radial_width"),
        # the largest ring the bore holds, on a fine mesh: refused on the estimate before meshing
        (["--set", "ring.radial_width=0.013", "--set", "ring.height=0.013", "--mesh-size", "3e-6"], "--allow-large"),
    ],
)
def test_section_bad_input_is_one_line_and_exit_2(argv, named, tmp_path, capsys):
    assert main(["section", "--out", str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err
    assert named in err
    assert len(err.strip().splitlines()) == 1
    assert not list(tmp_path.glob("*.png"))


def test_section_mesh_size_from_the_environment_is_checked(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("TLOCR_MESH_SIZE", "fine")
    assert main(["section", "--out", str(tmp_path)]) == 2
    assert "TLOCR_MESH_SIZE = 'fine': expected a number" in capsys.readouterr().err


def test_section_needs_an_output_directory(capsys, monkeypatch):
    monkeypatch.delenv("TLOCR_OUT", raising=False)
    assert main(["section"]) == 2
    assert "--out" in capsys.readouterr().err


def test_section_command_module_imports_nothing_heavy():
    code = (
        "import sys\n"
        "import pipelines.cli.section\n"
        "print([m for m in ('numpy', 'scipy', 'skfem', 'matplotlib') if m in sys.modules])\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"
