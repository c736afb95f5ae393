"""Wall time of the default ring's SectionModel, computed afresh (target: under 2 s); prints JSON."""

from __future__ import annotations

import json
import statistics
import time

from hifi_solver import default_case
from hifi_solver import section as sec


def main(repeats: int = 3) -> None:
    case = default_case()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        model = sec.section_model(case, use_cache=False)
        times.append(time.perf_counter() - start)
    fe_section = sec.build_section(case)
    figures = {
        "benchmark": "section",
        "section_model_seconds": statistics.median(times),
        "target_seconds": 2.0,
        "mesh_size": model.mesh_size,
        "elements": int(fe_section.fe.mesh.t.shape[1]),
        "dofs": int(fe_section.fe.basis.N),
        "interface_nodes": len(model.node_weights),
        "twist_stiffness": model.twist_stiffness,
    }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
