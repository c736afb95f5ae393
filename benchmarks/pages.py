"""docs/benchmarks/ regenerated: every page written by the command that measured it, stamped.

    python benchmarks/pages.py quick [--out docs/benchmarks] [--only bench_cycle ...] [--allow-dirty]
    python benchmarks/pages.py index [--out docs/benchmarks]

``quick`` runs the quick benchmarks (``make bench``'s: every ``benchmarks/bench_*.py`` but the
long optimisation and robustness runs) one after another, so that none times another, and writes
each one's JSON with its stamp to ``quick/<benchmark>.json`` and all of them as tables to
``quick/benchmarks.md`` (with ``--only``, the others' last runs). A benchmark that fails is
reported on that page and the others go on; the command then exits 1. ``index`` writes
``README.md``: every page, the command that writes it and the commit and solver version it is
stamped with, flagging pages of an older solver and pages that no command writes.

`make pages-quick` runs ``quick``, the default test suite with its measured figures
(``--figures-page``, tests/conftest.py) and ``index`` (most of an hour on 2 cores);
`make pages` also the optimisation benchmarks, the sensitivities' study and the surrogate at
10 000 designs (hours).

A page's commit must be the code that printed it, so pages are refused from a tree with
uncommitted changes to tracked files outside docs/benchmarks/; ``--allow-dirty`` writes them
stamped ``"dirty": true``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

REPOSITORY = Path(__file__).resolve().parent.parent
DOCS = REPOSITORY / "docs" / "benchmarks"
# Hours each: they have their own make targets (and pages).
LONG = ("bench_robustness", "bench_optimize_efficiency", "bench_optimize_pareto")
# Every page folder, what writes it and the command that regenerates it.
PAGES = {
    "quick": ("benchmarks/pages.py quick", "make pages-quick"),
    "tests": ("the default test suite's `report` figures (tests/conftest.py)", "make pages-quick"),
    "sensitivities": ("benchmarks/bench_sensitivities.py, validation/sensitivity_study.py", "make sensitivities"),
    "optimize-efficiency": ("benchmarks/bench_optimize_efficiency.py", "make efficiency"),
    "optimize-pareto": ("benchmarks/bench_optimize_pareto.py", "make efficiency"),
    "surrogate": ("validation/surrogate_report.py, validation/gradient_training.py", "make validate-surrogate"),
    "reversal-bump": ("validation/reversal_bump.py", "make reversal"),
}
# One core's BLAS, as the solver runs (a benchmark that wants more threads sets them itself).
_ENVIRONMENT = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _git(*arguments: str) -> str:
    done = subprocess.run(["git", "-C", str(REPOSITORY), *arguments], capture_output=True, text=True, check=False)
    return done.stdout.strip("\n") if done.returncode == 0 else ""


def uncommitted() -> list[str]:
    """Tracked files changed but not committed, outside docs/benchmarks/ (the pages themselves)."""
    lines = _git("status", "--porcelain", "--untracked-files=no").splitlines()
    return [line[3:] for line in lines if not line[3:].startswith("docs/benchmarks/")]


def stamp() -> dict[str, Any]:
    """What a page was measured on: solver version, commit, whether the tree differed, machine, date."""
    from hifi_solver import SOLVER_VERSION

    return {
        "solver_version": SOLVER_VERSION,
        "commit": _git("rev-parse", "HEAD") or None,
        "dirty": bool(uncommitted()),
        "written": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
    }


def stamp_line(page_stamp: Mapping[str, Any]) -> str:
    """The stamp as the line under a page's title."""
    commit = (page_stamp.get("commit") or "unknown")[:12]
    dirty = " with uncommitted changes" if page_stamp.get("dirty") else ""
    machine = page_stamp.get("machine", {})
    return (f"Solver {page_stamp.get('solver_version')}, commit {commit}{dirty}, written "
            f"{page_stamp.get('written')} on {machine.get('cpus')} CPUs ({machine.get('platform')}).")  # fmt: skip


def write_atomic(path: Path, text: str) -> None:
    """``text`` to ``path`` in a folder made where missing (hifi_solver.files.write_atomic: a kill
    leaves the old page or the new)."""
    from hifi_solver.files import write_atomic as write

    path.parent.mkdir(parents=True, exist_ok=True)
    write(path, text)


