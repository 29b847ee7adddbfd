"""bench/rigid_denoiser_judge_probe.py's pieces without a model: the matrix a pose implies, the kept mass and
the per-split summary."""
from __future__ import annotations

import numpy as np

from bench.rigid_denoiser_judge_probe import TIMESTEPS, implied_matrix, kept_mass, summarise
from tests.conftest import random_rigid


def test_implied_matrix_marks_the_mutual_matches_of_the_pose():
    rng = np.random.default_rng(3)
    t = random_rigid(rng)
    src = rng.uniform(-3, 3, (40, 3))
    ref = np.concatenate([src[:30] @ t[:3, :3].T + t[:3, 3], rng.uniform(20, 30, (5, 3))])  # 30 shared, 5 far
    x0 = implied_matrix(t, src, ref, 0.075)
    assert x0.shape == (40, 35) and x0.dtype == np.float32
    np.testing.assert_array_equal(np.argwhere(x0 > 0), np.stack([np.arange(30), np.arange(30)], 1))
    assert implied_matrix(np.eye(4), src + 100.0, ref, 0.075).sum() == 0      # a pose far off implies nothing


def test_kept_mass_is_the_mean_prediction_on_the_implied_entries():
    x0 = np.zeros((3, 4), np.float32)
    x0[0, 1] = x0[2, 3] = 1.0
    pred = np.full((3, 4), 0.5, np.float32)
    pred[0, 1], pred[2, 3] = 0.2, 0.6
    assert kept_mass(x0, pred) == np.float32(0.4)
    assert kept_mass(np.zeros((3, 4), np.float32), pred) == 0.0


def _row(ok, conf, mass, gt_mass):
    r = {"ok": ok, "conf": conf, "fitness": [0.5] * len(ok), "shortlist_oracle_fit": any(ok),
         "shortlist_oracle_mass": any(ok)}
    for t in TIMESTEPS:
        r[f"mass{t}"], r[f"gt_mass{t}"] = mass, gt_mass
    return r


def test_summary_picks_by_each_score_and_counts_the_truths_mass():
    rows = [_row([False, True], [0.9, 0.1], [0.1, 0.3], 0.3),     # conf keeps the wrong answer, mass swaps
            _row([True, False], [0.8, 0.2], [0.4, 0.1], 0.4)]     # both keep the right answer
    s = summarise(rows)
    assert s["served"] == 0.5 and s["oracle"] == 1.0 and s["poses"] == 4 and s["right_poses"] == 2
    assert s["pick"]["conf"] == 0.5 and s["pick"]["mass500"] == 1.0
    assert s["auroc"]["mass500"] == 1.0 and s["auroc"]["conf"] == 0.25     # right 0.1, 0.8 vs wrong 0.9, 0.2
    assert s["gt_mass_beats_wrong_served"]["500"] == 1.0          # the one wrong answer: truth 0.3 > 0.1
