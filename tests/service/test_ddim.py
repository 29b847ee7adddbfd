"""Tier 1: the NumPy DDIM step against closed-form values; the schedule from the manifest."""
from __future__ import annotations

import json

import numpy as np
import pytest

from service.pipeline.ddim import DdimSchedule, ddim_step, inference_timesteps, rigid_noise


def toy_schedule() -> DdimSchedule:
    ab = np.linspace(0.999, 0.01, 10)
    return DdimSchedule(ab, np.array([9, 6, 3, 0]))


def test_ddim_step_closed_form():
    s = toy_schedule()
    x_t = np.array([[0.3, -1.2], [2.0, 0.5]])
    x0 = np.array([[1.0, 0.0], [0.0, 1.0]])
    for i in range(3):
        a_t, a_p = s.alpha_bar[s.timesteps[i]], s.alpha_bar[s.timesteps[i + 1]]
        eps = (x_t - np.sqrt(a_t) * x0) / np.sqrt(1 - a_t)
        want = np.sqrt(a_p) * x0 + np.sqrt(1 - a_p) * eps
        np.testing.assert_allclose(ddim_step(s, i, x_t, x0), want, atol=1e-12)


def test_ddim_step_fixed_point_when_prediction_is_exact():
    s = toy_schedule()
    x0 = np.eye(3)
    eps = np.full((3, 3), 0.7)
    x_t = np.sqrt(s.alpha_bar_t(0)) * x0 + np.sqrt(1 - s.alpha_bar_t(0)) * eps
    x_prev = ddim_step(s, 0, x_t, x0)
    np.testing.assert_allclose(x_prev, np.sqrt(s.alpha_bar_prev(0)) * x0 + np.sqrt(1 - s.alpha_bar_prev(0)) * eps,
                               atol=1e-12)


def test_inference_timesteps_shape_and_order():
    for s in (1, 2, 5, 10, 20, 50):
        ts = inference_timesteps(s, 1000)
        assert len(ts) == s + 1 and ts[0] == 999 and ts[-1] == 0 and np.all(np.diff(ts) < 0)


def test_schedule_from_manifest_round_trip(golden_dir):
    sch = json.loads((golden_dir / "manifest.json").read_text())["schedule"]
    a = DdimSchedule.from_manifest(json.loads(json.dumps(sch)))
    b = DdimSchedule.from_manifest(sch)
    np.testing.assert_array_equal(a.alpha_bar, b.alpha_bar)
    np.testing.assert_array_equal(a.timesteps, sch["timesteps"])
    assert DdimSchedule.from_manifest(sch, 7).num_steps == 7
    with pytest.raises(ValueError):
        DdimSchedule.from_manifest({**sch, "timestep_spacing": "karras"}, 3)


def test_rigid_noise_law(rng):
    x = rigid_noise(rng, (200, 300), 1.5)
    assert x.dtype == np.float32 and np.abs(x).max() < 1.5
    assert abs(float(x.mean())) < 0.02 and 0.3 < float(x.std()) < 1.0
