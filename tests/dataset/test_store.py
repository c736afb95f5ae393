"""The dataset store: ids, atomic parts, the writer lock, resume, extension, refusals, a SIGKILL midway.

All generations here run the deterministic stand-in of tests/support.py (``standin_simulate``),
which exercises the store and runner on many designs in seconds; the same resume after a kill
with the real solver is tests/pipelines/test_dataset_cli.py::test_kill_and_resume_real_solver (slow).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dataset.design_space import DesignSpace, DesignVariable, default_design_space
from dataset.runner import generate
from dataset.store import (
    Dataset,
    StoreLocked,
    StoreWriter,
    dataset_digest,
    design_id,
    load_dataset,
    new_metadata,
    read_metadata,
    solver_config,
    stored_ids,
)
from hifi_solver import SOLVER_VERSION, default_case
from hifi_solver.outputs import curve_names
from tests.support import REPOSITORY, assert_same_rows, standin_simulate

FAST = {"simulate": standin_simulate, "prepare": None, "progress": False}


def _snapshot(path: Path) -> dict[str, bytes]:
    """Every file under ``path`` with its bytes (to show that a refused command wrote nothing)."""
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def test_id_depends_on_values_config_and_solver_version():
    space = default_design_space()
    values = [v.default for v in space.variables]
    key = design_id(values, space, "config-a", SOLVER_VERSION)
    assert key == design_id(list(values), space, "config-a", SOLVER_VERSION)
    assert len(key) == 32
    nudged = [np.nextafter(values[0], 1.0), *values[1:]]  # one ulp: another design
    assert design_id(nudged, space, "config-a", SOLVER_VERSION) != key
    assert design_id(values, space, "config-b", SOLVER_VERSION) != key
    assert design_id(values, space, "config-a", SOLVER_VERSION + "-next") != key


def test_solver_config_leaves_out_exactly_the_design_variables():
    space = default_design_space()
    config = solver_config(default_case(), space)
    assert not set(space.paths) & set(config)
    assert "numerics.land_nodes" in config
    changed = solver_config(default_case().replace(**{"ring.land_width_upper": 3e-4}), space)
    assert changed == config  # a design variable's base value is not part of the configuration
    finer = solver_config(default_case().replace(**{"numerics.land_nodes": 41}), space)
    assert finer != config


def test_metadata_records_how_the_rows_were_made(tmp_path):
    run = generate(tmp_path / "d", n=5, seed=9, workers=1, **FAST)
    metadata = read_metadata(tmp_path / "d")
    assert metadata == run.metadata
    assert metadata["space"] == default_design_space().to_dict()
    assert (metadata["seed"], metadata["blocks"], metadata["n"]) == (9, [5], 5)
    assert metadata["solver_version"] == SOLVER_VERSION
    assert "LatinHypercube" in metadata["sampler"]
    assert metadata["solver_config"] == default_case().to_toml(comments=False)
    assert {"package_version", "git_commit", "created", "generations"} <= set(metadata)


def test_load_dataset_sorted_one_row_per_design_with_curves(tmp_path):
    generate(tmp_path / "d", n=9, seed=2, workers=2, **FAST)
    data = load_dataset(tmp_path / "d")
    ids = data.designs["id"].tolist()
    assert ids == sorted(ids)
    assert len(set(ids)) == 9
    points = default_case().numerics.output_points
    assert set(data.curves) == set(curve_names())
    assert all(curve.shape == (9, points) for curve in data.curves.values())
    # Curves follow the rows' order: the stand-in's first curve is cos(angle) * its scale.
    scale = data.designs["ring.land_width_upper"] * data.designs["ring.expander_load"]
    scale = (scale * data.designs["oil.viscosity_scale"]).to_numpy()
    ok = (data.designs["status"] == "ok").to_numpy()
    assert ok.sum() >= 5, "seed 2 must give enough converged stand-in designs to compare"
    assert np.array_equal(data.curves["piston_speed"][ok, 0], scale[ok])  # cos(0) = 1 exactly
    assert np.all(np.isnan(data.curves["piston_speed"][~ok & (data.designs["reason"] != "").to_numpy(), 1:]))
    assert stored_ids(tmp_path / "d") == set(ids)


def test_resume_runs_nothing_twice_and_extend_adds_a_block(tmp_path):
    first = generate(tmp_path / "d", n=8, seed=1, workers=2, **FAST)
    assert (first.skipped, first.simulated) == (0, 8)
    again = generate(tmp_path / "d", n=8, seed=1, workers=2, **FAST)
    assert (again.skipped, again.simulated) == (8, 0)
    before = load_dataset(tmp_path / "d").designs
    more = generate(tmp_path / "d", n=8, seed=1, extend=5, workers=2, **FAST)
    assert (more.designs, more.skipped, more.simulated) == (13, 8, 5)
    after = load_dataset(tmp_path / "d")
    assert after.metadata["blocks"] == [8, 5]
    assert len(after.designs) == 13 == after.designs["id"].nunique()
    assert set(before["id"]) <= set(after.designs["id"])
    assert sorted(after.designs["block"].tolist()) == [0] * 8 + [1] * 5


def test_a_second_writer_is_refused_and_a_killed_writer_leaves_no_stale_lock(tmp_path):
    metadata = new_metadata(default_design_space(), default_case(), 0, [1])
    with StoreWriter(tmp_path, metadata), pytest.raises(StoreLocked, match="another process"):
        StoreWriter(tmp_path, metadata).__enter__()
    # A writer killed while holding the lock: the lock dies with its process.
    holder = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(f"""
            import sys, time
            sys.path.insert(0, {str(REPOSITORY)!r})
            from dataset.store import StoreWriter, new_metadata
            from dataset.design_space import default_design_space
            from hifi_solver import default_case
            with StoreWriter({str(tmp_path)!r}, new_metadata(default_design_space(), default_case(), 0, [1])):
                print("locked", flush=True)
                time.sleep(60)
        """)],
        stdout=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    assert holder.stdout.readline().strip() == "locked"
    with pytest.raises(StoreLocked):
        StoreWriter(tmp_path, metadata).__enter__()
    holder.kill()
    holder.wait()
    holder.stdout.close()
    with StoreWriter(tmp_path, metadata):
        pass


def test_unfinished_parts_are_never_read_and_are_cleaned_by_the_next_writer(tmp_path):
    generate(tmp_path / "d", n=4, seed=3, workers=1, **FAST)
    leftover = tmp_path / "d" / "parts" / ".part-000099.parquet.12345.tmp"
    leftover.write_bytes(b"PAR1 half a part")  # what a kill during a write leaves
    assert len(load_dataset(tmp_path / "d").designs) == 4
    generate(tmp_path / "d", n=4, seed=3, workers=1, **FAST)
    assert not leftover.exists()


def test_a_duplicate_row_is_read_once(tmp_path):
    generate(tmp_path / "d", n=3, seed=3, workers=1, **FAST)
    parts = sorted((tmp_path / "d" / "parts").glob("part-*.parquet"))
    (tmp_path / "d" / "parts" / "part-000900.parquet").write_bytes(parts[0].read_bytes())
    data = load_dataset(tmp_path / "d")
    assert len(data.designs) == 3 == data.designs["id"].nunique()


def test_digest_follows_ids_and_status(tmp_path):
    generate(tmp_path / "d", n=4, seed=3, workers=1, **FAST)
    designs = load_dataset(tmp_path / "d").designs
    digest = dataset_digest(designs)
    assert digest == dataset_digest(designs.iloc[::-1])  # order does not matter
    lost = designs.copy()
    lost.loc[0, "status"] = "worker_lost"
    assert dataset_digest(lost) != digest


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"seed": 2}, "seed"),
        ({"n": 7}, "n \\(the first block\\)"),
        ({"space": DesignSpace((DesignVariable("ring.expander_load", 400.0, 1400.0, 750.0),))}, "design space"),
        ({"base": default_case().replace(**{"numerics.land_nodes": 41})}, "solver configuration"),
    ],
)
def test_a_mismatch_with_the_store_is_refused_and_writes_nothing(tmp_path, change, message):
    generate(tmp_path / "d", n=6, seed=1, workers=1, **FAST)
    before = _snapshot(tmp_path / "d")
    with pytest.raises(ValueError, match=message):
        generate(tmp_path / "d", **{"n": 6, "seed": 1, "workers": 1, **FAST, **change})
    assert _snapshot(tmp_path / "d") == before


def test_bad_input_writes_nothing(tmp_path):
    with pytest.raises(ValueError, match="n = 0 is not allowed"):
        generate(tmp_path / "a", n=0, seed=1, **FAST)
    with pytest.raises(ValueError, match="holds no dataset to extend"):
        generate(tmp_path / "b", n=3, seed=1, extend=2, **FAST)
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not a dataset store"):
        generate(tmp_path / "c", n=3, seed=1, **FAST)
    # Bounds valid for each field but a corner that is not a valid case (lands wider than the ring).
    wide = DesignSpace((DesignVariable("ring.land_spacing", 1.2e-3, 3.9e-3, 1.8e-3),))
    with pytest.raises(ValueError, match="corner"):
        generate(tmp_path / "e", n=3, seed=1, space=wide, **FAST)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]
    assert _snapshot(tmp_path / "c") == {"notes.txt": b"mine"}


@pytest.mark.integration
def test_killed_midway_and_rerun_gives_every_design_once_as_if_never_killed(tmp_path, report):
    """The issue's kill test: 40 designs, SIGKILL to the whole process group midway, rerun.

    The store is read again and again while the generation runs (it must always load), the
    rerun simulates exactly the designs that were not stored (counted by the stand-in's call
    log), and the rows equal those of a generation that was never killed.
    """
    out, log = tmp_path / "killed", tmp_path / "calls"
    log.mkdir()
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(REPOSITORY)!r})
        from tests.support import standin_simulate
        from dataset.runner import generate
        generate({str(out)!r}, n=40, seed=6, workers=2, simulate=standin_simulate, prepare=None,
                 flush_rows=2, progress=False)
    """)
    environment = {**os.environ, "STANDIN_SECONDS": "0.1"}
    writer = subprocess.Popen([sys.executable, "-c", script], env=environment, start_new_session=True)
    seen = 0
    deadline = time.monotonic() + 60
    try:
        while seen < 12:  # kill once a good part of the 40, but far from all, is stored
            assert writer.poll() is None, "the generation ended before it could be killed"
            assert time.monotonic() < deadline, "the generation stored too little in 60 s"
            if (out / "metadata.json").exists():
                count = len(load_dataset(out).designs)  # readable at every moment
                assert count >= seen  # rows never disappear
                seen = count
            time.sleep(0.02)
    finally:
        os.killpg(writer.pid, signal.SIGKILL)  # the writer and its solver processes
        writer.wait()
    stored = stored_ids(out)
    assert 12 <= len(stored) < 40
    rerun_log = tmp_path / "rerun-calls"
    rerun_log.mkdir()
    os.environ["STANDIN_LOG"] = str(rerun_log)
    try:
        rerun = generate(out, n=40, seed=6, workers=2, **FAST)
    finally:
        del os.environ["STANDIN_LOG"]
    report("kill test (stand-in): designs stored when killed, of 40", len(stored))
    report("kill test (stand-in): designs the rerun simulated", rerun.simulated)
    assert rerun.skipped == len(stored)
    assert len(list(rerun_log.iterdir())) == 40 - len(stored)  # simulated only what was missing
    killed = load_dataset(out)
    assert len(killed.designs) == 40 == killed.designs["id"].nunique()
    never_killed = generate(tmp_path / "whole", n=40, seed=6, workers=2, **FAST)
    assert never_killed.simulated == 40
    assert_same_rows(killed, load_dataset(tmp_path / "whole"))


