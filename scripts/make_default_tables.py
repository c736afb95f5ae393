"""Build the default case's surface heights and tables that ship in hifi_solver/tables.

    python scripts/make_default_tables.py [--out hifi_solver/tables]

The default liner's synthetic heights, its contact and flow tables and the groove flank's
contact table, built as `tlocr simulate` builds them (one BLAS thread, the CPU kernels the
command pins), into an empty temporary cache with the package's shipped entries switched off,
then copied to ``--out`` under their cache names (kind and key: hifi_solver.disk_cache), after
removing the entries there before. The cache finds them there when its own directory lacks
them, so a fresh install answers the default case without a minute of table building.

Rerun after a change of the default surface, of the table code or of SOLVER_VERSION:
tests/hifi_solver/surface/test_shipped_tables.py fails fast when the shipped entries no longer match the keys the
default case computes, and (slow) checks that this script rebuilds them byte for byte.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent
KINDS = ("surface-heights", "surface-tables")  # the entries of a synthetic surface's tables


def build(out: Path) -> list[Path]:
    """Build the default case's entries and copy them into ``out``; the paths written."""
    from hifi_solver import default_case, disk_cache
    from hifi_solver.surface.mixed import build_tables

    disk_cache.SHIPPED = None  # build, never read the entries being rebuilt
    with tempfile.TemporaryDirectory() as folder:
        os.environ["TLOCR_CACHE_DIR"] = folder
        build_tables(default_case())
        built = sorted(path for path in Path(folder).iterdir() if path.name.startswith(KINDS))
        out.mkdir(parents=True, exist_ok=True)
        for stale in (path for kind in KINDS for path in out.glob(f"{kind}-*.npz")):  # its own entries only
            stale.unlink()
        return [Path(shutil.copy2(path, out / path.name)) for path in built]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=REPOSITORY / "hifi_solver" / "tables",
                        help="folder for the entries (default: the package's hifi_solver/tables)")  # fmt: skip
    options = parser.parse_args(argv)
    sys.path.insert(0, str(REPOSITORY))
    from pipelines.cpu_kernels import pin_cpu_kernels

    pin_cpu_kernels()  # before numpy loads: the same kernels as the tlocr command
    written = build(options.out)
    for path in written:
        print(f"{path} ({path.stat().st_size / 1024:.0f} KiB)")
    print(f"{len(written)} entries, {sum(path.stat().st_size for path in written) / 1024:.0f} KiB in all")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
