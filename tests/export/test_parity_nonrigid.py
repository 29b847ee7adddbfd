"""Tier 2, torch vs ORT for the non-rigid variant: Gaussian x_T, sigmoid before the warp's Sinkhorn, the loop."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from export.export_onnx import export  # noqa: E402
from models.config import tiny_nonrigid_config  # noqa: E402
from models.diffusion import ddim_step as torch_ddim_step  # noqa: E402
from models.model import DiffReg  # noqa: E402
from models.schedule import alpha_bar_schedule, inference_timesteps  # noqa: E402


@pytest.fixture(scope="module")
def tiny_nr(tmp_path_factory):
    torch.manual_seed(5)
    cfg = tiny_nonrigid_config()
    model = DiffReg(cfg).eval()
    out = tmp_path_factory.mktemp("tiny-nr") / "art"
    export(model, cfg, out, "test")
    return model, cfg, out


def test_deformable_warp_differs_from_rigid_prenorm(tiny_nr):
    model, _, _ = tiny_nr
    x = torch.randn(30, 40)
    src, ref = torch.randn(30, 3), torch.randn(40, 3)
    r_def, _ = model.denoiser.warp(x, src, ref)
    model.denoiser.noise = "rigid"
    try:
        r_rig, _ = model.denoiser.warp(x, src, ref)
    finally:
        model.denoiser.noise = "deformable"
    assert not torch.allclose(r_def, r_rig)             # the sigmoid is really in the deformable path


def test_nonrigid_loop_torch_vs_service(tiny_nr):
    from models.data.deforming import TEST_SEEDS, pairs_in_range
    from models.data.dataset import TrainPair
    from models.train import backbone_args, pair_tensors
    from service.pipeline.ddim import DdimSchedule, initial_noise
    from service.pipeline.nonrigid import NonRigidPipeline
    from service.pipeline.preprocess import prepare_cloud
    from service.pipeline import backbone_feed
    from service.pipeline.sampler import sample

    model, cfg, out = tiny_nr
    p = pairs_in_range(TEST_SEEDS[1], 0.3, 1.01, 1, np.random.default_rng(1))[0]
    pre = cfg.to_dict()["preprocess"]
    s, r = prepare_cloud(p.src - p.src.mean(0), pre), prepare_cloud(p.ref - p.ref.mean(0), pre)
    shape = (len(s.points_c), len(r.points_c))
    ab = alpha_bar_schedule(cfg.diffusion.num_train_timesteps, cfg.diffusion.beta_schedule, cfg.diffusion.cosine_s)
    ts = inference_timesteps(3, cfg.diffusion.num_train_timesteps)
    x_T = initial_noise("deformable", np.random.default_rng(0), shape, cfg.matching.noise_scale)
    b = pair_tensors(TrainPair(s, r, np.eye(4), np.zeros((0, 2), np.int64), 1.0))
    with torch.no_grad():
        fs, fr = model.backbone(*backbone_args(b))
        x = torch.from_numpy(x_T).double()
        for t, tp in zip(ts[:-1], ts[1:]):
            x0 = model.denoiser(x.float(), torch.tensor([float(t)]), fs, fr, b["src_xyz"], b["ref_xyz"])[0]
            x = torch_ddim_step(ab, int(t), int(tp), x, x0.double())
    pipe = NonRigidPipeline.load(out, threads=1)
    bb = pipe.backbone.run(**backbone_feed(s, r))
    feats = {"src_feats": bb["src_feats"], "ref_feats": bb["ref_feats"], "src_points_c": s.points_c,
             "ref_points_c": r.points_c}
    res = sample(pipe.denoiser, DdimSchedule(ab, ts), feats, shape, np.random.default_rng(0),
                 cfg.matching.noise_scale, noise="deformable")
    diff = np.abs(res.x0_pred - x0.numpy()).max()
    assert diff < 1e-4, f"final x0_pred differs by {diff:.3g}"


def test_oriented_feature_model_exports_and_matches_torch(tmp_path):
    """preprocess.features "oriented" (9 patch features, signed pairwise embedding): the manifest carries the set,
    the service's preprocessing follows it, and the backbone graph matches torch on a real prepared pair."""
    import json

    from models.config import with_features
    from models.data.deforming import TEST_SEEDS, pairs_in_range
    from models.data.dataset import TrainPair
    from models.train import backbone_args, pair_tensors
    from service.pipeline import backbone_feed
    from service.pipeline.nonrigid import NonRigidPipeline
    from service.pipeline.preprocess import prepare_cloud

    torch.manual_seed(6)
    cfg = with_features(tiny_nonrigid_config(), "oriented")
    assert cfg.backbone.patch_feat_dim == 9 and cfg.backbone.rel_signed
    model = DiffReg(cfg).eval()
    out = tmp_path / "art"
    export(model, cfg, out, "test")
    assert json.loads((out / "manifest.json").read_text())["config"]["preprocess"]["features"] == "oriented"
    p = pairs_in_range(TEST_SEEDS[2], 0.3, 1.01, 1, np.random.default_rng(2))[0]
    pipe = NonRigidPipeline.load(out, threads=1)
    pre = pipe.config["preprocess"]
    s, r = prepare_cloud(p.src - p.src.mean(0), pre), prepare_cloud(p.ref - p.ref.mean(0), pre)
    assert s.patch_feats.shape[2] == 9
    with torch.no_grad():
        want = model.backbone(*backbone_args(pair_tensors(TrainPair(s, r, np.eye(4), np.zeros((0, 2), np.int64), 1.0))))
    got = pipe.backbone.run(**backbone_feed(s, r))
    for w, g in zip(want, (got["src_feats"], got["ref_feats"])):
        np.testing.assert_allclose(g, w.numpy(), rtol=1e-4, atol=1e-4)