# The default case's configuration digest on the default space, as the stores made before the
# reversal study's case fields (commit 0320db3, solver 0.3.0) hold it in their metadata.
DIGEST_BEFORE_THE_REVERSAL_FIELDS = "3ba75e14eab7651b3371e9965102f7a77dbe489a28ddf7752d55158d774b6f25"


def test_fields_added_with_since_keep_older_stores_resumable():
    """A case field added after stores were made carries ``since`` with its neutral value: at that
    value it stays out of the configuration digest, so an older store's ids still match (a field
    added without it, or a neutral value that is not the default, changes this digest and every
    older store refuses to resume)."""
    from dataset.store import _config_digest, solver_config

    space = default_design_space()
    assert _config_digest(solver_config(default_case(), space)) == DIGEST_BEFORE_THE_REVERSAL_FIELDS
    changed = default_case().replace(**{"interface.friction_sign": "piston", "ring.twist_inertia": 0.0})
    config = solver_config(changed, space)  # away from their neutral values, they enter
    assert config["interface.friction_sign"] == "piston"
    assert config["ring.twist_inertia"] == 0.0


def test_a_store_reads_only_the_curves_asked_for(tmp_path):
    generate(tmp_path / "d", n=9, seed=2, workers=1, **FAST)
    full = load_dataset(tmp_path / "d")
    table = load_dataset(tmp_path / "d", curves=False)
    pd.testing.assert_frame_equal(table.designs, full.designs)
    assert table.curves == {}
    some = load_dataset(tmp_path / "d", curves=["moft_upper", "crank_angle_deg"])
    assert set(some.curves) == {"moft_upper", "crank_angle_deg"}
    for name, curve in some.curves.items():
        np.testing.assert_array_equal(curve, full.curves[name])
    with pytest.raises(ValueError, match="no_such_curve"):
        load_dataset(tmp_path / "d", curves=["no_such_curve"])


