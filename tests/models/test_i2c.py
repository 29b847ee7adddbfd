"""Image-to-cloud model (models/i2c.py), its data (models/data/i2c_dataset.py) and trainer (models/train_i2c.py)."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from models.config import I2CConfig, i2c_config, tiny_i2c_config  # noqa: E402
from models.data.i2c_dataset import I2CSampler, build_sample, patch_grid  # noqa: E402
from models.i2c import DiffRegI2C, rope2d_cos_sin  # noqa: E402
from models.train_i2c import (I2CTrainStep, backbone_args, pnp_ransac, registration_metrics,  # noqa: E402
                              sample_tensors)
from models.schedule import alpha_bar_schedule  # noqa: E402
from tests.conftest import random_rigid  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SEEDS = (3, 11)


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two real 160x120 samples (about a second each)."""
    d = tmp_path_factory.mktemp("i2c-cache")
    cfg = i2c_config()
    for s in SEEDS:
        build_sample(s, cfg.image.width, cfg.image.height, cfg.image.stride, cfg.matching.gt_radius,
                     dict(cfg.to_dict()["preprocess"]), 5, d)
    return d


@pytest.fixture(scope="module")
def sampler(cache: Path) -> I2CSampler:
    return I2CSampler([cache / f"sample_{s}.npz" for s in SEEDS])


@pytest.fixture(scope="module")
def tiny() -> DiffRegI2C:
    torch.manual_seed(0)
    return DiffRegI2C(tiny_i2c_config()).eval()


def test_config_round_trip() -> None:
    for cfg in (i2c_config(), tiny_i2c_config()):
        assert I2CConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError):
        I2CConfig.from_dict({**i2c_config().to_dict(), "nope": 1})


