"""Reading a large dataset store: designs alone, the training's curves, every curve; prints JSON.

    python benchmarks/bench_store.py [--rows 10000]

A synthetic store of ``--rows`` rows of the default space (random values, every scalar and every
curve of hifi_solver.outputs at the default 721 points) is written the way a generation writes
it, a part every 4 designs, with the compaction held off: the layout of a store made before
StoreWriter.compact, or of one whose writer was killed. ``load_dataset`` then reads it three
ways (``curves=False``, the training's ``surrogate.building.stored_curves_needed()``, every
curve), each in a fresh process (wall and CPU time, peak resident memory); then the store is
compacted (StoreWriter.compact, as a writer merges its parts) and read the same three ways again.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MODES = ("designs", "training", "all")


def _write(path: Path, rows: int) -> float:
    import numpy as np

    import dataset.store as store
    from dataset.design_space import default_design_space
    from hifi_solver import default_case
    from hifi_solver.outputs import curve_names, scalar_names

    space, base = default_design_space(), default_case()
    rng = np.random.default_rng(0)
    started = time.perf_counter()
    # The parts as a writer without compaction leaves them (or one killed before its merges).
    store.COMPACT_AT = 10**9
    store.StoreWriter._merge_as_it_goes = lambda writer, written: None
    with store.StoreWriter(path, store.new_metadata(space, base, 0, [rows]), flush_rows=4) as writer:
        for index in range(rows):
            writer.add({"id": f"{index:032x}", "block": 0, "index": index, "status": "ok", "reason": "",
                        **dict(zip(space.paths, rng.random(space.dimension), strict=True)),
                        **{name: float(rng.random()) for name in scalar_names()},
                        **{name: rng.random(base.numerics.output_points) for name in curve_names()},
                        "wall_time": 0.3, "host": "bench", "pid": 1, "finished_at": 0.0})  # fmt: skip
    return time.perf_counter() - started


def _read(path: str, mode: str) -> None:
    """In a child: load the store one way, print seconds and peak memory as JSON."""
    from dataset.store import load_dataset
    from surrogate.building import stored_curves_needed

    curves = {"designs": False, "training": stored_curves_needed(), "all": True}[mode]
    wall, cpu = time.perf_counter(), time.process_time()
    data = load_dataset(path, curves=curves)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    # VmHWM, this process's own peak: ru_maxrss would carry the parent's over the exec.
    status = Path("/proc/self/status").read_text().split("\n")
    peak = next(int(line.split()[1]) for line in status if line.startswith("VmHWM:")) / 1024
    print(json.dumps({"wall_seconds": wall, "cpu_seconds": cpu, "peak_rss_mb": peak, "rows": len(data.designs),
                      "curves": len(data.curves)}))  # fmt: skip


def _reads(path: Path) -> dict[str, dict]:
    def one(mode: str) -> dict:
        done = subprocess.run([sys.executable, __file__, "--read", str(path), mode], capture_output=True, text=True,
                              check=True)  # fmt: skip
        return json.loads(done.stdout)

    return {mode: one(mode) for mode in MODES}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rows", type=int, default=10000)
    parser.add_argument("--read", nargs=2, metavar=("PATH", "MODE"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.read:
        _read(*args.read)
        return
    import dataset.store as store

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "store"
        write_seconds = _write(path, args.rows)
        parts_before = len(store._part_files(path))
        before = _reads(path)
        started = time.perf_counter()
        with store.StoreWriter(path, store.read_metadata(path)) as writer:
            removed = writer.compact(least=1)
        compact_seconds = time.perf_counter() - started
        after = _reads(path)
        print(json.dumps({
            "benchmark": "store",
            "rows": args.rows,
            "write_seconds": write_seconds,
            "parts_before": parts_before,
            "parts_after": len(store._part_files(path)),
            "parts_merged": removed,
            "compact_seconds": compact_seconds,
            "before": before,
            "after": after,
            "speedup": {mode: before[mode]["wall_seconds"] / after[mode]["wall_seconds"] for mode in MODES},
        }))  # fmt: skip


if __name__ == "__main__":
    main()
