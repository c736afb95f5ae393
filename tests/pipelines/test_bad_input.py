"""The fault and bad-input suite: every command refuses what it cannot do before doing anything.

Each case runs a `tlocr` command in process, in a folder of inputs made once for the module, and
asserts the contract of docs/model.md 5: exit status 2, one line on stderr that names what is
wrong (the expected fragment), no traceback, and not one file of the folder written, changed or
added. The solver is replaced by one that fails the test, so a command that starts computing
before it has checked its inputs fails here even when it would refuse them later.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from hifi_solver.case import default_case
from pipelines.cli import main
from pipelines.optimization.record import LoopDesign, Proposal, Solve, Verdict
from surrogate.testing import write_synthetic_store

# A folder no process can create files in, root included: the read-only case of every writer.
UNWRITABLE = "/proc/tlocr-no-such-folder"
# Written into every broken file: no message may quote what it could not parse.
SECRET = "SECRET-7431"


@dataclass(frozen=True)
class Case:
    """One bad input: the command line, the fragment its message must contain, and its setting."""

    name: str
    argv: tuple[str, ...]
    message: str
    env: dict[str, str] = field(default_factory=dict)
    config: str | None = None  # the text of a --config file written for the case


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}


def _feasible_lacking() -> dict:
    """A round design as the loop writes it, feasible, its verdict holding FMEP but not the oil left."""
    verdict = Verdict({"fmep_total": 4.0e3}, feasible=True, ok=True, violation=0.0)
    return LoopDesign((0.5,), Solve(True, ("row-1",), {}), verdict, Proposal((0.5,), {})).to_json()


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """The inputs of every case: a dataset, case, space and scan files, broken ones beside good ones."""
    root = tmp_path_factory.mktemp("bad-input")
    write_synthetic_store(root / "store", 40, seed=3)
    write_synthetic_store(root / "small", 8, seed=5)
    default_case().to_toml(root / "case.toml")
    (root / "a-file").write_text("not a folder\n")
    (root / "a-folder").mkdir()
    (root / "binary.toml").write_bytes(b"\xff\xfe\x00" + SECRET.encode() + b"\x81\n")
    (root / "not-toml.toml").write_text(f"password = {SECRET} ???\n[ring\n")
    (root / "missing-scan.toml").write_text('[surface]\nkind = "file"\nfile = "scan.x3p"\n')
    (root / "outside.toml").write_text('[surface]\nkind = "file"\nfile = "../../../../etc/passwd"\n')
    (root / "no-high.toml").write_text('[[variable]]\npath = "ring.expander_load"\nlow = 500.0\n')
    (root / "low-text.toml").write_text('[[variable]]\npath = "ring.expander_load"\nlow = "a"\nhigh = 900.0\n'
                                        "default = 700.0\n")  # fmt: skip
    header = "ring.expander_load,ring.land_width_upper"
    (root / "twelve.csv").write_text(f"{header}\n700,1e-4,{SECRET}\n")
    (root / "binary.csv").write_bytes(b"\xff\xfe\x00\x81\x82" + SECRET.encode() + b"\n")
    (root / "mlflow-corrupt.db").write_bytes(f"this is not a database {SECRET}\n".encode() * 20)
    (root / "scan.txt").write_text(f"{SECRET}\n1 2 3\n")
    # Optimisation records the explorer's Pareto chart cannot draw (issue 29).
    objectives = [{"name": "fmep_total", "direction": "minimize"}, {"name": "oil_left_downstroke"}]
    records = {
        "loop-array": [SECRET],
        "loop-injected": {"settings": {"objectives": [{"name": "<img src=x onerror=alert(1)>", "direction": "minimize"},
                                                      objectives[1]]}, "rounds": []},
        "loop-lacking": {"settings": {"objectives": objectives}, "rounds": [{"designs": [_feasible_lacking()]}]},
    }  # fmt: skip
    for name, record in records.items():
        (root / name).mkdir()
        (root / name / "loop.json").write_text(json.dumps(record))
    # A store whose newest part was cut short (a disk filled up under another tool, say).
    shutil.copytree(root / "store", root / "truncated", ignore=shutil.ignore_patterns(".lock"))
    part = sorted((root / "truncated" / "parts").glob("part-*.parquet"))[-1]
    part.write_bytes(part.read_bytes()[: part.stat().st_size // 2])
    return root


@pytest.fixture(autouse=True)
def _no_solving(monkeypatch):
    """Any solver run fails the test: a refusal must come before the work."""
    import hifi_solver
    import hifi_solver.dynamics.cycle

    def refuse(*args, **kwargs):
        pytest.fail("a solver run started before the bad input was refused")

    monkeypatch.setattr(hifi_solver, "simulate_cycle", refuse)
    monkeypatch.setattr(hifi_solver.dynamics.cycle, "simulate_cycle", refuse)


# fmt: off
CASES = (
    # -- case files and --set --------------------------------------------------------------------
    Case("case file naming a missing scan", ("case", "validate", "missing-scan.toml"), "surface.file"),
    Case(
        "case file reaching outside its folder",
        ("simulate", "--case", "outside.toml", "--out", "o"),
        "a case file may name files in its own folder",
    ),
    Case("undecodable case file", ("case", "validate", "binary.toml"), "binary.toml"),
    Case("case file that is not TOML", ("case", "validate", "not-toml.toml"), "'not-toml.toml' is not valid TOML"),
    Case(
        "a land far wider than the ring",
        ("case", "validate", "case.toml", "--set", "ring.land_width_upper=1e300"),
        "ring.land_width_upper",
    ),
    Case("--set without a value", ("case", "show", "--set", "ring.land_width_upper"), "expected path=value"),
    Case("a preset that is none", ("case", "show", "--preset", "paper"), "paper-reversal"),
    Case(
        "a flank contact offset beyond its range",
        ("case", "validate", "case.toml", "--set", "groove.contact_offset=1e-3"),
        "groove.contact_offset",
    ),
    Case(
        "a negative twist inertia",
        ("case", "validate", "case.toml", "--set", "ring.twist_inertia=-1e-7"),
        "ring.twist_inertia",
    ),
    # -- options and the config file -------------------------------------------------------------
    Case("unknown config section", ("case", "show"), "unknown section [generat]", config="[generat]\nn = 4\n"),
    Case("out of the wrong type in the config", ("simulate",), "out = 5", config="[simulate]\nout = 5\n"),
    Case(
        "a number that is not one in the environment",
        ("generate", "--out", "new"),
        "expected an integer",
        env={"TLOCR_N": "abc"},
    ),
    # -- simulate ---------------------------------------------------------------------------------
    Case("simulate into a read-only place", ("simulate", "--out", UNWRITABLE), "cannot write"),
    Case("simulate --out naming a file", ("simulate", "--out", "a-file"), "a-file"),
    # -- generate ---------------------------------------------------------------------------------
    Case("generate --n 0", ("generate", "--out", "new", "--n", "0"), "--n = 0 is not allowed"),
    Case("generate far too many designs", ("generate", "--out", "new", "--n", "100000000000"), "--allow-large"),
    Case(
        "generate --set of a design variable",
        ("generate", "--out", "new", "--n", "4", "--set", "ring.expander_load=900"),
        "a design variable",
    ),
    Case(
        "generate with a preset that sets a design variable",
        ("generate", "--out", "new", "--n", "4", "--preset", "paper-reversal"),
        "ring.expander_load",
    ),
    Case("space file missing high", ("generate", "--out", "new", "--n", "4", "--space", "no-high.toml"), "high"),
    Case(
        "space file with a text bound", ("generate", "--out", "new", "--n", "4", "--space", "low-text.toml"), "low"
    ),
    Case(
        "undecodable space file", ("generate", "--out", "new", "--n", "4", "--space", "binary.toml"), "binary.toml"
    ),
    Case("generate --out naming a file", ("generate", "--out", "a-file", "--n", "4"), "a-file"),
    Case(
        "resume onto a truncated part",
        ("generate", "--out", "truncated", "--n", "40", "--seed", "3", "--no-track"),
        "part-",
    ),
    Case(
        "generate into a read-only place", ("generate", "--out", UNWRITABLE, "--n", "4", "--no-track"), "cannot write"
    ),
    Case(
        "generate with an unwritable tracking store",
        ("generate", "--out", "new", "--n", "4", "--tracking-uri", f"sqlite:///{UNWRITABLE}/mlflow.db"),
        "cannot write",
    ),
    # -- section ----------------------------------------------------------------------------------
    Case("section mesh far too fine", ("section", "--out", "s", "--mesh-size", "1e-9"), "--allow-large"),
    Case("section --out naming a file", ("section", "--out", "a-file"), "a-file"),
    # -- train ------------------------------------------------------------------------------------
    Case(
        "train on too few rows for its splits",
        ("train", "--data", "small", "--out", "t", "--tracking-uri", "sqlite:///t.db"),
        "rows",
    ),
    Case("train on a folder that is no dataset", ("train", "--data", "a-folder", "--out", "t"), "not a dataset"),
    Case(
        "train --out naming a file",
        ("train", "--data", "store", "--out", "a-file", "--tracking-uri", "sqlite:///t.db"),
        "a-file",
    ),
    Case(
        "train with a tracking server that does not answer",
        ("train", "--data", "store", "--out", "t", "--tracking-uri", "http://127.0.0.1:1"),
        "cannot be reached",
    ),
    Case(
        "train into an unwritable tracking store",
        ("train", "--data", "store", "--out", "t", "--tracking-uri", f"sqlite:///{UNWRITABLE}/mlflow.db"),
        "cannot write",
    ),
    # -- query ------------------------------------------------------------------------------------
    Case("query a negative expander load", ("query", "ring.expander_load=-750"), "ring.expander_load"),
    Case("query a CSV row with an extra value", ("query", "--csv", "twelve.csv"), "more values"),
    Case("query --csv naming a folder", ("query", "--csv", "a-folder"), "a-folder"),
    Case("query an undecodable CSV", ("query", "--csv", "binary.csv"), "binary.csv"),
    Case("query with no tracking store here", ("query", "ring.expander_load=700"), "no tracking store"),
    Case(
        "query a corrupted tracking store",
        ("query", "ring.expander_load=700", "--tracking-uri", "sqlite:///mlflow-corrupt.db"),
        "mlflow-corrupt.db",
    ),
    Case(
        "query an unknown kind of store",
        ("query", "ring.expander_load=700", "--tracking-uri", "bogus://x"),
        "bogus://x",
    ),
    Case(
        "query a model folder that is none", ("query", "ring.expander_load=700", "--model", "a-folder"), "a-folder"
    ),
    Case(
        "query a tracking server that does not answer",
        ("query", "ring.expander_load=700", "--tracking-uri", "http://127.0.0.1:1"),
        "the tracking server http://127.0.0.1:1 cannot be reached",
    ),
    # -- explore ----------------------------------------------------------------------------------
    Case("explore on a port that is none", ("explore", "--port", "70000"), "--port = 70000"),
    Case("explore an optimisation folder without a record", ("explore", "--optimization", "a-folder"),
         "no loop.json"),
    Case("explore with no tracking store here", ("explore", "--port", "0"), "no tracking store"),
    Case("explore a loop.json that is no object", ("explore", "--optimization", "loop-array"),
         "loop.json holds an array, not an optimisation record"),
    Case("explore a loop.json naming an objective that is no output",
         ("explore", "--optimization", "loop-injected"), "loop.json objective '<img src=x onerror=alert(1)>' is not "
                                                         "allowed: expected one of fmep_total"),
    Case("explore a loop.json whose feasible design lacks an objective",
         ("explore", "--optimization", "loop-lacking"), "lacks a finite oil_left_downstroke"),
    # -- optimize ---------------------------------------------------------------------------------
    Case(
        "optimize an unknown objective",
        ("optimize", "--data", "store", "--objectives", "fmep_totl", "--out", "o", "--tracking-uri", "sqlite:///o.db"),
        "fmep_totl",
    ),
    Case(
        "optimize under an unknown constraint",
        ("optimize", "--data", "store", "--constraint", "moft<=1", "--out", "o", "--tracking-uri", "sqlite:///o.db"),
        "moft",
    ),
    Case(
        "optimize a budget of none",
        ("optimize", "--data", "store", "--budget", "0", "--out", "o", "--tracking-uri", "sqlite:///o.db"),
        "budget",
    ),
    Case(
        "optimize on an unknown model",
        ("optimize", "--data", "store", "--model", "forest", "--out", "o", "--tracking-uri", "sqlite:///o.db"),
        "forest",
    ),
    Case(
        "optimize into a study storage Optuna cannot open",
        ("optimize", "--data", "store", "--study-storage", "nosuchdb://x", "--out", "o", "--tracking-uri",
         "sqlite:///o.db"),
        "nosuchdb://x",
    ),
    Case(
        "optimize into a study journal in a folder that does not exist",
        ("optimize", "--data", "store", "--study-storage", "nowhere/study.log", "--out", "o", "--tracking-uri",
         "sqlite:///o.db"),
        "nowhere/study.log",
    ),
    Case(
        "optimize --out naming a file",
        ("optimize", "--data", "store", "--out", "a-file", "--tracking-uri", "sqlite:///o.db"),
        "a-file",
    ),
    Case(
        "optimize into an unwritable tracking store",
        ("optimize", "--data", "store", "--out", "o", "--tracking-uri", f"sqlite:///{UNWRITABLE}/m.db"),
        "cannot write",
    ),
    # -- dataset ----------------------------------------------------------------------------------
    Case("dataset info of a folder that is none", ("dataset", "info", "a-folder"), "a-folder"),
    Case("dataset info of a truncated part", ("dataset", "info", "truncated"), "part-"),
    # -- surface ----------------------------------------------------------------------------------
    Case("surface of a missing scan", ("surface", "--file", "none.x3p", "--out", "s"), "none.x3p"),
    Case("surface of a scan no reader reads", ("surface", "--file", "scan.txt", "--pixel-size", "1e-6", "--unit", "um",
                                               "--out", "s"), "scan.txt"),
    Case("surface of a patch far too large", ("surface", "--synthetic", "--patch-size", "1e3", "--out", "s"),
         "--allow-large"),
    Case("surface --out naming a file", ("surface", "--synthetic", "--out", "a-file"), "a-file"),
)
# fmt: on


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_is_refused_in_one_line_before_any_work(case, world, monkeypatch, capsys):
    monkeypatch.chdir(world)
    for name in [n for n in os.environ if n.startswith("TLOCR_") and n != "TLOCR_CACHE_DIR"] + ["MLFLOW_TRACKING_URI"]:
        monkeypatch.delenv(name, raising=False)
    for name, value in case.env.items():
        monkeypatch.setenv(name, value)
    argv = list(case.argv)
    config = None
    if case.config is not None:
        config = world.parent / f"{world.name}-config.toml"  # outside the watched folder
        config.write_text(case.config)
        argv = ["--config", str(config), *argv]
    before = _snapshot(world)
    try:
        code = main(argv)
    except SystemExit as stop:  # argparse's own refusals
        code = stop.code
    error = capsys.readouterr().err
    lines = error.strip().splitlines()
    assert code == 2, error
    assert len(lines) == 1, error
    assert case.message in lines[0], lines[0]
    assert "Traceback" not in error
    assert SECRET not in error
    assert _snapshot(world) == before, "the refused command wrote, changed or added files"


def test_a_failed_run_removes_the_folders_it_made(tmp_path):
    from hifi_solver.files import output_folder

    def run(folder, writes):
        with output_folder(folder) as made:
            if writes:
                (made / "partial.json").write_text("{}")
            raise RuntimeError("the run failed")

    with pytest.raises(RuntimeError):
        run(tmp_path / "a" / "b", writes=False)
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "kept").mkdir()
    with pytest.raises(RuntimeError):
        run(tmp_path / "kept" / "c", writes=True)
    assert (tmp_path / "kept" / "c" / "partial.json").exists()  # what a run wrote is never removed


def test_the_suite_counts_its_cases(report):
    report("bad-input suite: cases", len(CASES))
    assert len({c.name for c in CASES}) == len(CASES)
