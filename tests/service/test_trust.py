"""Tier 1, NumPy: trust features, the logistic + Platt calibration, thresholds, AUROC and ECE."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from service.pipeline.pose import apply_transform, extract_correspondences, make_transform
from service.pipeline.trust import (FEATURES, Calibration, Descriptors, auroc, choose_thresholds,
                                    descriptor_agreement, fit_logistic, free_space, inlier_extent, mutual_mask,
                                    out_of_fold_logits, reliability, trust_features)
from tests.conftest import random_rigid


def test_auroc_known_values():
    assert auroc([0.9, 0.8, 0.1, 0.2], [True, True, False, False]) == 1.0
    assert auroc([0.1, 0.2, 0.9, 0.8], [True, True, False, False]) == 0.0
    assert auroc([0.5, 0.5, 0.5, 0.5], [True, False, True, False]) == 0.5
    assert auroc([0.3, 0.6, 0.6, 0.9], [False, True, False, True]) == pytest.approx(0.875)
    assert np.isnan(auroc([0.1, 0.2], [True, True]))


def test_reliability_perfect_and_overconfident():
    rng = np.random.default_rng(0)
    c = rng.uniform(0, 1, 20000)
    y = rng.uniform(0, 1, 20000) < c                                       # calibrated by construction
    ece, table = reliability(c, y)
    assert ece < 0.02 and sum(b["n"] for b in table) == 20000
    ece_bad, _ = reliability(np.full(1000, 0.95), rng.uniform(0, 1, 1000) < 0.5)
    assert ece_bad == pytest.approx(0.45, abs=0.05)


def test_fit_logistic_recovers_weights():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(5000, 2))
    y = (rng.uniform(size=5000) < 1 / (1 + np.exp(-(2.0 * x[:, 0] - 1.0 * x[:, 1] + 0.5)))).astype(float)
    w, b = fit_logistic(x, y, l2=0.0)
    np.testing.assert_allclose(w, [2.0, -1.0], atol=0.15)
    assert b == pytest.approx(0.5, abs=0.1)


# ---------------------------------------------------------------- features

def test_mutual_mask_matches_the_plan():
    rng = np.random.default_rng(4)
    plan = rng.uniform(0, 1, (40, 30)) ** 4
    corr = extract_correspondences(plan, 0.2)
    brute = np.array([plan[int(r)].argmax() == int(c) and plan[:, int(c)].argmax() == int(r) for r, c, _ in corr])
    assert len(corr) > 20 and 0 < brute.sum() < len(corr)
    np.testing.assert_array_equal(mutual_mask(corr), brute)
    assert mutual_mask(np.zeros((0, 3))).shape == (0,)


def test_inlier_extent_is_zero_on_a_plane():
    rng = np.random.default_rng(5)
    plane = np.c_[rng.uniform(-1, 1, (200, 2)), np.zeros(200)]
    box = rng.uniform(-1, 1, (200, 3))
    r = random_rigid(rng)
    assert inlier_extent(apply_transform(r, plane)) < 1e-6                 # any orientation
    assert inlier_extent(box) > 0.4
    assert inlier_extent(box[:3]) == 0.0                                   # too few to tell


def room(rng: np.random.Generator, size=(4.0, 3.0, 2.5), n: int = 12000, spacing_noise: float = 0.003) -> np.ndarray:
    """Points on the floor and the four walls of an open box (a scan of a room), centred."""
    sx, sy, sz = size
    faces = [lambda u, v: np.c_[u * sx, v * sy, np.zeros_like(u)],          # floor
             lambda u, v: np.c_[u * sx, np.zeros_like(u), v * sz],
             lambda u, v: np.c_[u * sx, np.full_like(u, sy), v * sz],
             lambda u, v: np.c_[np.zeros_like(u), u * sy, v * sz],
             lambda u, v: np.c_[np.full_like(u, sx), u * sy, v * sz]]
    pts = np.concatenate([f(rng.uniform(size=n // 5), rng.uniform(size=n // 5)) for f in faces])
    pts += rng.normal(scale=spacing_noise, size=pts.shape)
    return pts - np.array([sx, sy, sz]) / 2


def test_free_space_of_a_scan_against_itself_is_zero_and_of_a_box_inside_it_one():
    rng = np.random.default_rng(6)
    a = room(rng)
    tree = cKDTree(a)
    assert free_space(room(rng), a, tree, far=0.1) == (0.0, 0.0)          # surfaces on surfaces: nothing inside
    inner = room(rng, size=(1.0, 1.0, 1.0), n=2000)                        # a small box in the middle of the room
    ratio, share = free_space(inner, a, tree, far=0.1)
    assert ratio > 0.95 and share > 0.95
    flat = a[np.abs(a[:, 2] + 1.25) < 0.01]                                # the floor alone: no volume, no evidence
    assert free_space(inner, flat, cKDTree(flat), far=0.1) == (0.0, 0.0)


def features_for(src: np.ndarray, ref: np.ndarray, transform: np.ndarray, rng: np.random.Generator) -> dict[str, float]:
    vs = 0.05                                                              # the test rooms' spacing is ~6 cm
    st, rt = cKDTree(src), cKDTree(ref)
    d, _ = rt.query(apply_transform(transform, src), k=1, distance_upper_bound=2 * vs)
    sp = src[::60]                                                         # "superpoints"
    k = np.arange(len(sp))
    conf = rng.uniform(0.1, 1.0, len(sp))
    corr = np.r_[np.c_[k, k, conf], np.c_[k[:-1], k[1:], conf[:-1] / 2]]  # mutual i-i, and weaker i-(i+1)
    mask = rng.uniform(size=len(corr)) < 0.5
    return trust_features(transform, src, ref, st, rt, vs, float(np.isfinite(d).mean()), src[::2], corr, mask, sp,
                          support=3, num_hypotheses=3)


def test_descriptor_agreement_is_high_for_the_right_pose_and_low_for_a_wrong_one():
    rng = np.random.default_rng(11)
    ref_sp = rng.uniform(-1, 1, (120, 3))
    feats = rng.normal(size=(120, 16))                                   # distinct descriptors per superpoint
    gt = random_rigid(rng)
    src_sp = apply_transform(np.linalg.inv(gt), ref_sp[:80]) + rng.normal(0, 0.01, (80, 3))
    src_feats = feats[:80] + rng.normal(0, 0.3, (80, 16))               # the same surfaces, noisy descriptors
    share, n = descriptor_agreement(gt, src_sp, Descriptors.of(src_feats, feats, ref_sp, radius=0.05))
    assert share > 0.9 and n > 70
    wrong = gt @ make_transform(np.eye(3), np.array([0.3, 0.0, 0.0]))   # every superpoint lands elsewhere
    share_w, n_w = descriptor_agreement(wrong, src_sp, Descriptors.of(src_feats, feats, ref_sp, radius=0.2))
    assert n_w < 10 and share_w < 0.2
    far = make_transform(np.eye(3), np.array([10.0, 0.0, 0.0])) @ gt       # nothing overlaps
    assert descriptor_agreement(far, src_sp, Descriptors.of(src_feats, feats, ref_sp, radius=0.05)) == (0.0, 0)
    no_src = Descriptors.of(np.zeros((0, 16)), feats, ref_sp, radius=0.05)
    assert descriptor_agreement(gt, np.zeros((0, 3)), no_src) == (0.0, 0)


def test_trust_features_tell_a_right_pose_from_a_shifted_one():
    rng = np.random.default_rng(7)
    ref = room(rng)
    motion = random_rigid(rng)
    src = apply_transform(np.linalg.inv(motion), room(rng))               # another scan of the room, moved
    right = features_for(src, ref, motion, rng)
    wrong = features_for(src, ref, make_transform(np.eye(3), np.array([0.6, 0.0, 0.0])) @ motion, rng)
    assert list(right) == list(FEATURES)
    assert right["fitness"] > 0.95 and right["sharpness"] > 0.95 and right["free_space"] < 0.02
    assert right["support"] == 1.0 and right["log_inliers"] > right["log_mutual_inliers"] > 0
    assert wrong["free_space"] > 0.3 and wrong["free_space_share"] > 0.05
    assert wrong["sharpness"] < right["sharpness"] and wrong["fitness"] < right["fitness"]


# ---------------------------------------------------------------- calibration

def feats(rng: np.random.Generator, good: bool) -> dict[str, float]:
    """Synthetic feature rows, overlapping classes: the good ones have more and sharper support, the bad ones
    tend to cross free space."""
    g = 1.0 if good else 0.0
    return {"fitness": rng.uniform(0.3, 0.9) if good else rng.uniform(0.1, 0.7),
            "sharpness": rng.uniform(0.6, 1.0) if good else rng.uniform(0.4, 0.9),
            "support": float(rng.choice([2 / 3, 1.0])) if good else float(rng.choice([1 / 3, 2 / 3, 1.0])),
            "log_inliers": rng.normal(3.5 + g, 0.8), "log_mutual_inliers": rng.normal(2.5 + g, 0.8),
            "inlier_extent": rng.uniform(0.05, 0.4) if good else rng.uniform(0.0, 0.25),
            "free_space": rng.uniform(0.0, 0.2) if good else rng.uniform(0.0, 0.6),
            "free_space_share": rng.uniform(0.0, 0.05) if good else rng.uniform(0.0, 0.2),
            "descriptor_agreement": rng.uniform(0.2, 0.8) if good else rng.uniform(0.05, 0.4),
            "log_descriptor_agreeing": rng.normal(4.5, 0.5) if good else rng.normal(3.2, 0.5)}


def test_calibration_fit_thresholds_and_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    labels = rng.uniform(size=400) < 0.6
    rows = [feats(rng, bool(g)) for g in labels]
    cal = Calibration.fit(rows, labels, {"pairs": 400}, groups=[k // 4 for k in range(400)])
    conf = np.array([cal.confidence(r) for r in rows])
    assert auroc(conf, labels) > 0.95
    cv = cal.meta["cross_validated"]
    assert 0.9 < cv["auroc"] < auroc(conf, labels) and cv["failed_rate_correct"] <= 0.03
    assert cv["failed_rate_wrong"] > 0.3 and cv["ece"] < 0.1
    statuses = [cal.status(c) for c in conf]
    assert np.mean([s == "failed" for s, g in zip(statuses, labels) if g]) <= 0.05
    assert np.mean([g for s, g in zip(statuses, labels) if s == "ok"]) >= 0.95
    assert 0.0 < cal.thresholds["failed"] <= cal.thresholds["ok"] < 1.0
    cal.save(tmp_path / "calibration.json")
    back = Calibration.load(tmp_path / "calibration.json")
    assert back.platt == cal.platt and back.confidence(rows[0]) == pytest.approx(cal.confidence(rows[0]))


def test_confidence_is_platt_on_the_logit():
    rng = np.random.default_rng(8)
    cal = Calibration.fit([feats(rng, g) for g in (True, False) * 40], [True, False] * 40, {})
    f = feats(rng, True)
    a, c = cal.platt = [0.5, -1.0]
    assert cal.confidence(f) == pytest.approx(1 / (1 + np.exp(-(a * cal.logit(f) + c))))


def test_platt_is_near_identity_for_a_well_specified_model():
    rng = np.random.default_rng(9)
    x = rng.normal(size=(6000, len(FEATURES)))
    y = rng.uniform(size=6000) < 1 / (1 + np.exp(-(1.5 * x[:, 0] - 1.0 * x[:, 1])))
    rows = [dict(zip(FEATURES, v)) for v in x]
    cal = Calibration.fit(rows, y, {}, l2=0.0)
    assert cal.platt[0] == pytest.approx(1.0, abs=0.1) and cal.platt[1] == pytest.approx(0.0, abs=0.1)


def test_platt_tempers_an_overfit_model():
    """Few rows, many useless features: the fit is overconfident out of sample; the out-of-fold Platt step
    must shrink the logit (a < 1), which fitting on the in-sample logits would not do."""
    rng = np.random.default_rng(10)
    x = rng.normal(size=(60, len(FEATURES)))
    y = rng.uniform(size=60) < 1 / (1 + np.exp(-x[:, 0]))
    cal = Calibration.fit([dict(zip(FEATURES, v)) for v in x], y, {}, l2=1e-3)
    assert cal.platt[0] < 0.8


def test_out_of_fold_logits_never_see_their_own_group():
    rng = np.random.default_rng(11)
    x = rng.normal(size=(200, 3))
    y = (x[:, 0] + rng.normal(scale=0.5, size=200) > 0).astype(float)
    groups = [k // 10 for k in range(200)]
    z = out_of_fold_logits(x, y, groups)
    y2 = y.copy()
    y2[:10] = 1 - y2[:10]                                                  # relabel group 0 only
    z2 = out_of_fold_logits(x, y2, groups)
    np.testing.assert_allclose(z2[:10], z[:10])                            # its own logits do not move
    assert np.abs(z2[10:] - z[10:]).max() > 1e-3                           # the other folds' do


def test_choose_thresholds():
    conf = np.linspace(0.0, 1.0, 101)
    y = conf >= 0.5                                                        # 51 correct, from 0.50 up
    th = choose_thresholds(conf, y, max_failed_correct=0.03, ok_precision=0.95)
    assert th["failed"] == pytest.approx(0.51)                             # floor(0.03 * 51) = 1 correct below
    assert np.mean(conf[y] < th["failed"]) <= 0.03
    assert th["ok"] == pytest.approx(0.51)                                 # all from 0.5 up are right, >= failed
    y[-1] = False                                                          # the most confident answer is wrong:
    assert choose_thresholds(conf, y)["ok"] == pytest.approx(0.51)         # still 50/51 right from 0.5 up
    y[50:60] = False                                                       # 0.50-0.59 wrong: ok from 0.60 needs
    assert choose_thresholds(conf, y, max_failed_correct=0.0)["ok"] == pytest.approx(0.6)   # 40/41 >= 0.95
    assert choose_thresholds(conf, np.zeros(101, bool))["ok"] == 1.0       # nothing is ever right: never ok


def test_calibration_with_other_features_is_refused(tmp_path):
    rng = np.random.default_rng(3)
    cal = Calibration.fit([feats(rng, g) for g in (True, False) * 20], [True, False] * 20, {})
    cal.features = ["fitness"]
    cal.save(tmp_path / "c.json")
    with pytest.raises(ValueError, match="features"):
        Calibration.load(tmp_path / "c.json")


def test_calibration_without_platt_loads_as_plain_logistic(tmp_path):
    rng = np.random.default_rng(12)
    cal = Calibration.fit([feats(rng, g) for g in (True, False) * 20], [True, False] * 20, {})
    d = json.loads(json.dumps(cal.__dict__))
    del d["platt"]
    (tmp_path / "c.json").write_text(json.dumps(d))
    back = Calibration.load(tmp_path / "c.json")
    f = feats(rng, True)
    assert back.platt == [1.0, 0.0] and back.confidence(f) == pytest.approx(1 / (1 + np.exp(-back.logit(f))))


def hand_calibration(weights: dict[str, float]) -> Calibration:
    """Standardisation = identity, so a feature's contribution is platt_a * weight * value."""
    return Calibration(list(FEATURES), [0.0] * len(FEATURES), [1.0] * len(FEATURES),
                       [weights.get(k, 0.0) for k in FEATURES], 0.0, {"failed": 0.3, "ok": 0.7}, {}, [2.0, 0.0])


