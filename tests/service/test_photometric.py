"""NumPy units: photometric refinement of a camera pose against a coloured cloud (service.pipeline.photometric)."""
from __future__ import annotations

import numpy as np
import pytest

from service.pipeline.photometric import (PhotometricResult, _affine, _bilinear, choose_and_refine, distinct_poses,
                                         keep_refined, photometric_scores, refine_photometric)
from service.pipeline.pose import make_transform

cv2 = pytest.importorskip("cv2")

K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
W, H = 320, 240


def texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth colour pattern on the wall plane (metres) -> (..., 3) in [0, 1]."""
    return np.stack([0.5 + 0.4 * np.sin(4.0 * x) * np.cos(3.0 * y), 0.5 + 0.4 * np.cos(5.0 * x + 1.0),
                     0.5 + 0.4 * np.sin(3.5 * y + 0.5)], -1)


def wall_scene(rng: np.random.Generator, textured: bool = True):
    """A wall z = 2 m in the camera frame, rendered exactly (ray-plane), and its cloud with colours under a
    different exposure (gain 0.8, offset 0.05), in a cloud frame moved by a random rigid motion."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    x, y = (u - K[0, 2]) / K[0, 0] * 2.0, (v - K[1, 2]) / K[1, 1] * 2.0
    img = texture(x, y) if textured else np.full((H, W, 3), 0.6)
    pw = np.stack([rng.uniform(-2, 2, 40000), rng.uniform(-1.5, 1.5, 40000), np.full(40000, 2.0)], 1)
    col = (texture(pw[:, 0], pw[:, 1]) if textured else np.full((40000, 3), 0.6)) * 0.8 + 0.05
    a = rng.normal(size=3)
    r, _ = cv2.Rodrigues(a / np.linalg.norm(a) * 0.7)
    gt = make_transform(r, np.array([0.3, -0.2, 0.5]))                  # cloud frame -> camera
    cloud = (pw - gt[:3, 3]) @ gt[:3, :3]
    return img.astype(np.float32), cloud, col, gt


def perturb(t: np.ndarray, deg: float, metres: float) -> np.ndarray:
    r, _ = cv2.Rodrigues(np.array([[0.3], [1.0], [0.2]]) / np.linalg.norm([0.3, 1.0, 0.2]) * np.radians(deg))
    out = t.copy()
    out[:3, :3] = r @ t[:3, :3]
    out[:3, 3] = r @ t[:3, 3] + np.array([metres, -metres / 2, metres / 3])
    return out


def err(t: np.ndarray, gt: np.ndarray, cloud: np.ndarray) -> float:
    d = (cloud @ t[:3, :3].T + t[:3, 3]) - (cloud @ gt[:3, :3].T + gt[:3, 3])
    return float(np.sqrt((d ** 2).sum(1).mean()))


def test_refinement_pulls_a_nearby_pose_onto_the_texture(rng):
    img, cloud, col, gt = wall_scene(rng)
    start = perturb(gt, 1.5, 0.04)
    r = refine_photometric(start, img, K, cloud, col, cv2, photometric_widths=[160, 320])
    assert err(start, gt, cloud) > 0.05
    assert err(r.transformation, gt, cloud) < 0.2 * err(start, gt, cloud)
    assert r.cost_after < r.cost_before and keep_refined(r)
    assert r.moved_m > 0.01 and r.turned_deg > 0.5 and r.visible > 1000
    assert r.explained > 0.9                                           # the texture explains the image
    again = refine_photometric(start, img, K, cloud, col, cv2, photometric_widths=[160, 320])
    np.testing.assert_array_equal(again.transformation, r.transformation)


def test_the_true_pose_stays_put(rng):
    img, cloud, col, gt = wall_scene(rng)
    r = refine_photometric(gt, img, K, cloud, col, cv2)
    assert err(r.transformation, gt, cloud) < 5e-3


def test_a_blank_wall_gives_nothing_to_refine(rng):
    """No texture: no gradient, no step that lowers the cost; the pose is kept where it was."""
    img, cloud, col, gt = wall_scene(rng, textured=False)
    start = perturb(gt, 1.5, 0.04)
    r = refine_photometric(start, img, K, cloud, col, cv2)
    assert err(r.transformation, start, cloud) < 1e-3 and not keep_refined(r)


def test_a_pose_that_sees_nothing_is_returned_unchanged(rng):
    img, cloud, col, gt = wall_scene(rng)
    away = gt.copy()
    away[:3, 3] += [0, 0, -10.0]                                        # the wall is behind the camera
    r = refine_photometric(away, img, K, cloud, col, cv2)
    np.testing.assert_array_equal(r.transformation, away)
    assert not np.isfinite(r.cost_before) and not keep_refined(r) and r.visible == 0


