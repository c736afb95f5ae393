"""The step of a case field for its sensitivities: one rule for the tangent's shadows
(:mod:`hifi_solver.dynamics.tangent`), the section model's derivative (:mod:`hifi_solver.structure.section`) and
the finite differences (:mod:`hifi_solver.dynamics.sensitivity`), and the check of the fields asked for."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

__all__ = ["DEFAULT_RELATIVE_STEP", "check_paths", "field_step"]

# Relative step of a field: the differences' truncation error is c h^2 and their round-off the
# solution's error over h; Newton converged to 1e-10 (scaled) puts that at about 1e-6 at 1e-4.
DEFAULT_RELATIVE_STEP = 1e-4


def field_step(case: Any, path: str, relative_step: float) -> float:
    """The absolute step h [field unit] of a case field: ``relative_step`` times |x|, or times
    the ring height for a length at 0 (a centred land offset). Raises ValueError, naming the
    field, for one that is not real-valued (an integer count, a string, a table) or 0 in a field
    that is not a length."""
    value = case.get(path)  # raises for an unknown path
    if case.field_info(path)["kind"] is not float or isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(value):  # fmt: skip
        raise ValueError(f"paths: {path} = {value!r} is not allowed: expected a real-valued field")
    if value != 0:
        return relative_step * abs(value)
    if case.field_info(path).get("unit") == "m":
        return relative_step * case.ring.height
    raise ValueError(f"paths: {path} = 0 is not allowed: a relative step needs a nonzero value or a length")


def check_paths(case: Any, paths: Sequence[str], relative_step: float = DEFAULT_RELATIVE_STEP) -> dict[str, float]:
    """The absolute step h of each field of ``paths`` (:func:`field_step`); raises ValueError
    (naming the argument) for no paths, a repeated one, a field :func:`field_step` refuses, a
    numerical setting (``numerics``), a field the surface tables are built from (every perturbed
    run would build new tables, minutes each) or a step outside (0, 0.01]."""
    from hifi_solver.surface.mixed import reads_tables

    if isinstance(paths, str):  # list() would take its characters for fields
        raise ValueError(f"paths = {paths!r} is not allowed: expected a list of case fields, not one string")
    paths = list(paths)
    if not paths or len(set(paths)) != len(paths):
        raise ValueError(f"paths = {paths!r} is not allowed: expected distinct case fields, at least one")
    if not (isinstance(relative_step, (int, float)) and 0 < relative_step <= 1e-2):
        raise ValueError(f"relative_step = {relative_step!r} is not allowed: expected in (0, 0.01]")
    for path in paths:
        if path.startswith("numerics."):
            raise ValueError(f"paths: {path} is not allowed: a numerical setting, not a field of the design or its "
                             "running")  # fmt: skip
        if reads_tables(path):
            raise ValueError(f"paths: {path} is not allowed: the surface tables are built from it, and every "
                             "perturbed run would build new ones")  # fmt: skip
    return {path: field_step(case, path, relative_step) for path in paths}
