"""Tier 1, NumPy: trust features, the logistic calibration, AUROC and ECE."""
from __future__ import annotations

import numpy as np
import pytest

from service.pipeline.trust import FEATURES, Calibration, auroc, fit_logistic, reliability, trust_features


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


def feats(rng, good: bool) -> dict[str, float]:
    f = trust_features(fitness=rng.uniform(0.5, 0.9) if good else rng.uniform(0.05, 0.4), inlier_rmse=0.015,
                       voxel=0.025, best_score=rng.uniform(0.4, 0.8) if good else rng.uniform(0.0, 0.3),
                       support=3 if good else 1, num_hypotheses=3, ambiguity=0.0 if good else 0.6,
                       inlier_ratio=0.3, num_inliers=100, matched_mass=0.5)
    assert set(f) == set(FEATURES)
    return f


def test_calibration_fit_thresholds_and_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    labels = rng.uniform(size=400) < 0.6
    rows = [feats(rng, bool(g)) for g in labels]
    cal = Calibration.fit(rows, labels, {"pairs": 400})
    conf = np.array([cal.confidence(r) for r in rows])
    assert auroc(conf, labels) > 0.99
    statuses = [cal.status(c) for c in conf]
    assert np.mean([s == "failed" for s, g in zip(statuses, labels) if g]) <= 0.03
    assert cal.thresholds["failed"] <= cal.thresholds["ok"]
    cal.save(tmp_path / "calibration.json")
    back = Calibration.load(tmp_path / "calibration.json")
    assert back.confidence(rows[0]) == pytest.approx(cal.confidence(rows[0]))


def test_calibration_with_other_features_is_refused(tmp_path):
    rng = np.random.default_rng(3)
    cal = Calibration.fit([feats(rng, g) for g in (True, False) * 20], [True, False] * 20, {})
    cal.features = ["fitness"]
    cal.save(tmp_path / "c.json")
    with pytest.raises(ValueError, match="features"):
        Calibration.load(tmp_path / "c.json")
