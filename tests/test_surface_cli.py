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
