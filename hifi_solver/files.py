"""The file helpers every layer shares: atomic writes (a reader or a crash never sees half a file)
and values made fit for strict JSON."""

from __future__ import annotations

import contextlib
import math
import numbers
import os
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

__all__ = ["json_safe", "output_folder", "process_alive", "read_toml", "unwritable_reason", "write_atomic"]


def write_atomic(path: str | os.PathLike[str], data: str | bytes) -> Path:
    """Write ``data`` to ``path`` through a hidden temporary file, fsync and rename.

    The temporary file lives in the target directory (a rename is atomic only within one file
    system) and is removed if the write fails. Its name holds the process and the thread, so that
    two threads (the explorer's, say) writing the same entry each write their own file and the
    last rename wins, rather than one renaming or removing the other's half-written file.
    """
    path = Path(path)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    payload = data.encode("utf-8") if isinstance(data, str) else data
    try:
        with temporary.open("wb") as stream:
            stream.write(payload)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
    return path


def unwritable_reason(path: str | os.PathLike[str]) -> str | None:
    """Why a folder could not be made or written at ``path`` (None if it can), found by creating and
    removing an unnamed file in its nearest existing folder: permissions, read-only and pseudo file
    systems alike, for root too. Nothing is left behind."""
    import tempfile

    path = Path(path)
    if path.exists() and not path.is_dir():
        return f"{str(path)!r} is a file, not a folder"
    existing = path
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        return f"{str(existing)!r} is a file, not a folder"
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as error:
        return f"cannot write in {str(existing)!r} ({error.strerror or type(error).__name__})"
    return None


@contextlib.contextmanager
def output_folder(path: str | os.PathLike[str]) -> Iterator[Path]:
    """The folder ``path``, made (with its parents) for the block; should the block fail, the
    folders it made are removed again if it left them empty, so a failed run leaves no husk."""
    path = Path(path)
    made = [folder for folder in (path, *path.parents) if not folder.exists()]
    path.mkdir(parents=True, exist_ok=True)
    try:
        yield path
    except BaseException:
        for folder in made:  # deepest first; stops at the first that holds something
            try:
                folder.rmdir()
            except OSError:
                break
        raise


def read_toml(path: str | os.PathLike[str], what: str) -> dict[str, Any]:
    """The table of the TOML file ``path``; ValueError naming ``what`` and the file when it is missing,
    a folder, not UTF-8 text or not TOML. The parser's message is kept only for a TOML syntax error
    (it gives the line and column, never the file's text)."""
    import tomllib

    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} {str(path)!r} is a folder, not a TOML file")
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ValueError(f"{what} {str(path)!r} does not exist") from None
    except UnicodeDecodeError:
        raise ValueError(f"{what} {str(path)!r} is not UTF-8 text: expected a TOML file") from None
    except OSError as error:
        raise ValueError(f"{what} {str(path)!r} cannot be read: {error.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"{what} {str(path)!r} is not valid TOML: {error}") from None


def json_safe(value: Any) -> Any:
    """``value`` for strict JSON, recursively: non-finite numbers (a failed run's scalars) become
    null, numpy scalars Python numbers, tuples lists and mapping keys strings."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, bool):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        return float(value) if math.isfinite(value) else None
    return value


def process_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists on this host (0 or less: unknown, taken as gone): the owner
    test of what a process leaves behind it (staging copies, MLflow runs)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True