def test_patch_grid_is_row_major_and_matches_the_cnn() -> None:
    uv = patch_grid(24, 16, 8)
    np.testing.assert_array_equal(uv, [[3.5, 3.5], [11.5, 3.5], [19.5, 3.5], [3.5, 11.5], [11.5, 11.5], [19.5, 11.5]])
    with pytest.raises(ValueError):
        patch_grid(20, 16, 8)
    torch.manual_seed(0)
    im = DiffRegI2C(tiny_i2c_config()).eval().backbone.image
    img = torch.rand(1, 3, 32, 48)
    with torch.no_grad():
        flat = im(img)                                  # (P, d), P = 4 x 6
        x8 = im.layer3(im.layer2(im.stem((img - im.mean) / im.std)))
        up = torch.nn.functional.interpolate(im.lat4(im.layer4(x8)), size=(4, 6), mode="bilinear", align_corners=False)
        fmap = im.out(im.lat3(x8) + up)[0]              # (d, 4, 6)
    assert flat.shape == (24, fmap.shape[0])
    for i, (u, v) in enumerate(patch_grid(48, 32, 8)):  # patch i sits at row v // 8, column u // 8
        torch.testing.assert_close(flat[i], fmap[:, int(v) // 8, int(u) // 8])


def test_shapes(tiny: DiffRegI2C, sampler: I2CSampler) -> None:
    s = sampler.get(0, np.random.default_rng(0))
    b = sample_tensors(s)
    with torch.no_grad():
        fi, fc = tiny.backbone(*backbone_args(b))
        p, m = len(s.img_pixels), len(s.cloud.points_c)
        assert fi.shape == (p, 24) and fc.shape == (m, 24) and p == 300
        x0 = tiny.denoiser(torch.randn(p, m), torch.tensor([500.0]), fi, fc, b["img_pixels"], b["cloud_xyz"])
    assert x0.shape == (p, m) and float(x0.min()) >= 0 and float(x0.sum(1).max()) <= 1 + 1e-4
    cos, sin = rope2d_cos_sin(torch.rand(5, 2), 24, 1.0)
    assert cos.shape == sin.shape == (5, 24)


def test_gt_matches_are_one_to_one_and_consistent_under_augmentation(sampler: I2CSampler) -> None:
    rng = np.random.default_rng(1)
    for i in range(len(sampler)):
        plain, aug = sampler.get(i, None, augment=False), sampler.get(i, rng)
        m = plain.matches
        assert len(m) > 30
        assert len(np.unique(m[:, 0])) == len(m) and len(np.unique(m[:, 1])) == len(m)
        for s in (plain, aug):                          # GT pose maps each matched superpoint onto its patch point
            T = s.T_cloud_to_camera
            q = s.cloud.points_c[m[:, 1]].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
            assert np.linalg.norm(q - s.img_points[m[:, 0]], axis=1).max() < 0.125 + 1e-4
            uv = q @ s.K.T
            err = np.linalg.norm(uv[:, :2] / uv[:, 2:] - s.img_pixels[m[:, 0]], axis=1)
            assert np.median(err) < 8.0                 # within about a patch in the image
        assert not np.allclose(plain.cloud.points_c, aug.cloud.points_c)   # the frame really moved
        np.testing.assert_array_equal(plain.cloud.patch_feats, aug.cloud.patch_feats)
        assert 0.0 <= aug.image.min() and aug.image.max() <= 1.0 and not np.allclose(aug.image, plain.image)


def test_x_t_conditions_the_denoiser(tiny: DiffRegI2C, sampler: I2CSampler) -> None:
    """Two x_t at the same t give different x0_pred, and at low t the read-off finds the GT 3-D matches."""
    s = sampler.get(0, None, augment=False)
    b = sample_tensors(s)
    dn = tiny.denoiser
    with torch.no_grad():
        fi, fc = tiny.backbone(*backbone_args(b))
        t = torch.tensor([100.0])
        a = float(dn.alpha_bar[100])
        x_gt = a ** 0.5 * b["gt"] + (1 - a) ** 0.5 * torch.randn(b["gt"].shape, generator=torch.Generator().manual_seed(0))
        x_rand = torch.randn(b["gt"].shape, generator=torch.Generator().manual_seed(1))
        out_gt = dn(x_gt, t, fi, fc, b["img_pixels"], b["cloud_xyz"])
        out_rand = dn(x_rand, t, fi, fc, b["img_pixels"], b["cloud_xyz"])
        y, stats, _, _ = dn.read_off(x_gt, t, b["img_pixels"], b["cloud_xyz"])
    assert float((out_gt - out_rand).abs().max()) > 1e-3
    m = s.matches
    err = (y[m[:, 0]] - b["cloud_xyz"][m[:, 1]]).norm(dim=1)
    assert float(err.median()) < 0.05                  # y_i is the matched superpoint
    unmatched = np.setdiff1d(np.arange(len(s.img_pixels)), m[:, 0])
    # the row's mass is on it (3 Sinkhorn iterations leave ~0.7 of a unit row); unmatched rows go to the dustbin
    assert float(stats[m[:, 0], 0].mean()) > 0.5 and float(stats[unmatched, 0].mean()) < 0.2


def test_pnp_ransac_recovers_a_pose_with_outliers() -> None:
    rng = np.random.default_rng(0)
    K = np.array([[146.25, 0, 80.0], [0, 146.25, 60.0], [0, 0, 1.0]])
    T = random_rigid(rng)
    cam = rng.uniform([-1.5, -1, 1], [1.5, 1, 4], (60, 3))
    pts = (cam - T[:3, 3]) @ T[:3, :3]                  # cloud frame
    pix = cam @ K.T
    pix = pix[:, :2] / pix[:, 2:] + rng.normal(0, 0.5, (60, 2))
    pix[:25] = rng.uniform([0, 0], [160, 120], (25, 2))   # 40 % outliers
    est, inl = pnp_ransac(pix, pts, K, np.ones(60), 4.0, 1000, 10, rng)
    assert est is not None and inl[25:].mean() > 0.9 and inl[:25].mean() < 0.3
    assert np.abs(est[:3, 3] - T[:3, 3]).max() < 0.05 and np.abs(est[:3, :3] - T[:3, :3]).max() < 0.02
    assert pnp_ransac(pix[:5], pts[:5], K, np.ones(5), 4.0, 100, 5, rng)[0] is None


def test_registration_metrics_zero_at_gt(sampler: I2CSampler) -> None:
    s = sampler.get(0, np.random.default_rng(2))
    r = registration_metrics(s.T_cloud_to_camera, s)
    assert r["rmse"] < 1e-9 and r["rre"] < 1e-5 and r["rte"] < 1e-9
    assert registration_metrics(None, s)["rmse"] > 0.1


def test_twenty_training_steps_lower_the_loss(sampler: I2CSampler) -> None:
    torch.manual_seed(0)
    cfg = tiny_i2c_config()
    model = DiffRegI2C(cfg)
    step = I2CTrainStep(model, alpha_bar_schedule(1000), 0.5)
    rng = np.random.default_rng(0)
    s = sampler.get(0, None, augment=False)
    b = sample_tensors(s)

    def fixed_loss() -> float:                          # train mode (batch statistics), as the steps see it
        with torch.no_grad():
            return float(np.mean([step(b, t, torch.Generator().manual_seed(t))[0].item() for t in (50, 400, 900)]))

    before = fixed_loss()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    for _ in range(20):
        loss, _ = step(b, int(rng.integers(1000)), g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = fixed_loss()
    assert after < before - 0.05, f"loss {before:.3f} -> {after:.3f}"


def test_cli_trains_checkpoints_and_resumes(tmp_path: Path, cache: Path) -> None:
    """The trainer end to end on the tiny config: 3 steps, resume to 5, final checkpoint without optimiser."""
    name = f"i2c-smoke-{tmp_path.name}"
    (tmp_path / "cache" / "i2c-train").mkdir(parents=True)   # the fixture's samples serve as seeds 0, 1, 99000
    shutil.copy(cache / f"sample_{SEEDS[0]}.npz", tmp_path / "cache" / "i2c-train" / "sample_0.npz")
    shutil.copy(cache / f"sample_{SEEDS[1]}.npz", tmp_path / "cache" / "i2c-train" / "sample_1.npz")
    (tmp_path / "cache" / "i2c-val").mkdir()
    shutil.copy(cache / f"sample_{SEEDS[0]}.npz", tmp_path / "cache" / "i2c-val" / "sample_99000.npz")
    base = [sys.executable, "-m", "models.train_i2c", "--tiny", "--threads", "1", "--name", name, "--samples", "2",
            "--val-samples", "1", "--val-every", "1000", "--ckpt-every", "2", "--init", "none",
            "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out")]
    try:
        subprocess.run(base + ["--steps", "3"], cwd=ROOT, check=True, capture_output=True, timeout=300)
        subprocess.run(base + ["--steps", "5", "--resume", "--overwrite"], cwd=ROOT, check=True, capture_output=True,
                       timeout=300)
        ck = torch.load(tmp_path / "out" / "diffreg-i2c-tiny-0.0.0.pt", weights_only=False)
        assert ck["step"] == 5 and "optimizer" not in ck and ck["config"]["variant"] == "i2c"
        lines = [json.loads(x) for x in (ROOT / "runs" / name / "log.jsonl").read_text().splitlines()]
        val = [x["val"] for x in lines if "val" in x]
        assert len(val) == 2 and {"S1_rr", "S10_rr", "S1_ir", "S10_median_rre"} <= set(val[-1])
    finally:
        shutil.rmtree(ROOT / "runs" / name, ignore_errors=True)


def test_warm_start_copies_the_rigid_point_branch() -> None:
    ck_path = ROOT / "models" / "checkpoints" / "diffreg-pc2pc-0.2.0.pt"
    if not ck_path.exists():
        pytest.skip("pc2pc checkpoint not present")
    ck = torch.load(ck_path, map_location="cpu", weights_only=False)
    model = DiffRegI2C(i2c_config())
    copied = model.warm_start_points(ck["model"], tuple(ck["config"]["backbone"]["blocks"]))
    assert any(k.startswith("encoder.") for k in copied) and any(k.startswith("geo.") for k in copied)
    assert "cloud_layers.0.rel.weight" in copied and "cloud_layers.2.q.weight" in copied
    assert not any(k.startswith("cloud_layers.1.") for k in copied)   # rigid cross layers are cloud <-> cloud
    torch.testing.assert_close(model.backbone.encoder.head[0].weight, ck["model"]["backbone.encoder.head.0.weight"])