def test_keep_refined_needs_a_lower_cost_and_most_of_the_view():
    t = np.eye(4)
    assert keep_refined(PhotometricResult(t, 0.01, 0.005, 900, 1000, 0.9, 0.1, 1.0))
    assert not keep_refined(PhotometricResult(t, 0.01, 0.012, 900, 1000, 0.9, 0.1, 1.0))     # worse
    assert not keep_refined(PhotometricResult(t, 0.01, 0.001, 400, 1000, 0.9, 0.1, 1.0))     # looked away
    assert not keep_refined(PhotometricResult(t, np.inf, np.inf, 0, 0, -np.inf, 0.0, 0.0))


def test_matching_status_rule():
    from service.pipeline.image_to_cloud import matching_status
    assert matching_status(False, None, 0.7) == "failed"
    assert matching_status(True, None, 0.7) == "uncertain"                    # no colours: no evidence
    assert matching_status(True, {"kept": True, "explained": 0.8}, 0.7) == "ok"
    assert matching_status(True, {"kept": True, "explained": 0.6}, 0.7) == "uncertain"
    assert matching_status(True, {"kept": False, "explained": None}, 0.7) == "uncertain"


# ------------------------------------------------------------------------------------- choosing among hypotheses

def test_scores_rank_the_true_pose_first_and_equal_a_direct_fit(rng):
    """R^2 of the colour fit: highest at the true pose, lower the further off; and, for one pose, the value a
    direct fit (bilinear samples, per-channel least squares) gives."""
    img, cloud, col, gt = wall_scene(rng)
    poses = np.stack([gt, perturb(gt, 2.0, 0.05), perturb(gt, 6.0, 0.2), perturb(gt, 20.0, 0.6)])
    pick = rng.choice(len(cloud), 3000, replace=False)
    sc = photometric_scores(poses, img, K, cloud[pick], col[pick], cv2, width=160)
    assert sc[0] > 0.9 and np.all(np.diff(sc) < 0)
    from service.pipeline.photometric import _level
    lv = _level(img, 160, cv2)
    k2 = np.array([[K[0, 0] / 2, 0, (K[0, 2] + 0.5) / 2 - 0.5], [0, K[1, 1] / 2, (K[1, 2] + 0.5) / 2 - 0.5], [0, 0, 1]])
    pc = cloud[pick] @ poses[1][:3, :3].T + poses[1][:3, 3]
    u, v = k2[0, 0] * pc[:, 0] / pc[:, 2] + k2[0, 2], k2[1, 1] * pc[:, 1] / pc[:, 2] + k2[1, 2]
    ins = (u >= 0.5) & (u <= 160 - 1.5) & (v >= 0.5) & (v <= 120 - 1.5)
    obs = _bilinear(lv, u[ins], v[ins]).astype(np.float64)
    a, b = _affine(obs, col[pick][ins])
    r2 = 1 - ((obs - a * col[pick][ins] - b) ** 2).sum() / ((obs - obs.mean(0)) ** 2).sum()
    assert sc[1] == pytest.approx(r2, abs=1e-4)
    # poses scored a chunk at a time: the chunk changes only the products' rounding (BLAS blocks by size)
    for chunk in (1, 3, 128):
        np.testing.assert_allclose(photometric_scores(poses, img, K, cloud[pick], col[pick], cv2, width=160,
                                                      chunk=chunk), sc, rtol=1e-12, atol=1e-12)


def test_bilinear_planes_sample_what_the_four_corners_give(rng):
    """One gather per table at i = v0 w + u0 (value, step right, value below, its step right) gives the
    four-corner bilinear sample bit for bit, up to the last row and column a sample can read."""
    from service.pipeline.photometric import _bilinear_planes
    img = rng.random((30, 40, 3), dtype=np.float32)
    u = np.concatenate([rng.uniform(0, 39, 500), [0.0, 38.999, 39.0, 0.5]])
    v = np.concatenate([rng.uniform(0, 29, 500), [0.0, 28.999, 29.0, 28.5]])
    u0, v0 = np.minimum(u.astype(np.int64), 38), np.minimum(v.astype(np.int64), 28)
    du, dv = (u - u0).astype(np.float32), (v - v0).astype(np.float32)
    i = v0 * 40 + u0
    ref = _bilinear(img, u, v)
    for ch, (f, right, below, below_right) in enumerate(_bilinear_planes(img)):
        top = f[i] + right[i] * du
        np.testing.assert_array_equal(top + (below[i] + below_right[i] * du - top) * dv, ref[:, ch])


