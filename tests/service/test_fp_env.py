"""Loading and running the ONNX graphs must not leave denormals flushed for the rest of the process.

onnxruntime's session.set_denormal_as_zero (which OrtGraph uses: denormal Sinkhorn mass is slow) sets
flush-to-zero / denormals-are-zero on the thread that creates the session; left there, every later NumPy /
SciPy call in that thread and in the threads it starts ran with denormals flushed, and scipy's cKDTree
crashed (SIGSEGV) building a tree on a real 3DMatch cloud."""
from __future__ import annotations

import ctypes
import platform
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from service.pipeline import RegistrationPipeline
from service.pipeline.graphs import fp_controls, fp_env
from service.settings import DEFAULT_MODEL_DIR

TINY = 5e-324                                  # the smallest float64 denormal


def denormals_survive() -> bool:
    return bool((np.array([TINY]) * 1.0)[0] != 0.0)


def test_loading_and_registering_leave_the_callers_floating_point_environment_alone():
    assert denormals_survive()
    before = fp_env()
    pipe = RegistrationPipeline.load(DEFAULT_MODEL_DIR, threads=2)
    assert denormals_survive(), "loading the graphs flushed denormals in the calling thread"
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 2, (4000, 3))
    pipe.register(pts, pts + 0.01, num_hypotheses=2, escalate_to=None)
    assert denormals_survive(), "a request flushed denormals in the calling thread"
    if before is not None:
        assert fp_controls(fp_env()) == fp_controls(before)     # rounding, masks, flush-to-zero, DAZ
    seen: list[bool] = []
    t = threading.Thread(target=lambda: seen.append(denormals_survive()))    # threads inherit the environment
    t.start()
    t.join()
    assert seen == [True]


def test_fp_controls_see_flush_to_zero_and_rounding_but_not_instruction_pointers():
    """The comparison above must still catch what matters (FTZ / DAZ, rounding) and ignore what does not (the
    x87 instruction pointer, sticky exception flags), or it is either blind or flaky."""
    env = fp_env()
    if env is None or platform.machine().lower() not in ("x86_64", "amd64"):
        pytest.skip("the byte layout checked here is glibc's x86-64 fenv_t")
    raw = bytearray(env.raw)

    def with_(offset: int, value: int, size: int) -> ctypes.Array[ctypes.c_char]:
        b = bytearray(raw)
        b[offset:offset + size] = value.to_bytes(size, "little")
        return ctypes.create_string_buffer(bytes(b), len(b))

    mxcsr = int.from_bytes(raw[28:32], "little")
    assert fp_controls(with_(12, 0xDEADBEEF, 4)) == fp_controls(env)             # x87 FIP
    assert fp_controls(with_(28, mxcsr | 0x3F, 4)) == fp_controls(env)           # sticky flags
    assert fp_controls(with_(28, mxcsr ^ 0x8040, 4)) != fp_controls(env)         # FTZ and DAZ
    assert fp_controls(with_(28, mxcsr ^ 0x6000, 4)) != fp_controls(env)         # rounding
    assert fp_controls(with_(0, int.from_bytes(raw[0:2], "little") ^ 0x0C00, 2)) != fp_controls(env)  # x87 rounding


def test_the_graphs_still_run_with_denormals_flushed():
    """In a fresh process (onnxruntime sets the flag once, for its first session): the environment the
    graphs run under flushes denormals, the caller's does not."""
    if fp_env() is None:
        pytest.skip("no fegetenv in this libm: the graphs run without flushing")
    code = (
        "import numpy as np\n"
        "from service.pipeline import RegistrationPipeline\n"
        "from service.pipeline import graphs\n"
        "from service.settings import DEFAULT_MODEL_DIR\n"
        "RegistrationPipeline.load(DEFAULT_MODEL_DIR, threads=1)\n"
        "tiny = lambda: bool((np.array([5e-324]) * 1.0)[0] != 0.0)\n"
        "assert tiny(), 'caller flushed'\n"
        "caller = graphs.fp_env()\n"
        "graphs.set_fp_env(graphs._FLUSH_ENV[0])\n"
        "flushed = not tiny()\n"
        "graphs.set_fp_env(caller)\n"
        "assert flushed and tiny(), 'graph environment does not flush'\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       cwd=Path(__file__).resolve().parents[2])
    assert r.returncode == 0, r.stderr[-2000:]
