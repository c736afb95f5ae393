"""Registered surrogates without MLflow on the query path: the alias read from the store, the
weights from a local content-addressed copy.

Importing mlflow costs seconds (its SQLAlchemy store, pandas, alembic), more than the few
milliseconds a query takes. So for a sqlite tracking store (the default) a ``models:/NAME@ALIAS``
or ``models:/NAME/VERSION`` URI is resolved with the standard library's sqlite3, read-only, on
every query: a change of champion is seen at once. The version found is identified by the store's
file, the model's name, its version and the version's creation time (a store made again from
scratch reuses version numbers, not creation times). Its surrogate folder is copied once into
``<cache>/models/<digest>/``, named by the SHA-256 of its files, and checked against that digest
whenever it is read. ``index.json`` beside the copies maps each version to its digest.

The copy comes from the version's artifact folder when that is a local ``file://`` folder, which
is what a sqlite store's default artifact location is; another artifact location takes MLflow's
own path once (:func:`remember` then keeps the copy). Another kind of store (an MLflow server)
is not resolved here: its queries go through MLflow.

The index is input like any other file: only entries whose digest is 64 hexadecimal digits are
read (anything else, a path included, is no digest), so that nothing but a folder directly below
``<cache>/models`` is ever removed; an index that is not a JSON object is an empty one. A cache
that cannot be made or written (a read-only disk, say) is passed by: the model is read from its
artifact folder, with one line on stderr saying so.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import sqlite3
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote, urlparse

__all__ = ["RegisteredVersion", "artifact_folder", "cached_surrogate", "lookup", "parse_model_uri", "remember"]

_SQLITE = "sqlite:///"
# What a digest in the index may be: a SHA-256 in hex, which can never name a path elsewhere.
_DIGEST = re.compile(r"[0-9a-f]{64}")


@dataclass(frozen=True)
class RegisteredVersion:
    """One registered model version of a sqlite tracking store ``database``."""

    database: Path
    name: str
    version: int
    created_ms: int
    storage_location: str

    @property
    def key(self) -> str:
        return f"{self.database}|{self.name}|{self.version}|{self.created_ms}"


def parse_model_uri(uri: str) -> tuple[str, str | None, int | None] | None:
    """(name, alias, version) of ``models:/NAME@ALIAS`` or ``models:/NAME/VERSION``; None for other URIs."""
    if not uri.startswith("models:/"):
        return None
    rest = uri[len("models:/") :]
    name, at, alias = rest.partition("@")
    if at and name and alias and "/" not in alias:
        return name, alias, None
    name, slash, version = rest.partition("/")
    if slash and name and version.isdigit():
        return name, None, int(version)
    return None


def lookup(tracking_uri: str, model_uri: str) -> RegisteredVersion | None:
    """The version ``model_uri`` names in the sqlite store at ``tracking_uri``, read without MLflow.

    None where this module cannot answer (another store, another kind of URI, a store whose
    tables are not MLflow's); LookupError when the store answers that there is no such alias or
    version.
    """
    parsed = parse_model_uri(model_uri)
    if parsed is None or not tracking_uri.startswith(_SQLITE):
        return None
    name, alias, version = parsed
    database = Path(tracking_uri[len(_SQLITE) :]).resolve()
    try:
        with sqlite3.connect(f"{database.as_uri()}?mode=ro", uri=True) as connection:
            if alias is not None:
                row = connection.execute("SELECT version FROM registered_model_aliases WHERE name = ? AND alias = ?",
                                         (name, alias)).fetchone()  # fmt: skip
                if row is None:
                    raise LookupError(f"{model_uri}: no such alias in {tracking_uri}")
                version = int(row[0])
            row = connection.execute("SELECT creation_time, storage_location FROM model_versions "
                                     "WHERE name = ? AND version = ? AND status = 'READY'",
                                     (name, version)).fetchone()  # fmt: skip
    except sqlite3.Error:  # not MLflow's tables (a store never written), or a schema of another MLflow
        return None
    if row is None:
        raise LookupError(f"{model_uri}: no such version in {tracking_uri}")
    return RegisteredVersion(database, name, int(version), int(row[0]), str(row[1] or ""))


def _cache() -> Path:
    from hifi_solver.disk_cache import cache_dir

    return cache_dir() / "models"


def _digest(folder: Path) -> str:
    """SHA-256 of the names and bytes of the files of ``folder`` (sorted, recursively)."""
    digest = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        digest.update(path.relative_to(folder).as_posix().encode() + b"\0")
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _index() -> dict[str, str]:
    """The index's entries whose key is text and whose digest is a digest; {} for an index that is
    missing, unreadable, not JSON or not a JSON object."""
    try:
        index = json.loads((_cache() / "index.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}
    if not isinstance(index, dict):
        return {}
    return {key: digest for key, digest in index.items() if isinstance(digest, str) and _DIGEST.fullmatch(digest)}


def artifact_folder(version: RegisteredVersion) -> Path | None:
    """Where ``version``'s surrogate folder is among its artifacts, when they are a local folder
    (``file://``); None for another artifact store. The folder may be gone."""
    location = urlparse(version.storage_location)
    if location.scheme != "file":
        return None
    return Path(unquote(location.path)) / "artifacts" / "surrogate"


def cached_surrogate(version: RegisteredVersion) -> Path | None:
    """The local copy of ``version``'s surrogate folder, made now from a local artifact folder if
    there is none yet; None when it has to come through MLflow. A copy whose files no longer
    match its digest is dropped."""
    digest = _index().get(version.key)
    if digest is not None:
        folder = _cache() / digest  # a digest, checked by _index: a folder directly below the cache
        try:
            if folder.is_dir() and _digest(folder) == digest:
                return folder
        except OSError:  # a copy that cannot be read: made again below, or passed by
            pass
        shutil.rmtree(folder, ignore_errors=True)
    source = artifact_folder(version)
    if source is None or not (source / "surrogate.json").is_file():
        return None
    return remember(version, source)


def _remove_dead_stagings(cache: Path) -> None:
    """Remove the staging copies (``.<digest>.<pid>.<thread>.partial``) of processes no longer alive:
    a query killed while copying leaves its staging folder, which nothing else would remove."""
    from hifi_solver.files import process_alive

    for staging in cache.glob(".*.partial"):
        pid = staging.name.split(".")[2] if staging.name.count(".") == 4 else ""
        if pid.isdigit() and not process_alive(int(pid)):
            shutil.rmtree(staging, ignore_errors=True)


def remember(version: RegisteredVersion, surrogate_folder: Path) -> Path:
    """Copy a version's surrogate folder into the cache under its digest and index it; returns the
    copy, or ``surrogate_folder`` itself (one line on stderr) when the cache cannot be written."""
    from hifi_solver.files import write_atomic

    digest = _digest(surrogate_folder)
    cache = None
    try:
        cache = _cache()
        target = cache / digest
        _remove_dead_stagings(cache)
        if not target.is_dir():
            # Named by process and thread: two first queries at once each copy into their own.
            staging = cache / f".{digest}.{os.getpid()}.{threading.get_ident()}.partial"
            shutil.rmtree(staging, ignore_errors=True)  # a crashed earlier process's, of this name
            try:
                shutil.copytree(surrogate_folder, staging)
                staging.replace(target)  # atomic: a reader sees the whole copy or none
            except OSError:
                shutil.rmtree(staging, ignore_errors=True)
                if not target.is_dir():  # not another query's copy of the same bytes: a cache we cannot write
                    raise
        index = _index() | {version.key: digest}
        write_atomic(cache / "index.json", json.dumps(index, indent=1) + "\n")
    except OSError as error:
        where = error.filename or cache or "TLOCR_CACHE_DIR"
        print(f"tlocr: the model cache {where} cannot be written ({error.strerror or type(error).__name__}); "
              f"reading the model from its artifacts {surrogate_folder}", file=sys.stderr)  # fmt: skip
        return surrogate_folder
    return target
