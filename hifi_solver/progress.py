"""Progress of long library work on stderr: a tqdm bar on a terminal, plain log lines elsewhere."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TextIO

__all__ = ["progress_reporter"]

# Nothing is shown for work done within this many seconds (a cached load, a small surface).
QUIET_SECONDS = 2.0
# Off a terminal, a line each time this share of the work more is done.
LOG_SHARE = 0.1


@contextmanager
def progress_reporter(
    total: int, description: str, *, unit: str = "solve", stream: TextIO | None = None
) -> Iterator[Callable[[int], None]]:
    """A callback ``advance(steps)`` for library ``progress`` arguments, shown on ``stream`` (stderr).

    On a terminal: a tqdm bar with rate and ETA, shown once the work has taken QUIET_SECONDS.
    Elsewhere (a log file, a pipe): no escape codes or carriage returns, one line per tenth of the
    work once QUIET_SECONDS have passed, and a last line with the total time if any was shown.
    """
    stream = sys.stderr if stream is None else stream
    if stream.isatty():
        from tqdm import tqdm

        with tqdm(total=total, desc=description, unit=unit, file=stream, delay=QUIET_SECONDS,
                  dynamic_ncols=True) as bar:  # fmt: skip
            yield bar.update
        return
    started = time.perf_counter()
    done = 0
    last_share = 0.0  # the share of the work at the last line written

    def advance(steps: int) -> None:
        nonlocal done, last_share
        done += steps
        elapsed = time.perf_counter() - started
        share = done / total if total else 1.0
        if elapsed < QUIET_SECONDS or share - last_share < LOG_SHARE or done >= total:
            return
        left = elapsed / done * (total - done)
        stream.write(f"{description}: {done}/{total} {unit}s ({share:.0%}), {elapsed:.0f} s, about {left:.0f} s left\n")
        stream.flush()
        last_share = share

    yield advance
    if time.perf_counter() - started >= QUIET_SECONDS:
        stream.write(f"{description}: {done}/{total} {unit}s done in {time.perf_counter() - started:.0f} s\n")
        stream.flush()
