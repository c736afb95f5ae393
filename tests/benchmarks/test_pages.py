"""benchmarks/pages.py: the quick benchmarks' page, the test figures' page and the index."""

from __future__ import annotations

import json

import pytest

from hifi_solver import SOLVER_VERSION
from tests.support import script


@pytest.fixture(scope="module")
def pages():
    return script("benchmarks/pages.py", "_pages")


def test_figures_flatten_to_dotted_keys_short_lists_on_one_line(pages):
    figures = {"a": {"b": 1.234567891, "c": [1, 2.5]}, "long": list(range(7)), "name": "x"}
    assert dict(pages.flatten(figures)) == {"a.b": "1.23457", "a.c": "1, 2.5", "long": "(7 entries: see the JSON)",
                                            "name": "x"}  # fmt: skip


def test_the_quick_page_says_which_benchmark_failed_and_tables_the_others(pages):
    stamp = {"solver_version": "9", "commit": "abc", "dirty": True, "written": "now", "machine": {"cpus": 2}}
    entries = {"bench_a": {"stamp": stamp, "command": "bench_a", "wall_seconds": 1.0, "figures": {"x": 2.0}},
               "bench_b": {"command": "bench_b", "wall_seconds": 0.5, "failed": "exit status 1"}}  # fmt: skip
    page = pages.quick_page(entries)
    assert "| x | 2 |" in page
    assert "**Failed**: exit status 1" in page
    assert "commit abc with uncommitted changes" in page


def test_the_index_lists_every_page_and_flags_one_no_command_writes(pages, tmp_path):
    (tmp_path / "surrogate").mkdir()
    (tmp_path / "surrogate" / "surrogate.json").write_text(json.dumps({"commit": "0" * 40, "solver_version": "0.0"}))
    (tmp_path / "surrogate" / "surrogate.md").write_text("# page\n")
    (tmp_path / "orphan").mkdir()
    (tmp_path / "tests").mkdir()
    pages.write_test_figures(tmp_path / "tests", [("tests/x.py::test_y", "error", "1e-06 m")])
    index = pages.index_page(tmp_path)
    assert "[surrogate](surrogate/surrogate.md)" in index
    assert "0.0 (older solver)" in index
    assert "(not in this history)" in index  # a commit that was never made
    assert "| orphan | **no command writes this page** |" in index
    assert f"| {SOLVER_VERSION} |" in index  # the test figures' own stamp
    assert "Not yet written: quick" in index
    written = json.loads((tmp_path / "tests" / "tests.json").read_text())
    assert written["figures"] == [{"test": "tests/x.py::test_y", "name": "error", "value": "1e-06 m"}]


def test_an_unknown_benchmark_is_refused_by_name(pages, capsys):
    assert pages.main(["quick", "--only", "bench_nothing"]) == 2
    assert "bench_nothing: no such quick benchmark (allowed: bench_cli_startup" in capsys.readouterr().err


def test_a_benchmark_s_indented_json_is_read_whole(pages, tmp_path):
    script = tmp_path / "bench_x.py"
    script.write_text('import json\nprint("warming up")\nprint(json.dumps({"a": 1, "b": [2, 3]}, indent=1))\n')
    assert pages.run_benchmark(script)["figures"] == {"a": 1, "b": [2, 3]}
    script.write_text('import json\nprint(json.dumps({"a": 1}, indent=1))\n')
    assert pages.run_benchmark(script)["figures"] == {"a": 1}