def test_scores_of_a_pose_that_sees_nothing_are_minus_infinity(rng):
    img, cloud, col, gt = wall_scene(rng)
    away = gt.copy()
    away[:3, 3] += np.array([0.0, 0.0, -10.0])                             # the wall behind the camera
    assert photometric_scores(away[None], img, K, cloud[:2000], col[:2000], cv2)[0] == -np.inf


def test_distinct_poses_skip_near_duplicates():
    t = np.tile(np.eye(4), (4, 1, 1))
    t[1, :3, 3] = [0.05, 0, 0]                                             # 5 cm from the first: a duplicate
    t[2, :3, 3] = [0.5, 0, 0]
    r, _ = cv2.Rodrigues(np.array([[0.0], [np.radians(30.0)], [0.0]]))
    t[3, :3, :3] = r                                                       # same centre, turned 30 degrees
    assert distinct_poses(t, 3) == [0, 2, 3]
    assert distinct_poses(t, 1) == [0]
    assert distinct_poses(np.concatenate([t, t]), 8) == [0, 2, 3]             # repeats add nothing


def test_choice_finds_the_true_pose_among_wrong_hypotheses(rng):
    """The PnP's pick is 25 cm / 8 degrees off, a second hypothesis is near the truth: the image chooses the
    second and the answer lands on the truth; with no candidates only the pick is refined (and stays off)."""
    img, cloud, col, gt = wall_scene(rng)
    wrong = perturb(gt, 8.0, 0.25)
    near = perturb(gt, 1.0, 0.03)
    poses = np.stack([wrong, perturb(gt, -15.0, 0.5), near])
    ch = choose_and_refine(poses, img, K, cloud, col, cv2, photometric_candidates=3)
    assert ch.scored == 3 and ch.refined == 3 and ch.chosen_rank == 0     # near scores best
    np.testing.assert_array_equal(ch.hypothesis, near)
    assert keep_refined(ch.refinement) and err(ch.refinement.transformation, gt, cloud) < 0.01
    only = choose_and_refine(poses, img, K, cloud, col, cv2, photometric_candidates=0)
    assert only.chosen_rank == -1 and only.scored == 0
    np.testing.assert_array_equal(only.hypothesis, wrong)
    assert err(only.refinement.transformation if keep_refined(only.refinement) else wrong, gt, cloud) > 0.05


