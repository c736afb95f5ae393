"""The dataset store (docs/model.md 5): one directory of Parquet parts, written so a kill loses nothing.

Layout of a store directory::

    metadata.json        how every row was made (space, sampler, seed, blocks, solver, versions)
    parts/part-NNNNNN.parquet   one per flushed batch: scalars and curves (list<float64>)
    .lock                held (fcntl.flock) by the one process writing

A part is written as a hidden temporary file in ``parts/``, fsynced and renamed into place, so
a reader never sees half a part and a kill leaves at most an unfinished hidden file, which
readers ignore and the next writer deletes. The lock is an OS-level lock: a killed writer's
lock dies with its process, so a resume is never blocked by a stale file.

Each row is one design: ``id`` (hash of the design values, the solver configuration and
SOLVER_VERSION), ``block`` and ``index`` (its place in the sample), ``status`` (one of
STATUSES) and ``reason`` (why it failed; empty when ok), the design values (a column per
variable path, in the variable's unit), the solver's summary scalars, the curves of
hifi_solver.outputs (the curves) (NaN for failed rows), and TIMING_COLUMNS (where and how
long it ran; they differ between runs of the same design and are left out of comparisons).
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import subprocess
import time
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

from dataset.design_space import DesignSpace
from hifi_solver.files import write_atomic

__all__ = [
    "FORMAT",
    "STATUSES",
    "TIMING_COLUMNS",
    "Dataset",
    "StoreLocked",
    "StoreWriter",
    "base_case",
    "check_compatible",
    "dataset_digest",
    "design_id",
    "git_commit",
    "load_dataset",
    "new_metadata",
    "read_metadata",
    "solver_config",
    "stored_ids",
]

FORMAT = "tlocr-dataset/1"
STATUSES = ("ok", "failed", "timeout", "crashed", "worker_lost")
TIMING_COLUMNS = ("wall_time", "host", "pid", "finished_at")
HEAD_COLUMNS = ("id", "block", "index", "status", "reason", "source")
# Where a design came from: the Latin hypercube of the space, an optimisation's candidates, or
# the reference (default) design an optimisation compares them with. Parts written before the
# column existed hold Latin hypercube rows only.
SOURCES = ("lhs", "optimisation", "reference")
METADATA = "metadata.json"
PARTS = "parts"
_PART = re.compile(r"^part-(\d{6})\.parquet$")
# A writer merges its small parts into parts of at least COMPACT_ROWS rows each time it has
# written that many rows, and at a clean end once COMPACT_AT small parts are there
# (StoreWriter.compact): 1024 rows hold about 80 MB of curves.
COMPACT_ROWS, COMPACT_AT = 1024, 16


class Dataset(NamedTuple):
    """A loaded store: ``designs`` (DataFrame, one row per design, sorted by ``id``), ``curves``
    (name -> array (n_designs, n_points) in the rows' order; ``crank_angle_deg`` included) and
    ``metadata`` (the dict of metadata.json)."""

    designs: Any
    curves: dict[str, Any]
    metadata: dict[str, Any]


class StoreLocked(RuntimeError):
    """Another process holds the store's writer lock."""


# -- identity of a row ------------------------------------------------------------------------------


def solver_config(base: Any, space: DesignSpace) -> dict[str, Any]:
    """Every field of the base case that the design does not set: path -> value; a field added
    after stores were made (its ``since``, hifi_solver.case.parameter) is left out while it holds
    its neutral value, which keeps the earlier solver's results, so those stores still resume."""
    from hifi_solver.case import SimulationCase

    config = {}
    for path in SimulationCase.field_paths():
        since = SimulationCase.field_info(path)["since"]
        value = base.get(path)
        if path in space.paths or (since is not None and value == since[1]):
            continue
        config[path] = value
    return config


def _config_digest(config: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=repr).encode()).hexdigest()


