"""numba's disk cache of the compiled solver (hifi_solver._numba_cache): a change of a kernel
rebuilds the compiled code that calls it, the stamp covers every module the compiled code
reads, a damaged cache file is named in one line and compiled again, and a default solve
compiles one signature per function (docs: README, "The solver").

Each cache check runs in fresh processes on a private cache, as a user's next run would.
"""

from __future__ import annotations

import ast
import importlib
import json
import os
import pkgutil
import shutil
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

import hifi_solver
from hifi_solver import _numba_cache
from tests.support import REPOSITORY

# The smallest compiled caller in coupled.py of a kernel of _kernels.py: _curves calls curves_at.
_CURVES = """
import json, numpy as np
from hifi_solver.dynamics import coupled
curves = coupled._Curves(True, np.array([1e-6, 2e-6]), np.array([0.0, 1e-6, 2e-6]), np.full((1, 3, 4), 0.1))
values, _ = coupled._curves(curves, np.array([0.5e-6, 1.5e-6, 2.5e-6]))
stats = coupled._curves.stats
print(json.dumps({"values": values.ravel().tolist(), "module": coupled.__file__,
                  "hits": sum(stats.cache_hits.values()), "misses": sum(stats.cache_misses.values())}))
"""


def _run(script: str, environment: dict[str, str], cwd: Path) -> tuple[dict, str]:
    completed = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=environment,
                               cwd=cwd, check=False)  # fmt: skip
    assert completed.returncode == 0, completed.stderr[-3000:]
    return json.loads(completed.stdout.strip().splitlines()[-1]), completed.stderr


def test_a_kernel_change_rebuilds_the_compiled_code_that_calls_it(tmp_path):
    """numba's own stamp (the defining file's hash) would load coupled._curves with the old kernel."""
    shutil.copytree(Path(hifi_solver.__file__).parent, tmp_path / "hifi_solver",
                    ignore=shutil.ignore_patterns("__pycache__"))  # fmt: skip
    # The copy comes first on the path; its cache is its own __pycache__ (numba's in-tree locator).
    environment = {**os.environ, "PYTHONPATH": str(tmp_path)}
    environment.pop("NUMBA_CACHE_DIR", None)
    first, _ = _run(_CURVES, environment, tmp_path)
    assert Path(first["module"]).is_relative_to(tmp_path)
    assert first["misses"] == 1
    again, _ = _run(_CURVES, environment, tmp_path)
    assert (again["hits"], again["misses"], again["values"]) == (1, 0, first["values"])  # the cache is used

    kernels = tmp_path / "hifi_solver" / "_kernels.py"
    source = kernels.read_text()
    assert source.count("            values[c, i] = value\n") == 1
    kernels.write_text(source.replace("            values[c, i] = value\n", "            values[c, i] = 2.0 * value\n"))
    changed, _ = _run(_CURVES, environment, tmp_path)
    assert (changed["hits"], changed["misses"]) == (0, 1)
    assert changed["values"] == [2.0 * value for value in first["values"]]


def _compiled_modules() -> dict[str, list]:
    """Every compiled function of hifi_solver by the module that defines it (all modules imported)."""
    from numba.core.registry import CPUDispatcher

    found: dict[str, list] = {}
    for info in pkgutil.walk_packages(hifi_solver.__path__, "hifi_solver."):  # the subpackages' modules too
        module = importlib.import_module(info.name)
        for value in vars(module).values():
            if isinstance(value, CPUDispatcher) and value.__module__ == module.__name__:
                found.setdefault(module.__name__, []).append(value)
    return found


def _global_names(code: types.CodeType) -> set[str]:
    names = set(code.co_names)
    for constant in code.co_consts:
        if isinstance(constant, types.CodeType):
            names |= _global_names(constant)
    return names


def _module_of(module_name: str) -> str | None:
    """The file name of a hifi_solver module, else None."""
    if module_name == "hifi_solver" or not module_name.startswith("hifi_solver."):
        return None
    return module_name.removeprefix("hifi_solver.").replace(".", "/") + ".py"