def test_poses_around_stay_within_the_search_radius(rng):
    """around: the given pose first, then rotations (about the camera centre) of at most the given angle, camera
    centres spread by about the given distance, reproducible from the generator's seed."""
    from service.pipeline.hypotheses import pose_distance
    from service.pipeline.photometric import around
    _, _, _, gt = wall_scene(rng)
    got = around(gt, 300, 8.0, 0.1, np.random.default_rng(5))
    assert got.shape == (301, 4, 4)
    np.testing.assert_array_equal(got[0], gt)
    np.testing.assert_array_equal(got, around(gt, 300, 8.0, 0.1, np.random.default_rng(5)))
    r = got[:, :3, :3]
    np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.tile(np.eye(3), (301, 1, 1)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    angles = np.array([pose_distance(gt, t)[0] for t in got[1:]])
    assert angles.max() <= 8.0 + 1e-9 and angles.mean() > 3.0              # uniform in [0, 8]: mean 4
    centre = lambda t: -t[:3, :3].T @ t[:3, 3]                             # noqa: E731
    spread = np.array([centre(t) - centre(gt) for t in got[1:]])
    assert 0.08 < spread.std(0).mean() < 0.12 and np.abs(spread.mean(0)).max() < 0.03


def test_polish_finds_the_texture_from_further_off_and_keeps_the_start_as_reference(rng):
    """From a pose 6 degrees / 15 cm off, where one refinement falls short, the search around it lands on the
    truth; the result is measured against the start (cost_before, moved), so keep_refined still compares with it.
    No rounds: one more refinement over every level only, so never worse than the first."""
    from service.pipeline.photometric import polish
    img, cloud, col, gt = wall_scene(rng)
    start = perturb(gt, 6.0, 0.15)
    first = refine_photometric(start, img, K, cloud, col, cv2, photometric_widths=[160, 320])
    got = polish(first, start, img, K, cloud, col, cv2, photometric_search_rounds=2,
                 photometric_widths=[160, 320])
    assert err(got.transformation, gt, cloud) < 0.01 < err(first.transformation, gt, cloud)
    assert got.explained > first.explained and keep_refined(got)
    assert got.cost_before == first.cost_before and got.visible_before == first.visible_before
    assert got.moved_m == pytest.approx(float(np.linalg.norm(
        got.transformation[:3, :3].T @ got.transformation[:3, 3] - start[:3, :3].T @ start[:3, 3])))
    none = polish(first, start, img, K, cloud, col, cv2, photometric_search_rounds=0, photometric_widths=[160, 320])
    assert none.explained >= first.explained - 1e-9 and none.cost_before == first.cost_before


def test_affine_fit_equals_the_centred_least_squares_and_clips_the_gain(rng):
    """_affine's sums from one product equal the textbook centred fit; a flat channel gets gain 1, a
    negative or huge gain is clipped to [0.25, 4]."""
    col = rng.uniform(0, 1, (5000, 3))
    obs = (col * np.array([0.7, 1.3, 2.0]) + np.array([0.1, -0.05, 0.02]) + rng.normal(0, 0.01, (5000, 3)))
    a, b = _affine(obs.astype(np.float32), col)
    cm, om = col.mean(0), obs.astype(np.float32).astype(np.float64).mean(0)
    ref = ((col - cm) * (obs.astype(np.float32) - om)).mean(0) / ((col - cm) ** 2).mean(0)
    np.testing.assert_allclose(a, ref, atol=1e-10)
    np.testing.assert_allclose(b, om - ref * cm, atol=1e-10)
    flat = col.copy()
    flat[:, 1] = 0.5
    a2, _ = _affine(np.stack([obs[:, 0], obs[:, 1], -10 * col[:, 2]], 1), flat)
    assert a2[1] == 1.0 and a2[2] == 0.25


def test_choice_hands_its_quick_refinement_to_the_search(rng):
    """refine_fully=False: the same choice, but the Choice's refinement is the winner's quick one (measured at the
    quick level), and polish goes on from it without refining it again; its answer is measured at the finest
    level against the start, as a full choice's would be."""
    from service.pipeline.photometric import polish
    img, cloud, col, gt = wall_scene(rng)
    poses = np.stack([perturb(gt, 8.0, 0.25), perturb(gt, -15.0, 0.5), perturb(gt, 1.0, 0.03)])
    full = choose_and_refine(poses, img, K, cloud, col, cv2, photometric_candidates=3, photometric_widths=[160, 320])
    quick = choose_and_refine(poses, img, K, cloud, col, cv2, photometric_candidates=3, photometric_widths=[160, 320],
                              refine_fully=False)
    np.testing.assert_array_equal(quick.hypothesis, full.hypothesis)
    np.testing.assert_array_equal(quick.start, full.start)
    np.testing.assert_array_equal(quick.refinement.transformation, quick.start)
    assert quick.refinement.measured_at == (160, 5000) and full.refinement.measured_at == (320, 15000)
    got = polish(quick.refinement, quick.start, img, K, cloud, col, cv2, photometric_search_rounds=1,
                 photometric_widths=[160, 320])
    assert got.measured_at == (320, 15000) and keep_refined(got) and err(got.transformation, gt, cloud) < 0.02
    at_start = refine_photometric(quick.start, img, K, cloud, col, cv2, photometric_widths=[320],
                                  photometric_iterations=0)
    np.testing.assert_array_equal(at_start.transformation, quick.start)
    assert got.cost_before == at_start.cost_before and got.visible_before == at_start.visible_before
    assert isinstance(got.search_improved, bool)


def test_the_plans_support_can_outweigh_the_colours_and_the_pick_can_join_the_candidates(rng):
    """The choice's criterion is explained + plan_weight * support / best support: at weight 0 the
    colours choose the hypothesis near the truth; a plan that supports another ten times more, weighted heavily,
    chooses that one. with_pick (served): the PnP's own pick (poses[0]) is refined too when no candidate agrees
    with it."""
    img, cloud, col, gt = wall_scene(rng)
    near, other = perturb(gt, 1.0, 0.03), perturb(gt, 12.0, 0.3)       # distinct: 10 degrees / 0.2 m apart
    poses = np.stack([other, near])
    support = np.array([10.0, 1.0])
    by_colour = choose_and_refine(poses, img, K, cloud, col, cv2, photometric_candidates=2, support=support,
                                  photometric_plan_weight=0.0)
    np.testing.assert_array_equal(by_colour.hypothesis, near)
    by_plan = choose_and_refine(poses, img, K, cloud, col, cv2, photometric_candidates=2, support=support,
                                photometric_plan_weight=5.0)
    np.testing.assert_array_equal(by_plan.hypothesis, other)
    # the pick (poses[0], 8 degrees off) scores below the near one: one candidate refines only near; with_pick both
    three = np.stack([perturb(gt, 8.0, 0.25), near, perturb(gt, -15.0, 0.5)])
    one = choose_and_refine(three, img, K, cloud, col, cv2, photometric_candidates=1, photometric_with_pick=False)
    both = choose_and_refine(three, img, K, cloud, col, cv2, photometric_candidates=1, photometric_with_pick=True)
    assert one.refined == 1 and both.refined == 2
    np.testing.assert_array_equal(both.hypothesis, near)                # the colours still choose
