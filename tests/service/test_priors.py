"""Priors: dof-constrained Procrustes / RANSAC / ICP (NumPy) and the request options (HTTP, golden model)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from service.pipeline.pose import (apply_transform, constrained_procrustes, gravity_basis, icp_point_to_point,
                                   make_transform, ransac_rigid)
from tests.service.test_api import is_problem


def yaw(deg: float, t=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0)) -> np.ndarray:
    b = gravity_basis(np.asarray(axis))
    a = np.radians(deg)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    return make_transform(b.T @ rz @ b, np.asarray(t))


@pytest.mark.parametrize("axis", [(0, 0, 1), (0, 1, 0), (1, 2, 3)])
def test_dof4_recovers_yaw_about_any_gravity_axis(rng, axis):
    src = rng.normal(size=(200, 3))
    truth = yaw(37.0, (0.3, -1.0, 0.5), axis)
    est = constrained_procrustes(src, apply_transform(truth, src) + rng.normal(0, 1e-3, (200, 3)), dof="4",
                                 gravity=np.asarray(axis, float))
    np.testing.assert_allclose(est, truth, atol=5e-3)


def test_dof4_keeps_roll_and_pitch_zero_on_a_tilted_motion(rng):
    src = rng.normal(size=(200, 3))
    tilt = make_transform(np.array([[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]]),
                          np.zeros(3)) @ yaw(20.0)
    est = constrained_procrustes(src, apply_transform(tilt, src), dof="4")
    np.testing.assert_allclose(est[2, :3], [0, 0, 1], atol=1e-12)          # R e_z = e_z: no roll, no pitch
    np.testing.assert_allclose(est[:3, 2], [0, 0, 1], atol=1e-12)


def test_dof3_is_translation_only(rng):
    src = rng.normal(size=(50, 3))
    est = constrained_procrustes(src, src + [1.0, 2.0, 3.0], dof="3")
    np.testing.assert_allclose(est, make_transform(np.eye(3), np.array([1.0, 2.0, 3.0])), atol=1e-12)


def test_ransac_and_icp_respect_dof4_and_the_trust_region(rng):
    src = rng.uniform(-2, 2, (300, 3))
    truth = yaw(60.0, (0.5, 0.2, 0.0))
    ref = apply_transform(truth, src)
    bad = rng.permutation(300)[:150]                                       # half the matches are wrong
    ref_m = ref.copy()
    ref_m[bad] = rng.uniform(-2, 2, (150, 3))
    r = ransac_rigid(src, ref_m, np.ones(300), 0.05, 2000, np.random.default_rng(0), dof="4")
    np.testing.assert_allclose(r.transform_src_to_ref, truth, atol=1e-6)
    out = icp_point_to_point(src, cKDTree(ref), ref, yaw(55.0, (0.45, 0.25, 0.0)), 0.5, 50, dof="4")
    np.testing.assert_allclose(out[2, :3], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(out, truth, atol=1e-4)
    # a trust region around a wrong guess excludes the truth: the answer stays inside it
    far = yaw(-90.0)

    def accept(rr, tt):
        return np.linalg.norm(tt - far[:3, 3], axis=1) <= 0.05
    r2 = ransac_rigid(src, ref_m, np.ones(300), 0.05, 2000, np.random.default_rng(0), accept=accept)
    assert np.linalg.norm(r2.transform_src_to_ref[:3, 3] - far[:3, 3]) <= 0.05 + 0.05


def test_http_dof4_zero_roll_pitch_and_prior_reported(client, clouds):
    src, ref = clouds
    b = client.post("/register", json={"source": src.tolist(), "target": ref.tolist(), "dof": 4}).json()
    t = np.array(b["transformation"])
    np.testing.assert_allclose(t[2, :3], [0, 0, 1], atol=1e-9)
    assert b["prior"]["dof"] == 4 and b["prior"]["gravity"] == [0.0, 0.0, 1.0] and b["prior"]["init"] is False
    c = client.post("/register", json={"source": src.tolist(), "target": ref.tolist(), "dof": 3}).json()
    np.testing.assert_allclose(np.array(c["transformation"])[:3, :3], np.eye(3), atol=1e-12)


def test_http_init_near_the_truth_is_kept(client, clouds):
    """The golden model is random-init (it cannot register anything): the answer must come from the guess."""
    _, ref = clouds
    truth = yaw(25.0, (0.4, -0.2, 0.1))
    src = apply_transform(np.linalg.inv(truth), ref)
    init = truth.copy()
    init[:3, 3] += [0.02, -0.01, 0.0]
    b = client.post("/register", json={"source": src.tolist(), "target": ref.tolist(), "init": init.tolist(),
                                       "trust_radius": 0.1, "trust_angle": 10}).json()
    t = np.array(b["transformation"])
    assert np.linalg.norm(t[:3, 3] - init[:3, 3]) <= 0.1 + 1e-9
    np.testing.assert_allclose(t, truth, atol=2e-2)                        # ICP from the guess lands on the truth
    assert b["prior"]["init"] is True and b["prior"]["trust_radius"] == 0.1
    assert any(h["chain"] == -1 for h in b["hypotheses"])                  # the guess competed


def test_http_init_in_multipart_and_bad_priors(client, clouds):
    from tests.service.test_api import ply_bytes
    src, ref = clouds
    files = {"source": ("s.ply", ply_bytes(src)), "target": ("t.ply", ply_bytes(ref))}
    ok = client.post("/register", files=files, data={"init": str(np.eye(4).tolist()), "trust_radius": "5"})
    assert ok.status_code == 200, ok.text
    for data, needle in [({"init": "[[1,2],[3,4]]"}, "4x4"), ({"init": "not json"}, "init"),
                         ({"init": str((2 * np.eye(4)).tolist())}, "rigid"), ({"trust_radius": "1"}, "needs init"),
                         ({"dof": "5"}, "dof"), ({"dof": "4", "gravity": "[0, 0, 0]"}, "gravity")]:
        body = is_problem(client.post("/register", files=files, data=data), 422)
        assert needle in body["detail"], (data, body["detail"])


@pytest.fixture(scope="module")
def clouds(golden_dir):
    case = np.load(golden_dir / "case_000.npz")
    return case["src"], case["ref"]


def test_polish_hook_answers_with_the_pose_it_returns(golden_dir, rng):
    """RegistrationPipeline.register(polish=...): the caller's check sees the refined answer in the original
    frames, may call the request's ICP, and the answer (fitness, status) is that of the pose it returns."""
    from service.pipeline import RegistrationPipeline
    pipe = RegistrationPipeline.load(golden_dir, threads=1)
    src = rng.uniform(-1, 1, (3000, 3)) * [2.0, 1.5, 0.4] + [5.0, -3.0, 1.0]    # far from the origin: frames matter
    truth = make_transform(np.eye(3), np.array([0.3, -0.2, 0.1]))
    ref = apply_transform(truth, src)
    seen, far = [], make_transform(np.eye(3), np.array([50.0, 0.0, 0.0]))

    def polish(t, icp):
        seen.append((t.copy(), icp(truth)))
        return far
    r = pipe.register(src, ref, num_hypotheses=1, escalate_to=None, polish=polish)
    assert len(seen) == 1 and "polish" in r.timings_ms
    np.testing.assert_allclose(r.transformation, far, atol=1e-9)
    assert r.fitness == 0.0                                          # nothing of the source lands on the target
    np.testing.assert_allclose(seen[0][1], truth, atol=0.02)         # ICP from the truth stays there (original frames)
    plain = pipe.register(src, ref, num_hypotheses=1, escalate_to=None)
    np.testing.assert_allclose(seen[0][0], plain.transformation, atol=1e-9)   # it saw the answer it would give
