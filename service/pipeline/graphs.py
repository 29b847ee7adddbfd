"""OrtGraph: one onnxruntime session whose I/O is checked against the manifest at load time."""
from __future__ import annotations

import ctypes
import ctypes.util
import platform
from typing import Any, Mapping

import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

from service.errors import ModelContractError


def _libm() -> Any:
    try:
        lib = ctypes.CDLL(ctypes.util.find_library("m") or "libm.so.6")
    except OSError:
        return None
    return lib if hasattr(lib, "fegetenv") and hasattr(lib, "fesetenv") else None


_LIBM = _libm()


def fp_env() -> ctypes.Array[ctypes.c_char] | None:
    """The calling thread's floating-point environment (C fenv_t, which holds the SSE flush-to-zero and
    denormals-are-zero bits), or None where libm's fegetenv is not available."""
    if _LIBM is None:
        return None
    buf = ctypes.create_string_buffer(64)                 # >= sizeof(fenv_t) on every ABI we know
    return buf if _LIBM.fegetenv(buf) == 0 else None


def fp_controls(env: ctypes.Array[ctypes.c_char]) -> bytes:
    """The part of a saved environment that changes how arithmetic is done: on x86-64 (glibc's fenv_t) the x87
    control word (bytes 0-1) and MXCSR (bytes 28-31) without its six sticky exception flags; on aarch64 the
    FPCR (bytes 0-3). The rest of fenv_t is state, not settings: the exception flags any operation may raise,
    and on x86-64 the x87 last-instruction and operand pointers (bytes 12-27), which change whenever x87 code
    runs (a test comparing whole buffers failed once on byte 12 alone). Elsewhere: the whole buffer."""
    raw = env.raw
    machine = platform.machine().lower()
    if machine in ("x86_64", "amd64") and len(raw) >= 32:
        mxcsr = int.from_bytes(raw[28:32], "little") & ~0x3F
        return raw[0:2] + mxcsr.to_bytes(4, "little")
    if machine in ("aarch64", "arm64") and len(raw) >= 4:
        return raw[0:4]
    return raw


def set_fp_env(env: ctypes.Array[ctypes.c_char] | None) -> None:
    if env is not None and _LIBM is not None:
        _LIBM.fesetenv(env)


# onnxruntime applies set_denormal_as_zero to the creating thread once per process (for the first session
# only), so the flushing environment is captured from whichever OrtGraph is created first and shared. Were the
# process's first session created elsewhere without the option, nothing is captured and the graphs run without
# flushing: slower, never wrong.
_FLUSH_ENV: list[ctypes.Array[ctypes.c_char] | None] = [None]

_ORT_TO_NP = {"tensor(float)": "float32", "tensor(double)": "float64", "tensor(int64)": "int64",
              "tensor(int32)": "int32", "tensor(bool)": "bool"}


class OrtGraph:
    """A loaded graph: ``run(**inputs)`` -> dict of outputs; inputs are cast to the declared dtypes.

    Denormal floats are flushed inside the graphs (a trained model's Sinkhorn plans are full of tiny
    probabilities; with denormals the two graphs took about 3x as long on the real 3DMatch pairs), but only
    there: onnxruntime's ``session.set_denormal_as_zero`` also sets flush-to-zero / denormals-are-zero on the
    thread that creates the session, and threads inherit it, so every NumPy and SciPy call after loading would
    run with denormals flushed. That is wrong arithmetic for the rest of the process, and scipy's cKDTree
    crashed (a stack overflow, SIGSEGV) building a tree on a real 3DMatch cloud under it. So the creating
    thread's floating-point environment is put back after loading, and each ``run`` switches to the flushing
    one only for the call."""

    def __init__(self, path: str, spec: Mapping[str, Any], threads: int, name: str) -> None:
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        so.add_session_config_entry("session.set_denormal_as_zero", "1")  # tiny Sinkhorn mass: denormals are slow
        caller_env = fp_env()
        try:
            self.session = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        except Exception as e:  # a corrupt file: never become ready
            raise ModelContractError(f"{name}: onnxruntime cannot load {path}: {e}") from e
        finally:
            after = fp_env()
            if caller_env is not None and after is not None and fp_controls(after) != fp_controls(caller_env):
                _FLUSH_ENV[0] = after                    # what onnxruntime set: denormals flushed
            set_fp_env(caller_env)
        self.name = name
        self._dtypes: dict[str, np.dtype[Any]] = {}
        for kind, got in (("inputs", self.session.get_inputs()), ("outputs", self.session.get_outputs())):
            want = spec[kind]
            got_l = [(v.name, _ORT_TO_NP.get(v.type, v.type)) for v in got]
            want_l = [(v["name"], v["dtype"]) for v in want]
            if got_l != want_l:
                raise ModelContractError(f"{name} {kind}: manifest declares {want_l}, graph has {got_l}")
            if kind == "inputs":
                self._dtypes = {n: np.dtype(d) for n, d in got_l}
        self.output_names = [v.name for v in self.session.get_outputs()]
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)

    def dtype(self, name: str) -> np.dtype[Any]:
        return self._dtypes[name]

    def run(self, **inputs: NDArray[Any]) -> dict[str, NDArray[Any]]:
        feed = {k: np.ascontiguousarray(v, dtype=self._dtypes[k]) for k, v in inputs.items()}
        caller_env = fp_env()
        set_fp_env(_FLUSH_ENV[0])
        try:
            out = self.session.run(None, feed)
        finally:
            set_fp_env(caller_env)
        return dict(zip(self.output_names, out))
