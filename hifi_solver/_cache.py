"""The on-disk cache of per-surface and per-design tables (contact curves, flow factors, sections).

Entries are keyed by a SHA-256 of everything that determines them (input arrays, parameters,
the solver version), so a changed input or a new solver version never reads a stale entry.
The directory is ``$TLOCR_CACHE_DIR`` if set, else ``.cache/tlocr`` in the working directory
(nothing is written outside the project unless asked). Writes are atomic.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from hifi_solver._version import SOLVER_VERSION
from hifi_solver.files import write_atomic

__all__ = ["cache_dir", "cache_key", "load_arrays", "store_arrays"]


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


def _path(kind: str, key: str) -> Path:
    return cache_dir() / f"{kind}-{key[:32]}.npz"


def load_arrays(kind: str, key: str) -> dict[str, np.ndarray] | None:
    """The arrays stored under ``key``, or None if there is no entry."""
    path = _path(kind, key)
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as data:
        return {name: data[name] for name in data.files}


def store_arrays(kind: str, key: str, arrays: dict[str, np.ndarray]) -> Path:
    """Store named arrays under ``key`` (atomically)."""
    import io

    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return write_atomic(_path(kind, key), buffer.getvalue())