def quick_benchmarks() -> list[Path]:
    return sorted(p for p in (REPOSITORY / "benchmarks").glob("bench_*.py") if p.stem not in LONG)


def run_benchmark(script: Path) -> dict[str, Any]:
    """One benchmark run in its own process: its JSON (the last line it printed), wall time, failure."""
    started = time.monotonic()
    done = subprocess.run([sys.executable, str(script)], cwd=REPOSITORY, capture_output=True, text=True,
                          env={**os.environ, **_ENVIRONMENT}, check=False)  # fmt: skip
    entry: dict[str, Any] = {"command": f"python benchmarks/{script.name}",
                             "wall_seconds": round(time.monotonic() - started, 1)}  # fmt: skip
    lines = done.stdout.strip().splitlines()
    try:
        if done.returncode != 0 or not lines:
            raise ValueError(f"exit status {done.returncode}")
        # One JSON object, on one line or indented, after any lines of the benchmark's own: from
        # the last line that opens an object at the margin.
        starts = [k for k, line in enumerate(lines) if line.startswith("{")]
        entry["figures"] = json.loads("\n".join(lines[starts[-1] if starts else 0 :]))
    except ValueError as error:
        entry["failed"] = f"{error}: {done.stderr.strip().splitlines()[-1:] or ['no output']}"
    return entry


