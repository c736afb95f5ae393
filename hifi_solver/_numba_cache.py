"""numba's disk cache for the solver's compiled code: stamped by every source the code is compiled
from, damaged files named and replaced, and one line on stderr while a cold cache compiles.

numba (0.68 here) checks a cached function against a hash of the one file that defines it. The
compiled code of :mod:`hifi_solver.dynamics.coupled` calls the kernels of :mod:`hifi_solver._kernels`, and
numba compiles those calls into the caller's machine code; it also freezes the module constants
that compiled code reads (the cavitation models' kernel codes of :mod:`hifi_solver._model_codes`,
``CYCLE_DEG`` of :mod:`hifi_solver.engine.kinematics`). With numba's stamp alone, a change of
``_kernels.py`` would leave coupled.py's machine code, old kernels and all, in the cache. Every
function compiled through :func:`cached_njit` is stamped with numba's own stamp and the SHA-256
of all of :data:`COMPILED_SOURCES`, so that a change of any of them rebuilds all of them
(``tests/hifi_solver/test_kernel_cache.py`` checks that the list covers every module the compiled code reads).

The cache stays where numba puts it (``__pycache__`` beside the sources, numba's user cache
where that is read-only, or ``NUMBA_CACHE_DIR``): only the stamp and the handling of unreadable
files differ. A cache file that cannot be read (truncated by a full disk or a killed copy, say)
is named on stderr in one line, removed and compiled again, where numba would raise
``UnpicklingError`` or ``EOFError`` from every solve.

numba's own classes are subclassed and given to each dispatcher (its private ``_cache``
attribute: numba offers no public hook for one function's cache), so nothing changes for
compiled code outside hifi_solver.
"""

from __future__ import annotations

import functools
import hashlib
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TextIO

from numba import njit
from numba.core import event
from numba.core.caching import CompileResultCacheImpl, FunctionCache, IndexDataCacheFile

from hifi_solver.progress import QUIET_SECONDS

__all__ = ["COMPILED_SOURCES", "cached_njit", "compile_notice", "sources_digest"]

PACKAGE = Path(__file__).resolve().parent
# The modules with compiled code, and those whose constants the compiled code reads (numba
# freezes their values into the machine code): a change of any rebuilds every compiled function.
COMPILED_SOURCES = ("_kernels.py", "dynamics/coupled.py", "_model_codes.py", "engine/kinematics.py")

# What a cold cache costs the first solve on the 2-core machine of benchmarks/bench_compile.py.
COMPILE_SECONDS = 30


@functools.cache
def sources_digest() -> str:
    """SHA-256 (hex) of the names and bytes of COMPILED_SOURCES, read once per process."""
    digest = hashlib.sha256()
    for name in COMPILED_SOURCES:
        digest.update(name.encode() + b"\0")
        digest.update((PACKAGE / name).read_bytes())
        digest.update(b"\0")
    return digest.hexdigest()


class _StampedLocator:
    """numba's locator for a function, with the sources' digest added to its source stamp."""

    def __init__(self, locator: Any) -> None:
        self._locator = locator

    def __getattr__(self, name: str) -> Any:
        return getattr(self._locator, name)

    def get_source_stamp(self) -> tuple:
        return (self._locator.get_source_stamp(), sources_digest())


class _CacheImpl(CompileResultCacheImpl):
    def __init__(self, py_func: Callable) -> None:
        super().__init__(py_func)  # numba picks the locator (its rules, NUMBA_CACHE_DIR included)
        self._locator = _StampedLocator(self._locator)


def _discard(path: str, error: BaseException, stream: TextIO | None = None) -> None:
    """Name a damaged cache file in one line and remove it (numba then compiles and writes it anew)."""
    stream = sys.stderr if stream is None else stream
    reason = f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else 'no detail'}"
    try:
        os.remove(path)
        outcome = "removed it; compiling again"
    except FileNotFoundError:  # another process saw it first
        outcome = "already removed; compiling again"
    except OSError as failure:
        outcome = f"cannot remove it ({failure.strerror}): delete that file; compiling in memory meanwhile"
    stream.write(f"hifi_solver: damaged compiled-code cache file {path} ({reason}); {outcome}\n")
    stream.flush()


class _CheckedCacheFile(IndexDataCacheFile):
    """numba's index and data files, with an unreadable one named, removed and taken as absent."""

    def _load_index(self) -> dict:
        try:
            return super()._load_index()
        except OSError:
            raise  # not a damaged file: an unreadable folder is the user's to see (numba's behaviour)
        except Exception as error:  # unpickling garbage can raise nearly anything: all mean "damaged"
            _discard(self._index_path, error)
            return {}

    def _load_data(self, name: str) -> Any:
        try:
            return super()._load_data(name)
        except OSError:
            raise  # numba's load() takes a missing data file as a miss
        except Exception as error:  # as in _load_index
            _discard(self._data_path(name), error)
            return None


class _Cache(FunctionCache):
    _impl_class = _CacheImpl

    def __init__(self, py_func: Callable) -> None:
        super().__init__(py_func)
        self._cache_file = _CheckedCacheFile(cache_path=self._cache_path, filename_base=self._impl.filename_base,
                                             source_stamp=self._impl.locator.get_source_stamp())  # fmt: skip


def cached_njit(**options: Any) -> Callable[[Callable], Any]:
    """``numba.njit(cache=True, **options)`` with this module's cache (stamp and damaged-file handling)."""

    def decorate(function: Callable) -> Any:
        dispatcher = njit(**options)(function)
        dispatcher._cache = _Cache(dispatcher.py_func)
        return dispatcher

    return decorate


class _Notice(event.Listener):
    """Shows the notice once compilation has gone on for QUIET_SECONDS (see compile_notice)."""

    def __init__(self, stream: TextIO, text: str) -> None:
        self._stream, self._text = stream, text
        self._timer: threading.Timer | None = None
        self.started: float | None = None
        self.shown = False

    def _show(self) -> None:
        self.shown = True
        self._stream.write(self._text + "\n")
        self._stream.flush()

    def on_start(self, event: event.Event) -> None:
        if self.started is None:  # the first compilation of the block
            self.started = time.perf_counter()
            self._timer = threading.Timer(QUIET_SECONDS, self._show)
            self._timer.daemon = True
            self._timer.start()

    def on_end(self, event: event.Event) -> None:
        pass

    def cancel(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer.join()


@contextmanager
def compile_notice(where: str, stream: TextIO | None = None) -> Iterator[None]:
    """One line on ``stream`` (stderr) if numba compiles inside the block for longer than QUIET_SECONDS.

    Nothing is written when the block only loads cached code. Once shown, a second line gives the
    time taken when the block ends (the project's progress convention, hifi_solver.progress).
    ``where`` names the cache folder in the line.
    """
    stream = sys.stderr if stream is None else stream
    notice = _Notice(stream, f"compiling the solver's kernels (about {COMPILE_SECONDS} s, once: cached in {where})")
    try:
        with event.install_listener("numba:compile", notice):
            yield
    finally:
        notice.cancel()
        if notice.shown and notice.started is not None:
            stream.write(f"compiled the solver's kernels in {time.perf_counter() - notice.started:.0f} s\n")
            stream.flush()