def _origins(tree: ast.Module, module: str) -> tuple[dict[str, str], dict[str, set[str]]]:
    """Of a module's top level: the names imported from hifi_solver modules (name -> file) and the
    names assigned (name -> the names their values read)."""
    imported, assigned = {}, {}
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.module:
            for alias in node.names:
                source = f"{node.module}.{alias.name}" if node.module == "hifi_solver" else node.module
                if (file := _module_of(source)) is not None:
                    imported[alias.asname or alias.name] = file
        elif isinstance(node, (ast.Assign, ast.AnnAssign)) and node.value is not None:
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            reads = {name.id for name in ast.walk(node.value) if isinstance(name, ast.Name)}
            for target in targets:
                for name in ast.walk(target):
                    if isinstance(name, ast.Name):
                        assigned.setdefault(name.id, set()).update(reads)
    return imported, assigned


def test_the_stamp_covers_every_module_the_compiled_code_reads():
    """Every compiled function is cached through _numba_cache and lives in COMPILED_SOURCES, and so
    does every hifi_solver module whose names (or constants computed from them) the compiled code
    reads: numba freezes those values into the machine code."""
    from numba.core.registry import CPUDispatcher

    listed = set(_numba_cache.COMPILED_SOURCES)
    compiled = _compiled_modules()
    assert {_module_of(name) for name in compiled} <= listed
    needed = set()
    for module_name, dispatchers in compiled.items():
        module = sys.modules[module_name]
        imported, assigned = _origins(ast.parse(Path(module.__file__).read_text()), module_name)
        for dispatcher in dispatchers:
            assert isinstance(dispatcher._cache, _numba_cache._Cache), dispatcher
            pending, seen = list(_global_names(dispatcher.py_func.__code__)), set()
            while pending:
                name = pending.pop()
                if name in seen or name not in vars(module):
                    continue  # an attribute or a builtin
                seen.add(name)
                value = vars(module)[name]
                if isinstance(value, types.ModuleType):
                    needed.add(_module_of(value.__name__))
                elif isinstance(value, CPUDispatcher):
                    needed.add(_module_of(value.__module__))
                elif name in imported:
                    needed.add(imported[name])
                else:
                    pending.extend(assigned.get(name, ()))  # a constant of this module: what it is made of
    needed.discard(None)
    assert needed <= listed, f"add to COMPILED_SOURCES: {sorted(needed - listed)}"
    # The check sees what it must: coupled reads the kernels and CYCLE_DEG, _kernels the kernel codes.
    assert {"_kernels.py", "engine/kinematics.py", "_model_codes.py"} <= needed
    assert {"hifi_solver._kernels", "hifi_solver.dynamics.coupled"} <= set(compiled)


_SMALLEST = """
import json, numpy as np
from hifi_solver import _kernels as kernels
value = kernels.smallest(np.array([3.0, 1.0, 2.0]))
stats = kernels.smallest.stats
print(json.dumps({"value": value, "hits": sum(stats.cache_hits.values()), "misses": sum(stats.cache_misses.values())}))
"""


@pytest.mark.parametrize(("suffix", "keep"), [("nbi", 0.0), ("nbi", 0.5), ("nbc", 0.5)])
def test_a_damaged_cache_file_is_named_and_compiled_again(tmp_path, suffix, keep):
    """A truncated index (.nbi) or data (.nbc) file: one line naming it, then the answer; numba
    alone raised UnpicklingError or EOFError from every call."""
    environment = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    first, stderr = _run(_SMALLEST, environment, tmp_path)
    assert (first["value"], first["misses"], stderr) == (1.0, 1, "")
    (damaged,) = (tmp_path / "numba").rglob(f"_kernels.smallest-*.{suffix}")
    data = damaged.read_bytes()
    damaged.write_bytes(data[: int(len(data) * keep)])

    second, stderr = _run(_SMALLEST, environment, tmp_path)
    assert (second["value"], second["misses"]) == (1.0, 1)
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith(f"hifi_solver: damaged compiled-code cache file {damaged} (")
    assert lines[0].endswith("removed it; compiling again")
    third, stderr = _run(_SMALLEST, environment, tmp_path)
    assert (third["value"], third["hits"], stderr) == (1.0, 1, "")  # written anew, and read


