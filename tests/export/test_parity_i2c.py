"""Tier 2/3 for the image-to-cloud variant: a random tiny i2c model exported to tmp, torch vs ORT per graph at
sizes the exporter did not check (P != M, two image sizes), a short DDIM loop torch vs ORT + NumPy DDIM,
and the manifest contract."""
from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

from export.export_i2c import (BACKBONE_INPUTS, BACKBONE_OUTPUTS, DENOISER_INPUTS, DENOISER_OUTPUTS,  # noqa: E402
                               I2CBackboneGraph, I2CDenoiserGraph, backbone_inputs, denoiser_inputs, export)
from models.config import tiny_i2c_config  # noqa: E402
from models.diffusion import ddim_step as torch_ddim_step  # noqa: E402
from models.i2c import DiffRegI2C  # noqa: E402
from models.schedule import alpha_bar_schedule, inference_timesteps  # noqa: E402
from service.pipeline.ddim import DdimSchedule, ddim_step  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory):
    torch.manual_seed(3)
    cfg = tiny_i2c_config()
    model = DiffRegI2C(cfg).eval()
    out = tmp_path_factory.mktemp("tiny-i2c") / "art"
    manifest = export(model, cfg, out, "test")
    sess = {g: ort.InferenceSession(str(out / f"{g}.onnx"), providers=["CPUExecutionProvider"])
            for g in ("backbone", "denoiser")}
    return model, cfg, out, manifest, sess


def _check(ref: torch.Tensor, got: np.ndarray, what: str) -> None:
    assert got.shape == tuple(ref.shape), f"{what}: shape {got.shape} != {tuple(ref.shape)}"
    diff = float(np.abs(ref.numpy() - got).max())
    assert np.allclose(got, ref.numpy(), rtol=1e-4, atol=1e-5 * max(1.0, float(ref.abs().max()))), \
        f"{what}: max abs diff {diff:.3g}"


@pytest.mark.parametrize("size", [((64, 48), 100), ((128, 96), 75)])
def test_backbone_parity(tiny, size) -> None:
    model, cfg, _, _, sess = tiny
    (w, h), m = size
    args = backbone_inputs(cfg, w, h, m, seed=w)
    with torch.no_grad():
        ref = I2CBackboneGraph(model).eval()(*args)
    got = sess["backbone"].run(None, {k: a.numpy() for k, a in zip(BACKBONE_INPUTS, args)})
    assert got[0].shape[0] == (w // 8) * (h // 8) and got[1].shape[0] == m
    for name, r, g in zip(BACKBONE_OUTPUTS, ref, got):
        _check(r, g, f"{name} at {w}x{h}, M={m}")


@pytest.mark.parametrize("pm_t", [(48, 100, 999.0), (300, 173, 20.0), (90, 91, 0.0)])
def test_denoiser_parity(tiny, pm_t) -> None:
    model, cfg, _, _, sess = tiny
    p, m, t = pm_t
    args = denoiser_inputs(cfg, p, m, seed=p, t=t)
    with torch.no_grad():
        ref = I2CDenoiserGraph(model).eval()(*args)[0]
    got = sess["denoiser"].run(None, {k: a.numpy() for k, a in zip(DENOISER_INPUTS, args)})[0]
    _check(ref, got, f"x0_pred at (P, M) = ({p}, {m}), t = {t}")


def test_ddim_loop_torch_vs_ort(tiny) -> None:
    """Backbone once, then 4 DDIM steps: torch (model + models.diffusion) vs ORT + the service's NumPy DDIM."""
    model, cfg, _, manifest, sess = tiny
    bb = backbone_inputs(cfg, 96, 72, 150, seed=7)
    feeds = {k: a.numpy() for k, a in zip(BACKBONE_INPUTS, bb)}
    img_o, cloud_o = sess["backbone"].run(None, feeds)
    ab = alpha_bar_schedule(cfg.diffusion.num_train_timesteps, cfg.diffusion.beta_schedule, cfg.diffusion.cosine_s)
    ts = inference_timesteps(cfg.diffusion.num_inference_steps, cfg.diffusion.num_train_timesteps)
    x_T = np.random.default_rng(0).standard_normal((len(img_o), len(cloud_o))).astype(np.float32)
    with torch.no_grad():
        fi, fc = model.backbone(*bb)
        x = torch.from_numpy(x_T).double()
        for t, tp in zip(ts[:-1], ts[1:]):
            x0_t = model.denoiser(x.float(), torch.tensor([float(t)]), fi, fc, bb[1], bb[4])
            x = torch_ddim_step(ab, int(t), int(tp), x, x0_t.double())
    sched = DdimSchedule.from_manifest(manifest["schedule"])
    x_o = x_T.astype(np.float64)
    for i, t in enumerate(sched.timesteps[:-1]):
        x0_o = sess["denoiser"].run(None, {"x_t": x_o.astype(np.float32), "t": np.array([t], np.float32),
                                           "img_feats": img_o, "cloud_feats": cloud_o, "img_pixels": feeds["img_pixels"],
                                           "cloud_points_c": feeds["cloud_points_c"]})[0]
        x_o = ddim_step(sched, i, x_o, x0_o.astype(np.float64))
    diff = float(np.abs(x0_o - x0_t.numpy()).max())
    assert diff < 1e-4, f"final x0_pred differs by {diff:.3g}"


def test_manifest_contract(tiny) -> None:
    _, cfg, out, manifest, _ = tiny
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk["variant"] == "i2c" and on_disk["format_version"] == 1
    assert on_disk["config"] == cfg.to_dict()
    ab = alpha_bar_schedule(cfg.diffusion.num_train_timesteps, cfg.diffusion.beta_schedule, cfg.diffusion.cosine_s)
    np.testing.assert_array_equal(np.asarray(on_disk["schedule"]["alpha_bar"]), ab)
    assert on_disk["schedule"]["timesteps"] == inference_timesteps(cfg.diffusion.num_inference_steps).tolist()
    for g, ins, outs in (("backbone", BACKBONE_INPUTS, BACKBONE_OUTPUTS), ("denoiser", DENOISER_INPUTS, DENOISER_OUTPUTS)):
        entry = on_disk["graphs"][g]
        assert [i["name"] for i in entry["inputs"]] == list(ins)
        assert [o["name"] for o in entry["outputs"]] == list(outs)
        m = onnx.load(str(out / entry["file"]))
        meta = {p.key: p.value for p in m.metadata_props}
        assert json.loads(meta["diffreg.config"]) == on_disk["config"] and meta["diffreg.graph"] == g
        dims = {i["name"]: i["shape"] for i in entry["inputs"] + entry["outputs"]}
        if g == "backbone":
            assert dims["image"] == [1, 3, "height", "width"] and dims["img_pixels"][0] == "num_patches"
            assert dims["img_feats"][0] == "num_patches" and dims["cloud_feats"][0] == "num_cloud"
        else:
            assert dims["x_t"][:2] == ["num_patches", "num_cloud"] and dims["x0_pred"] == ["num_patches", "num_cloud"]
