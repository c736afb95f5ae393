"""One thread for the numerics whose bits depend on the thread count (issue 17).

A BLAS picks another kernel, or splits the work otherwise, when it runs on more threads: the
float32 products of the ensemble's forward pass over a few hundred rows and the SVD of 40 or
more 721-point curves come out with other last bits on 2 threads than on 1, and torch's
reductions over more than its grain size (32768 elements) add in another order. The thread
counts default to the machine's core count, so the same seeds could give another sigma
calibration, PCA basis or early-stopping epoch, hence another model, and other Sobol indices
in every optimisation report, on another machine (tests/pipelines/test_demo_reproducible.py shows each).

Training and prediction therefore run on one thread whatever the machine and the environment
say. For these small ensembles that costs nothing: the small demo's fit took 3.7 s on one
thread and on two on an idle 2-core machine, and on a loaded one 7.4 s on one against 55.5 s
on two (threads waiting for cores that others hold).

Not fixed by a thread count: the kernels a BLAS, MKL or torch choose for the CPU they find (an
x86 without AVX2, or one with AVX-512, computes the same products with other instructions and
other last bits). Those choices are made when the libraries load, from the environment, which
the `tlocr` command pins on x86-64 before they load (pipelines.cpu_kernels).
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

__all__ = ["fixed_threads", "one_blas_thread"]

_BLAS: Any = None


@contextmanager
def fixed_threads() -> Iterator[None]:
    """Every BLAS and OpenMP pool loaded so far, and torch's intra-op pool when torch is loaded,
    at one thread inside the block; the previous counts are restored after it.

    For stages that run for seconds (a fit): it looks the loaded libraries up afresh (about a
    millisecond), so that scipy's and torch's own BLAS are held as well as numpy's.
    """
    from threadpoolctl import threadpool_limits

    torch = sys.modules.get("torch")
    previous = torch.get_num_threads() if torch is not None else None
    with threadpool_limits(limits=1):
        if torch is not None:
            torch.set_num_threads(1)
        try:
            yield
        finally:
            if torch is not None:
                torch.set_num_threads(previous)


def one_blas_thread() -> Any:
    """A context manager holding numpy's BLAS at one thread: for predictions, which must cost
    microseconds. The libraries are looked up once, on first use; numpy's BLAS, the one a
    numpy matrix product calls, is loaded with numpy, so it is always among them."""
    global _BLAS
    if _BLAS is None:
        import numpy  # noqa: F401  (loads its BLAS, should this run first)
        from threadpoolctl import ThreadpoolController

        _BLAS = ThreadpoolController().select(user_api="blas")
    return _BLAS.limit(limits=1)
