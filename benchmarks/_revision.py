"""An earlier revision of the repository checked out beside it, for the benchmarks' ``--against REV``."""

from __future__ import annotations

import contextlib
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parent.parent


@contextlib.contextmanager
def revision_worktree(revision: str) -> Iterator[tuple[str, Path]]:
    """(commit, folder) of ``revision`` in a temporary git worktree, removed on exit."""
    commit = subprocess.run(["git", "-C", str(REPOSITORY), "rev-parse", revision], capture_output=True, text=True,
                            check=True).stdout.strip()  # fmt: skip
    with tempfile.TemporaryDirectory() as folder:
        worktree = Path(folder) / "against"
        subprocess.run(["git", "-C", str(REPOSITORY), "worktree", "add", "--detach", str(worktree), commit],
                       capture_output=True, check=True)  # fmt: skip
        try:
            yield commit, worktree
        finally:
            subprocess.run(["git", "-C", str(REPOSITORY), "worktree", "remove", "--force", str(worktree)],
                           capture_output=True, check=False)  # fmt: skip
