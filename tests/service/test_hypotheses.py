"""Tier 1, NumPy: ranking of diffusion hypotheses and the ambiguity score."""
from __future__ import annotations

import numpy as np
import pytest

from service.pipeline.hypotheses import (Hypothesis, agrees, ambiguity, groups, pose_distance, rank, rank_by_confidence,
                                         support)
from tests.conftest import random_rigid


def hyp(t: np.ndarray, score: float, chain: int, inliers: int = 10) -> Hypothesis:
    return Hypothesis(t, score, 0.5, inliers, chain, np.zeros((0, 3)), np.zeros(0, bool), [])


def small_motion(deg: float, shift: float) -> np.ndarray:
    a = np.radians(deg)
    t = np.eye(4)
    t[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    t[0, 3] = shift
    return t


def test_pose_distance_of_known_motion():
    r, t = pose_distance(np.eye(4), small_motion(30.0, 0.5))
    assert r == pytest.approx(30.0, abs=1e-6) and t == pytest.approx(0.5)


def test_rank_is_by_score_then_inliers_then_chain(rng):
    a, b, c = (hyp(random_rigid(rng), s, k, n) for k, (s, n) in enumerate([(0.2, 5), (0.8, 1), (0.8, 7)]))
    assert [h.chain for h in rank([a, b, c])] == [2, 1, 0]
    assert [h.chain for h in rank([hyp(np.eye(4), 0.5, 1), hyp(np.eye(4), 0.5, 0)])] == [0, 1]


def test_ambiguity_zero_when_all_chains_agree():
    hs = rank([hyp(small_motion(d, 0.01 * d), 0.8, k) for k, d in enumerate([0.0, 1.0, 2.0])])
    assert ambiguity(hs) == 0.0 and support(hs) == 3


def test_ambiguity_is_score_share_of_disagreeing_poses():
    good, bad = np.eye(4), small_motion(180.0, 1.0)
    hs = rank([hyp(good, 0.6, 0), hyp(bad, 0.2, 1), hyp(good, 0.2, 2)])
    assert ambiguity(hs) == pytest.approx(0.2)
    assert support(hs) == 2
    # two equally supported but different alignments: the answer is a coin flip
    assert ambiguity(rank([hyp(good, 0.5, 0), hyp(bad, 0.5, 1)])) == pytest.approx(0.5)


def test_ambiguity_edge_cases():
    assert ambiguity([]) == 0.0 and ambiguity([hyp(np.eye(4), 0.9, 0)]) == 0.0
    assert ambiguity(rank([hyp(np.eye(4), 0.0, 0), hyp(small_motion(90, 2), 0.0, 1)])) == 1.0
    assert support([]) == 0


def test_agreement_thresholds():
    assert agrees(np.eye(4), small_motion(9.9, 0.19), 10.0, 0.2)
    assert not agrees(np.eye(4), small_motion(10.5, 0.0), 10.0, 0.2)
    assert not agrees(np.eye(4), small_motion(0.0, 0.25), 10.0, 0.2)


def test_groups_collect_agreeing_poses_under_the_best_scored():
    hs = rank([hyp(np.eye(4), 0.5, 0), hyp(small_motion(90.0, 1.0), 0.9, 1), hyp(small_motion(2.0, 0.01), 0.7, 2)])
    assert [[h.chain for h in g] for g in groups(hs)] == [[1], [2, 0]]


def test_rank_by_confidence_orders_distinct_poses_by_their_confidence():
    """Fitness prefers chain 1; the calibrated confidence of the other pose (chains 2 and 0 agree) is higher,
    so that group leads, its members in score order; the callback sees each group's leader and size once."""
    hs = [hyp(np.eye(4), 0.5, 0), hyp(small_motion(90.0, 1.0), 0.9, 1), hyp(small_motion(2.0, 0.01), 0.7, 2)]
    seen = []

    def conf(h, n):
        seen.append((h.chain, n))
        return {1: 0.2, 2: 0.8}[h.chain]
    ranked = rank_by_confidence(hs, conf)
    assert [h.chain for h in ranked] == [2, 0, 1]
    assert sorted(seen) == [(1, 1), (2, 2)]


def test_rank_by_confidence_computes_nothing_when_all_agree():
    hs = [hyp(small_motion(d, 0.0), 0.8 - 0.1 * k, k) for k, d in enumerate([0.0, 1.0, 2.0])]
    ranked = rank_by_confidence(hs, lambda h, n: pytest.fail("no confidence needed"))
    assert [h.chain for h in ranked] == [0, 1, 2]
