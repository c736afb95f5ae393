"""Tables of the default 256 x 256 synthetic liner at 40 separations (target under 60 s on one core); prints JSON.

Also the cached load time (target under 0.1 s) and the cost of one MixedLubrication call on 200
nodes (goal: a few microseconds), measured single-threaded.
"""

from __future__ import annotations

import json
import os
import tempfile
import time

for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(variable, "1")  # one core, as the solver runs in production

import numpy as np  # noqa: E402

from hifi_solver import default_case  # noqa: E402

METHODS = ("contact_pressure", "poiseuille", "couette", "mean_gap", "shear_poiseuille", "shear_couette")


def main() -> None:
    from hifi_solver.surface.contact import contact_curve
    from hifi_solver.surface.flow_factors import compute_flow_factors
    from hifi_solver.surface.mixed import case_surface, liner_composite_modulus, mixed_lubrication
    from hifi_solver.surface.tables import table_separations

    case = default_case()
    with tempfile.TemporaryDirectory() as folder:
        os.environ["TLOCR_CACHE_DIR"] = folder
        start = time.perf_counter()
        heights, pixel = case_surface(case, use_cache=False)
        surface_seconds = time.perf_counter() - start
        separations = table_separations(heights, case.surface.separations)
        start = time.perf_counter()
        contact = contact_curve(
            heights, pixel, separations, e_star=liner_composite_modulus(case), hardness=case.liner.hardness
        )
        contact_seconds = time.perf_counter() - start
        start = time.perf_counter()
        compute_flow_factors(heights, pixel, separations, contact=contact)
        flow_seconds = time.perf_counter() - start
        start = time.perf_counter()
        mixed = mixed_lubrication(case)  # builds the cache (the tables again, through the public path)
        build_seconds = time.perf_counter() - start
        start = time.perf_counter()
        mixed = mixed_lubrication(case)
        load_seconds = time.perf_counter() - start
    h = np.linspace(0.3e-6, 5e-6, 200)  # film nodes from heavy contact to the smooth limit
    calls = {}
    for name in METHODS:
        function = getattr(mixed, name)
        repeats = 20000
        start = time.perf_counter()
        for _ in range(repeats):
            function(h)
        calls[f"{name}_microseconds"] = (time.perf_counter() - start) / repeats * 1e6
    print(
        json.dumps(
            {
                "benchmark": "surface_tables",
                "pixels": int(heights.shape[0]),
                "separations": int(separations.size),
                "surface_seconds": surface_seconds,
                "contact_seconds": contact_seconds,
                "flow_factor_seconds": flow_seconds,
                "tables_seconds": surface_seconds + contact_seconds + flow_seconds,
                "tables_target_seconds": 60.0,
                "mixed_lubrication_build_seconds": build_seconds,
                "cached_load_seconds": load_seconds,
                "cached_load_target_seconds": 0.1,
                "call_nodes": int(h.size),
                **calls,
            }
        )
    )


if __name__ == "__main__":
    main()