def _small_parts_store(path: Path, rows: int, monkeypatch) -> Dataset:
    """A store of ``rows`` stand-in designs in parts of one row each (compaction held off)."""
    import dataset.store as store

    generate(path, n=rows, seed=4, workers=1, **FAST)
    data = load_dataset(path)
    with monkeypatch.context() as patch:
        patch.setattr(store, "COMPACT_AT", 10**9)
        for part in store._part_files(path):
            part.unlink()
        with StoreWriter(path, read_metadata(path), flush_rows=1) as writer:
            for row in range(rows):
                record = data.designs.iloc[row].to_dict()
                writer.add({**record, **{name: data.curves[name][row] for name in data.curves}})
    assert len(store._part_files(path)) == rows
    return load_dataset(path)


def test_compaction_merges_small_parts_and_keeps_every_row(tmp_path, monkeypatch):
    import dataset.store as store

    before = _small_parts_store(tmp_path / "d", 20, monkeypatch)
    with StoreWriter(tmp_path / "d", read_metadata(tmp_path / "d")):
        pass  # a writer that ends cleanly merges the small parts
    assert len(store._part_files(tmp_path / "d")) == 1
    after = load_dataset(tmp_path / "d")
    pd.testing.assert_frame_equal(after.designs, before.designs)
    for name in before.curves:
        np.testing.assert_array_equal(after.curves[name], before.curves[name])


