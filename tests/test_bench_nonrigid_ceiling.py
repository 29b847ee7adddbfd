"""bench/nonrigid_ceiling.py's label plan: the ground-truth superpoint matches, as training defines them."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from bench.nonrigid_ceiling import label_plan


def test_label_plan_marks_mutual_nearest_superpoints_within_the_radius_after_the_true_motion():
    rng = np.random.default_rng(0)
    src = rng.uniform(0, 1, (400, 3))
    warped = src + [0.5, 0.0, 0.0]                                     # a pure shift, known to the "pair"
    ref = np.concatenate([warped[:200], rng.uniform(5, 6, (50, 3))])   # half the source seen, plus clutter
    pair = SimpleNamespace(src=src, ref=ref, src_warped=warped)
    sp_s, sp_r = src[::10], ref[::5]                                   # superpoints: a subset of each cloud
    s_in = SimpleNamespace(points_c=(sp_s - src.mean(0)).astype(np.float32))   # the pipeline re-centres each cloud
    r_in = SimpleNamespace(points_c=(sp_r - ref.mean(0)).astype(np.float32))
    x0, steps = label_plan(pair, 0.03)(s_in, r_in, None, 0, None, None)
    assert steps == 0 and x0.shape == (len(sp_s), len(sp_r))
    i, j = np.nonzero(x0)
    assert len(i) > 0 and (x0.sum(1) <= 1).all() and (x0.sum(0) <= 1).all()            # one-to-one
    np.testing.assert_allclose(sp_s[i] + [0.5, 0, 0], sp_r[j], atol=0.03 + 1e-6)         # right under the motion
    assert (sp_r[j] < 2).all()                                                           # never the clutter
