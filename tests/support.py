"""What several test modules share: the small fast case, the solver's stand-ins, row comparisons.

The stand-ins live in this importable module (not in a test module) because the worker processes
that the runner spawns unpickle them by name: ``tests.support.standin_simulate``.
"""

from __future__ import annotations

import importlib.util
import os
import signal
import time
from pathlib import Path
from types import ModuleType

import numpy as np

from dataset.store import TIMING_COLUMNS
from hifi_solver import default_case
from hifi_solver.outputs import curve_names
from hifi_solver.results import CycleResult

# The repository's root, for the tests that run its scripts, examples and benchmarks.
REPOSITORY = Path(__file__).resolve().parent.parent


def script(relative: str, name: str | None = None) -> ModuleType:
    """The repository's script at ``relative`` (benchmarks/ and validation/ are folders of scripts,
    not packages) loaded as a module, named ``name`` (default its file's stem)."""
    path = REPOSITORY / relative
    spec = importlib.util.spec_from_file_location(name or path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# A small synthetic liner (64 x 64 pixels at the default pixel size, 16 table separations) and
# coarse film grids keep each run to seconds; the physics is the default case's.
SMALL = {
    "surface.pixels": 64,
    "surface.patch_size": 0.125e-3,
    "surface.separations": 16,
    "numerics.land_nodes": 21,
    "numerics.flank_nodes": 9,
}


def small_case(**changes):
    return default_case().replace(**{**SMALL, **changes})


# The small case (a few seconds a design), six cycles at most: a
# heavily loaded slow design needs more than the default's 1.5 (seed 1's first, 1324 N/m at
# 899 rpm, becomes periodic after 4.5).
SMALL_RUN = {**SMALL, "numerics.max_cycles": 6}
# Stand-in behaviours, keyed on the expander load [N/m] of the design (default space: 400..1400).
FAIL_ABOVE = 1300.0  # returns converged=False
RAISE_ABOVE = 1360.0  # raises inside the "solver"


def standin_simulate(case) -> CycleResult:
    """A deterministic function of the design values shaped like simulate_cycle's result.

    ``STANDIN_SECONDS`` (env) makes each call sleep that long (for kills midway);
    ``STANDIN_LOG`` (env, a folder) gets one file per call, to count what was simulated.
    """
    seconds = float(os.environ.get("STANDIN_SECONDS", "0"))
    if seconds:
        time.sleep(seconds)
    ring = case.ring
    if folder := os.environ.get("STANDIN_LOG"):
        Path(folder, f"{os.getpid()}-{time.monotonic_ns()}.call").write_text(repr(ring.expander_load))
    if ring.expander_load > RAISE_ABOVE:
        raise FloatingPointError("stand-in: diverged")
    angle = np.linspace(0.0, 720.0, case.numerics.output_points)
    scale = ring.land_width_upper * ring.expander_load * case.oil.viscosity_scale
    curves = {name: np.cos(np.deg2rad(angle) * (k + 1)) * scale for k, name in enumerate(curve_names())}
    curves["crank_angle_deg"] = angle
    scalars = {"fmep_total": 1e5 * scale, "moft_min_upper": ring.land_opening_upper * case.engine.speed_rpm}
    converged = ring.expander_load <= FAIL_ABOVE
    reason = "" if converged else "stand-in: not periodic after 2 cycles"
    return CycleResult(curves, scalars, {"wall_time": seconds, "steps": 7.0}, converged, reason)


def crashing_simulate(case) -> CycleResult:
    """The stand-in, except that designs with expander load above ``STANDIN_CRASH_ABOVE`` (env) kill their process.

    With ``STANDIN_KILL_ONCE`` (env, a folder) each such design kills its process only the
    first time it runs (a marker file remembers), as a worker lost to something outside would.
    """
    load = case.ring.expander_load
    if load > float(os.environ.get("STANDIN_CRASH_ABOVE", "inf")):
        once = os.environ.get("STANDIN_KILL_ONCE")
        marker = Path(once, f"{load.hex()}.killed") if once else None
        if marker is None or not marker.exists():
            if marker is not None:
                marker.write_text("killed once")
            os.kill(os.getpid(), signal.SIGKILL)
    return standin_simulate(case)


def comparable(designs):
    """The designs without the columns that say where and how long a design ran."""
    return designs.drop(columns=list(TIMING_COLUMNS)).reset_index(drop=True)


def assert_same_rows(first, second) -> None:
    """Rows bitwise equal in every column except timing and host (curves compared as arrays)."""
    a, b = comparable(first.designs), comparable(second.designs)
    assert list(a.columns) == list(b.columns)
    assert a["id"].tolist() == b["id"].tolist()
    for column in a.columns:
        if a[column].dtype.kind == "f":
            assert np.array_equal(a[column].to_numpy(), b[column].to_numpy(), equal_nan=True), column
        else:
            assert a[column].tolist() == b[column].tolist(), column
    for name in first.curves:
        assert np.array_equal(first.curves[name], second.curves[name], equal_nan=True), name


# The small run as `tlocr generate --set` arguments.
SMALL_SET = [item for path, value in SMALL_RUN.items() for item in ("--set", f"{path}={value}")]
