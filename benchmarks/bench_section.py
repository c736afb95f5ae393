"""The section model of a new design: its cost and its figures, against an earlier revision; prints JSON.

    python benchmarks/bench_section.py [--against REV] [--designs 20] [--repeats 5] [--rounds 3]

What the cycle solver reads of a section model (hifi_solver.dynamics.cycle.section_properties) is K_phi,
the mass, inertia and centroid, and the ``numerics.elastic_modes`` largest eigenpairs of the
land compliance. Each revision runs in a child process on one core with one BLAS thread:

- the CPU time of ``section_model(case, use_cache=False)`` for the default ring (the median of
  ``--repeats``, after an untimed first build that pays the imports' first calls), the peak
  memory the build adds to the process (resident set, kernel's high-water mark), and the FE size;
- the figures of the default ring and of ``--designs`` Latin hypercube designs (seed 0).

With ``--against``, the times are those of ``--rounds`` more children per revision, the two
revisions taking turns (each the median of all their builds): this VM has slow spells in which
everything runs up to twice slower, and one child after the other would compare the spells.

Compared: this code against REV on every design at the default mesh (the relative change of
K_phi, of the largest land-compliance entry, of the kept eigenvalues and of the compliance
rebuilt from the kept modes, each relative to its largest value), and the default mesh against
its uniform refinement (this code, default ring): how far the discretisation is from a finer
one, the scale any speed-up's change should be compared with. Target: the default build in at
most 0.05 s of CPU.

``--cycle`` also runs the cycle (this code, fixed periods: periodicity tolerance 1e-9 and two
periods after the start-up, as bench_cycle.py --deep) on the default ring and the designs with
four section models each: the default mesh's; its uniform refinement's; the mesh of half the
element size; and the default's with its compliance scaled by 1 + 1e-9. The largest relative
change of each cycle figure against the first tells what the mesh costs the answers: the last is
the solver's own noise, the change of a figure under a perturbation that changes no physics.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _revision import revision_worktree

TARGET_SECONDS = 0.05


def _figures(model, modes: int) -> dict[str, np.ndarray]:
    lands = len(model.land_upper_z) + len(model.land_lower_z)
    compliance = np.asarray(model.compliance)[:lands, :lands]  # earlier revisions held the flanks too
    values, vectors = np.linalg.eigh(0.5 * (compliance + compliance.T))
    keep = np.argsort(values)[::-1][:modes]
    return {
        "twist_stiffness": np.array(model.twist_stiffness),
        "mass_per_length": np.array(model.mass_per_length),
        "polar_inertia_per_length": np.array(model.polar_inertia_per_length),
        "centroid_radius": np.array(model.centroid_radius),
        "land_compliance": compliance,
        "mode_compliance": values[keep],
        "compliance_of_the_modes": (vectors[:, keep] * values[keep]) @ vectors[:, keep].T,
    }


def _child(job: dict) -> None:
    """Measure with whichever hifi_solver is on the path; figures to job["out"] (npz), timings to stdout."""
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    from threadpoolctl import threadpool_limits

    import hifi_solver
    from hifi_solver import default_case
    from hifi_solver.structure import section as sec

    cases = [default_case().replace(**assignments) for assignments in job["designs"]]
    modes = cases[0].numerics.elastic_modes
    arrays = {}
    with threadpool_limits(limits=1):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        first = sec.section_model(cases[0], use_cache=False)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - before
        times = []
        for _ in range(job["repeats"]):
            start = time.process_time()
            sec.section_model(cases[0], use_cache=False)
            times.append(time.process_time() - start)
        if job.get("timing_only"):
            print(json.dumps({"times": times}))
            return
        fe = sec.build_section(cases[0])
        for index, case in enumerate(cases):
            model = first if index == 0 else sec.section_model(case, use_cache=False)
            for name, value in _figures(model, modes).items():
                arrays[f"{index}/{name}"] = value
        if job["refined"]:
            refined = sec.model_from_section(sec.build_section(cases[0], refinements=1), sec.DEFAULT_MESH_SIZE / 2)
            for name, value in _figures(refined, modes).items():
                arrays[f"refined/{name}"] = value
        if job["cycle"]:
            arrays.update(_cycle_figures(cases))
    np.savez(job["out"], **arrays)
    print(json.dumps({
        "solver": hifi_solver.__file__,
        "section_model_cpu_seconds": statistics.median(times),
        "section_model_cpu_seconds_min": min(times),
        "first_build_peak_memory_bytes": peak,
        "elements": int(fe.fe.mesh.t.shape[1]),
        "dofs": int(fe.fe.basis.N),
        "film_nodes": len(first.node_weights),
    }))  # fmt: skip


CYCLE_FIGURES = ("fmep_total", "fmep_viscous", "fmep_boundary", "moft_min_upper", "moft_min_lower",
                 "oil_left_downstroke", "oil_left_upstroke")  # fmt: skip
CYCLE_MODELS = ("default mesh", "refined", "half size", "noise")
FIXED_PERIODS = {"numerics.periodicity_tolerance": 1e-9, "numerics.max_cycles": 2}


def _cycle_figures(cases: list) -> dict[str, np.ndarray]:
    """The cycle figures (len(CYCLE_FIGURES),) of every case with each of CYCLE_MODELS' section models."""
    import dataclasses

    from hifi_solver import simulate_cycle
    from hifi_solver.structure import section as sec

    arrays = {}
    for index, case in enumerate(cases):
        size = sec.default_mesh_size(sec.ring_profile(case))
        default = sec.section_model(case, use_cache=False)
        models = {
            "default mesh": default,
            "refined": sec.model_from_section(sec.build_section(case, refinements=1), size / 2),
            "half size": sec.section_model(case, mesh_size=size / 2, use_cache=False),
            "noise": dataclasses.replace(default, compliance=default.compliance * (1 + 1e-9)),
        }
        for name, model in models.items():
            result = simulate_cycle(case.replace(**FIXED_PERIODS), section=model)
            summary = result.summary()
            arrays[f"cycle {index}/{name}"] = np.array([summary[figure] for figure in CYCLE_FIGURES])
    return arrays


