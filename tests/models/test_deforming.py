"""Tier 1, data: the procedural deforming shapes (models.data.deforming) and their cached training pairs."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from models.data.deforming import (NUM_STATES, TEST_SEEDS, fragment_pair, make_deform_fragments, make_sequence,
                                   pairs_in_range)


def test_sequence_is_deterministic_and_covers_the_families():
    a, b = make_sequence(7), make_sequence(7)
    assert a.kind == b.kind and np.array_equal(a.states, b.states)
    kinds = {make_sequence(s).kind for s in range(12)}
    assert kinds == {"articulated", "sheet", "blob"}
    assert a.states.shape[0] == NUM_STATES and a.states.shape[2] == 3


@pytest.mark.parametrize("seed", [0, 1, 2, 5])
def test_states_really_deform_but_stay_smooth(seed):
    st = make_sequence(seed).states
    d = np.linalg.norm(st[1] - st[0], axis=1)
    assert d.max() > 0.05                                   # something moves ...
    # ... and the motion is smooth: neighbours on the surface move alike (no tearing)
    tree = cKDTree(st[0])
    _, nn = tree.query(st[0][::50], k=2)
    jump = np.linalg.norm((st[1] - st[0])[nn[:, 0]] - (st[1] - st[0])[nn[:, 1]], axis=1)
    assert np.percentile(jump, 95) < 0.03


def test_gt_flow_lands_on_the_target_where_they_overlap():
    seq, frags = make_deform_fragments(TEST_SEEDS[3])
    pairs = [fragment_pair(seq, frags, i, j) for i in range(len(frags)) for j in range(len(frags))
             if frags[i].state != frags[j].state]
    p = max(pairs, key=lambda q: q.overlap)
    assert p.overlap > 0.3
    d, _ = cKDTree(p.ref).query(p.src_warped)
    # the overlapping part of the source lands on target samples (1.5 mm depth noise on both)
    assert np.median(d[d < 0.02]) < 0.008
    np.testing.assert_allclose(p.src + p.flow, p.src_warped)
    # a rigid fit cannot explain the motion: it is non-rigid
    from service.pipeline.pose import weighted_procrustes
    t = weighted_procrustes(p.src, p.src_warped)
    res = np.linalg.norm(p.src @ t[:3, :3].T + t[:3, 3] - p.src_warped, axis=1)
    assert np.median(res) > 0.005


def test_pairs_in_range_respects_the_bounds():
    ps = pairs_in_range(TEST_SEEDS[0], 0.15, 0.45, 3, np.random.default_rng(0))
    assert ps and all(0.15 <= p.overlap < 0.45 and p.states[0] != p.states[1] for p in ps)


def test_cached_pairs_carry_consistent_gt(tmp_path):
    from models.config import nonrigid_config
    from models.data.deform_dataset import DeformPairSampler, build_deform_cache
    cfg = nonrigid_config()
    files = build_deform_cache([11], cfg.preprocess, tmp_path, workers=1)
    sampler = DeformPairSampler(files, cfg.preprocess.match_radius)
    p = sampler.sample(np.random.default_rng(0))
    assert p.src_warped is not None and p.src_warped.shape == p.src.points_c.shape
    assert len(p.matches) > 3
    i, j = p.matches[:, 0], p.matches[:, 1]
    assert np.linalg.norm(p.src_warped[i] - p.ref.points_c[j], axis=1).max() < cfg.preprocess.match_radius
