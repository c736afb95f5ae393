"""The on-disk cache of per-surface and per-design tables (contact curves, flow factors, sections).

Entries are keyed by a SHA-256 of everything that determines them (input arrays, parameters,
the solver version), so a changed input or a new solver version never reads a stale entry.
The directory is ``$TLOCR_CACHE_DIR`` if set, else ``.cache/tlocr`` in the working directory
(nothing is written outside the project unless asked). Writes are atomic, and the same arrays
always give the same bytes (fixed archive dates), so an entry can be checked by its bytes.

Entries not in the cache directory are looked up in the package's own ``tables`` folder, read
only: the default case's surface heights and tables ship there (``scripts/make_default_tables.py``
makes them, under the same keys), so that a fresh install does not spend a minute on them.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from hifi_solver._version import SOLVER_VERSION
from hifi_solver.files import write_atomic

__all__ = ["SHIPPED", "cache_dir", "cache_key", "entry_name", "load_arrays", "npz_bytes", "store_arrays"]

# The read-only second location of entries (None: the cache directory alone, as the script that
# rebuilds the shipped entries needs).
SHIPPED: Path | None = Path(__file__).resolve().parent / "tables"
# The date of every member of an entry's archive (zip's earliest): np.savez stamps the current time.
_ARCHIVE_DATE = (1980, 1, 1, 0, 0, 0)


def cache_dir() -> Path:
    """The cache directory, created on first use."""
    path = Path(os.environ.get("TLOCR_CACHE_DIR", Path.cwd() / ".cache" / "tlocr"))
    path.mkdir(parents=True, exist_ok=True)
    return path


def cache_key(kind: str, arrays: Iterable[np.ndarray] = (), **parameters: Any) -> str:
    """A hex digest of the kind, the arrays (shape, dtype, bytes), the parameters and SOLVER_VERSION."""
    digest = hashlib.sha256()
    digest.update(f"{kind}\0{SOLVER_VERSION}\0".encode())
    for array in arrays:
        array = np.ascontiguousarray(array)
        digest.update(f"{array.shape}{array.dtype.str}".encode())
        digest.update(array.tobytes())
    digest.update(json.dumps(parameters, sort_keys=True, default=repr).encode())
    return digest.hexdigest()


def entry_name(kind: str, key: str) -> str:
    """The file name of an entry, in the cache directory and in SHIPPED alike."""
    return f"{kind}-{key[:32]}.npz"


def load_arrays(kind: str, key: str) -> dict[str, np.ndarray] | None:
    """The arrays stored under ``key`` in the cache directory, else in SHIPPED, else None."""
    for folder in (cache_dir(), SHIPPED):
        if folder is not None and (path := folder / entry_name(kind, key)).exists():
            with np.load(path, allow_pickle=False) as data:
                return {name: data[name] for name in data.files}
    return None


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """The .npz archive of named arrays (numpy.load reads it), the same bytes for the same arrays."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED) as archive:
        for name, array in arrays.items():
            member = zipfile.ZipInfo(f"{name}.npy", date_time=_ARCHIVE_DATE)
            member.create_system = 3  # Unix, wherever it is written
            with archive.open(member, "w", force_zip64=True) as stream:  # force_zip64 as numpy.savez
                np.lib.format.write_array(stream, np.asanyarray(array), allow_pickle=False)
    return buffer.getvalue()


def store_arrays(kind: str, key: str, arrays: dict[str, np.ndarray]) -> Path:
    """Store named arrays under ``key`` in the cache directory (atomically)."""
    return write_atomic(cache_dir() / entry_name(kind, key), npz_bytes(arrays))