def test_reasons_name_the_features_that_lower_confidence_largest_first():
    cal = hand_calibration({"fitness": -0.5, "support": 1.0, "free_space": -1.0, "free_space_share": -1.0,
                            "sharpness": 1.0})
    f = {k: 0.0 for k in FEATURES} | {"support": -2.0, "free_space": 1.0, "free_space_share": 0.5, "fitness": 3.0,
                                      "sharpness": 0.2}
    assert cal.contributions(f)["support"] == pytest.approx(-4.0)          # platt a * w * z
    r = cal.reasons(f)
    assert [x["feature"] for x in r] == ["support", "free_space"]          # fitness: weight against its sense
    assert r[0]["effect"] == pytest.approx(-4.0) and r[0]["value"] == -2.0 and "disagree" in r[0]["why"]
    assert all(x["effect"] < -0.5 for x in r)                              # sharpness raises it: not a reason
    assert cal.reasons(f, top=1) == r[:1]
    assert cal.reasons({k: 0.0 for k in FEATURES}) == []                   # an average answer: nothing to say


def test_reasons_on_the_committed_model_for_two_different_rooms():
    """A non-overlapping pair (training-range scenes) comes back failed, with reasons; a right answer has none."""
    from models.data.synthetic import make_scene_fragments
    from service.pipeline import RegistrationPipeline
    from tests.conftest import TRAINED
    if not (TRAINED / "calibration.json").exists():
        pytest.skip(f"no trained, calibrated artifacts at {TRAINED}")
    pipe = RegistrationPipeline.load(TRAINED, threads=2)
    a, b = make_scene_fragments(50_010)[0].points, make_scene_fragments(50_011)[1].points
    r = pipe.register(a, b)
    assert r.status == "failed" and r.trust_reasons, (r.status, r.confidence)
    assert [x["effect"] for x in r.trust_reasons] == sorted(x["effect"] for x in r.trust_reasons)
    assert {x["feature"] for x in r.trust_reasons} <= set(FEATURES)
    ok = pipe.register(a, a)
    assert ok.status == "ok" and ok.trust_reasons == []