def test_a_damaged_cache_file_that_cannot_be_removed_says_to_delete_it(tmp_path, capsys):
    blocker = tmp_path / "file"  # a path below a file: removing it raises NotADirectoryError
    blocker.write_text("")
    _numba_cache._discard(str(blocker / "x.nbc"), EOFError("Ran out of input"))
    assert capsys.readouterr().err == (
        f"hifi_solver: damaged compiled-code cache file {blocker / 'x.nbc'} (EOFError: Ran out of input); "
        "cannot remove it (Not a directory): delete that file; compiling in memory meanwhile\n"
    )


_SIGNATURES = """
import json, sys
from hifi_solver import default_case
from hifi_solver.dynamics.cycle import prepare
from numba.core.registry import CPUDispatcher
prepare(default_case())
counts = {}
for name, module in list(sys.modules.items()):
    if name.startswith("hifi_solver"):
        for attribute, value in vars(module).items():
            if isinstance(value, CPUDispatcher) and value.__module__ == name and value.signatures:
                counts[f"{name}.{attribute}"] = [str(signature) for signature in value.signatures]
print(json.dumps(counts))
"""


def _one_signature_each(environment: dict[str, str], cwd: Path) -> dict:
    counts, _ = _run(_SIGNATURES, environment, cwd)
    assert "hifi_solver.dynamics.coupled._step" in counts
    assert {name: listed for name, listed in counts.items() if len(listed) != 1} == {}
    return counts


def test_a_solve_loads_one_signature_of_each_function_it_calls(tmp_path):
    """With the project's compile cache, a process loads what the solve calls from Python: one
    signature each, or CoupledSystem.compile() and the calls disagree on an argument's type."""
    counts = _one_signature_each(dict(os.environ), tmp_path)
    assert {"hifi_solver.dynamics.coupled._forcing", "hifi_solver.dynamics.coupled._newton"} <= set(counts)


@pytest.mark.slow
def test_a_solve_compiles_one_signature_of_each_function(tmp_path):
    """From an empty compile cache (about 30 s): every function compiled inside another counts too.
    A literal argument (a type of its own), a readonly or non-contiguous array or another dtype
    would compile a function again, and the code of each caller of it with it."""
    counts = _one_signature_each({**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}, tmp_path)
    assert {"hifi_solver._kernels.film_balance", "hifi_solver._kernels.curves_at"} <= set(counts)


def test_make_install_recompiles_when_a_compiled_source_changes():
    """The Makefile's prerequisites of the compile step are the sources of the stamp."""
    makefile = (REPOSITORY / "Makefile").read_text()
    (line,) = [line for line in makefile.splitlines() if line.startswith("$(COMPILED):")]
    listed = line.split("$(addprefix hifi_solver/,", 1)[1].split(")", 1)[0].split()
    assert sorted(listed) == sorted([*_numba_cache.COMPILED_SOURCES, "_numba_cache.py"])


def test_the_compiled_step_refuses_arrays_it_would_misread():
    """step() calls the compiled entry point, which checks only item sizes: an int64, a
    Fortran-ordered or a wrongly ranked array is refused rather than read as other numbers."""
    from hifi_solver import default_case
    from hifi_solver.dynamics.coupled import CoupledSystem, History
    from hifi_solver.dynamics.cycle import section_properties
    from hifi_solver.dynamics.ring import RingGeometry
    from hifi_solver.surface.mixed import groove_contact, mixed_lubrication

    case = default_case()
    system = CoupledSystem(case, RingGeometry.from_case(case, section_properties(case)), mixed_lubrication(case),
                           groove_contact(case))  # fmt: skip
    size, stored = system.layout.size, 2 * system.layout.land_interior + 2 * system.layout.flank_interior
    good = History(np.zeros(1), np.zeros((1, size)), np.zeros((1, stored)), np.zeros((1, 2)))
    bad = [
        good._replace(angles=np.zeros(1, dtype=np.int64)),
        good._replace(states=np.asfortranarray(np.zeros((2, size)))),
        good._replace(totals=np.zeros(2)),
    ]
    for history in bad:
        with pytest.raises(TypeError, match="float64 C-contiguous"):
            system.step(np.ones(2), history, 0.01, 1e-6, 30, np.ones(8))