def _cycle_changes(figures: dict[str, np.ndarray], designs: int) -> dict[str, dict[str, dict]]:
    """Per section model and cycle figure: the largest relative change against the default mesh's, and where."""
    changes: dict[str, dict[str, dict]] = {}
    for name in CYCLE_MODELS[1:]:
        relative = np.array([np.abs(figures[f"cycle {index}/{name}"] / figures[f"cycle {index}/default mesh"] - 1)
                             for index in range(designs)])  # fmt: skip
        changes[name] = {figure: {"relative": float(relative[:, k].max()), "design": int(relative[:, k].argmax())}
                         for k, figure in enumerate(CYCLE_FIGURES)}  # fmt: skip
    return changes


def _measure(job: dict, python_path: Path | None) -> tuple[dict, dict[str, np.ndarray]]:
    environment = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    if python_path is not None:
        environment["PYTHONPATH"] = str(python_path)
    with tempfile.TemporaryDirectory() as folder:
        out = str(Path(folder) / "figures.npz")
        completed = subprocess.run([sys.executable, __file__, "--child"], input=json.dumps({**job, "out": out}),
                                   capture_output=True, text=True, env=environment, check=False)  # fmt: skip
        if completed.returncode != 0:
            raise SystemExit(f"the measurement failed ({python_path or 'this revision'}):\n{completed.stderr[-3000:]}")
        arrays = {}
        if not job.get("timing_only"):
            with np.load(out) as data:
                arrays = {name: data[name] for name in data.files}
    return json.loads(completed.stdout.strip().splitlines()[-1]), arrays


def _interleaved_times(job: dict, paths: list[Path | None], rounds: int) -> list[list[float]]:
    """The default build's CPU times of each revision (path None: this code), ``rounds`` child
    processes each, taking turns: a slow spell of the machine falls on both revisions alike."""
    times: list[list[float]] = [[] for _ in paths]
    for _ in range(rounds):
        for index, path in enumerate(paths):
            measured, _ = _measure({**job, "timing_only": True}, path)
            times[index].extend(measured["times"])
    return times


def _relative(this: np.ndarray, other: np.ndarray) -> float:
    return float(np.max(np.abs(this - other)) / np.max(np.abs(other)))


def _changes(this: dict[str, np.ndarray], other: dict[str, np.ndarray], prefixes: list[tuple[str, str]]) -> dict:
    """The largest relative change of each figure over the pairs of prefixes (this, other)."""
    names = sorted({key.split("/", 1)[1] for key in this})
    worst = {}
    for name in names:
        changes = [_relative(this[f"{a}/{name}"], other[f"{b}/{name}"]) for a, b in prefixes]
        worst[name] = max(changes)
    return worst


def _designs(count: int) -> list[dict[str, float]]:
    from dataset.design_space import default_design_space
    from dataset.sampling import latin_hypercube

    space = default_design_space()
    designs = [{}]
    for values in space.values(latin_hypercube(space.dimension, count, seed=0)):
        designs.append({path: float(value) for path, value in zip(space.paths, values, strict=True)})
    return designs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--against", metavar="REV", help="a git revision to measure in the same run")
    parser.add_argument("--designs", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3, help="timing children per revision, taking turns")
    parser.add_argument("--cycle", action="store_true", help="the cycle figures with finer and perturbed sections")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        _child(json.loads(sys.stdin.read()))
        return
    started = time.perf_counter()
    designs = _designs(args.designs)
    job = {"designs": designs, "repeats": args.repeats}
    this, this_figures = _measure({**job, "refined": True, "cycle": args.cycle}, None)
    report = {"benchmark": "section", "this": this, "target_seconds": TARGET_SECONDS}
    report["default_mesh_against_its_refinement"] = _changes(
        {k: v for k, v in this_figures.items() if k.startswith("0/")}, this_figures, [("0", "refined")]
    )
    if args.against:
        with revision_worktree(args.against) as (commit, worktree):
            other, other_figures = _measure({**job, "refined": False, "cycle": False}, worktree)
            this_times, other_times = _interleaved_times(job, [None, worktree], args.rounds)
        for measured, times in ((this, this_times), (other, other_times)):
            measured["section_model_cpu_seconds"] = statistics.median(times)
            measured["section_model_cpu_seconds_min"] = min(times)
            measured["timed_builds"] = len(times)
        report["against"] = {"revision": commit, **other}
        report["speedup"] = other["section_model_cpu_seconds"] / this["section_model_cpu_seconds"]
        # 0: the build stayed below the high-water mark of the imports
        peak = other["first_build_peak_memory_bytes"]
        report["memory_ratio"] = this["first_build_peak_memory_bytes"] / peak if peak else None
        pairs = [(str(index), str(index)) for index in range(len(designs))]
        report["largest_changes_against_revision"] = _changes(
            {k: v for k, v in this_figures.items() if k.split("/")[0].isdigit()}, other_figures, pairs
        )
        report["designs"] = len(designs)
    if args.cycle:
        report["cycle_figures_against_the_default_mesh"] = _cycle_changes(this_figures, len(designs))
    report["benchmark_seconds"] = time.perf_counter() - started
    print(json.dumps(report))


if __name__ == "__main__":
    main()
