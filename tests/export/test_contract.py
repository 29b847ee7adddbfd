"""Tier 3, contract: graph I/O equals the manifest, metadata equals the config, schedule equals models.schedule,
no unexpected ops, and the service never imports torch."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")

from export.graphs import BACKBONE_INPUTS, BACKBONE_OUTPUTS, DENOISER_INPUTS, DENOISER_OUTPUTS  # noqa: E402
from models.config import DiffRegConfig  # noqa: E402
from models.schedule import alpha_bar_schedule, inference_timesteps  # noqa: E402
from service.pipeline import ddim  # noqa: E402
from tests.conftest import ROOT, TRAINED, TRAINED_NONRIGID  # noqa: E402

ALLOWED_OPS = {"MatMul", "Gemm", "Add", "Sub", "Mul", "Div", "Relu", "Sigmoid", "Exp", "Log", "Sqrt", "Pow", "Neg",
               "Abs", "ReduceMax", "ReduceMean", "ReduceSum", "ReduceMin", "ReduceLogSumExp", "Softmax", "Concat",
               "Reshape", "Transpose", "Unsqueeze", "Squeeze", "Gather", "Slice", "Shape", "Constant", "ConstantOfShape",
               "Expand", "Cast", "Cos", "Sin", "ArgMax", "LayerNormalization", "Max", "Min", "Clip", "Where", "Equal",
               "Flatten", "Range", "Split", "Identity", "Tile", "Less", "Greater", "Not", "ReduceL2", "GatherElements",
               "Mod", "Floor", "Sum", "Trilu", "EyeLike", "Einsum", "Erf", "Tanh", "Softplus", "Sign", "Reciprocal",
               "ScatterND", "Mish", "HardSigmoid", "GreaterOrEqual", "LessOrEqual", "And", "Or"}


def artifact_dirs() -> list:
    dirs = [ROOT / "tests" / "golden" / "tiny", ROOT / "tests" / "golden" / "tiny-nonrigid"]
    return dirs + [d for d in (TRAINED, TRAINED_NONRIGID) if (d / "manifest.json").exists()]


@pytest.fixture(params=artifact_dirs(), ids=lambda p: p.name)
def art(request):
    return request.param, json.loads((request.param / "manifest.json").read_text())


def test_graph_io_equals_manifest(art):
    d, man = art
    for name, ins, outs in (("backbone", BACKBONE_INPUTS, BACKBONE_OUTPUTS), ("denoiser", DENOISER_INPUTS, DENOISER_OUTPUTS)):
        m = onnx.load(str(d / man["graphs"][name]["file"]))
        assert [i.name for i in m.graph.input] == list(ins) == [i["name"] for i in man["graphs"][name]["inputs"]]
        assert [o.name for o in m.graph.output] == list(outs) == [o["name"] for o in man["graphs"][name]["outputs"]]
        dims = {i.name: [x.dim_param or x.dim_value for x in i.type.tensor_type.shape.dim] for i in m.graph.input}
        if name == "denoiser":
            assert dims["x_t"] == ["num_src", "num_ref"], dims["x_t"]
        else:
            assert dims["src_points_c"][0] == "num_src" and dims["ref_points_c"][0] == "num_ref"


def test_graph_metadata_equals_manifest_config(art):
    d, man = art
    for g in man["graphs"].values():
        meta = {p.key: p.value for p in onnx.load(str(d / g["file"])).metadata_props}
        assert json.loads(meta["diffreg.config"]) == man["config"]
        assert meta["diffreg.model_name"] == man["model_name"] and meta["diffreg.version"] == man["version"]


def test_manifest_schedule_equals_models_schedule(art):
    _, man = art
    cfg = DiffRegConfig.from_dict(man["config"]).diffusion
    ab = alpha_bar_schedule(cfg.num_train_timesteps, cfg.beta_schedule, cfg.cosine_s)
    np.testing.assert_array_equal(np.asarray(man["schedule"]["alpha_bar"]), ab)
    np.testing.assert_array_equal(man["schedule"]["timesteps"], inference_timesteps(cfg.num_inference_steps))


def test_service_timestep_rule_equals_models():
    for s in (1, 2, 3, 5, 10, 20, 33, 100):
        np.testing.assert_array_equal(ddim.inference_timesteps(s, 1000), inference_timesteps(s, 1000))


def _restricted(full: dict, like: dict) -> dict:
    """``full`` with only the keys ``like`` has (recursively)."""
    return {k: _restricted(full[k], v) if isinstance(v, dict) else full[k] for k, v in like.items()}


def test_config_round_trip(art):
    """Every key a manifest holds survives from_dict/to_dict; keys added to the config since that export
    (e.g. matching.noise, flow) take their defaults, which are what that model was trained with."""
    _, man = art
    full = DiffRegConfig.from_dict(json.loads(json.dumps(man["config"]))).to_dict()
    assert _restricted(full, man["config"]) == man["config"]
    assert DiffRegConfig.from_dict(full).to_dict() == full
    if "noise" not in man["config"]["matching"]:
        assert full["matching"]["noise"] == "rigid" and man["variant"] == "pc2pc"
    with pytest.raises(ValueError):
        DiffRegConfig.from_dict({**man["config"], "surprise": 1})


def test_only_expected_ops(art):
    d, man = art
    for g in man["graphs"].values():
        ops = {n.op_type for n in onnx.load(str(d / g["file"])).graph.node}
        assert ops <= ALLOWED_OPS, f"{g['file']}: unexpected ops {sorted(ops - ALLOWED_OPS)}"


def test_service_never_imports_torch():
    code = "import service.main, service.pipeline, service.routes, sys; assert 'torch' not in sys.modules; " \
           "assert not any(m.startswith('models') for m in sys.modules)"
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)
