"""Stationary film solves on 400 nodes (targets: Häggström under 10 ms, LCP under 50 ms); prints JSON.

The case is the cavitating double parabolic slider of the paper's Fig. 4 at 10 m/s, 0.01 Pa s,
beta = 2e5 Pa: rupture on pad 1, reformation and a second pressure rise on pad 2.
"""

from __future__ import annotations

import json
import time

from hifi_solver.film.reynolds import solve_stationary
from hifi_solver.reference import double_parabolic_slider


def _best_time(model: str, repeats: int = 20) -> tuple[float, int]:
    x, h = double_parabolic_slider(201)  # 401 nodes
    best, iterations = float("inf"), 0
    for _ in range(repeats):
        start = time.perf_counter()
        film = solve_stationary(x, h, speed=10.0, viscosity=0.01, cavitation=model, beta=2e5)
        best = min(best, time.perf_counter() - start)
        iterations = film.iterations
    return best, iterations


def main() -> None:
    figures = {"benchmark": "films", "nodes": 401}
    for model, target in (("haggstrom", 0.010), ("lcp", 0.050), ("half_sommerfeld", None)):
        seconds, iterations = _best_time(model)
        figures[f"{model}_seconds"] = seconds
        figures[f"{model}_newton_iterations"] = iterations
        if target is not None:
            figures[f"{model}_target_seconds"] = target
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
