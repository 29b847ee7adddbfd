"""Tier 4, golden end to end for mode=nonrigid on the committed trained model: held-out deforming pairs."""
from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import TRAINED_NONRIGID

pytestmark = pytest.mark.skipif(not (TRAINED_NONRIGID / "manifest.json").exists(),
                                reason=f"no trained non-rigid model at {TRAINED_NONRIGID}")


@pytest.fixture(scope="module")
def pipe():
    from service.pipeline.nonrigid import NonRigidPipeline
    return NonRigidPipeline.load(TRAINED_NONRIGID, threads=2)


@pytest.fixture(scope="module")
def pairs():
    from bench.nonrigid import test_pairs
    return test_pairs(0.45, 1.01, 6)


def test_trained_correspondences_and_flow_on_held_out_pairs(pipe, pairs):
    """On held-out 4DMatch-like pairs the inlier ratio is well above the FPFH baseline's (11 % on this split in
    bench/nonrigid.py; a random or broken model gives ~1 %) and a quarter of the dense flow is within 5 cm
    (bench: AccR 41 %; the identity flow gives ~0 % because of the camera motion)."""
    from bench.nonrigid import correspondence_metrics
    irs, accs = [], []
    for p in pairs:
        r = pipe.register(p.src, p.ref)
        assert r.flow.shape == p.src.shape and np.isfinite(r.flow).all()
        m = correspondence_metrics(p, r.correspondences[:, :2].astype(int), r.flow.astype(np.float64))
        irs.append(m["ir"])
        accs.append(m["acc_r"])
    assert np.mean(irs) > 0.2, irs
    assert np.mean(accs) > 0.25, accs


def test_trained_same_answer_twice(pipe, pairs):
    p = pairs[0]
    a, b = pipe.register(p.src, p.ref, seed=3), pipe.register(p.src, p.ref, seed=3)
    assert np.array_equal(a.flow, b.flow) and np.array_equal(a.correspondences, b.correspondences)
