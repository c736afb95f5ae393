"""Every example runs, and the README's quickstart is the example file itself."""

import runpy
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))


@pytest.mark.parametrize("example", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_runs(example, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    runpy.run_path(str(example), run_name="__main__")


def test_readme_quickstart_is_the_example():
    body = (ROOT / "examples" / "quickstart.py").read_text().split("\n", 2)[2].strip()
    assert body in (ROOT / "README.md").read_text()
