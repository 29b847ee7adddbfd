"""bench/i2c_plan_support_probe.py: its count of the PnP's raw hypotheses near the truth."""
from __future__ import annotations

import numpy as np
import pytest

from bench.i2c_plan_support_probe import near_hypotheses
from service.pipeline.plan_pnp import PLAN_PNP_DEFAULTS
from service.pipeline.pose import make_transform
from tests.service.test_image_to_cloud import K160
from tests.service.test_plan_pnp import scene

pytest.importorskip("cv2")


def test_near_truth_hypotheses_are_found_and_ranked_first_by_the_count(rng):
    """A plan with a fifth of its patches right: P3P makes poses near the truth and the count ranks one of them
    first; against a pose 1 m away from the truth, none is near."""
    sp, t, pix, plan, _ = scene(rng, right=0.2)
    kw = {**PLAN_PNP_DEFAULTS, "hypotheses": 2000}
    got = near_hypotheses((plan, pix, sp, K160.matrix(), 4.0, 3), kw, t)
    assert got["hypotheses"] > 2000 and got["near_truth"] > 0 and got["best_near_rank"] == 0
    away = make_transform(t[:3, :3], t[:3, 3] + np.array([1.0, 0.0, 0.0]))
    none = near_hypotheses((plan, pix, sp, K160.matrix(), 4.0, 3), kw, away)
    assert none["near_truth"] == 0 and none["best_near_rank"] == -1 and none["hypotheses"] == got["hypotheses"]
