"""NumPy units: the RGB-only pose from a soft 2-D / 3-D plan (service.pipeline.plan_pnp)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from service.pipeline.image_to_cloud import project, reprojection_errors
from service.pipeline.plan_pnp import (associate, candidates, draw_triples, heaviest, inlier_mask, p3p_many, plan_pnp,
                                       plan_support, refine_many, reprojection_many)
from service.pipeline.pose import make_transform
from service.settings import DEFAULT_I2C_MODEL_DIR
from tests.conftest import random_rigid
from tests.service.test_image_to_cloud import GOLDEN_I2C, K160

cv2 = pytest.importorskip("cv2")


def scene(rng: np.random.Generator, n_patch: int = 120, n_sp: int = 200, right: float = 0.2,
          decoy: float = 0.4) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Superpoints (M, 3) in the cloud frame, a true pose, patch pixels (P, 2) and a plan (P, M) where only
    ``right`` of the patches put their heaviest mass on their true superpoint; the others put it on a random
    one, and ``decoy`` of the mass of every right patch sits on a wrong superpoint too."""
    t = make_transform(random_rigid(rng, 0.0)[:3, :3], np.array([0.2, -0.1, 0.3]))
    cam = rng.uniform([-1.5, -1, 1.5], [1.5, 1, 4], (n_sp, 3))
    sp = (cam - t[:3, 3]) @ t[:3, :3]
    uv, _ = project(np.eye(4), K160, cam)
    owner = rng.choice(n_sp, n_patch, replace=False)                      # patch p sees superpoint owner[p]
    pix = uv[owner] + rng.normal(0, 0.5, (n_patch, 2))
    plan = rng.uniform(0, 0.01, (n_patch, n_sp))
    good = rng.random(n_patch) < right
    for p in range(n_patch):
        wrong = int(rng.integers(n_sp))
        if good[p]:
            plan[p, owner[p]] = 0.5
            plan[p, wrong] = decoy
        else:
            plan[p, wrong] = 0.6
            plan[p, owner[p]] = 0.05                                     # a little mass on the truth
    return sp, t, pix, plan, good


def test_candidates_are_patch_major_and_heaviest_first():
    plan = np.array([[0.1, 0.7, 0.2], [0.5, 0.0, 0.4]])
    c = candidates(plan, 2)
    np.testing.assert_array_equal(c[:, :2], [[0, 1], [0, 2], [1, 0], [1, 2]])
    np.testing.assert_allclose(c[:, 2], [0.7, 0.2, 0.5, 0.4])
    assert candidates(plan, 99).shape == (6, 3)                           # capped at the superpoints


def test_triples_take_three_patches_and_follow_the_weights(rng):
    patch = np.repeat(np.arange(50), 2)
    w = np.zeros(100)
    w[:20] = 1.0                                                          # only the first ten patches weigh
    t = draw_triples(patch, w, 500, rng)
    assert len(t) == 500 and (t < 20).all()
    pa = patch[t]
    assert ((pa[:, 0] != pa[:, 1]) & (pa[:, 1] != pa[:, 2]) & (pa[:, 0] != pa[:, 2])).all()
    assert draw_triples(np.zeros(10, np.int64), np.ones(10), 5, rng).shape == (0, 3)   # one patch: none
    assert len(draw_triples(patch, np.zeros(100), 5, rng)) == 5          # no weight at all: uniform


def test_inlier_mask_matches_the_reprojection_errors(rng):
    sp, t, pix, _, _ = scene(rng)
    rs = np.stack([t[:3, :3], random_rigid(rng, 0.0)[:3, :3], t[:3, :3]])
    ts = np.stack([t[:3, 3], t[:3, 3], t[:3, 3] + [0, 0, -10.0]])        # the third: everything behind
    pts, px = sp[:60], rng.uniform([0, 0], [160, 120], (60, 2))
    e = reprojection_many(rs, ts, pts, px, K160.matrix())
    for h in range(2):
        np.testing.assert_allclose(e[h], reprojection_errors(make_transform(rs[h], ts[h]), K160, pts, px),
                                   rtol=1e-9)
    assert np.isinf(e[2]).all()
    m = inlier_mask(rs, ts, pts, px, K160.matrix(), 20.0)
    near = np.abs(e - 20.0) > 1e-3                                        # float32 may differ on the edge
    np.testing.assert_array_equal(m[near], (e < 20.0)[near])
    assert not m[2].any()


