"""The default case's surface heights and tables shipped in hifi_solver/tables
(scripts/make_default_tables.py): found under the keys the default case computes today, small,
packaged, and (slow) rebuilt byte for byte by the script.
"""

from __future__ import annotations

import fnmatch
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from hifi_solver import default_case, disk_cache
from hifi_solver.surface import mixed, tables, topography
from tests.support import REPOSITORY

SCRIPT = REPOSITORY / "scripts" / "make_default_tables.py"
STALE = "the shipped default tables are stale: rerun scripts/make_default_tables.py"


def _shipped() -> list[Path]:
    return sorted(disk_cache.SHIPPED.glob("*.npz"))


def test_the_default_case_reads_every_shipped_entry_and_builds_nothing(tmp_path, monkeypatch):
    """Fails fast when the default surface, the tables' inputs or SOLVER_VERSION change the keys."""
    monkeypatch.setenv("TLOCR_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(mixed, "_BUILT", {})  # this process's interpolations, which would skip the lookup

    def refuse(*args, **kwargs):
        raise AssertionError(STALE)

    for module, name in ((tables, "contact_curve"), (tables, "compute_flow_factors"), (topography, "synthetic_liner")):
        monkeypatch.setattr(module, name, refuse)
    read = []

    def load(kind, key):
        read.append(disk_cache.entry_name(kind, key))
        return disk_cache.load_arrays(kind, key)

    monkeypatch.setattr(mixed, "load_arrays", load)  # the heights
    monkeypatch.setattr(tables, "load_arrays", load)  # the tables
    case = default_case()
    assert not mixed.mixed_lubrication(case).is_smooth
    assert mixed.groove_contact(case).curve is not None
    assert list(tmp_path.iterdir()) == []  # nothing was built into the cache
    assert sorted(set(read)) == [path.name for path in _shipped()], STALE  # and nothing shipped goes unused


def test_the_shipped_entries_are_small_and_packaged(report):
    sizes = {path.name: path.stat().st_size for path in _shipped()}
    assert sorted(name.rsplit("-", 1)[0] for name in sizes) == ["surface-heights", "surface-tables", "surface-tables"]
    total = sum(sizes.values())
    report("shipped default tables", total / 1024, "KiB")
    assert total < 1024**2
    setuptools = tomllib.loads((REPOSITORY / "pyproject.toml").read_text())["tool"]["setuptools"]
    patterns = setuptools["package-data"]["hifi_solver"]
    assert all(any(fnmatch.fnmatch(f"tables/{name}", pattern) for pattern in patterns) for name in sizes)


@pytest.mark.slow
def test_the_script_rebuilds_the_shipped_entries_byte_for_byte(tmp_path):
    """About 80 s on 2 cores: the tables of a 256 x 256 surface at 80 separations, liner and groove."""
    completed = subprocess.run([sys.executable, str(SCRIPT), "--out", str(tmp_path)], capture_output=True,
                               text=True, check=False, cwd=tmp_path)  # fmt: skip
    assert completed.returncode == 0, completed.stderr[-3000:]
    rebuilt = sorted(tmp_path.glob("*.npz"))
    assert [path.name for path in rebuilt] == [path.name for path in _shipped()], STALE
    for new, shipped in zip(rebuilt, _shipped(), strict=True):
        assert new.read_bytes() == shipped.read_bytes(), f"{shipped.name}: {STALE}"
