"""Wall time of `tlocr --help` and `tlocr case validate` (target: well under 1 s); prints JSON."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hifi_solver import default_case


def _time(args: list[str], repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "pipelines.cli", *args], check=True, capture_output=True)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    with tempfile.TemporaryDirectory() as folder:
        case_file = Path(folder) / "case.toml"
        default_case().to_toml(case_file)
        figures = {
            "benchmark": "cli_startup",
            "help_seconds": _time(["--help"]),
            "case_validate_seconds": _time(["case", "validate", str(case_file)]),
            "target_seconds": 1.0,
        }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
