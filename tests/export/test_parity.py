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
        want = BackboneGraph(model).eval()(*args)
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
        want = DenoiserGraph(model).eval()(*args)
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
    """torch model + torch DDIM vs ORT + NumPy DDIM from the same x_T: same final plan, same correspondences,
    same RANSAC pose (the RANSAC is the service's NumPy code on both sides)."""
    from models.train import backbone_args, pair_tensors
    from models.data.dataset import TrainPair
    from models.schedule import inference_timesteps
    from service.pipeline import RegistrationPipeline, backbone_feed
    from service.pipeline.ddim import DdimSchedule, rigid_noise
    from service.pipeline.pose import extract_correspondences, ransac_rigid
    from service.pipeline.preprocess import prepare_cloud
    from service.pipeline.sampler import sample
    from tests.golden.make_cases import golden_clouds

    model, out = tiny
    cfg = tiny_config()
    src, ref = golden_clouds()
    pre = cfg.to_dict()["preprocess"]
    s, r = prepare_cloud(src - src.mean(0), pre), prepare_cloud(ref - ref.mean(0), pre)
    shape = (len(s.points_c), len(r.points_c))
    ab = alpha_bar_schedule(cfg.diffusion.num_train_timesteps, cfg.diffusion.beta_schedule, cfg.diffusion.cosine_s)
    ts = inference_timesteps(4, cfg.diffusion.num_train_timesteps)
    # torch reference loop
    b = pair_tensors(TrainPair(s, r, np.eye(4), np.zeros((0, 2), np.int64), 1.0))
    with torch.no_grad():
        fs, fr = model.backbone(*backbone_args(b))
        x = torch.from_numpy(rigid_noise(np.random.default_rng(0), shape, cfg.matching.noise_scale)).double()
        for t, tp in zip(ts[:-1], ts[1:]):
            x0 = model.denoiser(x.float(), torch.tensor([float(t)]), fs, fr, b["src_xyz"], b["ref_xyz"])[0]
            x = torch_ddim_step(ab, int(t), int(tp), x, x0.double())
    # service loop
    pipe = RegistrationPipeline.load(out, threads=1)
    bb = pipe.backbone.run(**backbone_feed(s, r))
    feats = {"src_feats": bb["src_feats"], "ref_feats": bb["ref_feats"], "src_points_c": s.points_c, "ref_points_c": r.points_c}
    sched = DdimSchedule(ab, ts)
    res = sample(pipe.denoiser, sched, feats, shape, np.random.default_rng(0), cfg.matching.noise_scale)
    diff = np.abs(res.x0_pred - x0.numpy()).max()
    assert diff < 1e-4, f"final x0_pred differs by {diff:.3g}"
    ca, cb = extract_correspondences(x0.numpy(), 0.0), extract_correspondences(res.x0_pred, 0.0)
    # a random-init plan is nearly flat, so a few argmax ties may flip between torch and ORT (< 1e-4 apart)
    sa, sb = {tuple(x) for x in ca[:, :2].astype(int)}, {tuple(x) for x in cb[:, :2].astype(int)}
    assert len(sa & sb) >= 0.97 * max(len(sa), len(sb)), f"{len(sa ^ sb)} correspondences differ"
    common = np.array(sorted(sa & sb))
    w = x0.numpy()[common[:, 0], common[:, 1]].astype(np.float64)
    poses = [ransac_rigid(s.points_c[common[:, 0]].astype(np.float64), r.points_c[common[:, 1]].astype(np.float64),
                          wv, 0.1, 2000, np.random.default_rng(0)).transform_src_to_ref
             for wv in (w, res.x0_pred[common[:, 0], common[:, 1]].astype(np.float64))]
    from service.pipeline.pose import rotation_error_deg
    assert rotation_error_deg(poses[0][:3, :3], poses[1][:3, :3]) < 0.05
    assert np.linalg.norm(poses[0][:3, 3] - poses[1][:3, 3]) < 1e-4 * 1.5
