"""bench/rigid.py's own arithmetic: the "fits better than the truth" count (no model, no Open3D)."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from bench.rigid import COVER_DIST, RRE_MAX, summarise
from service.pipeline.pose import fitness_rmse, make_transform


def test_coverage_of_the_true_pose_and_of_a_shifted_one():
    """The coverage column is the service's fitness of a source subsample at COVER_DIST."""
    rng = np.random.default_rng(0)
    ref = rng.uniform(0, 1, (3000, 3))
    tree = cKDTree(ref)
    assert fitness_rmse(ref[::3], tree, np.eye(4), COVER_DIST)[0] == 1.0
    assert fitness_rmse(ref[::3], tree, make_transform(np.eye(3), np.array([5.0, 0, 0])), COVER_DIST)[0] == 0.0


def test_summarise_counts_failures_the_geometry_prefers():
    row = {"rte": 0.01, "ir": 0.5, "time_s": 0.1}
    rows = [{**row, "rre": 1.0, "coverage": 0.9, "gt_coverage": 0.9},               # right
            {**row, "rre": RRE_MAX + 90, "coverage": 0.8, "gt_coverage": 0.4},      # wrong, fits better
            {**row, "rre": RRE_MAX + 90, "coverage": 0.2, "gt_coverage": 0.4}]      # wrong, fits worse
    s = summarise(rows)
    assert s["recall"] == 1 / 3 and s["failed_but_fits_better_than_truth"] == 1
    assert "failed_but_fits_better_than_truth" not in summarise([{k: v for k, v in r.items() if "coverage" not in k}
                                                                 for r in rows])
