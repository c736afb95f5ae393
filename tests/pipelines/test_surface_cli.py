import json
import subprocess
import sys


def _run(*args, cwd, env_dir):
    import os

    env = {**os.environ, "TLOCR_CACHE_DIR": str(env_dir)}
    return subprocess.run([sys.executable, "-m", "pipelines.cli", *args], capture_output=True, text=True, cwd=cwd,
                          env=env, timeout=300)  # fmt: skip


def test_surface_synthetic_writes_tables_and_plots(tmp_path):
    out = tmp_path / "out"
    result = _run("surface", "--synthetic", "--pixels", "32", "--patch-size", "6.4e-5", "--separations", "8",
                  "--out", str(out), cwd=tmp_path, env_dir=tmp_path / "cache")  # fmt: skip
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    names = {p.name for p in out.iterdir()}
    assert {"surface_tables.csv", "topography.png", "material_ratio.png", "contact_pressure.png",
            "flow_factors.png"} <= names  # fmt: skip
    assert summary["separations"] == 8
    lines = (out / "surface_tables.csv").read_text().splitlines()
    assert lines[0].startswith("separation,pressure,")
    assert len(lines) == 9


def test_surface_bad_input_exits_2_with_one_line(tmp_path):
    missing = _run("surface", "--file", str(tmp_path / "none.x3p"), "--out", str(tmp_path / "o"), cwd=tmp_path,
                   env_dir=tmp_path / "cache")  # fmt: skip
    assert missing.returncode == 2
    assert len(missing.stderr.strip().splitlines()) == 1, missing.stderr
    assert "does not exist" in missing.stderr
    garbage = tmp_path / "garbage.x3p"
    garbage.write_bytes(b"not a scan")
    unreadable = _run("surface", "--file", str(garbage), "--out", str(tmp_path / "o"), cwd=tmp_path,
                      env_dir=tmp_path / "cache")  # fmt: skip
    assert unreadable.returncode == 2, unreadable.stderr
    assert "cannot be read" in unreadable.stderr
    neither = _run("surface", "--out", str(tmp_path / "o"), cwd=tmp_path, env_dir=tmp_path / "cache")
    assert neither.returncode == 2
    bad_seed = _run("surface", "--synthetic", "--seed", "-1", cwd=tmp_path, env_dir=tmp_path / "cache")
    assert bad_seed.returncode == 2
    assert "surface.seed" in bad_seed.stderr


def _matrix(path, pixels=24):
    """A plain text matrix of heights [um], one row per line: a crop of a synthetic liner."""
    import numpy as np

    from hifi_solver.surface.topography import synthetic_liner

    liner = synthetic_liner(patch_size=2 * pixels * 2e-6, pixels=2 * pixels, rk=0.6e-6, rpk=0.2e-6, rvk=1.5e-6,
                            honing_angle_deg=40.0, seed=5)  # fmt: skip
    np.savetxt(path, liner.heights[:pixels, :pixels] * 1e6, fmt="%.5f")
    return path


def test_surface_ascii_matrix_takes_pixel_size_and_unit_and_warns_when_small(tmp_path):
    matrix = _matrix(tmp_path / "liner.txt")
    out = tmp_path / "out"
    result = _run("surface", "--file", str(matrix), "--pixel-size", "2e-6", "--unit", "um", "--separations", "8",
                  "--out", str(out), cwd=tmp_path, env_dir=tmp_path / "cache")  # fmt: skip
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["patches"]["count"] == 1
    assert summary["standard_error"] is None
    assert any("under 64 a side" in line for line in summary["warnings"])
    assert "warning: the scan is 24 x 24 pixels" in result.stderr
    assert "\x1b" not in result.stderr
    assert "\r" not in result.stderr
    assert len((out / "surface_tables.csv").read_text().splitlines()) == 9


def test_surface_ascii_matrix_without_its_pixel_size_or_unit_is_one_line(tmp_path):
    matrix = _matrix(tmp_path / "liner.txt")
    for given, option in (((), "--pixel-size"), (("--pixel-size", "2e-6"), "--unit")):
        result = _run("surface", "--file", str(matrix), *given, "--out", str(tmp_path / "o"), cwd=tmp_path,
                      env_dir=tmp_path / "cache")  # fmt: skip
        assert result.returncode == 2, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
        assert f"give {option}" in result.stderr
    synthetic = _run("surface", "--synthetic", "--unit", "um", cwd=tmp_path, env_dir=tmp_path / "cache")
    assert synthetic.returncode == 2
    assert "only for --file" in synthetic.stderr


def test_surface_refuses_hours_of_work_before_computing(tmp_path):
    import time

    cache = tmp_path / "cache"
    for option, value, said in (("--patch-size", "1e3", "honing valleys"), ("--pixels", "4096", "GB")):
        start = time.perf_counter()
        result = _run("surface", "--synthetic", option, value, "--out", str(tmp_path / "o"), cwd=tmp_path,
                      env_dir=cache)  # fmt: skip
        assert time.perf_counter() - start < 60  # refused at once (it would run for hours)
        assert result.returncode == 2, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
        assert "--allow-large" in result.stderr
        assert said in result.stderr
    assert not cache.exists() or not any(cache.iterdir())  # nothing generated, nothing tabled


def test_allow_large_lets_a_large_build_through():
    import pytest

    from hifi_solver import default_case
    from hifi_solver.surface.table_cost import table_cost
    from pipelines.cli.config import UsageError
    from pipelines.cli.surface import _check_cost

    cost = table_cost(default_case().replace(**{"surface.pixels": 4096}))
    with pytest.raises(UsageError, match="--allow-large"):
        _check_cost(cost, allow_large=False)
    _check_cost(cost, allow_large=True)  # logs the estimate and goes on
