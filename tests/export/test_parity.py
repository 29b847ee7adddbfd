"""Tier 2, torch vs ORT: per graph at several (N, M) with N != M, NumPy vs torch DDIM step, and a full loop."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")

from export.export_onnx import export  # noqa: E402
from export.graphs import BACKBONE_INPUTS, DENOISER_INPUTS, BackboneGraph, DenoiserGraph, example_inputs  # noqa: E402
from models.config import tiny_config  # noqa: E402
from models.diffusion import ddim_step as torch_ddim_step  # noqa: E402
from models.model import DiffReg  # noqa: E402
from models.schedule import alpha_bar_schedule  # noqa: E402
from service.pipeline.ddim import DdimSchedule, ddim_step  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[DiffReg, Path]:
    torch.manual_seed(3)
    cfg = tiny_config()
    model = DiffReg(cfg).eval()
    out = tmp_path_factory.mktemp("tiny") / "art"
    export(model, cfg, out, "test")
    return model, out


@pytest.mark.parametrize("n,m", [(5, 9), (64, 40), (211, 300)])
def test_backbone_parity(tiny, n, m):
    model, out = tiny
    sess = ort.InferenceSession(str(out / "backbone.onnx"), providers=["CPUExecutionProvider"])
    args = example_inputs(model, n, m, tiny_config().preprocess.patch_k, seed=n + m)[0]
    with torch.no_grad():
        want = BackboneGraph(model)(*args)
    got = sess.run(None, dict(zip(BACKBONE_INPUTS, (a.numpy() for a in args))))
    for w, g in zip(want, got):
        diff = np.abs(w.numpy() - g).max()
        assert g.shape == tuple(w.shape)
        np.testing.assert_allclose(g, w.numpy(), rtol=1e-4, atol=1e-5, err_msg=f"max abs diff {diff:.3g} at ({n},{m})")


@pytest.mark.parametrize("n,m", [(5, 9), (64, 40), (211, 300)])
def test_denoiser_parity(tiny, n, m):
    model, out = tiny
    sess = ort.InferenceSession(str(out / "denoiser.onnx"), providers=["CPUExecutionProvider"])
    args = example_inputs(model, n, m, tiny_config().preprocess.patch_k, seed=n * m)[1]
    with torch.no_grad():
        want = DenoiserGraph(model)(*args)
    got = sess.run(None, dict(zip(DENOISER_INPUTS, (a.numpy() for a in args))))
    for w, g in zip(want, got):
        diff = np.abs(w.numpy() - g).max()
        # x0_pred is a Sinkhorn plan (values <= 1); the warp is a rotation + translation of O(1) metres
        np.testing.assert_allclose(g, w.numpy(), rtol=1e-4, atol=2e-5, err_msg=f"max abs diff {diff:.3g} at ({n},{m})")


def test_numpy_ddim_matches_torch_step_by_step(rng):
    cfg = tiny_config().diffusion
    ab = alpha_bar_schedule(cfg.num_train_timesteps, cfg.beta_schedule, cfg.cosine_s)
    sched = DdimSchedule.from_manifest({"alpha_bar": ab.tolist(), "timesteps": [999, 749, 499, 249, 0],
                                        "num_train_timesteps": 1000, "timestep_spacing": "linspace_int_descending"})
    x = rng.normal(size=(7, 5))
    for i in range(sched.num_steps):
        x0 = rng.uniform(0, 1, (7, 5))
        t, tp = int(sched.timesteps[i]), int(sched.timesteps[i + 1])
        want = torch_ddim_step(ab, t, tp, torch.from_numpy(x), torch.from_numpy(x0)).numpy()
        got = ddim_step(sched, i, x, x0)
        np.testing.assert_allclose(got, want, atol=1e-12)
        x = got


def test_full_loop_torch_vs_service_same_pose(tiny):
    """torch model + torch DDIM + NumPy RANSAC vs ORT + NumPy DDIM + RANSAC on the same pair: same pose."""
    from models.data.dataset import TrainPair
    from models.train import register_pair
    from service.pipeline import RegistrationPipeline
    from service.pipeline.preprocess import mutual_nn_matches, prepare_cloud
    from tests.golden.make_cases import golden_clouds

    model, out = tiny
    cfg = tiny_config()
    src, ref = golden_clouds()
    pre = cfg.to_dict()["preprocess"]
    s, r = prepare_cloud(src - src.mean(0), pre), prepare_cloud(ref - ref.mean(0), pre)
    pair = TrainPair(s, r, np.eye(4), mutual_nn_matches(s.points_c, r.points_c, 0.05), 1.0)
    t_torch = register_pair(model, pair, cfg, num_steps=4, seed=0)
    pipe = RegistrationPipeline.load(out, threads=1)
    res = pipe.register(src, ref, num_steps=4, seed=0, refine=False)
    # the service returns the transform in the original frames; map the torch one (centred frames) there
    c_s, c_r = np.eye(4), np.eye(4)
    c_s[:3, 3], c_r[:3, 3] = -src.mean(0), ref.mean(0)
    t_torch_orig = c_r @ t_torch @ c_s
    from service.pipeline.pose import rotation_error_deg
    assert rotation_error_deg(res.transformation[:3, :3], t_torch_orig[:3, :3]) < 0.05
    assert np.linalg.norm(res.transformation[:3, 3] - t_torch_orig[:3, 3]) < 1e-4 * 1.5
