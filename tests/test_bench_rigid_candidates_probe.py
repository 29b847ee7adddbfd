"""bench/rigid_candidates_probe.py's pieces without a model: translation voting and the margin sweep."""
from __future__ import annotations

import numpy as np

from bench.rigid_candidates_probe import margin_recall, vote
from tests.conftest import random_rigid


def test_vote_finds_the_translation_most_pairs_agree_on():
    rng = np.random.default_rng(1)
    t = random_rigid(rng)
    s = rng.uniform(-2, 2, (200, 3))
    r = s @ t[:3, :3].T + t[:3, 3]
    r[120:] = rng.uniform(-20, 20, (80, 3))               # 40 % outliers, none near the true translation
    got = vote(t[:3, :3], s, r)
    np.testing.assert_allclose(got, t[:3, 3], atol=1e-9)  # the inliers' mean is exact
    assert vote(t[:3, :3], s[:0], r[:0]) is None


def test_margin_recall_replaces_only_above_the_margin():
    rows = [{"served": False, "best_conf": True, "conf_served": 0.1, "conf_best": 0.5},    # rescued if m < 0.4
            {"served": True, "best_conf": False, "conf_served": 0.2, "conf_best": 0.25},   # lost if m < 0.05
            {"served": True, "best_conf": True, "conf_served": 0.9, "conf_best": 0.8}]     # never replaced
    assert margin_recall(rows, 0.0) == round(2 / 3, 4)
    assert margin_recall(rows, 0.1) == 1.0
    assert margin_recall(rows, 0.45) == round(2 / 3, 4)
