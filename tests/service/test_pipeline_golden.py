"""Tier 4, golden, no torch: the ORT + NumPy pipeline reproduces the torch reference stored in case_000.npz."""
from __future__ import annotations

import numpy as np

from service.pipeline import RegistrationPipeline, backbone_feed
from service.pipeline.ddim import DdimSchedule, ddim_step, rigid_noise
from service.pipeline.preprocess import prepare_cloud


def test_golden_trajectory(golden_dir):
    case = np.load(golden_dir / "case_000.npz")
    p = RegistrationPipeline.load(golden_dir, threads=1)
    pre = p.config["preprocess"]
    src, ref = case["src"], case["ref"]
    s, r = prepare_cloud(src - src.mean(0), pre), prepare_cloud(ref - ref.mean(0), pre)
    bb = p.backbone.run(**backbone_feed(s, r))
    for k in ("src_feats", "ref_feats"):
        np.testing.assert_allclose(bb[k], case[k], rtol=1e-4, atol=1e-4,
                                   err_msg=f"{k}: max abs diff {np.abs(bb[k] - case[k]).max():.3g}")
    sched = DdimSchedule.from_manifest(p.manifest.data["schedule"])
    x = rigid_noise(np.random.default_rng(0), (len(s.points_c), len(r.points_c)), p.config["matching"]["noise_scale"])
    for i, t in enumerate(sched.timesteps[:-1]):
        out = p.denoiser.run(x_t=x, t=np.array([t], np.float32), src_feats=case["src_feats"], ref_feats=case["ref_feats"],
                             src_points_c=s.points_c, ref_points_c=r.points_c)
        d = np.abs(out["x0_pred"] - case["x0_pred"][i]).max()
        assert d < 1e-4, f"step {i}: x0_pred max abs diff {d:.3g} (expected {case['x0_pred'][i].max():.4f} max)"
        np.testing.assert_allclose(out["warp_src_to_ref"], case["warps"][i], atol=1e-4)
        x = ddim_step(sched, i, x.astype(np.float64), out["x0_pred"].astype(np.float64)).astype(np.float32)
    np.testing.assert_allclose(x, case["x_final"], atol=1e-4)


def test_register_is_deterministic_and_rigid(golden_dir):
    case = np.load(golden_dir / "case_000.npz")
    p = RegistrationPipeline.load(golden_dir, threads=1)
    a = p.register(case["src"], case["ref"], seed=3)
    b = p.register(case["src"], case["ref"], seed=3)
    np.testing.assert_array_equal(a.transformation, b.transformation)
    r = a.transformation[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
    assert np.isclose(np.linalg.det(r), 1.0) and np.allclose(a.transformation[3], [0, 0, 0, 1])
    assert a.num_steps == len(p.manifest.data["schedule"]["timesteps"]) - 1
    assert len(a.step_transformations) == a.num_steps
    assert set(a.timings_ms) >= {"preprocess", "backbone", "denoise", "pose", "refine", "total"}
    if len(a.correspondences):
        assert a.correspondences[:, 0].max() < len(case["src"]) and a.correspondences[:, 1].max() < len(case["ref"])


def test_big_coordinates_give_the_same_answer(golden_dir):
    """Georeferenced-size offsets: clouds are re-centred in float64 before float32 work."""
    case = np.load(golden_dir / "case_000.npz")
    p = RegistrationPipeline.load(golden_dir, threads=1)
    off = np.array([500000.0, 4000000.0, 100.0])
    a = p.register(case["src"], case["ref"], seed=1)
    b = p.register(case["src"] + off, case["ref"] + off, seed=1)
    sh = np.eye(4)
    sh[:3, 3] = off
    want = sh @ a.transformation @ np.linalg.inv(sh)
    np.testing.assert_allclose(b.transformation[:3, :3], want[:3, :3], atol=1e-6)
    # Compare where the answers put the points, not the translation alone: at 4e6 m from the frame's origin a
    # rotation difference of 1e-7 (float32 rounding of the re-centred clouds) moves t by 0.4 m while the
    # points move by 0.1 um. The translation must still be the original frame's (off by ~off if it were not).
    moved_b = (case["src"] + off) @ b.transformation[:3, :3].T + b.transformation[:3, 3]
    moved_a = case["src"] @ a.transformation[:3, :3].T + a.transformation[:3, 3] + off
    assert np.abs(moved_b - moved_a).max() < 1e-4
    assert np.abs(b.transformation[:3, 3] - want[:3, 3]).max() < 1.0


def test_refinement_follows_the_manifest_icp_method(golden_dir, monkeypatch):
    """No pose.icp_method in the manifest (models up to 0.2.0): point-to-plane; a manifest may ask for
    point-to-point (constrained requests, dof 4 / 3, always do: tests/service/test_pose.py)."""
    import service.pipeline as sp
    from service.pipeline.pose import refine_icp
    case = np.load(golden_dir / "case_000.npz")
    p = RegistrationPipeline.load(golden_dir, threads=1)
    assert "icp_method" not in p.config["pose"]
    seen = []
    monkeypatch.setattr(sp, "refine_icp", lambda *a, **k: seen.append((a[6], a[8])) or refine_icp(*a, **k))
    plane = p.register(case["src"], case["ref"], seed=1)
    p.config["pose"]["icp_method"] = "point_to_point"
    p2p = p.register(case["src"], case["ref"], seed=1)
    assert seen == [("6", "point_to_plane"), ("6", "point_to_point")]
    assert not np.allclose(plane.transformation, p2p.transformation, atol=1e-9)


def test_chains_side_by_side_give_the_same_answer(golden_dir):
    """The K DDIM chains (and the two clouds' preprocessing) may run on several threads; each chain is
    seeded by (seed, k) alone, so the answer, its hypotheses and trust features equal the one-thread run."""
    case = np.load(golden_dir / "case_000.npz")
    par = RegistrationPipeline.load(golden_dir, threads=2)
    seq = RegistrationPipeline.load(golden_dir, threads=1)
    assert par.chain_workers == 2 and seq.chain_workers == 1
    a = par.register(case["src"], case["ref"], seed=5, num_hypotheses=3)
    b = seq.register(case["src"], case["ref"], seed=5, num_hypotheses=3)
    np.testing.assert_array_equal(a.transformation, b.transformation)
    assert [h.chain for h in a.hypotheses] == [h.chain for h in b.hypotheses]
    np.testing.assert_array_equal(a.correspondences, b.correspondences)
    assert a.trust_features == b.trust_features and a.confidence == b.confidence
    assert a.timings_ms["total"] >= a.timings_ms["chains"]


def test_a_failing_chain_is_raised_not_lost(golden_dir):
    """An exception in one chain's progress hook (a cancelled request) reaches the caller."""
    case = np.load(golden_dir / "case_000.npz")
    p = RegistrationPipeline.load(golden_dir, threads=2)

    class Stop(Exception):
        pass

    def progress(stage, done, total):
        if stage == "pose":
            raise Stop(stage)
    import pytest
    with pytest.raises(Stop):
        p.register(case["src"], case["ref"], seed=5, num_hypotheses=3, progress=progress)
