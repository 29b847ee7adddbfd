"""OrtGraph: one onnxruntime session whose I/O is checked against the manifest at load time."""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

from service.errors import ModelContractError

_ORT_TO_NP = {"tensor(float)": "float32", "tensor(double)": "float64", "tensor(int64)": "int64",
              "tensor(int32)": "int32", "tensor(bool)": "bool"}


class OrtGraph:
    """A loaded graph: ``run(**inputs)`` -> dict of outputs; inputs are cast to the declared dtypes."""

    def __init__(self, path: str, spec: Mapping[str, Any], threads: int, name: str) -> None:
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        so.add_session_config_entry("session.set_denormal_as_zero", "1")  # tiny Sinkhorn mass: denormals are slow
        try:
            self.session = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        except Exception as e:  # a corrupt file: never become ready
            raise ModelContractError(f"{name}: onnxruntime cannot load {path}: {e}") from e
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
        return dict(zip(self.output_names, self.session.run(None, feed)))
