"""Hypothesis needs IEEE subnormals: restore the default floating-point environment before each test.

Loading an onnxruntime session with ``session.set_denormal_as_zero`` (service/pipeline/graphs.py) turns on
flush-to-zero / denormals-are-zero in the loading thread, and threads started from it inherit that.  Any test
earlier in the same pytest process that loads the model on the main thread leaves it on, and hypothesis then
refuses to generate floats ("we can't represent subnormal floats right now").  The tests here run ORT in a
worker thread (see test_numerics.py) and this fixture undoes what earlier tests left behind.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

import pytest


def subnormals_flushed() -> bool:
    return sys.float_info.min / 2 == 0.0


def reset_fp_env() -> bool:
    """glibc ``fesetenv(FE_DFL_ENV)`` (FE_DFL_ENV is ``(const fenv_t *) -1``) resets MXCSR; -> success."""
    name = ctypes.util.find_library("m")
    if not name or not sys.platform.startswith("linux"):
        return False
    try:
        return ctypes.CDLL(name).fesetenv(ctypes.c_void_p(-1)) == 0 and not subnormals_flushed()
    except (OSError, AttributeError):
        return False


@pytest.fixture(autouse=True)
def default_fp_env():
    if subnormals_flushed() and not reset_fp_env():
        pytest.skip("flush-to-zero is on in this process (an onnxruntime session was loaded on this thread) "
                    "and it could not be reset; run tests/property in its own process")
    yield