def flatten(figures: Any, prefix: str = "") -> Iterator[tuple[str, str]]:
    """(dotted key, text) of every scalar; lists of up to six scalars as one line, longer ones as their length."""
    if isinstance(figures, Mapping):
        for key, value in figures.items():
            yield from flatten(value, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(figures, list) and len(figures) <= 6 and all(not isinstance(v, dict | list) for v in figures):
        yield prefix, ", ".join(_text(v) for v in figures)
    elif isinstance(figures, list):
        yield prefix, f"({len(figures)} entries: see the JSON)"
    else:
        yield prefix, _text(figures)


def _text(value: Any) -> str:
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def quick_page(entries: Mapping[str, Mapping[str, Any]]) -> str:
    """The quick benchmarks' Markdown page: one table of figures per benchmark, each with its stamp."""
    lines = ["# The quick benchmarks (written by benchmarks/pages.py quick)", "",
             "Each ran alone, one after another; the figures are the JSON it printed (`<name>.json` beside "
             "this page). A benchmark's own docstring says what it measures and its targets.", ""]  # fmt: skip
    for name, entry in entries.items():
        stamp_text = stamp_line(entry["stamp"]) if "stamp" in entry else ""
        lines += [f"## {name}", "", f"`{entry['command']}`: {entry['wall_seconds']} s wall. {stamp_text}".rstrip(), ""]
        if "failed" in entry:
            lines += [f"**Failed**: {entry['failed']}", ""]
            continue
        lines += ["| figure | value |", "|---|---|"]
        lines += [f"| {key} | {value} |" for key, value in flatten(entry["figures"])]
        lines.append("")
    return "\n".join(lines)


def write_quick(out: Path, only: Sequence[str]) -> int:
    scripts = [s for s in quick_benchmarks() if not only or s.stem in only]
    page_stamp, failed = stamp(), {}
    for k, script in enumerate(scripts, 1):
        print(f"pages: [{k}/{len(scripts)}] {script.name} ...", file=sys.stderr, flush=True)
        entry = {"stamp": page_stamp, **run_benchmark(script)}
        print(f"pages: {script.name} {'FAILED' if 'failed' in entry else 'done'} in {entry['wall_seconds']} s",
              file=sys.stderr, flush=True)  # fmt: skip
        if "figures" in entry:
            write_atomic(out / "quick" / f"{script.stem}.json", json.dumps(entry, indent=2) + "\n")
        else:
            failed[script.stem] = entry
    # The page of every benchmark's last good run (and this run's failures): `--only` updates one.
    entries = {s.stem: json.loads((out / "quick" / f"{s.stem}.json").read_text())
               for s in quick_benchmarks() if (out / "quick" / f"{s.stem}.json").is_file()}  # fmt: skip
    write_atomic(out / "quick" / "benchmarks.md", quick_page(entries | failed))
    return 1 if failed else 0


def test_figures_page(figures: Sequence[tuple[str, str, str]], page_stamp: Mapping[str, Any]) -> str:
    """The test suite's measured figures (test, name, value with unit) as a Markdown table."""
    lines = ["# Figures the test suite measured (written by `pytest --figures-page`)", "", stamp_line(page_stamp), "",
             "Each figure is one a test computed and printed through the `report` fixture (validation "
             "errors, fitted orders, reference values) in a passing run of the default suite.", "",
             "| figure | value | test |", "|---|---|---|"]  # fmt: skip
    lines += [f"| {name} | {value} | `{test}` |" for test, name, value in figures]
    return "\n".join(lines) + "\n"


def write_test_figures(folder: Path, figures: Sequence[tuple[str, str, str]]) -> None:
    """``tests.json`` and ``tests.md`` in ``folder``: the figures of a passing test run, stamped."""
    page_stamp = stamp()
    rows = [{"test": test, "name": name, "value": value} for test, name, value in figures]
    write_atomic(folder / "tests.json", json.dumps({"stamp": page_stamp, "figures": rows}, indent=2) + "\n")
    write_atomic(folder / "tests.md", test_figures_page(figures, page_stamp))


def _named_first(folder: Path, suffix: str) -> list[Path]:
    """A folder's files of ``suffix``, the one named like the folder (surrogate/surrogate.md) first."""
    stem = folder.name.replace("-", "_")
    return sorted(folder.glob(f"*{suffix}"), key=lambda p: (p.stem != stem, p.name))


def _page_stamp(folder: Path) -> dict[str, Any]:
    """The commit and solver version a folder's JSON files are stamped with (the main page's first)."""
    for path in _named_first(folder, ".json"):
        figures = json.loads(path.read_text())
        found = figures.get("stamp", figures)
        if found.get("commit") or found.get("solver_version"):
            return found
    return {}


def index_page(out: Path) -> str:
    from hifi_solver import SOLVER_VERSION

    lines = ["# Benchmark and validation pages", "",
             f"Every page is written by the command that measured it (`benchmarks/pages.py index` wrote this "
             f"list); `make pages` regenerates them all. Solver version of this tree: {SOLVER_VERSION}.", "",
             "| page | written by | regenerate | commit | solver |", "|---|---|---|---|---|"]  # fmt: skip
    folders = sorted(p for p in out.iterdir() if p.is_dir())
    for folder in folders:
        writer, command = PAGES.get(folder.name, ("**no command writes this page**", "-"))
        found = _page_stamp(folder)
        version = found.get("solver_version", "?")
        older = " (older solver)" if version != SOLVER_VERSION else ""
        pages = _named_first(folder, ".md")
        link = f"[{folder.name}]({folder.name}/{pages[0].name})" if pages else folder.name
        commit = str(found.get("commit") or "?")[:12]
        if commit != "?" and not _git("cat-file", "-t", f"{commit}^{{commit}}"):
            commit += " (not in this history)"
        lines.append(f"| {link} | {writer} | `{command}` | {commit} | {version}{older} |")
    missing = sorted(set(PAGES) - {f.name for f in folders})
    lines += ["", *(f"Not yet written: {name} (`{PAGES[name][1]}`)." for name in missing)]
    return "\n".join(lines).rstrip() + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("quick", "index"))
    parser.add_argument("--out", type=Path, default=DOCS, help="the pages' folder (default docs/benchmarks)")
    parser.add_argument("--only", nargs="+", default=[], metavar="NAME", help="quick: only these benchmarks "
                        "(the page keeps the others' last runs)")  # fmt: skip
    parser.add_argument("--allow-dirty", action="store_true", help="write pages from uncommitted code")
    args = parser.parse_args(argv)
    if args.what == "index":
        write_atomic(args.out / "README.md", index_page(args.out))
        return 0
    if unknown := sorted(set(args.only) - {s.stem for s in quick_benchmarks()}):
        print(f"pages: --only {' '.join(unknown)}: no such quick benchmark "
              f"(allowed: {', '.join(s.stem for s in quick_benchmarks())})", file=sys.stderr)  # fmt: skip
        return 2
    if (changed := uncommitted()) and not args.allow_dirty:
        print(f"pages: uncommitted changes to {', '.join(changed[:5])}: commit them first (a page's commit "
              "must be the code that printed it) or pass --allow-dirty", file=sys.stderr)  # fmt: skip
        return 2
    return write_quick(args.out, args.only)


if __name__ == "__main__":
    sys.exit(main())