def test_http_response_carries_the_reasons():
    """POST /register on the committed model: the same pair's reasons reach the JSON answer."""
    from models.data.synthetic import make_scene_fragments
    from tests.conftest import TRAINED, make_client
    from tests.service.test_api import ply_bytes
    if not (TRAINED / "calibration.json").exists():
        pytest.skip(f"no trained, calibrated artifacts at {TRAINED}")
    a, b = make_scene_fragments(50_010)[0].points, make_scene_fragments(50_011)[1].points
    for client in make_client(TRAINED, ort_threads=2):
        r = client.post("/register", files={"source": ("a.ply", ply_bytes(a)), "target": ("b.ply", ply_bytes(b))})
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["status"] == "failed" and body["trust_reasons"]
        assert set(body["trust_reasons"][0]) == {"feature", "value", "effect", "why"}


def test_an_answer_that_is_not_ok_escalates_to_more_chains():
    """The committed model: two different rooms are not ok after 3 chains, so 5 more run (8 hypotheses, chains
    0..7, the timings add up); with escalate_to=None it stays at 3; a right answer never escalates."""
    from models.data.synthetic import make_scene_fragments
    from service.pipeline import ESCALATE_HYPOTHESES, RegistrationPipeline
    from tests.conftest import TRAINED
    if not (TRAINED / "calibration.json").exists():
        pytest.skip(f"no trained, calibrated artifacts at {TRAINED}")
    pipe = RegistrationPipeline.load(TRAINED, threads=2)
    a, b = make_scene_fragments(50_010)[0].points, make_scene_fragments(50_011)[1].points
    r = pipe.register(a, b)
    assert r.status != "ok" and ESCALATE_HYPOTHESES == 8
    assert sorted(h.chain for h in r.hypotheses) == list(range(8))
    assert r.timings_ms["total"] >= r.timings_ms["chains"] + r.timings_ms["refine"]
    fixed = pipe.register(a, b, escalate_to=None)
    assert sorted(h.chain for h in fixed.hypotheses) == [0, 1, 2]
    ok = pipe.register(a, a)
    assert ok.status == "ok" and len(ok.hypotheses) == 3
    pipe.confidence_ranking = False                       # the earlier ranking: by fitness alone
    by_fitness = pipe.register(a, b, escalate_to=None)
    scores = [h.score for h in by_fitness.hypotheses]
    assert scores == sorted(scores, reverse=True)


def test_http_escalates_only_when_the_request_names_no_k(monkeypatch):
    from service.pipeline import RegistrationPipeline
    from tests.conftest import GOLDEN, make_client
    from tests.service.test_api import ply_bytes
    seen = []
    orig = RegistrationPipeline.register
    monkeypatch.setattr(RegistrationPipeline, "register",
                        lambda self, *a, **k: seen.append((k["num_hypotheses"], k["escalate_to"])) or orig(self, *a, **k))
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (3000, 3))
    files = {"source": ("s.ply", ply_bytes(pts)), "target": ("t.ply", ply_bytes(pts))}
    for client in make_client(GOLDEN, min_points=10, ort_threads=1):
        assert client.post("/register", files=files, data={"num_steps": "1"}).status_code == 200
        assert client.post("/register", files=files, data={"num_steps": "1", "num_hypotheses": "2"}).status_code == 200
    assert seen == [(3, 8), (2, None)]
