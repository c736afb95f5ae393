"""Shared test fixtures.

``report(name, value, unit)`` records a figure a test measured (a validation error, a fitted
order, a reference value); the figures are printed in a section at the end of the run, so that
numbers quoted in notes and the README are ones the test suite printed.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# The tlocr command's kernel pin (pipelines.cpu_kernels), set before anything loads numpy: the
# tests' own process and the solver workers it spawns, which inherit the pin, then compute with
# the same kernels, as the command's processes do. Without it a test that compares a worker's
# result with its own to the last bits passed or failed by whether an earlier test had imported
# pipelines (and so set the pin for the workers only).
import pipelines  # noqa: F401

_FIGURES: list[tuple[str, str, str]] = []


@pytest.fixture(scope="session", autouse=True)
def _session_cache(tmp_path_factory: pytest.TempPathFactory):
    """Surface and section tables go to one temporary cache for the whole run, not the working tree."""
    previous = os.environ.get("TLOCR_CACHE_DIR")
    os.environ["TLOCR_CACHE_DIR"] = str(tmp_path_factory.mktemp("tlocr-cache"))
    yield
    if previous is None:
        os.environ.pop("TLOCR_CACHE_DIR", None)
    else:
        os.environ["TLOCR_CACHE_DIR"] = previous


@pytest.fixture
def torch_one_thread():
    """torch on one thread and seeded inside the test, its thread count restored after: training's
    bits depend on the thread count (surrogate.threads)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def report(request: pytest.FixtureRequest):
    def record(name: str, value: float | str, unit: str = "") -> None:
        text = f"{value:.6g}" if isinstance(value, float) else str(value)
        _FIGURES.append((request.node.nodeid, name, f"{text} {unit}".strip()))

    return record


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--figures-page", metavar="DIR", help="after a passing run, write the measured figures "
                     "to DIR/tests.json and DIR/tests.md, stamped (benchmarks/pages.py)")  # fmt: skip


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    folder = session.config.getoption("--figures-page")
    if folder is None:
        return
    if exitstatus != 0:
        print(f"\n--figures-page: not written, the run did not pass (exit status {exitstatus})")
        return
    from tests.support import script

    script("benchmarks/pages.py", "_pages").write_test_figures(Path(folder), _FIGURES)


def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:
    if not _FIGURES:
        return
    terminalreporter.section("measured figures")
    for nodeid, name, value in _FIGURES:
        terminalreporter.write_line(f"{name}: {value}    [{nodeid.split('::')[-1]}]")