def design_id(values: Sequence[float], space: DesignSpace, config_digest: str, solver_version: str) -> str:
    """Content hash (32 hex digits) of the design values, the solver configuration and the solver version.

    Values enter by their exact binary (float.hex), so two designs share an id only if they are
    bitwise the same design run by the same solver on the same configuration.
    """
    design = {path: float(value).hex() for path, value in zip(space.paths, values, strict=True)}
    text = json.dumps({"design": design, "config": config_digest, "solver": solver_version}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


# -- metadata ---------------------------------------------------------------------------------------


def git_commit() -> str | None:
    """The commit of the source tree this package runs from, or None without git."""
    try:
        done = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() or None if done.returncode == 0 else None


def base_case(metadata: Mapping[str, Any], origin: str) -> Any:
    """The case a store's rows ran on (its metadata's ``solver_config``); ``origin`` names the store
    in the error of a configuration that is no valid case."""
    import tomllib

    from hifi_solver.case import SimulationCase

    return SimulationCase.from_dict(tomllib.loads(metadata["solver_config"]), origin=f"{origin} metadata")


def new_metadata(space: DesignSpace, base: Any, seed: int, block_sizes: Sequence[int], *,
                 sensitivities: bool = False) -> dict[str, Any]:  # fmt: skip
    """The metadata of a store drawn from ``space`` around the case ``base``; with
    ``sensitivities``, its rows also hold the learned scalars' derivatives with respect to the
    space's variables (``sensitivities`` names them, hifi_solver.dynamics.sensitivity.column_name)."""
    from dataset.sampling import SAMPLER
    from hifi_solver import SOLVER_VERSION, __version__
    from hifi_solver.outputs import curve_names

    config = solver_config(base, space)
    return {
        "format": FORMAT,
        "space": space.to_dict(),
        "sampler": SAMPLER,
        "seed": int(seed),
        "blocks": [int(n) for n in block_sizes],
        "n": int(sum(block_sizes)),
        "solver_version": SOLVER_VERSION,
        "solver_config": base.to_toml(comments=False),
        "solver_config_digest": _config_digest(config),
        "output_points": int(base.numerics.output_points),
        "curves": list(curve_names()),
        "package_version": __version__,
        "git_commit": git_commit(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "sensitivities": sensitivity_metadata(space) if sensitivities else None,
    }


def sensitivity_columns(paths: Sequence[str]) -> list[tuple[str, str, str]]:
    """(column, path, output) of a store's sensitivity columns: every learned scalar for each path."""
    from hifi_solver import outputs
    from hifi_solver.dynamics.sensitivity import column_name

    names = [scalar.name for scalar in outputs.scalars(learned=True)]
    return [(column_name(name, path), path, name) for path in paths for name in names]


def sensitivity_metadata(space: DesignSpace) -> dict[str, Any]:
    """What a store's sensitivity columns hold: the fields, the outputs, how they were computed."""
    from hifi_solver import outputs
    from hifi_solver.dynamics.tangent import SECTION_RELATIVE_STEP, TANGENT_RELATIVE_STEP

    return {
        "paths": list(space.paths),
        "outputs": [scalar.name for scalar in outputs.scalars(learned=True)],
        "columns": [column for column, _, _ in sensitivity_columns(space.paths)],
        "method": "the run's tangent, carried through its steps (hifi_solver.dynamics.tangent)",
        "relative_step": TANGENT_RELATIVE_STEP,
        "section_relative_step": SECTION_RELATIVE_STEP,
    }


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The metadata of the store at ``path``; ValueError if ``path`` is not a store."""
    file = Path(path) / METADATA
    try:
        metadata = json.loads(file.read_text())
    except FileNotFoundError:
        raise ValueError(f"{str(path)!r} is not a dataset store: it has no {METADATA}") from None
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{str(file)!r} cannot be read: {error}") from None
    if metadata.get("format") != FORMAT:
        raise ValueError(f"{str(file)!r}: format {metadata.get('format')!r} is not allowed: expected {FORMAT!r}")
    return metadata


def _holds(metadata: Mapping[str, Any]) -> str:
    return "yes" if metadata.get("sensitivities") else "no"


def check_compatible(stored: Mapping[str, Any], wanted: Mapping[str, Any], path: str | os.PathLike[str]) -> None:
    """Refuse to write ``wanted``'s designs into the store made with metadata ``stored``.

    The space, seed, first block size, solver version and solver configuration must agree; a
    ValueError names the first that does not.
    """
    checks = (
        ("design space", stored["space"], wanted["space"]),
        ("seed", stored["seed"], wanted["seed"]),
        ("n (the first block)", stored["blocks"][0], wanted["blocks"][0]),
        ("solver version", stored["solver_version"], wanted["solver_version"]),
        ("solver configuration (base case)", stored["solver_config_digest"], wanted["solver_config_digest"]),
        # stores made before sensitivities existed have no entry: they hold none
        ("sensitivities", _holds(stored), _holds(wanted)),
    )
    for what, old, new in checks:
        if old != new:
            shown = (old, new) if what != "design space" else ("[stored]", "[another space]")
            raise ValueError(
                f"{str(path)!r} was made with {what} {shown[0]!r}, not {shown[1]!r}: "
                "use the same options to resume, --extend N to add designs, or a new directory"
            )


# -- writing ----------------------------------------------------------------------------------------


class StoreWriter:
    """The one writer of a store: holds its lock, buffers rows and writes them as Parquet parts.

    ``add`` buffers a row and writes a part once ``flush_rows`` rows are waiting or
    ``flush_seconds`` [s] have passed since the last part; ``close`` writes the rest. Use it as
    a context manager. Raises :class:`StoreLocked` if another process writes the store.
    """

    def __init__(
        self, path: str | os.PathLike[str], metadata: Mapping[str, Any], *, flush_rows: int = 4, flush_seconds=30.0
    ) -> None:
        if flush_rows < 1 or not flush_seconds > 0:
            raise ValueError(f"flush_rows = {flush_rows!r}, flush_seconds = {flush_seconds!r}: expected >= 1 and > 0")
        self.path = Path(path)
        self.metadata = dict(metadata)
        self.flush_rows, self.flush_seconds = flush_rows, flush_seconds
        self._rows: list[dict[str, Any]] = []
        self._unmerged_rows = 0  # rows in the small parts this writer wrote since its last merge
        self._last_flush = time.monotonic()
        self._lock_file: Any = None

    def __enter__(self) -> StoreWriter:
        parts = self.path / PARTS
        parts.mkdir(parents=True, exist_ok=True)
        self._lock_file = (self.path / ".lock").open("a+")
        try:
            fcntl.flock(self._lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock_file.seek(0)
            holder = self._lock_file.read().strip() or "?"
            self._lock_file.close()
            raise StoreLocked(f"{str(self.path)!r} is being written by another process (pid {holder})") from None
        self._lock_file.seek(0)
        self._lock_file.truncate()
        self._lock_file.write(str(os.getpid()))
        self._lock_file.flush()
        # Unfinished parts of a killed writer: never renamed, so never read; safe to remove under the lock.
        for leftover in parts.glob(".part-*.tmp"):
            leftover.unlink(missing_ok=True)
        numbers = [int(m.group(1)) for p in parts.iterdir() if (m := _PART.match(p.name))]
        self._next_part = max(numbers, default=0) + 1
        write_atomic(self.path / METADATA, json.dumps(self.metadata, indent=2) + "\n")
        return self

    def __exit__(self, *exc_info: Any) -> None:
        try:
            self.flush()
            if exc_info[0] is None:  # a clean end; after a crash the small parts wait for the next one
                self.compact()
        finally:
            fcntl.flock(self._lock_file, fcntl.LOCK_UN)
            self._lock_file.close()

    def add(self, row: Mapping[str, Any]) -> None:
        self._rows.append(dict(row))
        if len(self._rows) >= self.flush_rows or time.monotonic() - self._last_flush >= self.flush_seconds:
            self.flush()

    def flush(self) -> Path | None:
        """Write the buffered rows as one part (atomically); returns its path, None if there were none."""
        self._last_flush = time.monotonic()
        if not self._rows:
            return None
        target = self._write_part(_rows_table(self._rows, self.metadata))
        written, self._rows = len(self._rows), []
        self._merge_as_it_goes(written)
        return target

    def _write_part(self, table: Any) -> Path:
        """Write an Arrow table as the next part: a hidden file, fsynced, renamed, the rename synced."""
        import pyarrow.parquet as pq

        target = self.path / PARTS / f"part-{self._next_part:06d}.parquet"
        temporary = target.with_name(f".{target.name}.{os.getpid()}.tmp")
        try:
            with temporary.open("wb") as stream:
                pq.write_table(table, stream)
                stream.flush()
                os.fsync(stream.fileno())
            os.replace(temporary, target)
        finally:
            temporary.unlink(missing_ok=True)
        _sync_directory(target.parent)  # the rename is durable only once the directory entry is on disk
        self._next_part += 1
        return target

    def compact(self, *, least: int | None = None) -> int:
        """Merge the parts of fewer than COMPACT_ROWS rows, in order, into parts of at least
        COMPACT_ROWS rows (the rest, fewer rows, into one part), once there are ``least`` (default
        COMPACT_AT) of them; returns how many parts it removed.

        A store read part by part pays about 2 ms a part: a 10 000-design generation flushing every
        4 designs leaves 2500 parts (benchmarks/bench_store.py prints the reads before and after).
        The writer merges as it goes (every COMPACT_ROWS rows, so that a merge holds about 80 MB)
        and at a clean end. The merged part is written like any part, and only then are the small
        ones removed: a kill in between leaves rows twice, and load_dataset keeps the first of the
        same bytes; a merge keeps each id once and leaves out those that a full part holds.
        """
        import pyarrow as pa

        parts = _part_files(self.path)
        rows = {part: _part_rows(part) for part in parts}
        small = [part for part in parts if rows[part] < COMPACT_ROWS]
        if len(small) < (COMPACT_AT if least is None else least):
            return 0
        done = set().union(*(_read_part(part, columns=["id"]).column("id").to_pylist()
                             for part in parts if rows[part] >= COMPACT_ROWS))  # fmt: skip
        removed, group, count = 0, [], 0
        for part in small:
            group.append(part)
            count += rows[part]
            if count < COMPACT_ROWS and (part is not small[-1] or len(group) < 2):
                continue  # a group still short of COMPACT_ROWS, or a rest that is one part already
            merged = pa.concat_tables([_read_part(p) for p in group], promote_options="default")
            first: dict[str, int] = {}
            for position, key in enumerate(merged.column("id").to_pylist()):
                if key not in done:
                    first.setdefault(key, position)
            done.update(first)
            self._write_part(merged.take(pa.array(sorted(first.values()), pa.int64())))
            _remove_parts(group)
            removed, group, count = removed + len(group), [], 0
        return removed

    def _merge_as_it_goes(self, written: int) -> None:
        """After a flush of ``written`` rows: merge once the small parts written since the last merge
        hold COMPACT_ROWS rows."""
        self._unmerged_rows += written
        if self._unmerged_rows >= COMPACT_ROWS:
            self.compact(least=2)
            self._unmerged_rows = 0


def _remove_parts(parts: Sequence[Path]) -> None:
    for part in parts:
        part.unlink()
    if parts:
        _sync_directory(parts[0].parent)


def _part_rows(part: Path) -> int:
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.read_metadata(part).num_rows
    except (pa.ArrowInvalid, OSError) as error:
        raise _damaged(part, error) from None


def _sync_directory(directory: Path) -> None:
    """Make the renames and removals in ``directory`` durable."""
    descriptor = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def _rows_table(rows: list[dict[str, Any]], metadata: Mapping[str, Any]) -> Any:
    """An Arrow table of rows in the store's column order and types."""
    import numpy as np
    import pyarrow as pa

    paths = [v["path"] for v in metadata["space"]["variable"]]
    curves = metadata["curves"]
    known = set(HEAD_COLUMNS) | set(paths) | set(curves) | set(TIMING_COLUMNS)
    # the sensitivity columns in every part of a store that has them, a failed design's NaN
    declared = set((metadata.get("sensitivities") or {}).get("columns", ()))
    scalars = sorted(({key for row in rows for key in row} - known) | declared)
    columns: dict[str, Any] = {
        "id": pa.array([row["id"] for row in rows], pa.string()),
        "block": pa.array([row["block"] for row in rows], pa.int64()),
        "index": pa.array([row["index"] for row in rows], pa.int64()),
        "status": pa.array([row["status"] for row in rows], pa.string()),
        "reason": pa.array([row.get("reason", "") for row in rows], pa.string()),
        "source": pa.array([row.get("source", "lhs") for row in rows], pa.string()),
    }
    for name in (*paths, *scalars):
        columns[name] = pa.array([float(row.get(name, np.nan)) for row in rows], pa.float64())
    for name in curves:
        columns[name] = pa.array([np.asarray(row[name], dtype=np.float64) for row in rows], pa.list_(pa.float64()))
    columns["wall_time"] = pa.array([float(row.get("wall_time", np.nan)) for row in rows], pa.float64())
    columns["host"] = pa.array([str(row.get("host", "")) for row in rows], pa.string())
    columns["pid"] = pa.array([int(row.get("pid", -1)) for row in rows], pa.int64())
    columns["finished_at"] = pa.array([float(row.get("finished_at", np.nan)) for row in rows], pa.float64())
    return pa.table(columns)


# -- reading ----------------------------------------------------------------------------------------


def _part_files(path: Path) -> list[Path]:
    parts = path / PARTS
    if not parts.is_dir():
        return []
    return sorted(p for p in parts.iterdir() if _PART.match(p.name))


def _read_part(part: Path, columns: Sequence[str] | None = None, *, skip: Collection[str] = ()) -> Any:
    """The Arrow table of one part (``columns`` only, or every column but ``skip``); ValueError naming it
    when it is not whole Parquet."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        if not skip:
            return pq.read_table(part, columns=columns)
        with pq.ParquetFile(part) as file:
            return file.read(columns=[name for name in file.schema_arrow.names if name not in skip])
    except FileNotFoundError:
        raise
    except (pa.ArrowInvalid, OSError) as error:
        raise _damaged(part, error) from None


def _damaged(part: Path, error: Exception) -> ValueError:
    return ValueError(f"{str(part)!r} is damaged ({type(error).__name__}: not whole Parquet, e.g. cut short): "
                      "move it out of the store; its designs are solved again when the generation resumes")  # fmt: skip


def check_parts(path: str | os.PathLike[str]) -> None:
    """ValueError naming the first part of the store at ``path`` whose Parquet footer cannot be read."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    for part in _part_files(Path(path)):
        try:
            pq.read_metadata(part)
        except (pa.ArrowInvalid, OSError) as error:
            raise _damaged(part, error) from None


def stored_ids(path: str | os.PathLike[str]) -> set[str]:
    """The ids of every row stored at ``path`` (reads only the id column)."""
    ids: set[str] = set()
    for table in _read_parts(Path(path), columns=["id"]):
        ids.update(table.column("id").to_pylist())
    return ids


def _read_parts(path: Path, columns: Sequence[str] | None = None, *, skip: Collection[str] = ()) -> list[Any]:
    """The Arrow tables of every part, as :func:`_read_part` reads one. A part removed while they are
    read (a writer's compaction merged it into a later part) starts the reading over: the listing
    is then the merged one."""
    for _ in range(3):
        try:
            return [_read_part(part, columns, skip=skip) for part in _part_files(path)]
        except FileNotFoundError:
            continue
    raise ValueError(f"{str(path)!r}: its parts kept changing while they were read; try again")


def load_dataset(path: str | os.PathLike[str], *, curves: bool | Sequence[str] = True) -> Dataset:
    """The store at ``path``: designs sorted by ``id``, one row per design, and their curves.

    ``curves``: True for every stored curve, False for none (the designs' table alone, which the
    loop and the resume of a generation need), or the names of those to read; the others are not
    read from the parts. A curve comes out as one (rows, output points) array, copied once from
    the Parquet column's values (a 10 000-row store holds 12 curves of 721 points: 0.7 GB).
    Safe while a writer is running (it sees the parts renamed so far). Should an id appear in
    two parts (only if two writers ever raced past the lock), the row of the earlier part is kept.
    """
    import numpy as np
    import pandas as pd
    import pyarrow as pa

    path = Path(path)
    metadata = read_metadata(path)
    stored = metadata["curves"]
    if isinstance(curves, str):  # a name alone would be read as its letters
        raise ValueError(f"curves = {curves!r} is not allowed: expected True, False or a sequence of curve names")
    wanted = list(stored) if curves is True else [] if curves is False else list(curves)
    if unknown := [name for name in wanted if name not in stored]:
        raise ValueError(f"curves = {unknown!r} is not allowed: the store holds the curves {', '.join(stored)}")
    skipped = set(stored) - set(wanted)
    tables = _read_parts(path, skip=skipped)
    paths = [v["path"] for v in metadata["space"]["variable"]]
    points = metadata["output_points"]
    if not tables:
        text = ("id", "status", "reason", "source", "host")
        empty = pd.DataFrame({name: pd.Series(dtype=object if name in text else float)
                              for name in (*HEAD_COLUMNS, *paths, *TIMING_COLUMNS)})  # fmt: skip
        return Dataset(empty, {name: np.empty((0, points)) for name in wanted}, metadata)
    table = pa.concat_tables(tables, promote_options="default")
    frame = table.drop_columns(wanted).to_pandas()
    frame["source"] = frame["source"].fillna("lhs") if "source" in frame else "lhs"
    frame = frame.drop_duplicates("id", keep="first").sort_values("id", kind="stable")
    order = frame.index.to_numpy()  # the kept rows' positions in the table, in id order
    frame = frame.reset_index(drop=True)
    arrays = {name: _curve_array(table.column(name), points, name)[order] for name in wanted}
    scalars = sorted(set(frame.columns) - set(HEAD_COLUMNS) - set(paths) - set(stored) - set(TIMING_COLUMNS))
    designs = frame[[*HEAD_COLUMNS, *paths, *scalars, *TIMING_COLUMNS]]
    return Dataset(designs, arrays, metadata)


def _curve_array(column: Any, points: int, name: str) -> Any:
    """A list<float64> column of Arrow chunks as a (rows, points) float64 array."""
    import numpy as np
    import pyarrow.compute as pc

    lists = column.combine_chunks()
    if lists.null_count or pc.any(pc.not_equal(pc.list_value_length(lists), points)).as_py():
        raise ValueError(f"curve {name} has rows without {points} values; the store is damaged")
    return np.asarray(lists.flatten().to_numpy(zero_copy_only=False), dtype=np.float64).reshape(len(lists), points)


def dataset_digest(designs: Any) -> str:
    """A 16-hex-digit digest of a dataset: its sorted ids with their status.

    The id already fixes the design, the solver configuration and its version, so the rows'
    results are fixed by it too (the solver is deterministic); the status tells apart a design
    lost to a dead worker from one that ran.
    """
    text = "\n".join(f"{i} {s}" for i, s in sorted(zip(designs["id"], designs["status"], strict=True)))
    return hashlib.sha256(text.encode()).hexdigest()[:16]
