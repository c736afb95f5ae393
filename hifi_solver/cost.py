"""A run's estimated cost, told before it starts: what refuses work that would take hours or
exhaust memory (docs/model.md 5; the `--allow-large` flag of the commands goes ahead anyway).

Each estimate comes from its own calibrated model (:mod:`hifi_solver.surface.table_cost` for surface
tables, :func:`dataset.runner.generation_cost`, :func:`hifi_solver.structure.section.section_cost`); this
module holds only what they share: the estimate, its limits and its words.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

__all__ = ["MAX_MEMORY_SHARE", "MAX_SECONDS", "Cost", "duration", "machine_memory"]

# Beyond these a run is refused without --allow-large: an hour, or half the machine's memory.
MAX_SECONDS = 3600.0
MAX_MEMORY_SHARE = 0.5


def machine_memory() -> float:
    """Physical memory of this machine [bytes] (inf where the system does not say)."""
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return math.inf


@dataclass(frozen=True)
class Cost:
    """Estimated ``seconds`` and peak ``memory`` [bytes] of a run; ``what`` it is, in words.

    ``max_seconds``: the time beyond which the run is too large (runs that are long by nature,
    such as a dataset's generation, set their own)."""

    seconds: float
    memory: float
    what: str
    max_seconds: float = MAX_SECONDS

    def too_large(self, memory_limit: float | None = None) -> bool:
        """Whether the run would take over ``max_seconds`` or over half of ``memory_limit`` (default this machine's)."""
        limit = machine_memory() if memory_limit is None else memory_limit
        return self.seconds > self.max_seconds or self.memory > MAX_MEMORY_SHARE * limit

    def describe(self) -> str:
        return f"about {duration(self.seconds)} and {self.memory / 1e9:.2g} GB for {self.what}"


def duration(seconds: float) -> str:
    """A time in the unit a person reads it in (s, min, h, days)."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    if seconds < 48 * 3600:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.3g} days"