def triples(rng: np.random.Generator, n: int, noise_px: float = 0.0):
    """n random camera poses, each seeing three points -> world (n, 3, 3), pixels (n, 3, 2), R (n, 3, 3), t (n, 3)."""
    cam = rng.uniform([-1.5, -1, 1.5], [1.5, 1, 5], (n, 3, 3))
    r = np.stack([cv2.Rodrigues(a)[0] for a in rng.normal(size=(n, 3))])
    t = rng.normal(size=(n, 3))
    world = np.einsum("nji,nkj->nki", r, cam - t[:, None])                 # R^T (p_cam - t)
    kk = K160.matrix()
    pix = cam @ kk.T
    return world, pix[..., :2] / pix[..., 2:] + rng.normal(0, noise_px, (n, 3, 2)), r, t


def rays(pix: np.ndarray) -> np.ndarray:
    kk = K160.matrix()
    d = np.concatenate([(pix - kk[:2, 2]) / [kk[0, 0], kk[1, 1]], np.ones(pix.shape[:-1] + (1,))], -1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def test_p3p_many_recovers_exact_poses_and_every_solution_fits(rng):
    world, pix, r0, t0 = triples(rng, 400)
    r, t, src = p3p_many(world, rays(pix))
    kk = K160.matrix()
    for i in range(400):
        err = np.abs(r[src == i] - r0[i]).max((1, 2)) + np.abs(t[src == i] - t0[i]).max(1)
        assert len(err) and err.min() < 1e-6, i                                            # the true pose is among the solutions
    cam = np.einsum("hij,hnj->hni", r, world[src]) + t[:, None]
    assert (cam[..., 2] > 0).all()                                       # all three points in front
    uv = cam @ kk.T
    assert np.abs(uv[..., :2] / uv[..., 2:] - pix[src]).max() < 1e-6     # and each solution reprojects exactly


def test_p3p_many_gives_opencvs_ap3p_solutions_in_front_of_the_camera(rng):
    world, pix, _, _ = triples(rng, 300, noise_px=0.5)
    r, t, src = p3p_many(world, rays(pix))
    kk = K160.matrix()
    for i in range(300):
        _, rv, tv = cv2.solveP3P(world[i].reshape(-1, 1, 3), pix[i].reshape(-1, 1, 2), kk, None,
                                 flags=cv2.SOLVEPNP_AP3P)
        theirs = [(cv2.Rodrigues(a)[0], np.ravel(b)) for a, b in zip(rv, tv)]
        theirs = [(a, b) for a, b in theirs if ((world[i] @ a.T + b)[:, 2] > 0).all()]
        ours = list(zip(r[src == i], t[src == i]))
        assert len(ours) == len(theirs), i
        for a, b in theirs:
            assert min(np.abs(a - c).max() + np.abs(b - d).max() for c, d in ours) < 1e-4


def test_refine_many_reaches_opencvs_levenberg_marquardt(rng):
    """Start 40 poses off the truth, each on its own subset of 60 noisy pairs: the batched refinement ends at
    (or below) the squared error of OpenCV's solvePnPRefineLM from the same start."""
    kk = K160.matrix()
    t_true = make_transform(random_rigid(rng, 0.0)[:3, :3], np.array([0.1, -0.2, 0.4]))
    cam = rng.uniform([-1.5, -1, 1.5], [1.5, 1, 4], (60, 3))
    obj = (cam - t_true[:3, 3]) @ t_true[:3, :3]
    uv, _ = project(np.eye(4), K160, cam)
    img = uv + rng.normal(0, 1.0, uv.shape)
    rs = np.stack([cv2.Rodrigues(cv2.Rodrigues(t_true[:3, :3])[0] + rng.normal(0, 0.05, (3, 1)))[0] for _ in range(40)])
    ts = t_true[:3, 3] + rng.normal(0, 0.1, (40, 3))
    masks = rng.random((40, 60)) < 0.5
    r, t = refine_many(rs, ts, obj, img, kk, masks)
    mine = ((reprojection_many(r, t, obj, img, kk) ** 2) * masks).sum(1)
    start = ((reprojection_many(rs, ts, obj, img, kk) ** 2) * masks).sum(1)
    for h in range(40):
        rv, tv = cv2.solvePnPRefineLM(obj[masks[h]].reshape(-1, 1, 3), img[masks[h]].reshape(-1, 1, 2), kk, None,
                                      cv2.Rodrigues(rs[h])[0], ts[h].reshape(3, 1).copy())
        theirs = (reprojection_many(cv2.Rodrigues(rv)[0][None], tv.reshape(1, 3), obj, img, kk)[0] ** 2)[masks[h]].sum()
        assert mine[h] <= theirs * (1 + 1e-6) + 1e-9 and mine[h] < start[h]
    np.testing.assert_allclose(np.einsum("hij,hkj->hik", r, r), np.tile(np.eye(3), (40, 1, 1)), atol=1e-9)
    # in groups of similar inlier counts (each padded to its own largest): the same poses, up to the last damped
    # steps of a group that stopped on its own
    for group in (8, 16):
        rg, tg = refine_many(rs, ts, obj, img, kk, masks, group=group)
        np.testing.assert_allclose(rg, r, atol=1e-8)
        np.testing.assert_allclose(tg, t, atol=1e-8)
    r1, t1 = refine_many(rs, ts, obj, img, kk, masks, group=0)             # 0: one batch
    r40, t40 = refine_many(rs, ts, obj, img, kk, masks, group=40)          # as large as the batch: one batch too
    np.testing.assert_array_equal(r1, r40)
    np.testing.assert_array_equal(t1, t40)


def test_plan_support_prefers_the_true_pose(rng):
    sp, t, pix, plan, _ = scene(rng)
    off = t.copy()
    off[:3, 3] += [0.05, 0.0, 0.0]
    rs, ts = np.stack([t[:3, :3], off[:3, :3]]), np.stack([t[:3, 3], off[:3, 3]])
    s, best = plan_support(rs, ts, heaviest(plan, 4), pix, sp, K160.matrix(), 2.0)
    assert s[0] > 2 * s[1]
    assert best.shape == (2, len(pix))
    # under the true pose most patches are associated with a superpoint that projects onto them
    e = reprojection_errors(t, K160, sp[best[0]], pix)
    assert (e < 4.0).mean() > 0.5


def test_plan_pnp_finds_the_pose_where_the_heaviest_matches_are_mostly_wrong(rng):
    """A fifth of the patches right, each with a decoy; RANSAC on the mutual maxima has ~10 % inliers."""
    sp, t, pix, plan, good = scene(rng, right=0.2)
    r = plan_pnp(plan, pix, sp, K160.matrix(), 4.0, seed=3, cv2=cv2, hypotheses=3000)
    assert r.transformation is not None and r.num_hypotheses > 3000
    np.testing.assert_allclose(r.transformation, t, atol=1e-2)              # 0.5 px pixel noise
    assert r.correspondences.shape == (len(pix), 3) and r.score > 0
    # the association under the pose finds the true superpoint even for patches whose heaviest was wrong
    e = reprojection_errors(t, K160, sp[r.correspondences[:, 1].astype(int)], pix)
    assert (e[~good] < 4.0).mean() > 0.5
    again = plan_pnp(plan, pix, sp, K160.matrix(), 4.0, seed=3, cv2=cv2, hypotheses=3000)
    np.testing.assert_array_equal(again.transformation, r.transformation)   # same seed, same answer
    # the counting step's chunk (poses counted at a time) changes the arrays' size only, not one count
    other = plan_pnp(plan, pix, sp, K160.matrix(), 4.0, seed=3, cv2=cv2, hypotheses=3000, chunk=7)
    np.testing.assert_array_equal(other.transformation, r.transformation)


def test_associate_takes_each_patchs_superpoint_that_fits_the_pose(rng):
    """Under the true pose every right patch gets its true superpoint, although a decoy holds 40 % of its mass;
    the mass column is the plan's."""
    sp, t, pix, plan, good = scene(rng)
    corr = associate(plan, t, pix, sp, K160.matrix(), 4.0)
    j = corr[:, 1].astype(int)
    err = reprojection_many(t[None, :3, :3], t[None, :3, 3], sp[j], pix, K160.matrix())[0]
    assert corr.shape == (len(pix), 3) and np.array_equal(corr[:, 0], np.arange(len(pix)))
    assert (err[good] < 2.0).all()
    np.testing.assert_array_equal(corr[:, 2], plan[np.arange(len(pix)), j])


@pytest.mark.parametrize("shape", [(2, 50), (50, 2), (0, 10)])
def test_plan_pnp_without_enough_patches_or_superpoints_gives_no_pose(rng, shape):
    plan = rng.random(shape)
    pix = rng.uniform(0, 100, (shape[0], 2))
    sp = rng.uniform(-1, 1, (shape[1], 3)) + [0, 0, 3]
    r = plan_pnp(plan, pix, sp, K160.matrix(), 4.0, 0, cv2)
    assert r.transformation is None and r.score == 0.0 and r.correspondences.shape == (0, 3)


def test_plan_pnp_on_noise_finds_no_pose_with_a_high_inlier_bar(rng):
    plan = rng.random((40, 60))
    pix = rng.uniform([0, 0], [160, 120], (40, 2))
    sp = rng.uniform(-1, 1, (60, 3)) + [0, 0, 3]
    assert plan_pnp(plan, pix, sp, K160.matrix(), 1.0, 0, cv2, hypotheses=500, min_inliers=20).transformation is None


def test_an_unknown_pose_method_is_refused_at_load(monkeypatch):
    """(The manifest's config is sealed into the graphs, so a bad method is set through the defaults here.)"""
    from service.errors import ModelContractError
    from service.pipeline import image_to_cloud
    assert "method" not in json.loads((GOLDEN_I2C / "manifest.json").read_text())["config"].get("pose", {})
    monkeypatch.setitem(image_to_cloud.PNP_DEFAULTS, "method", "magic")
    with pytest.raises(ModelContractError, match="pose.method"):
        image_to_cloud.I2CModel.load(GOLDEN_I2C, 1)


# ------------------------------------------------------------------------------------- the chains' repeat stop

@pytest.mark.parametrize("reads_noise", [True, False])
def test_i2c_chains_stop_when_a_plan_repeats(reads_noise, monkeypatch):
    """A denoiser that ignores x_T gives every chain the same plan: the first repeat ends the chains. One that
    reads it gives each chain its own plan, and all num_hypotheses run."""
    import service.pipeline.image_to_cloud as i2c
    from service.pipeline.sampler import SampleResult

    calls = []

    def fake_sample(denoiser, schedule, feats, shape, rng, scale, on_step=None, noise="gaussian"):
        calls.append(1)
        x = np.full(shape, 0.5, np.float32)
        if reads_noise:
            x += rng.uniform(0, 1e-2, shape).astype(np.float32)                # a different plan per seed
        return SampleResult(x, [])

    class Graph:
        def run(self, **kw):
            return {"img_feats": np.zeros((1, 4, 8), np.float32), "cloud_feats": np.zeros((1, 5, 8), np.float32)}

    m = object.__new__(i2c.I2CModel)
    m.backbone, m.denoiser, m.needs_color, m.noise = Graph(), None, False, "deformable"
    m.manifest = type("M", (), {"data": {"schedule": {"alpha_bar": [0.5] * 1000, "timesteps": [999, 0],
                                                       "num_train_timesteps": 1000}}})()
    ci = type("CI", (), {"patch_feats": None, "point_feats": None, "points_c": np.zeros((5, 3), np.float32),
                         "normals_c": None})()
    monkeypatch.setattr(i2c, "sample", fake_sample)
    plans, steps, _ = m.plans(np.zeros((8, 8, 3), np.float32), np.zeros((4, 2), np.float32), ci, None, 0, 4,
                              lambda *a: None)
    assert steps == 1
    assert len(plans) == (4 if reads_noise else 1) and len(calls) == (4 if reads_noise else 2)


# ------------------------------------------------------------------------------------- trained i2c, end to end

TRAINED_I2C = DEFAULT_I2C_MODEL_DIR        # the served model: its version is bumped in service.settings only


@pytest.fixture(scope="module")
def dev_view():
    """A development view (training range, never trained on: the i2c model saw seeds < 3,000) where the
    served route registers: the plan's pose is ~7 cm off, the photometric refinement brings it under 1 cm."""
    from models.data.rgbd import make_rgbd_sample
    return make_rgbd_sample(99_207, 640, 480)


@pytest.mark.skipif(not (TRAINED_I2C / "manifest.json").is_file(), reason="trained i2c model not in artifacts/")
@pytest.mark.parametrize("photometric,search", [(True, 2), (True, 0), (False, 2)])
def test_trained_i2c_registers_a_development_view_from_rgb_only(dev_view, photometric, search, monkeypatch):
    from service.pipeline.image_to_cloud import I2CModel, ImageToCloudPipeline
    from service.pipeline.images import Intrinsics
    s = dev_view
    m = I2CModel.load(TRAINED_I2C, 2)
    m.pose_cfg["photometric"] = photometric
    m.pose_cfg["photometric_search_rounds"] = search
    pipe = ImageToCloudPipeline(None, m)                                  # route matching needs no rigid model
    k = Intrinsics(float(s.K[0, 0]), float(s.K[1, 1]), float(s.K[0, 2]), float(s.K[1, 2]))
    r = pipe._rgb(s.image, s.cloud, k, None, 0, 3, lambda *a: None, s.cloud_colors.astype(np.float64) / 255.0)
    assert r.num_chains == 1                                              # S = 1: the chains repeat one plan
    d = (s.cloud @ r.transformation[:3, :3].T + r.transformation[:3, 3]) - \
        (s.cloud @ s.T_cloud_to_camera[:3, :3].T + s.T_cloud_to_camera[:3, 3])
    rmse = float(np.sqrt((d ** 2).sum(1).mean()))
    assert r.registered and r.route == "matching"
    if photometric:
        assert r.photometric_refinement is not None and r.photometric_refinement["kept"]
        assert rmse < 0.02 and "photometric" in r.timings_ms
        assert r.photometric_refinement["explained"] > 0.9 and r.status == "ok"
        assert r.photometric_refinement["search_rounds"] == search               # 0: the search is off
        assert search or not r.photometric_refinement["search_improved"]
        # the JSON answer: a non-finite cost (nothing visible) is left out, never sent as NaN / Infinity
        import dataclasses

        from service.schemas import image_to_cloud_response
        bad = dataclasses.replace(r, photometric_refinement={**r.photometric_refinement, "cost_before": float("inf")})
        body = image_to_cloud_response(bad, "req-1")
        json.dumps(body, allow_nan=False)
        assert "cost_before" not in body["photometric_refinement"] and body["photometric_refinement"]["kept"]
        assert body["status"] == "ok"
    else:
        assert r.photometric_refinement is None and 0.02 < rmse < 0.2   # the plan's pose alone: close, coarse
        assert r.status == "uncertain"                                  # no photometric evidence