def test_a_kill_during_compaction_loses_nothing_and_the_next_one_cleans_up(tmp_path, monkeypatch):
    import dataset.store as store

    before = _small_parts_store(tmp_path / "d", 20, monkeypatch)

    def killed(parts):  # the merged part is written, then the kill comes
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(store, "_remove_parts", killed)
        with pytest.raises(KeyboardInterrupt), StoreWriter(tmp_path / "d", read_metadata(tmp_path / "d")):
            pass
    assert len(store._part_files(tmp_path / "d")) == 21  # every row twice: in its part and in the merge
    pd.testing.assert_frame_equal(load_dataset(tmp_path / "d").designs, before.designs)
    with StoreWriter(tmp_path / "d", read_metadata(tmp_path / "d")):
        pass
    parts = store._part_files(tmp_path / "d")
    assert len(parts) == 1
    assert store._part_rows(parts[0]) == 20  # each row once
    pd.testing.assert_frame_equal(load_dataset(tmp_path / "d").designs, before.designs)


def test_a_reader_starts_over_when_a_compaction_removes_a_part(tmp_path, monkeypatch):
    import dataset.store as store

    generate(tmp_path / "d", n=5, seed=3, workers=1, **FAST)
    expected = load_dataset(tmp_path / "d")
    listing = store._part_files
    stale = [[*listing(tmp_path / "d"), tmp_path / "d" / "parts" / "part-000999.parquet"]]
    monkeypatch.setattr(store, "_part_files", lambda path: stale.pop() if stale else listing(path))
    pd.testing.assert_frame_equal(load_dataset(tmp_path / "d").designs, expected.designs)
