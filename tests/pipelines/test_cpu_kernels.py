"""The kernel pin of the command (pipelines.cpu_kernels): set before the libraries load, user settings kept."""

import os
import subprocess
import sys

import pytest

from pipelines.cpu_kernels import PINNED_KERNELS, _has_avx2, pin_cpu_kernels

x86_avx2 = pytest.mark.skipif(
    not (sys.platform == "linux" and os.uname().machine == "x86_64" and _has_avx2()),
    reason="the pin applies to x86-64 Linux machines with AVX2 and FMA",
)


@x86_avx2
def test_the_pin_sets_what_the_user_left_unset():
    environ = {"MKL_CBWR": "COMPATIBLE"}
    pinned = pin_cpu_kernels(environ)
    assert environ["MKL_CBWR"] == "COMPATIBLE"  # the user's choice stands
    assert pinned == {name: value for name, value in PINNED_KERNELS.items() if name != "MKL_CBWR"}
    assert {name: environ[name] for name in pinned} == pinned


def test_native_kernels_on_request():
    environ = {"TLOCR_NATIVE_KERNELS": "1"}
    assert pin_cpu_kernels(environ) == {}
    assert environ == {"TLOCR_NATIVE_KERNELS": "1"}


@x86_avx2
def test_the_command_pins_before_anything_loads_numpy():
    """The `tlocr` entry point and `python -m pipelines.demo` import the package first: its pin must
    be in the environment before numpy (and with it OpenBLAS) is loaded, or it comes too late."""
    environ = {k: v for k, v in os.environ.items() if k not in PINNED_KERNELS and k != "TLOCR_NATIVE_KERNELS"}
    code = (
        "import os, sys; import pipelines;"
        "print('numpy' in sys.modules, os.environ['OPENBLAS_CORETYPE']);"
        "import numpy, threadpoolctl;"
        "print([i.get('architecture') for i in threadpoolctl.threadpool_info() if i['internal_api'] == 'openblas'][0])"
    )
    found = subprocess.run([sys.executable, "-c", code], env=environ, capture_output=True, text=True, check=True)
    assert found.stdout.split() == ["False", "Haswell", "Haswell"]
