"""Wall time of `simulate_cycle` on the default case, caches warm, one core; prints JSON.

Target under 5 s, stretch under 1 s (from the start until the cycle is periodic). The first,
untimed run builds the surface tables and the section model into the cache.
"""

from __future__ import annotations

import json
import sys
import time

from hifi_solver import default_case, simulate_cycle
from hifi_solver.case import parse_field_value


def main(assignments: list[str]) -> None:
    case = default_case()
    for assignment in assignments:
        path, _, text = assignment.partition("=")
        case = case.replace(**{path: parse_field_value(path, text)})
    simulate_cycle(case.replace(**{"numerics.wall_time_limit": 1.0}))  # warm the caches
    start = time.perf_counter()
    result = simulate_cycle(case)
    seconds = time.perf_counter() - start
    summary = result.summary()
    print(json.dumps({
        "benchmark": "cycle",
        "converged": result.converged,
        "seconds": seconds,
        "target_seconds": 5.0,
        "stretch_seconds": 1.0,
        "cycles": summary["cycles"],
        "steps": summary["steps"],
        "rejected_steps": summary["rejected_steps"],
        "newton_iterations": summary["newton_iterations"],
        "seconds_per_step": seconds / summary["steps"],
        "fmep_total": summary.get("fmep_total"),
    }))  # fmt: skip


if __name__ == "__main__":
    main(sys.argv[1:])
