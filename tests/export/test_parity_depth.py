"""Tier 2/3 for the monocular depth graph: a random tiny net exported to tmp, torch vs ORT at image sizes the
exporter did not check, the service wrapper (resize + rays) vs torch on the same input, the manifest contract,
and the committed golden graph against a re-export from its seed."""
from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

from export.export_depth import INPUTS, OUTPUTS, PARITY_SIZES, EXPORT_SIZE, example_inputs, export  # noqa: E402
from models.config import tiny_depth_config  # noqa: E402
from models.depth import MonoDepthNet, ray_grid as torch_rays  # noqa: E402
from service.pipeline.images import Intrinsics  # noqa: E402
from service.pipeline.mono_depth import MonoDepthModel, ray_grid  # noqa: E402
from tests.conftest import GOLDEN_DEPTH  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory):
    torch.manual_seed(5)
    cfg = tiny_depth_config()
    model = MonoDepthNet(cfg).eval()
    torch.nn.init.normal_(model.head.weight, std=0.3)                  # non-constant output
    with torch.no_grad():                                               # BatchNorm statistics that are not 0 / 1
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
    out = tmp_path_factory.mktemp("tiny-depth") / "art"
    manifest = export(model, cfg, out, "test")
    return model, cfg, out, manifest


@pytest.mark.parametrize("size", [(48, 40), (200, 152), (64, 96)])
def test_depth_parity_at_unseen_sizes(tiny, size) -> None:
    model, _, out, _ = tiny
    assert size not in PARITY_SIZES and size != EXPORT_SIZE
    sess = ort.InferenceSession(str(out / "depth.onnx"), providers=["CPUExecutionProvider"])
    args = example_inputs(*size, seed=size[0])
    with torch.no_grad():
        ref = model(*args).numpy()
    got = sess.run(None, {k: a.numpy() for k, a in zip(INPUTS, args)})[0]
    assert got.shape == ref.shape == (1, 1, size[1], size[0])
    assert float(ref.std()) > 1e-3                                      # the check is not on a constant
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-5 * max(1.0, float(np.abs(ref).max())))


def test_service_wrapper_matches_torch(tiny) -> None:
    model, cfg, out, _ = tiny
    m = MonoDepthModel.load(out, threads=1)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (cfg.height, cfg.width, 3), dtype=np.uint8)     # at the training size: no resize
    k = Intrinsics(150.0, 140.0, 79.5, 59.0)
    depth, ks, _ = m.predict(img, k)
    assert ks == k
    np.testing.assert_allclose(ray_grid(cfg.width, cfg.height, k),
                               torch_rays(cfg.width, cfg.height, k.fx, k.fy, k.cx, k.cy).numpy(), atol=1e-7)
    with torch.no_grad():
        ref = model(torch.from_numpy(img.astype(np.float32) / 255.0).permute(2, 0, 1)[None],
                    torch_rays(cfg.width, cfg.height, k.fx, k.fy, k.cx, k.cy))[0, 0].numpy()
    np.testing.assert_allclose(depth, np.clip(ref, cfg.min_depth, cfg.max_depth), rtol=1e-4, atol=1e-5)


def test_manifest_contract(tiny) -> None:
    _, cfg, out, manifest = tiny
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk == manifest and on_disk["variant"] == "mono_depth" and on_disk["config"] == cfg.to_dict()
    entry = on_disk["graphs"]["depth"]
    assert [i["name"] for i in entry["inputs"]] == list(INPUTS) and [o["name"] for o in entry["outputs"]] == list(OUTPUTS)
    dims = {i["name"]: i["shape"] for i in entry["inputs"] + entry["outputs"]}
    assert dims == {"image": [1, 3, "height", "width"], "rays": [1, 2, "height", "width"],
                    "depth": [1, 1, "height", "width"]}
    meta = {p.key: p.value for p in onnx.load(str(out / "depth.onnx")).metadata_props}
    assert json.loads(meta["diffreg.config"]) == cfg.to_dict() and meta["diffreg.graph"] == "depth"


def test_golden_depth_graph_is_the_seeded_tiny_export(tmp_path) -> None:
    """tests/golden/tiny-depth = `python export/export_depth.py --tiny-random`: same weights, same outputs."""
    from export.export_depth import main
    main(["--tiny-random", "--out", str(tmp_path / "d")])
    args = example_inputs(96, 72, seed=1)
    outs = [ort.InferenceSession(str(d / "depth.onnx"), providers=["CPUExecutionProvider"])
            .run(None, {k: a.numpy() for k, a in zip(INPUTS, args)})[0] for d in (GOLDEN_DEPTH, tmp_path / "d")]
    np.testing.assert_allclose(outs[0], outs[1], rtol=1e-6, atol=1e-6)


def test_parity_check_refuses_a_graph_that_disagrees(tiny) -> None:
    """export_onnx.parity_check (shared by every exporter) raises on other numbers and on other shapes."""
    import copy

    from export.export_depth import DepthGraph
    from export.export_onnx import parity_check
    model, _, out, _ = tiny
    other = copy.deepcopy(model)
    with torch.no_grad():
        other.head.bias += 0.1
    cases = [("96x72", example_inputs(96, 72, seed=1))]
    assert parity_check(DepthGraph(model), out / "depth.onnx", cases, INPUTS) < 1e-4
    with pytest.raises(RuntimeError, match="mismatch at 96x72"):
        parity_check(DepthGraph(other), out / "depth.onnx", cases, INPUTS)

    class Cropped(torch.nn.Module):
        def forward(self, image, rays):
            return (DepthGraph(model)(image, rays)[0][..., :-8],)
    with pytest.raises(RuntimeError, match="shape"):
        parity_check(Cropped(), out / "depth.onnx", cases, INPUTS)
