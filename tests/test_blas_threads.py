"""The service's processes run BLAS single-threaded unless told otherwise (app/__init__.py)."""

from __future__ import annotations

import ctypes
import glob
import os
import subprocess
import sys
from pathlib import Path

import numpy

_LIBRARIES = sorted(glob.glob(str(Path(numpy.__file__).parent.parent / "numpy.libs" / "libscipy_openblas*.so")))

PROBE = f"""
import ctypes, sys
import app  # first, as the hordewatch entry point does
import numpy
library = ctypes.CDLL({_LIBRARIES[0] if _LIBRARIES else ''!r})
print(library.scipy_openblas_get_num_threads64_())
"""


def blas_threads(env: dict[str, str]) -> int:
    result = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=60,
                            env={**{k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}, **env},
                            cwd=Path(__file__).parent.parent)
    assert result.returncode == 0, result.stderr
    return int(result.stdout.strip())


def test_openblas_is_found():
    # numpy's wheels bundle OpenBLAS here; if a build moves it, this test says so rather than skip.
    assert _LIBRARIES, f"no libscipy_openblas in {Path(numpy.__file__).parent.parent / 'numpy.libs'}"


def test_the_service_runs_blas_on_one_thread():
    assert blas_threads({}) == 1


def test_an_operator_s_own_setting_is_kept():
    assert blas_threads({"OPENBLAS_NUM_THREADS": "2"}) == 2
