"""The colour variant of the image-to-cloud model (``fusion.cloud_color``): a warm start from a colour-blind
checkpoint starts as that model, the exported backbone takes ``cloud_patch_colors`` and matches torch, and the
service feeds the colours of a coloured PLY (and refuses, with a 422, a cloud without them)."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")

from export.export_i2c import (BACKBONE_OUTPUTS, COLOR_INPUT, I2CColorBackboneGraph, backbone_input_names,  # noqa: E402
                               backbone_inputs, export)
from models.config import tiny_i2c_config  # noqa: E402
from models.i2c import DiffRegI2C  # noqa: E402
from models.train_i2c import init_weights  # noqa: E402
from tests.conftest import GOLDEN, make_client  # noqa: E402
from tests.service.test_cloud_colors import ply  # noqa: E402


def color_config():
    cfg = tiny_i2c_config()
    return dataclasses.replace(cfg, fusion=dataclasses.replace(cfg.fusion, cloud_color=True), version="0.0.1",
                               pose=dataclasses.replace(cfg.pose, min_confidence=0.0))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory):
    torch.manual_seed(5)
    cfg = color_config()
    model = DiffRegI2C(cfg).eval()
    with torch.no_grad():                       # the colour head starts at zero: give it weights, so colours count
        for p in model.backbone.color.head[-1].parameters():
            p.normal_(0.0, 0.5)
    out = tmp_path_factory.mktemp("tiny-i2c-color") / "art"
    manifest = export(model, cfg, out, "test")
    return model, cfg, out, manifest


def test_colour_inputs_change_the_cloud_features(tiny) -> None:
    model, cfg, _, _ = tiny
    args = backbone_inputs(cfg, 64, 48, 40, seed=1)
    with torch.no_grad():
        a = model.backbone(*args)[1]
        b = model.backbone(*args[:-1], torch.rand_like(args[-1]))[1]
    assert float((a - b).abs().max()) > 1e-3
    with pytest.raises(ValueError, match="needs cloud_colors"):
        model.backbone(*args[:-1])


def test_warm_start_from_a_colour_blind_checkpoint_starts_as_it(tmp_path) -> None:
    torch.manual_seed(0)
    blind_cfg = tiny_i2c_config()
    blind = DiffRegI2C(blind_cfg).eval()
    ck = tmp_path / "blind.pt"
    torch.save({"model": blind.state_dict(), "config": blind_cfg.to_dict(), "step": 1}, ck)
    colour = DiffRegI2C(color_config())
    assert "colour encoder fresh" in init_weights(colour, ck)
    colour.eval()
    cfg = color_config()
    args = backbone_inputs(cfg, 64, 48, 40, seed=2)
    with torch.no_grad():
        ref, got = blind.backbone(*args[:-1]), colour.backbone(*args)
    for r, g in zip(ref, got):
        torch.testing.assert_close(g, r)
    # the other way round is refused: a colour checkpoint has weights a colour-blind model has no place for
    torch.save({"model": colour.state_dict(), "config": cfg.to_dict(), "step": 1}, tmp_path / "colour.pt")
    with pytest.raises(SystemExit, match="do not fit"):
        init_weights(DiffRegI2C(blind_cfg), tmp_path / "colour.pt")


@pytest.mark.parametrize("size", [((64, 48), 100), ((128, 96), 75)])
def test_backbone_parity_with_colours(tiny, size) -> None:
    model, cfg, out, manifest = tiny
    names = backbone_input_names(cfg)
    assert names[-1] == COLOR_INPUT and [i["name"] for i in manifest["graphs"]["backbone"]["inputs"]] == list(names)
    (w, h), m = size
    args = backbone_inputs(cfg, w, h, m, seed=w)
    sess = ort.InferenceSession(str(out / "backbone.onnx"), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        ref = I2CColorBackboneGraph(model).eval()(*args)
    got = sess.run(None, {k: a.numpy() for k, a in zip(names, args)})
    for name, r, g in zip(BACKBONE_OUTPUTS, ref, got):
        np.testing.assert_allclose(g, r.numpy(), rtol=1e-4, atol=1e-4, err_msg=f"{name} at {w}x{h}, M={m}")


@pytest.fixture(scope="module")
def client(tiny):
    yield from make_client(GOLDEN, min_points=10, ort_threads=1, i2c_model_dir=tiny[2], depth_model_dir="none")


@pytest.fixture(scope="module")
def sample():
    from models.data.rgbd import TEST_SEEDS, make_rgbd_sample
    return make_rgbd_sample(TEST_SEEDS[0], 160, 120)


def _post(client, s, cloud: bytes):
    from tests.service.test_image_to_cloud import png
    k = json.dumps({"fx": s.K[0, 0], "fy": s.K[1, 1], "cx": s.K[0, 2], "cy": s.K[1, 2]})
    return client.post("/register", files={"image": ("rgb.png", png(s.image)), "cloud": ("cloud.ply", cloud)},
                       data={"mode": "image_to_cloud", "intrinsics": k, "num_hypotheses": "1", "num_steps": "2"})


def test_http_colour_model_takes_a_coloured_ply(client, sample) -> None:
    r = _post(client, sample, ply(sample.cloud.astype(np.float32), sample.cloud_colors))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["route"] == "matching" and body["model"]["version"] == "0.0.1" and body["used_depth"] is False
    if body["registered"]:                     # a coloured cloud: the pose went through the photometric refinement
        p = body["photometric_refinement"]
        assert {"kept", "visible_points", "moved", "turned_deg"} <= set(p) and isinstance(p["kept"], bool)
        assert p["hypotheses_scored"] >= 1 and 1 <= p["candidates_refined"] <= 5   # the 4 best distinct + the pick
        assert -1 <= p["chosen_rank"] < p["candidates_refined"] and isinstance(p["changed_hypothesis"], bool)
        assert p["search_rounds"] == 2 and isinstance(p["search_improved"], bool)    # the search around it
    assert 1 <= body["num_chains"] <= 3                                  # chains stop at a repeated plan


def test_http_colour_model_refuses_a_cloud_without_colours(client, sample) -> None:
    r = _post(client, sample, ply(sample.cloud.astype(np.float32)))
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert "has none" in body["detail"] and "red, green and blue" in body["detail"] and body.get("request_id")
