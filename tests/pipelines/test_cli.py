import json
import subprocess
import sys

import pytest

from hifi_solver import SimulationCase, default_case
from pipelines.cli import main

HEAVY = ("torch", "mlflow", "optuna", "dask", "distributed", "scipy", "matplotlib", "pandas", "sklearn", "numpy")


def _run(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "pipelines.cli", *args], capture_output=True, text=True, **kwargs)


def test_help_and_case_validate_import_no_heavy_library():
    code = (
        "import sys, contextlib, io\n"
        "from pipelines.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    try: main(['--help'])\n"
        "    except SystemExit: pass\n"
        f"print([m for m in {HEAVY!r} if m in sys.modules])\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


def test_version(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0
    assert capsys.readouterr().out.startswith("tlocr ")


def test_case_show_prints_the_default_case_as_toml(tmp_path):
    result = _run("case", "show")
    assert result.returncode == 0, result.stderr
    path = tmp_path / "shown.toml"
    path.write_text(result.stdout)
    assert SimulationCase.from_toml(path) == default_case()


def test_case_show_with_set():
    result = _run("case", "show", "--set", "ring.land_width_upper=2e-4", "--set", "interface.cavitation=lcp")
    assert result.returncode == 0, result.stderr
    assert "land_width_upper = 0.0002" in result.stdout
    assert 'cavitation = "lcp"' in result.stdout


def test_case_validate_accepts_the_default_case(tmp_path):
    path = tmp_path / "default.toml"
    default_case().to_toml(path)
    result = _run("case", "validate", str(path))
    assert result.returncode == 0, result.stderr
    assert "valid" in result.stdout


def test_case_validate_names_the_bad_field_in_one_line(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[ring]\nland_width_upper = -2e-4\n")
    result = _run("case", "validate", str(path))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "ring.land_width_upper" in lines[0]
    assert "Traceback" not in result.stderr


def test_case_validate_refuses_an_unknown_key(tmp_path):
    path = tmp_path / "typo.toml"
    path.write_text("[ring]\nland_widht_upper = 2e-4\n")
    result = _run("case", "validate", str(path))
    assert result.returncode == 2
    assert "unknown field ring.land_widht_upper" in result.stderr


def test_missing_file_and_bad_usage_exit_2(tmp_path):
    assert _run("case", "validate", str(tmp_path / "none.toml")).returncode == 2
    result = _run("case", "frobnicate")
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1
    result = _run("case", "show", "--set", "ring.land_width_upper")
    assert result.returncode == 2
    assert "expected path=value" in result.stderr


def test_case_option_resolution_order(tmp_path, monkeypatch):
    """--case beats TLOCR_CASE beats the config file beats the default."""
    files = {}
    for name, width in (("cli", 1.1e-4), ("env", 1.2e-4), ("config", 1.3e-4)):
        files[name] = tmp_path / f"{name}.toml"
        files[name].write_text(f"[ring]\nland_width_upper = {width!r}\n")
    config = tmp_path / "tlocr.toml"
    config.write_text(f"[case.show]\ncase = {json.dumps(str(files['config']))}\n")

    def shown(*args, env=None):
        result = _run("--config", str(config), "case", "show", *args, env=env)
        assert result.returncode == 0, result.stderr
        return next(line for line in result.stdout.splitlines() if line.startswith("land_width_upper"))

    import os

    env = {**os.environ, "TLOCR_CASE": str(files["env"])}
    assert "0.00011" in shown("--case", str(files["cli"]), env=env)
    assert "0.00012" in shown(env=env)
    assert "0.00013" in shown()


def test_config_file_with_an_unknown_option_is_refused(tmp_path):
    config = tmp_path / "tlocr.toml"
    config.write_text("[case.show]\ncsae = 'x.toml'\n")
    result = _run("--config", str(config), "case", "show")
    assert result.returncode == 2
    assert "unknown option 'csae'" in result.stderr
    config.write_text("[generat]\nn = 4\n")  # a misspelt command would be ignored
    result = _run("--config", str(config), "case", "show")
    assert result.returncode == 2
    assert result.stderr.strip() == (
        "tlocr: error: config: unknown section [generat]; the sections are the commands: case, dataset, explore, "
        "figures, generate, optimize, query, section, simulate, surface, train"
    )


def test_case_fields_lists_every_path():
    result = _run("case", "fields")
    assert result.returncode == 0
    listed = {line.split()[0] for line in result.stdout.splitlines()}
    assert listed == set(SimulationCase.field_paths())
