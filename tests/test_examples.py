"""Every example runs, the README's quickstart is the example file itself and prints what the
solver gives, and the README's other Python calls take the arguments it gives them."""

import ast
import importlib
import inspect
import re
import runpy

import pytest

from tests.support import REPOSITORY

ROOT = REPOSITORY
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))


@pytest.mark.parametrize("example", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_runs(example, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    runpy.run_path(str(example), run_name="__main__")


def test_readme_quickstart_is_the_example():
    body = (ROOT / "examples" / "quickstart.py").read_text().split('"""', 2)[2].strip()
    assert body in (ROOT / "README.md").read_text()


def test_the_quickstart_prints_the_solvers_answers(tmp_path, monkeypatch, capsys):
    from hifi_solver import SimulationCase, simulate_cycle

    monkeypatch.chdir(tmp_path)
    runpy.run_path(str(ROOT / "examples" / "quickstart.py"), run_name="__main__")
    printed = capsys.readouterr().out.splitlines()
    fmep, moft = map(float, re.fullmatch(r"FMEP (\S+) Pa, upper land MOFT (\S+) um", printed[0]).groups())
    slope = float(re.fullmatch(r"FMEP per 0\.01 mm more upper land: (\S+) Pa", printed[1]).group(1))
    assert printed[2].startswith("ring.land_width_upper = -0.0001 is not allowed")
    # The case it saved, solved again: the same figures to the digits printed.
    case = SimulationCase.from_toml("narrow.toml")
    assert case.ring.land_width_upper == 0.15e-3
    scalars = simulate_cycle(case).scalars
    assert fmep == pytest.approx(scalars["fmep_total"], abs=0.05)
    assert moft == pytest.approx(scalars["moft_min_upper"] * 1e6, abs=5e-4)
    # The printed slope against a central difference of two plain solves 0.005 mm either side:
    # each solve draws its own step grid (0.01-0.03 Pa of FMEP noise, docs/model.md 3.8.1) and the
    # step's truncation is of the order of (h / width)^2 = 1e-3 of the slope; 1 % bounds both.
    width, step = case.ring.land_width_upper, 0.5e-5
    ends = [simulate_cycle(case.replace(**{"ring.land_width_upper": width + s})).scalars["fmep_total"]
            for s in (step, -step)]  # fmt: skip
    assert slope == pytest.approx((ends[0] - ends[1]) / (2 * step) * 1e-5, rel=1e-2)


def _readme_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)


def test_the_readmes_python_calls_take_the_arguments_it_gives():
    """Each call of an imported function or class in the README's Python blocks binds to its
    signature (positional count and keyword names), so the README cannot drift from the API."""
    checked = 0
    for block in _readme_blocks():
        tree = ast.parse(block)
        imported = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                module = importlib.import_module(node.module)
                imported.update({alias.asname or alias.name: getattr(module, alias.name) for alias in node.names})
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in imported:
                if any(isinstance(a, ast.Starred) for a in node.args) or any(k.arg is None for k in node.keywords):
                    continue  # *args or **kwargs: nothing to bind by name
                signature = inspect.signature(imported[node.func.id])
                signature.bind(*range(len(node.args)), **{k.arg: None for k in node.keywords})
                checked += 1
    assert checked >= 6  # the quickstart's two and the workflow block's five calls at least
