"""The same numerical kernels on every x86-64 machine, pinned before numpy, OpenBLAS and torch load.

OpenBLAS, numpy's SIMD loops, MKL and torch choose their kernels for the CPU they find when they
load, so a machine with AVX-512 (or without AVX2) computes the same products, SVDs and
exponentials with other instructions and other last bits. The solver's step-size control and the
surrogate's training amplify such bits: on the small demo, other OpenBLAS, torch and MKL kernels
on this machine moved the default design's FMEP by 6e-11, the demo designs' by up to 2e-5 and the
best verified design from 4758.64 Pa to 4462.33 Pa (issue 17). Thread counts are fixed where the
work runs (hifi_solver.dynamics.cycle, surrogate.threads); the kernel choice can only be made here, in the
environment, before the libraries load.

On x86-64 machines with AVX2 the `tlocr` command and the demo therefore pin every library to the
AVX2 (Haswell) kernels, the ones they pick by themselves on such a machine without AVX-512. The
variables reach the solver's worker processes, which inherit the environment. A variable the
user has set is kept, and ``TLOCR_NATIVE_KERNELS=1`` keeps every library's own choice. Not
covered: other architectures (arm64 computes with its own kernels), code compiled by numba for
the host CPU (plain IEEE arithmetic without fused or reordered operations, so the same on every
x86-64 with FMA), and programs that import hifi_solver without the command.
"""

from __future__ import annotations

import os
import platform
import sys
from collections.abc import MutableMapping
from pathlib import Path

__all__ = ["PINNED_KERNELS", "pin_cpu_kernels"]

PINNED_KERNELS = {
    "OPENBLAS_CORETYPE": "Haswell",
    "MKL_CBWR": "AVX2",
    "ATEN_CPU_CAPABILITY": "avx2",
    # numpy's dispatchable AVX-512 groups (numpy >= 2.4 names); disabling one the CPU lacks is a no-op
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR",
}


def _has_avx2(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    try:
        flags = next(line for line in cpuinfo.read_text().splitlines() if line.startswith("flags"))
    except (OSError, StopIteration):
        return False
    return {"avx2", "fma"} <= set(flags.split(":", 1)[1].split())


def pin_cpu_kernels(environ: MutableMapping[str, str] = os.environ) -> dict[str, str]:
    """Set the variables of PINNED_KERNELS the user has not set; returns those it set.

    Nothing on other architectures, without AVX2 and FMA, or with TLOCR_NATIVE_KERNELS set.
    Libraries already loaded keep their kernels; the processes started afterwards get the pin.
    """
    if environ.get("TLOCR_NATIVE_KERNELS") or platform.machine().lower() not in ("x86_64", "amd64"):
        return {}
    if sys.platform != "linux" or not _has_avx2():
        return {}
    pinned = {name: value for name, value in PINNED_KERNELS.items() if name not in environ}
    environ.update(pinned)
    return pinned
