"""The integer codes by which the compiled kernels (:mod:`hifi_solver._kernels`) know the
cavitation models (the ``kernel_code`` of each model of :mod:`hifi_solver.film.cavitation`).

Plain constants in a module of their own, so that the models' registry imports no compiler (the
case reads it, and `tlocr case validate` stays fast) and the kernels import no registry. numba
freezes them into the machine code: this file is one of ``_numba_cache.COMPILED_SOURCES``.
"""

HAGGSTROM, LCP, HALF_SOMMERFELD = 0, 1, 2
