"""The model cache and the atomic writes under a tampered index, concurrent writers and a cache
that cannot be written (issue 29): nothing outside ``<cache>/models`` is ever removed, no two
threads share a temporary name, and a cache that cannot be used is passed by in one line."""

from __future__ import annotations

import json
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from hifi_solver.files import write_atomic
from pipelines import model_cache
from pipelines.model_cache import RegisteredVersion


def _version(tmp_path: Path, number: int = 1) -> RegisteredVersion:
    """A registered version whose local artifact folder holds a small surrogate folder."""
    artifacts = tmp_path / "mlartifacts" / f"v{number}"
    surrogate = artifacts / "artifacts" / "surrogate"
    surrogate.mkdir(parents=True)
    (surrogate / "surrogate.json").write_text(json.dumps({"version": number}))
    (surrogate / "ensembles.npz").write_bytes(bytes(range(256)) * 64)
    return RegisteredVersion(tmp_path / "mlflow.db", "tlocr-surrogate", number, 1_700_000_000_000 + number,
                             artifacts.as_uri())  # fmt: skip


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    monkeypatch.setenv("TLOCR_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache" / "models"


def _victim(tmp_path: Path) -> Path:
    """A folder outside the cache that a tampered index names."""
    victim = tmp_path / "precious"
    (victim / "inner").mkdir(parents=True)
    (victim / "inner" / "work.txt").write_text("a week of results\n")
    return victim


@pytest.mark.parametrize("kind", ["an absolute path", "../..", "a path below the cache", "a digest in capitals"])
def test_a_tampered_index_removes_nothing_outside_the_cache(tmp_path, cache, kind):
    version = _version(tmp_path)
    copy = model_cache.cached_surrogate(version)  # indexes the version
    assert copy.parent == cache
    victim = _victim(tmp_path)
    digest = {"an absolute path": str(victim), "../..": "../..", "a path below the cache": f"{copy.name}/../..",
              "a digest in capitals": copy.name.upper()}[kind]  # fmt: skip
    (cache / "index.json").write_text(json.dumps({version.key: digest}))
    again = model_cache.cached_surrogate(version)
    assert (victim / "inner" / "work.txt").read_text() == "a week of results\n"
    assert (tmp_path / "mlartifacts").is_dir()
    assert again == copy  # the entry was no digest: the version is copied (found) and indexed again
    assert json.loads((cache / "index.json").read_text()) == {version.key: copy.name}


def test_a_copy_that_no_longer_matches_its_digest_is_replaced(tmp_path, cache):
    version = _version(tmp_path)
    copy = model_cache.cached_surrogate(version)
    (copy / "surrogate.json").write_text("{}")  # changed on disk
    again = model_cache.cached_surrogate(version)
    assert again == copy
    assert json.loads((copy / "surrogate.json").read_text()) == {"version": 1}


@pytest.mark.parametrize("text", ["[]", "42", "null", '"index"', "{", '{"a": 1}', "\xff"])
def test_an_index_that_is_not_an_object_of_digests_is_an_empty_index(tmp_path, cache, text):
    version = _version(tmp_path)
    cache.mkdir(parents=True)
    (cache / "index.json").write_text(text, errors="surrogateescape")
    copy = model_cache.cached_surrogate(version)
    assert (copy / "surrogate.json").is_file()
    assert json.loads((cache / "index.json").read_text()) == {version.key: copy.name}


@pytest.mark.parametrize("unusable", ["a cache folder under /proc", "a read-only cache"])
def test_a_cache_that_cannot_be_written_is_passed_by_in_one_line(tmp_path, monkeypatch, capsys, unusable):
    import os

    version = _version(tmp_path)
    if unusable == "a cache folder under /proc":
        monkeypatch.setenv("TLOCR_CACHE_DIR", "/proc/tlocr-no-such-cache")
    else:
        monkeypatch.setenv("TLOCR_CACHE_DIR", str(tmp_path / "cache"))
        (tmp_path / "cache" / "models").mkdir(parents=True)
        monkeypatch.setattr(os, "replace", _refuse)  # writes of the index fail
        monkeypatch.setattr(model_cache.shutil, "copytree", _refuse)  # and the copy
    folder = model_cache.cached_surrogate(version)
    assert folder == tmp_path / "mlartifacts" / "v1" / "artifacts" / "surrogate"  # the artifacts themselves
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("tlocr: the model cache ")
    assert "cannot be written" in lines[0]
    assert str(folder) in lines[0]


def _refuse(*args, **kwargs):
    raise PermissionError(13, "Permission denied", str(args[-1]))


def test_concurrent_first_queries_each_stage_their_own_copy(tmp_path, cache):
    """Twenty threads asking for one new version at once: every one gets the copy."""
    version = _version(tmp_path)
    barrier = threading.Barrier(20)

    def ask(_: int) -> Path:
        barrier.wait()
        return model_cache.cached_surrogate(version)

    with ThreadPoolExecutor(20) as pool:
        answers = list(pool.map(ask, range(20)))
    assert len(set(answers)) == 1
    assert json.loads((answers[0] / "surrogate.json").read_text()) == {"version": 1}
    assert sorted(p.name for p in cache.iterdir()) == sorted([answers[0].name, "index.json"])  # no staging left


def test_write_atomic_from_many_threads_at_once(tmp_path):
    """Twenty threads writing one file twenty times each: no write fails, the file is always one
    whole payload, and no temporary file is left."""
    target = tmp_path / "entry.json"
    payloads = [json.dumps({"writer": k, "data": "x" * (1000 + k)}) for k in range(20)]
    barrier = threading.Barrier(20)
    seen: list[str] = []

    def write(k: int) -> None:
        barrier.wait()
        for _ in range(20):
            write_atomic(target, payloads[k])
            seen.append(target.read_text())

    with ThreadPoolExecutor(20) as pool:
        list(pool.map(write, range(20)))  # re-raises any thread's error
    assert all(text in payloads for text in seen)
    assert target.read_text() in payloads
    assert [p.name for p in tmp_path.iterdir()] == ["entry.json"]


def _registry(tmp_path: Path, storage: str) -> str:
    """A sqlite tracking store holding only what the query path reads of MLflow's tables: the
    champion alias of tlocr-surrogate version 1, whose files are at ``storage``."""
    import sqlite3

    database = tmp_path / "mlflow.db"
    with sqlite3.connect(database) as connection:
        connection.execute("CREATE TABLE registered_model_aliases (name TEXT, alias TEXT, version INTEGER)")
        connection.execute("CREATE TABLE model_versions (name TEXT, version INTEGER, creation_time INTEGER, "
                           "storage_location TEXT, status TEXT)")  # fmt: skip
        connection.execute("INSERT INTO registered_model_aliases VALUES ('tlocr-surrogate', 'champion', 1)")
        connection.execute("INSERT INTO model_versions VALUES ('tlocr-surrogate', 1, 1700000000000, ?, 'READY')",
                           (storage,))  # fmt: skip
    return f"sqlite:///{database}"


def test_a_champion_whose_files_are_gone_is_said_to_be_so(tmp_path, cache, capsys):
    from pipelines.cli import main

    gone = tmp_path / "mlartifacts" / "1" / "models" / "m-1"
    uri = _registry(tmp_path, gone.as_uri())
    assert main(["query", "ring.expander_load=700", "--tracking-uri", uri]) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    assert "is version 1 of tlocr-surrogate" in lines[0]
    assert f"its files are gone (no {gone / 'artifacts' / 'surrogate' / 'surrogate.json'}" in lines[0]
    assert "no champion" not in lines[0]


def test_a_killed_query_s_staging_copy_is_removed_and_a_live_one_is_kept(tmp_path, cache):
    """A query killed while copying leaves ``.<digest>.<pid>.<thread>.partial``; the next copy into
    the cache removes those of processes no longer alive, and leaves a live process's alone."""
    import os
    import subprocess
    import sys

    ended = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = int(ended.stdout)  # a process that has exited (its pid is not reused within this test)
    cache.mkdir(parents=True)
    killed = cache / f".{'a' * 64}.{dead}.7.partial"
    live = cache / f".{'b' * 64}.{os.getpid()}.{threading.get_ident() + 1}.partial"
    for staging in (killed, live):
        (staging / "half").mkdir(parents=True)
    model_cache.cached_surrogate(_version(tmp_path))
    assert not killed.exists()
    assert live.exists()
