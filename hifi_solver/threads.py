"""One BLAS/OpenMP thread for a block of solver work, cheaply (docs/model.md 5).

A solve's bits must not depend on where it ran: the section model's dense products and
eigenvectors, and the tables' least squares, round differently on more threads. threadpoolctl's
``threadpool_limits`` looks up the loaded libraries on every call (1 to 2.5 ms, several times a
design); :func:`one_thread` looks them up once per process and then costs about 20 us.
"""

from __future__ import annotations

import functools
from typing import Any

__all__ = ["one_thread"]


@functools.cache
def _controller() -> Any:
    # numpy's and scipy's BLAS (and their OpenMP) are all the solver calls; both are loaded here,
    # before the libraries are listed, so a later first use of scipy is held too.
    import scipy.linalg
    import scipy.sparse.linalg  # noqa: F401
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


def one_thread() -> Any:
    """A context manager holding numpy's and scipy's BLAS and OpenMP pools to one thread inside
    the block (the previous counts restored after it)."""
    return _controller().limit(limits=1)
